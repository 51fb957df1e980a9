"""The ground station's Zenoh link against a real peer session on loopback."""

from __future__ import annotations

import time
from collections.abc import Callable

import zenoh

from groundstation.link import FleetLink, GroundZenohSettings
from tests.helpers import free_tcp_port, latest_telemetry, wait_until
from tests.vehicle.test_interface import make_status, make_telemetry
from vehicle.interface import Keys
from vehicle.zenoh_bridge import ZenohSettings


def _publish_until(
    publish: Callable[[], object], predicate: Callable[[], object], timeout_s: float = 5.0
) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        publish()
        if wait_until(predicate, 0.1):
            return True
    return False


def test_a_vehicle_cannot_speak_for_another() -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    keys = Keys()
    link = FleetLink(keys, GroundZenohSettings(listen=(endpoint,)))
    peer = zenoh.open(ZenohSettings(connect=(endpoint,)).build())
    try:
        # Vehicle 2's keys carrying vehicle 3's messages: dropped and counted.
        impostor = make_telemetry(vehicle_id=3)
        honest = make_telemetry(vehicle_id=2)
        # Repeated until the peers have met (a put before that goes nowhere).
        assert _publish_until(
            lambda: peer.put(keys.telemetry(2), impostor.encode()), lambda: link.bad_messages >= 1
        )
        peer.put(keys.status(2), make_status(vehicle_id=3).encode())
        assert wait_until(lambda: link.bad_messages >= 2)
        assert link.latest(3) is None and link.status(3) is None
        # The same messages on their own keys count.
        peer.put(keys.telemetry(2), honest.encode())
        peer.put(keys.status(2), make_status(vehicle_id=2).encode())
        assert wait_until(lambda: link.latest(2) is not None and link.status(2) is not None)
        assert latest_telemetry(link, 2).vehicle_id == 2
    finally:
        peer.close()
        link.close()

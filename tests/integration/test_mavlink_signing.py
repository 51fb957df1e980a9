"""MAVLink 2 signing on the autopilot link: ``python -m sim_link --mavlink-signing-key`` with
pymavlink clients (unsigned, wrongly signed, replayed, correctly signed) and with the vehicle
process (``python -m vehicle --mavlink-signing-key``: MAVSDK behind its signing relay)."""

from __future__ import annotations

import math
import secrets
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from groundstation.link import FleetLink, GroundZenohSettings
from sim_link.signing import SignatureCheck, Verdict, signing_timestamp
from tests.helpers import VehicleProcess, free_tcp_port, telemetry_at_rest, wait_until
from tests.integration.conftest import MavClient, SimLinkProcess
from vehicle.interface import Command, CommandKind, Keys, VehicleMode

pytestmark = pytest.mark.integration

ARM = 400  # MAV_CMD_COMPONENT_ARM_DISARM
ARMED_FLAG = 128  # MAV_MODE_FLAG_SAFETY_ARMED


@pytest.fixture
def key_file(tmp_path: Path) -> tuple[Path, bytes]:
    key = secrets.token_bytes(32)
    path = tmp_path / "link.mavlink-key"
    path.write_text(key.hex() + "\n")
    return path, key


def _sign_with(client: MavClient, key: bytes | None, link_id: int = 1) -> None:
    signing = client.mav.signing
    signing.secret_key = key
    signing.sign_outgoing = key is not None
    signing.link_id = link_id
    signing.timestamp = signing_timestamp(time.time())


def _no_ack(client: MavClient, command: int, window_s: float = 1.0) -> bool:
    t = client.now()
    client.send(client.mav.command_long_encode(1, 1, command, 0, 1, *[math.nan] * 6))
    # An absence over a window: the client is not trusted, so no later request of its own
    # would be answered to show that this one was handled.
    time.sleep(window_s)
    return not client.select("COMMAND_ACK", lambda m: m.command == command, since=t)


def _setpoint(client: MavClient) -> Any:
    mask = 0b1101_1111_1000  # position only (velocity, acceleration, yaw, yaw rate ignored)
    return client.mav.set_position_target_local_ned_encode(
        0, 1, 1, 1, mask, 0.0, 0.0, -1.0, 0, 0, 0, 0, 0, 0, 0, 0
    )


@pytest.mark.timeout(90)
def test_signed_sim_link_ignores_unsigned_wrong_and_replayed_input(
    sim_factory: Callable[..., SimLinkProcess],
    mav_client_factory: Callable[..., MavClient],
    key_file: tuple[Path, bytes],
) -> None:
    path, key = key_file
    sim = sim_factory("--mavlink-signing-key", str(path))
    gcs = mav_client_factory(sim.ports.gcs_port, sim.ports.gcs_local(0))
    offboard = mav_client_factory(sim.ports.offboard_remote(0), sim.ports.offboard_local(0))
    gcs.heartbeat(timeout_s=30.0, since=-math.inf)

    # What the plant sends is signed with the key (a fresh checker: the stream is new to it).
    check = SignatureCheck(key)
    frames = [r.msg for r in gcs.select("HEARTBEAT")]
    assert frames
    assert all(
        check.check(bytes(m.get_msgbuf()), m.get_msgId(), time.time()) == Verdict.ACCEPTED
        for m in frames
    )

    # Unsigned, then signed with another key: the arm command is never answered or obeyed,
    # and setpoints are dropped.
    for phase_key in (None, secrets.token_bytes(32)):
        _sign_with(gcs, phase_key)
        _sign_with(offboard, phase_key)
        for _ in range(10):
            offboard.send(_setpoint(offboard))
        assert _no_ack(gcs, ARM), f"key {phase_key!r}: command answered"
    assert not gcs.heartbeat(timeout_s=2.0).base_mode & ARMED_FLAG

    # The right key: answered and armed. Its frame sent again (a replay) is ignored.
    _sign_with(gcs, key)
    ack = gcs.command_long(ARM, [1])
    assert ack.result == 0, ack  # MAV_RESULT_ACCEPTED
    assert gcs.heartbeat(timeout_s=2.0).base_mode & ARMED_FLAG
    replayed = gcs.sent[-1]
    t = gcs.now()
    gcs.send_raw(replayed)
    gcs.round_trip()  # a fresh signed request after it: an ACK of the replay comes first
    assert not gcs.select("COMMAND_ACK", since=t)
    _sign_with(offboard, key)
    for _ in range(5):
        offboard.send(_setpoint(offboard))
        time.sleep(0.02)
    offboard.round_trip()  # they have been handled

    stats = sim.final_stats()["vehicles"][0]
    gcs_stats, offboard_stats = stats["links"]["gcs"], stats["links"]["offboard"]
    assert gcs_stats["unsigned_rejected"] >= 1
    assert gcs_stats["bad_signature_rejected"] >= 1
    assert gcs_stats["replayed_rejected"] == 1
    assert offboard_stats["unsigned_rejected"] >= 10
    assert offboard_stats["bad_signature_rejected"] >= 10
    # Only the 5 signed setpoints reached the autopilot.
    assert stats["setpoint_timing"]["setpoints"] == 5


@pytest.mark.timeout(150)
@pytest.mark.parametrize("vehicle_has_key", [True, False], ids=["signed", "unsigned"])
def test_only_a_vehicle_with_the_key_flies_a_signed_sim_link(
    sim_factory: Callable[..., SimLinkProcess], key_file: tuple[Path, bytes], vehicle_has_key: bool
) -> None:
    path, _ = key_file
    sim = sim_factory("--mavlink-signing-key", str(path))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    vehicle_args = ["--mavlink-signing-key", str(path)] if vehicle_has_key else []
    with FleetLink(Keys(), GroundZenohSettings(listen=(endpoint,))) as link:
        vehicle = VehicleProcess(1, sim.ports.offboard_remote(0), endpoint, vehicle_args)
        try:

            def mode() -> VehicleMode | None:
                status = link.status(1)
                return status.mode if status else None

            # The plant's telemetry is signed; MAVSDK reads it either way.
            assert wait_until(lambda: mode() == VehicleMode.IDLE, 90), vehicle.output
            arm = link.send(1, Command(CommandKind.ARM), timeout_s=20.0)
            if not vehicle_has_key:
                assert not arm.accepted  # the plant never answered the unsigned ARM
            else:
                assert arm.accepted, arm.reason
                reply = link.send(1, Command(CommandKind.TAKEOFF, altitude_m=1.0))
                assert reply.accepted, reply.reason
                assert wait_until(lambda: mode() == VehicleMode.HOVER, 30), link.status(1)
                assert telemetry_at_rest(link, 1), "not at rest after the take-off"
                record = link.latest(1)
                assert record is not None
                assert record.telemetry.position_ned_m[2] == pytest.approx(-1.0, abs=0.15)
        finally:
            assert vehicle.stop() == 0, vehicle.output
    stats = sim.final_stats()["vehicles"][0]
    offboard = stats["links"]["offboard"]
    assert offboard["bad_signature_rejected"] == 0
    assert offboard["replayed_rejected"] == 0
    if vehicle_has_key:
        # Everything the vehicle sent was signed and accepted; its setpoints flew the hover.
        assert offboard["unsigned_rejected"] == 0
        assert stats["setpoint_timing"]["setpoints"] > 50
    else:
        assert offboard["unsigned_rejected"] > 0
        assert offboard["received"] == 0
        assert stats["setpoint_timing"]["setpoints"] == 0

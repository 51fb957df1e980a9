"""``python -m sim_link --load shared``: each vehicle's load message describes its own cable to
the one payload, over real UDP MAVLink."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest

from tests.integration.conftest import MavClient, SimLinkProcess

LOAD_COMPONENT_ID = 197


@pytest.mark.timeout(60)
def test_each_vehicle_reports_its_cable_to_the_shared_payload(
    sim_factory: Callable[..., SimLinkProcess], mav_client_factory: Callable[..., MavClient]
) -> None:
    radius = 0.8
    sim = sim_factory(
        "--load",
        "shared",
        "--payload-ring-radius-m",
        str(radius),
        "--load-mass-kg",
        "0.3",
        vehicles=2,
    )
    assert "shared payload 0.3 kg on 1.2 m cables" in sim.stderr
    for instance, north in ((0, radius), (1, -radius)):
        link = mav_client_factory(
            sim.ports.offboard_remote(instance), sim.ports.offboard_local(instance)
        )
        # Each vehicle's local frame starts where it spawned, so the payload (at home) is
        # ``north`` south of its origin.
        # (To 6 mm: the origin is on GPS_GLOBAL_ORIGIN's 1e-7 deg grid, as from a GPS fix.)
        position = link.wait_msg("LOCAL_POSITION_NED", timeout_s=10.0)
        assert position.x == pytest.approx(0.0, abs=0.006)
        assert position.y == pytest.approx(0.0, abs=0.006)
        load = link.wait(
            "DEBUG_FLOAT_ARRAY",
            lambda m: m.get_srcComponent() == LOAD_COMPONENT_ID and m.name == "LOAD",
            timeout_s=10.0,
        ).msg
        data = load.data
        # On the ground: payload at home, cable slack and pointing at it (horizontal, so
        # theta_L = -90 deg from vehicle 1 north of it, +90 deg from vehicle 2 south of it).
        assert data[4:7] == pytest.approx([-north, 0.0, 0.0], abs=0.006)
        assert data[4] - position.x == pytest.approx(-north, abs=1e-6)
        assert data[10] == 0.0  # slack
        assert data[11] == pytest.approx(1.2)
        assert data[12] == pytest.approx(0.3)
        assert math.degrees(data[1]) == pytest.approx(-90.0 if north > 0 else 90.0, abs=0.1)
        assert data[0] == pytest.approx(0.0, abs=1e-6)
    sim.stop()
    stats = sim.final_stats()
    assert stats["shared_payload"]["position_ned_m"] == [0.0, 0.0, 0.0]

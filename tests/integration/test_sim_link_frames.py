"""``python -m sim_link --frames``: each vehicle's local NED frame over real UDP MAVLink.

per-vehicle (the default) starts each vehicle's frame at its spawn point, as PX4's EKF2 does,
and says where in GPS_GLOBAL_ORIGIN; shared is one arena frame for all (motion capture)."""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from typing import Any

import pytest

from sim_link.mavlink_endpoint import Home
from tests.helpers import wait_until
from tests.integration.conftest import Mav, MavClient, SimLinkProcess

pytestmark = pytest.mark.integration

HOME = Home()  # sim_link's default --home
SPACING_M = 2.0  # its default --spacing-m: vehicle 2 spawns at arena (0, 2, 0)
LOAD_COMPONENT_ID = 197


def _from(system_id: int) -> Callable[[Any], bool]:
    return lambda m: m.get_srcSystem() == system_id and m.get_srcComponent() == 1


def _e7(degrees: float) -> int:
    return round(degrees * 1e7)


def _offboard(sim: SimLinkProcess, factory: Callable[..., MavClient], instance: int) -> MavClient:
    client = factory(sim.ports.offboard_remote(instance), sim.ports.offboard_local(instance))
    client.heartbeat(system_id=instance + 1, timeout_s=10.0, since=-math.inf)
    return client


def _global_ned_m(m: Any) -> tuple[float, float, float]:
    """GLOBAL_POSITION_INT (or GPS_RAW_INT) as arena NED, through PX4's inverse projection."""
    return HOME.to_local(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3)


def _local_target(mav: Any, system_id: int, north: float, east: float, down: float) -> Any:
    return mav.dialect.MAVLink_set_position_target_local_ned_message(
        0, system_id, 1, mav.dialect.MAV_FRAME_LOCAL_NED, 0x9F8, north, east, down,
        *[0.0] * 6, 0.0, 0.0,
    )  # fmt: skip


def _fly_offboard(
    client: MavClient, mav: Mav, system_id: int, target: tuple[float, ...]
) -> Any:  # a pymavlink LOCAL_POSITION_NED
    """Stream a LOCAL_NED position target, switch to offboard, arm; the vehicle's settled
    LOCAL_POSITION_NED near ``target``."""
    dialect = mav.dialect
    streamer = client.stream(lambda: _local_target(mav, system_id, *target), 20.0)
    assert wait_until(lambda: streamer.count >= 3, 2.0)
    mode = [dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *mav.OFFBOARD]
    ack = client.command_long(dialect.MAV_CMD_DO_SET_MODE, mode, target_system=system_id)
    assert ack.result == dialect.MAV_RESULT_ACCEPTED, ack
    ack = client.command_long(dialect.MAV_CMD_COMPONENT_ARM_DISARM, [1], target_system=system_id)
    assert ack.result == dialect.MAV_RESULT_ACCEPTED, ack
    t = client.now()
    client.wait(
        "LOCAL_POSITION_NED",
        lambda m: (
            _from(system_id)(m)
            and math.dist((m.x, m.y, m.z), target) < 0.05
            and math.hypot(m.vx, m.vy, m.vz) < 0.05
        ),
        timeout_s=20.0,
        since=t,
    )
    return client.wait_settled(client.now(), system_id=system_id).msg


def _load(client: MavClient, system_id: int) -> list[float]:
    return client.wait_msg(
        "DEBUG_FLOAT_ARRAY",
        lambda m: (
            m.get_srcSystem() == system_id
            and m.get_srcComponent() == LOAD_COMPONENT_ID
            and m.name == "LOAD"
        ),
        timeout_s=5.0,
    ).data


@pytest.mark.timeout(60)
def test_per_vehicle_frames_start_at_each_spawn_point(
    sim_factory: Callable[..., SimLinkProcess],
    mav_client_factory: Callable[..., MavClient],
    mav: Mav,
) -> None:
    sim = sim_factory(vehicles=2)
    assert "per-vehicle frames" in sim.stderr
    links = [_offboard(sim, mav_client_factory, i) for i in (0, 1)]
    global_ned = []
    for i, link in enumerate(links):
        system_id = i + 1
        local = link.wait_msg("LOCAL_POSITION_NED", _from(system_id))
        assert (local.x, local.y, local.z) == pytest.approx((0.0, 0.0, 0.0), abs=0.01)
        odometry = link.wait_msg("ODOMETRY", _from(system_id))
        assert (odometry.x, odometry.y, odometry.z) == pytest.approx((0.0, 0.0, 0.0), abs=0.01)
        position = link.wait_msg("GLOBAL_POSITION_INT", _from(system_id))
        assert position.relative_alt == pytest.approx(0, abs=10)
        global_ned.append(_global_ned_m(position))
        gps = link.wait_msg("GPS_RAW_INT", _from(system_id))
        assert gps.fix_type == mav.dialect.GPS_FIX_TYPE_3D_FIX
        assert _global_ned_m(gps)[:2] == pytest.approx(global_ned[i][:2], abs=0.02)
        # Home is the spawn point: the local frame's (0, 0, 0), and its geodetic point.
        home = link.wait_msg("HOME_POSITION", _from(system_id), timeout_s=3.0)
        # The local origin sits on GPS_GLOBAL_ORIGIN's grid (1e-7 deg, 1 mm), as EKF2 takes it
        # from a GPS fix: within 6 mm of the spawn point.
        assert (home.x, home.y, home.z) == pytest.approx((0.0, 0.0, 0.0), abs=0.006)
        lat, lon, _ = HOME.to_global(0.0, SPACING_M * i, 0.0)
        assert (home.latitude, home.longitude, home.altitude) == (_e7(lat), _e7(lon), 488_000)
    # The global positions still say where the vehicles are: vehicle 2 is 2 m east of 1
    # (1e-7 deg of GLOBAL_POSITION_INT is 1.1 cm north, 0.75 cm east here).
    east_of_1 = [b - a for a, b in zip(global_ned[0], global_ned[1], strict=True)]
    assert east_of_1 == pytest.approx([0.0, SPACING_M, 0.0], abs=0.02)


@pytest.mark.timeout(60)
def test_gps_global_origin_is_streamed_on_both_links_and_answered(
    sim_factory: Callable[..., SimLinkProcess],
    mav_client_factory: Callable[..., MavClient],
    mav: Mav,
) -> None:
    sim = sim_factory(vehicles=2)
    offboard = _offboard(sim, mav_client_factory, 1)
    gcs = mav_client_factory(sim.ports.gcs_port, sim.ports.gcs_local(1))  # vehicle 2's only
    lat, lon, alt = HOME.to_global(0.0, SPACING_M, 0.0)
    expected = (_e7(lat), _e7(lon), round(alt * 1000))
    t0 = offboard.now()
    for client in (offboard, gcs):
        origins = client.wait_count("GPS_GLOBAL_ORIGIN", 5, _from(2), timeout_s=7.0, since=t0)
        # 1 Hz, as PX4's onboard link: over four or more periods within 10 %, and none missed.
        # (Arrival times: one message once came 0.22 s late on a loaded machine, the next on
        # time.)
        periods = [b.t - a.t for a, b in itertools.pairwise(origins)]
        assert 0.9 < sum(periods) / len(periods) < 1.1, periods
        assert all(0.5 < p < 1.5 for p in periods), periods
        for origin in (r.msg for r in origins):
            assert (origin.latitude, origin.longitude, origin.altitude) == expected
    # On request (MAV_CMD_REQUEST_MESSAGE 49), at once.
    t = offboard.now()
    ack = offboard.command_long(
        mav.dialect.MAV_CMD_REQUEST_MESSAGE,
        [mav.dialect.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN],
        target_system=2,
    )
    assert ack.result == mav.dialect.MAV_RESULT_ACCEPTED
    answer = offboard.wait("GPS_GLOBAL_ORIGIN", _from(2), timeout_s=0.5, since=t)
    assert (answer.msg.latitude, answer.msg.longitude, answer.msg.altitude) == expected
    # Vehicle 2's origin is 2 m east of vehicle 1's (home).
    assert HOME.to_local(lat, lon, alt) == pytest.approx((0.0, SPACING_M, 0.0), abs=1e-6)


@pytest.mark.timeout(90)
def test_a_local_position_setpoint_flies_to_the_vehicles_own_frame(
    sim_factory: Callable[..., SimLinkProcess],
    mav_client_factory: Callable[..., MavClient],
    mav: Mav,
) -> None:
    sim = sim_factory(vehicles=2)
    link = _offboard(sim, mav_client_factory, 1)
    target = (1.0, 0.5, -1.5)  # local: arena (1.0, 2.5, -1.5)
    settled = _fly_offboard(link, mav, 2, target)
    assert (settled.x, settled.y, settled.z) == pytest.approx(target, abs=0.05)
    position = link.wait_msg("GLOBAL_POSITION_INT", _from(2))
    arena = _global_ned_m(position)
    assert arena == pytest.approx((1.0, 2.5, -1.5), abs=0.05)
    assert position.relative_alt == pytest.approx(1500, abs=50)
    # The load hangs below the vehicle, in the same local frame.
    local = link.wait_msg("LOCAL_POSITION_NED", _from(2))
    load = _load(link, 2)
    assert load[4:7] == pytest.approx([local.x, local.y, local.z + 0.6], abs=0.03)
    # Vehicle 1 never moved: its frame is its own.
    first = _offboard(sim, mav_client_factory, 0).wait_msg("LOCAL_POSITION_NED", _from(1))
    assert (first.x, first.y, first.z) == pytest.approx((0.0, 0.0, 0.0), abs=0.01)


@pytest.mark.timeout(60)
def test_the_load_position_is_in_the_vehicles_local_frame(
    sim_factory: Callable[..., SimLinkProcess], mav_client_factory: Callable[..., MavClient]
) -> None:
    sim = sim_factory(vehicles=2)
    link = _offboard(sim, mav_client_factory, 1)
    local = link.wait_msg("LOCAL_POSITION_NED", _from(2))
    load = _load(link, 2)
    # On the ground, the slung load rests next to its vehicle at local (0, 0), not 2 m east.
    assert math.hypot(load[4] - local.x, load[5] - local.y) < 0.6 + 1e-3
    assert math.hypot(load[4], load[5]) < 0.6 + 1e-3


@pytest.mark.timeout(90)
def test_shared_frames_are_one_arena_frame(
    sim_factory: Callable[..., SimLinkProcess],
    mav_client_factory: Callable[..., MavClient],
    mav: Mav,
) -> None:
    sim = sim_factory("--frames", "shared", vehicles=2)
    assert "shared frames" in sim.stderr
    link = _offboard(sim, mav_client_factory, 1)
    local = link.wait_msg("LOCAL_POSITION_NED", _from(2))
    assert (local.x, local.y, local.z) == pytest.approx((0.0, SPACING_M, 0.0), abs=0.01)
    origin = link.wait_msg("GPS_GLOBAL_ORIGIN", _from(2), timeout_s=3.0)
    assert (origin.latitude, origin.longitude, origin.altitude) == (473977420, 85455940, 488_000)
    home = link.wait_msg("HOME_POSITION", _from(2), timeout_s=3.0)
    assert (home.x, home.y, home.z) == pytest.approx((0.0, SPACING_M, 0.0))
    lat, lon, _ = HOME.to_global(0.0, SPACING_M, 0.0)
    assert (home.latitude, home.longitude) == (_e7(lat), _e7(lon))
    # Setpoints are arena positions: (1, 2.5) is 1 m north, 0.5 m east of the spawn point.
    settled = _fly_offboard(link, mav, 2, (1.0, 2.5, -1.5))
    assert (settled.x, settled.y, settled.z) == pytest.approx((1.0, 2.5, -1.5), abs=0.05)
    assert _global_ned_m(link.wait_msg("GLOBAL_POSITION_INT", _from(2))) == pytest.approx(
        (1.0, 2.5, -1.5), abs=0.05
    )
    load = _load(link, 2)
    assert load[4:6] == pytest.approx([settled.x, settled.y], abs=0.03)


@pytest.mark.timeout(60)
def test_set_gps_global_origin_moves_the_local_frame_as_px4(
    sim_factory: Callable[..., SimLinkProcess],
    mav_client_factory: Callable[..., MavClient],
    mav: Mav,
) -> None:
    """PX4's EKF2 takes a new origin and shifts the local position; the vehicle stays put."""
    sim = sim_factory(vehicles=2)
    link = _offboard(sim, mav_client_factory, 1)
    home = (473977420, 85455940, 488_000)
    t = link.send(mav.dialect.MAVLink_set_gps_global_origin_message(2, *home, 0))
    # Answered at once (a streamed one of the old origin may come first).
    link.wait(
        "GPS_GLOBAL_ORIGIN",
        lambda m: _from(2)(m) and (m.latitude, m.longitude, m.altitude) == home,
        timeout_s=0.5,
        since=t,
    )
    local = link.wait_msg("LOCAL_POSITION_NED", _from(2), since=link.now())
    assert (local.x, local.y, local.z) == pytest.approx((0.0, SPACING_M, 0.0), abs=0.01)
    home_position = link.wait_msg("HOME_POSITION", _from(2), timeout_s=3.0, since=link.now())
    assert (home_position.x, home_position.y) == pytest.approx((0.0, SPACING_M), abs=1e-3)

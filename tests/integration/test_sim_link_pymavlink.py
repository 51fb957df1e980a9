"""pymavlink as a second client of ``python -m sim_link``: the ground-control link (and raw UDP
on the offboard link), checked against what PX4 SITL does on the wire.

Each test starts its own sim_link process on ports unique to the session (fixture ``sim``); the
fixture ``gcs`` is a MavClient on vehicle 1's ground-control link.
"""

from __future__ import annotations

import itertools
import math
import random
import socket
import time
from collections.abc import Callable
from typing import Any

import pytest

from tests.helpers import SimLinkProcess, wait_until
from tests.integration.conftest import Mav, MavClient

pytestmark = pytest.mark.integration

PX4_MODES = {
    (1, 0),
    (2, 0),
    (3, 0),
    (4, 1),
    (4, 2),
    (4, 3),
    (4, 4),
    (4, 5),
    (4, 6),
    (5, 0),
    (6, 0),
    (7, 0),
}


def _from_autopilot(system_id: int = 1) -> Callable[[Any], bool]:
    return lambda m: m.get_srcSystem() == system_id and m.get_srcComponent() == 1


def _field_is(field: str, value: object) -> Callable[[Any], bool]:
    """A predicate for messages whose ``field`` equals ``value`` (bound now, not at call)."""
    return lambda m: bool(getattr(m, field) == value)


def _text_contains(part: str) -> Callable[[Any], bool]:
    return lambda m: part in m.text


def _rate_hz(client: MavClient, kind: str, window_s: float, system_id: int = 1) -> float:
    t0 = client.now()
    # A rate is a count over a window of time: nothing to await but the window's end.
    time.sleep(window_s)
    got = client.select(kind, _from_autopilot(system_id), since=t0, until=t0 + window_s)
    if len(got) < 2:
        return 0.0
    return (len(got) - 1) / (got[-1].t - got[0].t)


def _take_off(gcs: MavClient, mav: Mav, altitude_m: float = 1.5) -> tuple[float, float, float]:
    """Arm, NAV_TAKEOFF to ``altitude_m`` (via MIS_TAKEOFF_ALT), wait for AUTO_LOITER, settle."""
    mavlink = mav.dialect
    assert gcs.param_set("MIS_TAKEOFF_ALT", altitude_m).param_value == pytest.approx(altitude_m)
    ack = gcs.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1])
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED, ack
    t = gcs.now()
    ack = gcs.command_long(mavlink.MAV_CMD_NAV_TAKEOFF)
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED, ack
    gcs.wait_mode(mav.AUTO_TAKEOFF, 2.0, since=t)
    gcs.wait_mode(mav.AUTO_LOITER, 10.0, since=t)
    gcs.wait(
        "LOCAL_POSITION_NED",
        lambda m: abs(m.z + altitude_m) < 0.05 and math.hypot(m.vx, m.vy, m.vz) < 0.05,
        timeout_s=10.0,
    )
    return gcs.position()


@pytest.mark.timeout(60)
def test_heartbeat_identifies_a_px4_quadrotor(
    sim: SimLinkProcess, gcs: MavClient, mav: Mav
) -> None:
    mavlink = mav.dialect
    t0 = gcs.now()
    beats = gcs.wait_count("HEARTBEAT", 4, _from_autopilot(1), timeout_s=6.0, since=t0)
    assert len(beats) >= 3
    periods = [b.t - a.t for a, b in itertools.pairwise(beats)]
    assert all(0.8 < p < 1.2 for p in periods), periods  # 1 Hz, like PX4
    for beat in beats:
        hb = beat.msg
        assert hb.get_srcSystem() == 1  # instance 0 -> system id 1
        assert hb.type == mavlink.MAV_TYPE_QUADROTOR
        assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert hb.system_status == mavlink.MAV_STATE_STANDBY
        assert hb.mavlink_version == 3
        assert mav.decode_custom_mode(hb.custom_mode) in PX4_MODES
        assert hb.custom_mode & 0xFFFF == 0  # PX4's reserved low half
        assert beat.source == ("127.0.0.1", sim.ports.gcs_local(0))
    # The load tracker is a separate component that must not look like an autopilot.
    load = gcs.wait_msg("HEARTBEAT", lambda m: m.get_srcComponent() != 1, since=t0)
    assert load.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    assert load.autopilot == mavlink.MAV_AUTOPILOT_INVALID
    assert (load.base_mode, load.custom_mode) == (0, 0)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("sim", [{"vehicles": 2}], indirect=True)
def test_two_vehicles_have_their_own_system_ids_and_ports(
    sim: SimLinkProcess, mav: Mav, mav_client_factory: Callable[..., MavClient]
) -> None:
    ports = sim.ports
    start_line = sim.wait_for_start()
    for i in range(2):
        assert f"offboard udp {ports.offboard_local(i)}->{ports.offboard_remote(i)}" in start_line
        assert f"gcs udp {ports.gcs_local(i)}->{ports.gcs_port}" in start_line
    gcs_links = frozenset(("127.0.0.1", ports.gcs_local(i)) for i in (0, 1))
    gcs = mav_client_factory(ports.gcs_port, ports.gcs_local(0), peers=gcs_links)
    offboard = [
        mav_client_factory(ports.offboard_remote(i), ports.offboard_local(i)) for i in (0, 1)
    ]
    for i in (0, 1):  # a heartbeat of each vehicle on each link it should reach
        gcs.wait("HEARTBEAT", _from_autopilot(i + 1), timeout_s=5.0, since=-math.inf)
        offboard[i].wait("HEARTBEAT", _from_autopilot(i + 1), timeout_s=5.0, since=-math.inf)
    # Both ground-control links send to the one GCS port, each from its own socket.
    for i in (0, 1):
        beats = gcs.select("HEARTBEAT", _from_autopilot(i + 1))
        assert beats, f"no heartbeat from system {i + 1} on the GCS port"
        assert {b.source for b in beats} == {("127.0.0.1", ports.gcs_local(i))}
        assert all(b.msg.autopilot == mav.dialect.MAV_AUTOPILOT_PX4 for b in beats)
    # Each offboard link carries only its own vehicle, from 14580+i to 14540+i (shifted).
    for i, client in enumerate(offboard):
        systems = {r.msg.get_srcSystem() for r in client.select()}
        assert systems == {i + 1}, systems
        assert {r.source for r in client.select()} == {("127.0.0.1", ports.offboard_local(i))}
        ack = client.command_long(
            mav.dialect.MAV_CMD_REQUEST_MESSAGE,
            [mav.dialect.MAVLINK_MSG_ID_AUTOPILOT_VERSION],
            target_system=i + 1,
        )
        assert ack.result == mav.dialect.MAV_RESULT_ACCEPTED
        assert ack.get_srcSystem() == i + 1
        # Each starts its own local frame where it spawned (per-vehicle frames, the default);
        # vehicle i spawned spacing_m (2 m) east of vehicle i-1 (tests/integration/
        # test_sim_link_frames.py checks the geodetic side).
        lpn = client.wait_msg("LOCAL_POSITION_NED", _from_autopilot(i + 1))
        assert (lpn.x, lpn.y) == pytest.approx((0.0, 0.0), abs=0.01)


@pytest.mark.timeout(60)
def test_every_command_long_is_acknowledged(
    sim: SimLinkProcess, gcs: MavClient, mav: Mav, mav_client_factory: Callable[..., MavClient]
) -> None:
    mavlink = mav.dialect
    ok = mavlink.MAV_RESULT_ACCEPTED

    ack = gcs.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [1])
    assert ack.result == ok
    assert (ack.target_system, ack.target_component) == (gcs.system_id, gcs.component_id)
    assert ack.get_srcSystem() == 1 and ack.get_srcComponent() == 1
    gcs.wait_armed(True, 2.0)
    assert gcs.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [0]).result == ok
    gcs.wait_armed(False, 2.0)
    ack = gcs.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [2])
    assert ack.result == mavlink.MAV_RESULT_DENIED

    t = gcs.now()
    ack = gcs.command_long(31000)  # MAV_CMD_USER_1: nobody implements it
    assert ack.result == mavlink.MAV_RESULT_UNSUPPORTED
    gcs.wait_statustext("31000", since=t)
    # Addressed to another component of this system, or to another system: FAILED (PX4).
    ack = gcs.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, [148], target_component=42)
    assert ack.result == mavlink.MAV_RESULT_FAILED
    ack = gcs.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, [148], target_system=7)
    assert ack.result == mavlink.MAV_RESULT_FAILED

    t = gcs.now()
    ack = gcs.command_long(
        mavlink.MAV_CMD_REQUEST_MESSAGE, [mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION]
    )
    assert ack.result == ok
    version = gcs.wait_msg("AUTOPILOT_VERSION", timeout_s=1.0, since=t)
    assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    t = gcs.now()
    ack = gcs.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, [mavlink.MAVLINK_MSG_ID_HOME_POSITION])
    assert ack.result == ok
    home = gcs.wait_msg("HOME_POSITION", timeout_s=1.0, since=t)
    assert (home.latitude, home.longitude) == (473977420, 85455940)
    ack = gcs.command_long(mavlink.MAV_CMD_REQUEST_MESSAGE, [12345])
    assert ack.result != ok

    # A burst of assorted commands: one ACK each, none lost.
    burst = [31000 + i for i in range(10)]
    t = gcs.now()
    for command in burst:
        gcs.send(mavlink.MAVLink_command_long_message(1, 1, command, 0, *[math.nan] * 7))
    gcs.wait_count("COMMAND_ACK", len(burst), lambda m: m.command in burst, since=t)
    gcs.round_trip()  # a second ACK of any of them would have arrived by now
    acked = [r.msg.command for r in gcs.select("COMMAND_ACK", since=t)]
    assert sorted(acked) == sorted(burst)

    # SET_MESSAGE_INTERVAL applies to the link it came on, as in PX4.
    offboard = mav_client_factory(sim.ports.offboard_remote(0), sim.ports.offboard_local(0))
    attitude = mavlink.MAVLINK_MSG_ID_ATTITUDE
    ack = gcs.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [attitude, 1e6 / 50.0])
    assert ack.result == ok
    time.sleep(0.2)
    gcs_rate = _rate_hz(gcs, "ATTITUDE", 2.0)
    offboard_rate = _rate_hz(offboard, "ATTITUDE", 0.5)
    assert gcs_rate == pytest.approx(50.0, rel=0.2)
    assert offboard_rate == pytest.approx(100.0, rel=0.2)  # PX4 onboard default, unchanged
    assert gcs.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [attitude, -1]).result == ok
    time.sleep(0.2)
    assert _rate_hz(gcs, "ATTITUDE", 0.5) == 0.0  # -1 stops the stream
    assert gcs.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, [attitude, 0]).result == ok
    time.sleep(0.2)
    assert 0.0 < _rate_hz(gcs, "ATTITUDE", 1.0) < 50.0 * 0.8  # 0 -> the link's default


@pytest.mark.timeout(60)
def test_parameters_read_set_and_list(sim: SimLinkProcess, gcs: MavClient, mav: Mav) -> None:
    mavlink = mav.dialect
    real32 = mavlink.MAV_PARAM_TYPE_REAL32

    t = gcs.now()
    gcs.send(mavlink.MAVLink_param_request_list_message(1, 1))
    listed_count = gcs.wait_msg("PARAM_VALUE", since=t, timeout_s=2.0).param_count
    gcs.wait_count("PARAM_VALUE", listed_count, since=t, timeout_s=5.0)
    values = gcs.select("PARAM_VALUE", since=t)
    assert values
    count = values[0].msg.param_count
    by_index = {r.msg.param_index: r.msg for r in values}
    assert sorted(by_index) == list(range(count)), sorted(by_index)
    assert all(r.msg.param_type == real32 and r.msg.param_count == count for r in values)
    listed = {m.param_id: m.param_value for m in by_index.values()}
    assert listed["MIS_TAKEOFF_ALT"] == pytest.approx(2.5)  # PX4 defaults
    assert listed["COM_OF_LOSS_T"] == pytest.approx(1.0)
    assert listed["COM_DISARM_LAND"] == pytest.approx(2.0)

    # Every listed name reads back by name (param_index -1) and by index.
    for index, m in by_index.items():
        t = gcs.now()
        gcs.send(mavlink.MAVLink_param_request_read_message(1, 1, m.param_id.encode(), -1))
        echo = gcs.wait_msg(
            "PARAM_VALUE", _field_is("param_id", m.param_id), timeout_s=1.0, since=t
        )
        assert (echo.param_index, echo.param_type) == (index, real32)
        assert echo.param_value == pytest.approx(m.param_value)
    t = gcs.now()
    gcs.send(mavlink.MAVLink_param_request_read_message(1, 1, b"", 0))
    assert gcs.wait_msg("PARAM_VALUE", timeout_s=1.0, since=t).param_index == 0

    # PARAM_SET -> PARAM_VALUE echo with the same name, type and value (what MAVSDK checks).
    echo = gcs.param_set("MIS_TAKEOFF_ALT", 3.25)
    assert (echo.param_id, echo.param_type) == ("MIS_TAKEOFF_ALT", real32)
    assert echo.param_value == pytest.approx(3.25)
    t = gcs.now()
    gcs.send(mavlink.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1))
    assert gcs.wait_msg("PARAM_VALUE", since=t).param_value == pytest.approx(3.25)

    # Unknown names and bad values: no echo (PX4 stays silent), a STATUSTEXT, value unchanged.
    for name, value in (("NO_SUCH_PARAM", 1.0), ("MIS_TAKEOFF_ALT", math.nan)):
        t = gcs.now()
        gcs.send(mavlink.MAVLink_param_set_message(1, 1, name.encode(), value, real32))
        warned = gcs.wait("STATUSTEXT", lambda m: "Param set rejected" in m.text, 3.0, since=t)
        gcs.round_trip()  # an echo of the set would have arrived before this answer
        assert not gcs.select("PARAM_VALUE", _field_is("param_id", name), since=t)
        gcs.wait_sim_clock(warned.t, 1.0)  # the sim sends one warning a second per kind
    t = gcs.now()
    gcs.send(mavlink.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1))
    assert gcs.wait_msg("PARAM_VALUE", since=t).param_value == pytest.approx(3.25)


@pytest.mark.timeout(60)
def test_forced_disarm_in_the_air(sim: SimLinkProcess, gcs: MavClient, mav: Mav) -> None:
    mavlink = mav.dialect
    _take_off(gcs, mav, 1.5)

    t = gcs.now()
    ack = gcs.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [0])
    assert ack.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
    gcs.wait_statustext("not landed", since=t)
    assert gcs.heartbeat(since=gcs.now()).base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED

    t = gcs.now()
    ack = gcs.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, [0, 21196])  # MAVSDK kill()
    assert ack.result == mavlink.MAV_RESULT_ACCEPTED
    disarmed = gcs.wait_armed(False, 0.5, since=t)  # the new state is sent at once
    assert disarmed.t - t < 0.2
    # Motors off: it falls.
    fall = gcs.wait("LOCAL_POSITION_NED", lambda m: m.vz > 1.0, timeout_s=1.0, since=t)
    assert fall.t - t < 0.5
    gcs.wait(
        "EXTENDED_SYS_STATE",
        lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND,
        timeout_s=5.0,
        since=fall.t,
    )


def _bad_frames_in(datagram: bytes, mavlink: Any) -> int:
    """How many bad frames a fresh robust parser finds in one datagram, counting an incomplete
    trailing frame as one (a MAVLink frame never spans UDP datagrams)."""
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    found = parser.parse_buffer(datagram) or []
    bad = sum(isinstance(m, mavlink.MAVLink_bad_data) for m in found)
    return bad + (1 if parser.buf_len() > 0 else 0)


@pytest.mark.timeout(90)
def test_bad_input_is_dropped_counted_and_harmless(
    sim: SimLinkProcess, gcs: MavClient, mav: Mav, mav_client_factory: Callable[..., MavClient]
) -> None:
    """Garbage on the offboard link while the vehicle hovers in offboard on setpoints streamed
    over the ground-control link: nothing moves it, the process keeps answering, and the stats
    at SIGINT count what was sent."""
    mavlink = mav.dialect
    ok = mavlink.MAV_RESULT_ACCEPTED
    rng = random.Random(20240611)
    offboard = mav_client_factory(sim.ports.offboard_remote(0), sim.ports.offboard_local(0))
    offboard.heartbeat(timeout_s=5.0, since=-math.inf)

    hold = _take_off(gcs, mav, 1.5)
    streamer = gcs.stream(lambda: mav.position_target(*hold), 20.0)
    assert wait_until(lambda: streamer.count >= 3, 2.0)
    assert gcs.set_mode(*mav.OFFBOARD).result == ok
    in_offboard = gcs.wait_mode(mav.OFFBOARD, 3.0)
    gcs.wait_settled(in_offboard.t)
    hold = gcs.position()  # settled in offboard
    t_garbage = gcs.now()

    def answers(client: MavClient) -> bool:
        ack = client.command_long(
            mavlink.MAV_CMD_REQUEST_MESSAGE,
            [mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION],
            timeout_s=0.5,
        )
        return ack.result == ok

    # A kill command: if any corrupted copy got through, the vehicle would drop out of the sky.
    kill = offboard.encode(
        mavlink.MAVLink_command_long_message(
            1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 21196, 0, 0, 0, 0, 0
        )
    )
    garbage: list[bytes] = []
    for _ in range(40):  # random bytes
        garbage.append(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))))
    for _ in range(20):  # truncated frames
        garbage.append(kill[: rng.randrange(1, len(kill))])
    for _ in range(20):  # one flipped bit outside the framing bytes (magic, length, flags)
        flipped = bytearray(kill)
        byte = rng.choice([*range(3, 7), *range(10, len(kill))])
        flipped[byte] ^= 1 << rng.randrange(8)
        garbage.append(bytes(flipped))
    rng.shuffle(garbage)
    for i, datagram in enumerate(garbage):
        offboard.send_raw(datagram)
        time.sleep(0.002)
        if i % 20 == 19:
            assert answers(offboard), f"no answer after garbage datagram {i}"
    expected_bad = sum(_bad_frames_in(d, mavlink) for d in garbage)
    assert expected_bad >= len(garbage)

    # Bad setpoints, each far from the hold point so that accepting it would show.
    n, e, d = hold
    bad_setpoints = [
        (
            mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x9F8, math.nan, e, d, 0, 0, 0, 0, 0, 0, 0, 0
            ),
            "non-finite x",
            True,
        ),
        (
            mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x9C7, 0, 0, 0, 0, math.inf, 0, 0, 0, 0, 0, 0
            ),
            "non-finite vy",
            True,
        ),
        (
            mavlink.MAVLink_set_position_target_local_ned_message(
                0, 1, 1, mavlink.MAV_FRAME_GLOBAL, 0x9F8, n + 5, e, d, 0, 0, 0, 0, 0, 0, 0, 0
            ),
            "coordinate_frame",
            False,
        ),
        (
            mavlink.MAVLink_set_attitude_target_message(
                0, 1, 1, 7, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 2.0
            ),
            "thrust 2.0",
            False,
        ),
    ]
    for message, reason, _ in bad_setpoints:
        t = offboard.send(message)
        text = gcs.wait("STATUSTEXT", _text_contains(reason), timeout_s=2.0, since=t)
        assert "rejected" in text.msg.text.lower(), text.msg.text
        gcs.wait_sim_clock(text.t, 1.0)  # the sim sends at most one such warning per second
    flood = 200  # and a burst of the NaN one
    for _ in range(flood):
        offboard.send(bad_setpoints[0][0])
    offboard.round_trip()  # the flood has been handled

    # Unknown-message garbage from a stranger must not redirect the offboard link.
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind(("127.0.0.1", 0))
    stranger.settimeout(0.5)
    try:
        unknown_id = bytes([0xFD, 5, 0, 0, 0, 99, 99, 0xEF, 0xCD, 0xAB, 1, 2, 3, 4, 5, 0, 0])
        stranger.sendto(unknown_id, ("127.0.0.1", sim.ports.offboard_local(0)))
        t = offboard.round_trip()  # the stranger's datagram, sent first, has been handled
        assert wait_until(lambda: offboard.select("ATTITUDE", since=t), 0.5), (
            "offboard link stopped after a stranger"
        )
        with pytest.raises(TimeoutError):
            stranger.recvfrom(65535)
    finally:
        stranger.close()
    t_end = gcs.now()

    # Still answering on both links, still in offboard, and it never moved.
    assert answers(offboard) and answers(gcs)
    assert mav.decode_custom_mode(gcs.heartbeat(since=gcs.now()).custom_mode) == mav.OFFBOARD
    during = gcs.select("LOCAL_POSITION_NED", since=t_garbage, until=t_end)
    assert len(during) > 10 * (t_end - t_garbage) * 0.8  # GCS link streams it at 10 Hz
    worst = max(math.dist((r.msg.x, r.msg.y, r.msg.z), hold) for r in during)
    print(
        f"bad input: {len(garbage)} garbage datagrams ({expected_bad} bad frames), "
        f"{len(bad_setpoints) + flood} bad setpoints; worst deviation {worst * 100:.1f} cm"
    )
    assert worst < 0.1, worst
    assert all(
        r.msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        for r in gcs.select("HEARTBEAT", _from_autopilot(1), since=t_garbage)
    )

    streamer.stop()
    assert gcs.set_mode(*mav.AUTO_LOITER).result == ok
    assert sim.running()
    stats = sim.final_stats()  # SIGINT
    assert sim.returncode == 0
    vehicle = stats["vehicles"][0]
    off_link, gcs_link = vehicle["links"]["offboard"], vehicle["links"]["gcs"]
    n_nonfinite = sum(1 for _, _, nonfinite in bad_setpoints if nonfinite) + flood
    assert off_link["nonfinite_setpoints"] == n_nonfinite
    assert off_link["rejected_setpoints"] == len(bad_setpoints) + flood
    assert off_link["bad_packets"] == expected_bad
    assert off_link["unknown_messages"] >= 1  # the stranger's frame
    assert gcs_link["bad_packets"] == gcs_link["rejected_setpoints"] == 0
    assert vehicle["counters"]["offboard_rejected"] == len(bad_setpoints) + flood
    assert vehicle["counters"]["offboard_setpoints"] >= streamer.count * 0.95


@pytest.mark.timeout(60)
def test_timesync_requests_are_answered_like_px4(
    sim: SimLinkProcess, gcs: MavClient, mav: Mav
) -> None:
    """PX4 answers TIMESYNC (tc1 = 0) with its clock in tc1 and the request's ts1; the vehicle
    times these round trips to fly ahead of the link latency, and follows the autopilot's clock
    with them. An answer is not answered."""
    mavlink = mav.dialect
    for ts1 in (123_456_789, 987_654_321):
        t = gcs.now()
        gcs.send(mavlink.MAVLink_timesync_message(0, ts1))
        reply = gcs.wait_msg("TIMESYNC", _field_is("ts1", ts1), since=t, timeout_s=2.0)
        assert reply.tc1 > 0 and reply.get_srcSystem() == 1
        # Its clock in ns since boot, as PX4's (hrt, the simulator's in lockstep): the clock
        # of time_boot_ms. The GCS link streams ATTITUDE at 20 Hz: one within 0.1 s of it.
        attitude = gcs.wait_msg("ATTITUDE", since=t, timeout_s=2.0)
        assert abs(reply.tc1 / 1e9 - attitude.time_boot_ms / 1e3) < 0.1
    t = gcs.now()
    gcs.send(mavlink.MAVLink_timesync_message(5, 42))
    # A request sent after it is answered after it: an answer to the answer would be in first.
    gcs.send(mavlink.MAVLink_timesync_message(0, 777))
    gcs.wait_msg("TIMESYNC", lambda m: m.ts1 == 777, since=t, timeout_s=2.0)
    assert not gcs.select("TIMESYNC", lambda m: m.ts1 == 42, since=t)

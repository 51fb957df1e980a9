"""Contract tests of the wire interface: key expressions, message round-trips, and rejection of
malformed payloads with a ``MessageError`` that names the field."""

from __future__ import annotations

import contextlib
import json
import math
import struct
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.polynomial import polynomial as npoly
from numpy.testing import assert_allclose, assert_array_equal

from vehicle.interface import (
    MAGIC,
    MAX_POLYNOMIAL_DEGREE,
    MAX_TRAJECTORY_SAMPLES,
    MAX_TRAJECTORY_SEGMENTS,
    SCHEMA_VERSION,
    Command,
    CommandKind,
    CommandReply,
    ConsensusPlan,
    FleetFrame,
    FrameMode,
    FrameStatus,
    Geodetic,
    Heartbeat,
    Keys,
    MessageError,
    MessageType,
    OffsetStreamPlan,
    PolynomialTrajectory,
    SampledTrajectory,
    SetpointOffset,
    Status,
    Telemetry,
    VehicleMode,
    message_type,
    trajectory_from_json,
)

pytestmark = pytest.mark.untimed

PROPERTY = settings(
    max_examples=200, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow]
)


# --- builders -----------------------------------------------------------------------------------


def make_telemetry(**overrides: Any) -> Telemetry:
    values: dict[str, Any] = dict(
        vehicle_id=3,
        seq=1234,
        t_s=12.5,
        sample_unix_s=1.7e9 + 0.25,
        position_ned_m=(1.0, -2.0, -1.5),
        velocity_ned_m_s=(0.1, 0.2, -0.3),
        quaternion_wxyz=(1.0, 0.0, 0.0, 0.0),
        rates_frd_rad_s=(0.01, -0.02, 0.03),
        load_angles_rad=(0.1, -0.05),
        load_rates_rad_s=(0.0, 0.5),
        load_position_ned_m=(1.0, -2.0, -0.9),
        reference_position_ned_m=(2.0, -2.0, -1.5),
        armed=True,
        mode=VehicleMode.TRACKING,
        flight_mode=7,
        load_valid=True,
        autopilot_connected=True,
        battery_remaining=0.75,
        battery_voltage_v=11.5,
    )
    values.update(overrides)
    return Telemetry(**values)


def make_status(**overrides: Any) -> Status:
    values: dict[str, Any] = dict(
        vehicle_id=2,
        mode=VehicleMode.HOVER,
        reason="took off",
        failsafe="",
        active_trajectory="ref",
        loaded_trajectories=("ref", "swing_free"),
        counters={"rejected_inputs": 2, "commands_accepted": 7},
        autopilot_connected=True,
        autopilot_url="udpin://0.0.0.0:14541",
    )
    values.update(overrides)
    return Status(**values)


def reference_sampled(n: int = 21, *, full: bool = True) -> SampledTrajectory:
    """Reference maneuver: 1.5 m up, a cubic 2 m north in 4 s."""
    t = np.linspace(0.0, 4.0, n)
    s = t / 4.0
    zero = np.zeros_like(t)
    position = np.c_[2.0 * (3 * s**2 - 2 * s**3), zero, zero - 1.5]
    velocity = np.c_[2.0 * (6 * s - 6 * s**2) / 4.0, zero, zero]
    acceleration = np.c_[2.0 * (6 - 12 * s) / 16.0, zero, zero]
    if not full:
        return SampledTrajectory("ref_sampled", t, position)
    return SampledTrajectory("ref_sampled", t, position, velocity, acceleration, 0.1 * s)


def reference_polynomial(with_yaw: bool = False) -> PolynomialTrajectory:
    north = [0.0, 0.0, 0.375, -0.0625]
    axes = [north, [0.0] * 4, [-1.5, 0.0, 0.0, 0.0]]
    hold = [[2.0, 0.0, 0.0, 0.0], [0.0] * 4, [-1.5, 0.0, 0.0, 0.0]]
    if with_yaw:
        axes.append([0.0, 0.1, 0.0, 0.0])
        hold.append([0.4, 0.0, 0.0, 0.0])
    return PolynomialTrajectory("ref_poly", np.array([0.0, 4.0, 9.0]), np.array([axes, hold]))


def command_of(kind: CommandKind) -> Command:
    if kind == CommandKind.TAKEOFF:
        return Command(kind, altitude_m=1.5)
    if kind == CommandKind.LOAD_TRAJECTORY:
        return Command(kind, trajectory=reference_sampled())
    if kind == CommandKind.START_TRAJECTORY:
        return Command(kind, trajectory_id="ref_sampled", start_unix_s=1.7e9 + 3.0)
    if kind == CommandKind.START_CONSENSUS:
        plan = ConsensusPlan(
            "formation", 2, (0.0, 2.0, 0.0), 1, 1.0, (), 2.4, 1.2, 1.0, 0.5, 1.0,
            reference_sampled(), 1.7e9 + 3.0,
        )  # fmt: skip
        return Command(kind, consensus=plan)
    if kind == CommandKind.START_OFFSETS:
        return Command(kind, offsets=OffsetStreamPlan("lspi", 2.0, 0.2))
    if kind == CommandKind.SET_FRAME:
        return Command(kind, frame=FleetFrame(FrameMode.GPS, Geodetic(47.397742, 8.545594, 488.0)))
    return Command(kind)


def frame(kind: MessageType | int, body: bytes) -> bytes:
    return MAGIC + bytes((SCHEMA_VERSION, int(kind))) + body


def json_frame(kind: MessageType, body: object) -> bytes:
    return frame(kind, json.dumps(body).encode())


def command_payload(body: object) -> bytes:
    return json_frame(MessageType.COMMAND, body)


def sampled_body(**overrides: Any) -> dict[str, Any]:
    body: dict[str, Any] = {
        "kind": "sampled",
        "id": "t1",
        "t_s": [0.0, 1.0, 2.0],
        "position_ned_m": [[0.0, 0.0, -1.5], [0.5, 0.0, -1.5], [1.0, 0.0, -1.5]],
    }
    body.update(overrides)
    return body


def load_payload(trajectory: object) -> bytes:
    return command_payload({"kind": "load_trajectory", "trajectory": trajectory})


def reject(field: str, decode: Any, payload: Any) -> MessageError:
    with pytest.raises(MessageError) as info:
        decode(payload)
    assert info.value.field == field, str(info.value)
    assert str(info.value).startswith(f"{field}: ")
    return info.value


def bits(value: float) -> bytes:
    return struct.pack("<d", value)


def assert_trajectories_equal(a: object, b: object) -> None:
    assert type(a) is type(b)
    if isinstance(a, SampledTrajectory):
        assert isinstance(b, SampledTrajectory)
        assert a.trajectory_id == b.trajectory_id
        for name in (
            "t_s",
            "position_ned_m",
            "velocity_ned_m_s",
            "acceleration_ned_m_s2",
            "yaw_rad",
        ):
            x, y = getattr(a, name), getattr(b, name)
            if x is None:
                assert y is None, name
            else:
                assert_array_equal(x, y, err_msg=name)
    else:
        assert isinstance(a, PolynomialTrajectory) and isinstance(b, PolynomialTrajectory)
        assert a.trajectory_id == b.trajectory_id
        assert_array_equal(a.breaks_s, b.breaks_s)
        assert_array_equal(a.coefficients, b.coefficients)


def assert_commands_equal(a: Command, b: Command) -> None:
    assert a.kind == b.kind
    assert a.altitude_m == b.altitude_m
    assert a.trajectory_id == b.trajectory_id
    assert a.start_unix_s == b.start_unix_s
    if a.trajectory is None:
        assert b.trajectory is None
    else:
        assert_trajectories_equal(a.trajectory, b.trajectory)
    if a.consensus is None:
        assert b.consensus is None
    else:
        assert b.consensus is not None and a.consensus.to_json() == b.consensus.to_json()
    assert a.frame == b.frame


# --- round trips --------------------------------------------------------------------------------


def test_telemetry_round_trip() -> None:
    telemetry = make_telemetry()
    payload = telemetry.encode()
    assert payload[:2] == MAGIC and payload[2] == SCHEMA_VERSION
    assert message_type(payload) == MessageType.TELEMETRY
    assert Telemetry.decode(payload) == telemetry
    # decode is annotated with bytes, but takes any buffer (Zenoh hands out other kinds).
    assert Telemetry.decode(cast(bytes, bytearray(payload))) == telemetry
    assert Telemetry.decode(cast(bytes, memoryview(payload))) == telemetry


def test_telemetry_round_trip_keeps_nan_where_allowed() -> None:
    nan = float("nan")
    telemetry = make_telemetry(
        reference_position_ned_m=(nan, nan, nan),
        load_angles_rad=(nan, nan),
        load_valid=False,
        battery_remaining=nan,
        battery_voltage_v=nan,
        armed=False,
        mode=VehicleMode.CONNECTING,
        autopilot_connected=False,
    )
    decoded = Telemetry.decode(telemetry.encode())
    assert all(math.isnan(v) for v in decoded.reference_position_ned_m)
    assert all(math.isnan(v) for v in decoded.load_angles_rad)
    assert math.isnan(decoded.battery_remaining) and math.isnan(decoded.battery_voltage_v)
    assert decoded.mode is VehicleMode.CONNECTING
    assert (decoded.armed, decoded.load_valid, decoded.autopilot_connected) == (False,) * 3


def test_telemetry_wraps_sequence_and_flight_mode() -> None:
    decoded = Telemetry.decode(make_telemetry(seq=2**32 + 5, flight_mode=0x1FF).encode())
    assert decoded.seq == 5 and decoded.flight_mode == 0xFF


def test_status_round_trip() -> None:
    status = make_status()
    payload = status.encode()
    assert message_type(payload) == MessageType.STATUS
    assert Status.decode(payload) == status
    for mode in VehicleMode:
        quiet = make_status(mode=mode, counters={}, loaded_trajectories=(), failsafe="x")
        assert Status.decode(quiet.encode()) == quiet


def test_status_optional_fields_default() -> None:
    body = json.loads(make_status().encode()[4:])
    del body["counters"], body["autopilot_url"]
    decoded = Status.decode(json_frame(MessageType.STATUS, body))
    assert decoded.counters == {} and decoded.autopilot_url == ""


def test_status_autopilot_clock_rate_is_optional_and_checked() -> None:
    """The rate the vehicle flies its trajectories at (autopilot s per wall s): absent on the
    wire while unmeasured (NaN), else a number in [0.01, 100]."""
    measured = make_status(autopilot_clock_rate=0.4987)
    assert Status.decode(measured.encode()).autopilot_clock_rate == 0.4987
    body = json.loads(make_status().encode()[4:])
    assert "autopilot_clock_rate" not in body
    assert math.isnan(Status.decode(json_frame(MessageType.STATUS, body)).autopilot_clock_rate)
    for bad in (0.0, -1.0, 1000.0, "1.0", True, None):
        body["autopilot_clock_rate"] = bad
        with pytest.raises(MessageError, match=r"status\.autopilot_clock_rate"):
            Status.decode(json_frame(MessageType.STATUS, body))


def test_heartbeat_round_trip() -> None:
    heartbeat = Heartbeat(sent_unix_s=1.7e9 + 0.125, sequence=2**64 - 1)
    payload = heartbeat.encode()
    assert message_type(payload) == MessageType.HEARTBEAT
    assert Heartbeat.decode(payload) == heartbeat


@pytest.mark.parametrize("accepted", [True, False])
def test_command_reply_round_trip(accepted: bool) -> None:
    reply = CommandReply(accepted, "" if accepted else "takeoff needs mode ARMED", "takeoff")
    payload = reply.encode()
    assert message_type(payload) == MessageType.REPLY
    assert CommandReply.decode(payload) == reply


@pytest.mark.parametrize("kind", list(CommandKind))
def test_command_round_trip_every_kind(kind: CommandKind) -> None:
    command = command_of(kind)
    payload = command.encode()
    assert message_type(payload) == MessageType.COMMAND
    assert_commands_equal(Command.decode(payload), command)


@pytest.mark.parametrize(
    "trajectory",
    [
        reference_sampled(),
        reference_sampled(full=False),
        SampledTrajectory(
            "two",
            np.array([0.0, 0.5]),
            np.array([[0.0, 0.0, -1.0], [0.1, 0.2, -1.1]]),
            velocity_ned_m_s=np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]),
        ),
        reference_polynomial(),
        reference_polynomial(with_yaw=True),
        PolynomialTrajectory("constant", np.array([0.0, 1.0]), np.array([[[1.0], [2.0], [-3.0]]])),
        PolynomialTrajectory(
            "deg15", np.array([0.0, 0.5]), np.linspace(-1, 1, 3 * 16).reshape(1, 3, 16)
        ),
    ],
    ids=lambda t: t.trajectory_id,
)
def test_load_trajectory_round_trip(trajectory: SampledTrajectory | PolynomialTrajectory) -> None:
    command = Command(CommandKind.LOAD_TRAJECTORY, trajectory=trajectory)
    decoded = Command.decode(command.encode())
    assert_commands_equal(decoded, command)
    assert decoded.trajectory is not None
    assert decoded.trajectory.duration_s == trajectory.duration_s
    assert_trajectories_equal(trajectory_from_json(trajectory.to_json()), trajectory)


def test_trajectory_arrays_are_read_only_copies() -> None:
    t = np.array([0.0, 1.0])
    position = np.zeros((2, 3))
    trajectory = SampledTrajectory("ro", t, position)
    t[1] = 5.0
    position[1, 0] = 5.0
    assert trajectory.duration_s == 1.0 and trajectory.position_ned_m[1, 0] == 0.0
    with pytest.raises(ValueError):
        trajectory.position_ned_m[0, 0] = 1.0


# --- key expressions ----------------------------------------------------------------------------


def test_default_keys() -> None:
    keys = Keys()
    assert keys.root == "loadlift/default"
    assert keys.vehicle(1) == "loadlift/default/vehicle/1"
    assert keys.telemetry(3) == "loadlift/default/vehicle/3/telemetry"
    assert keys.status(3) == "loadlift/default/vehicle/3/status"
    assert keys.command(3) == "loadlift/default/vehicle/3/command"
    assert keys.alive(3) == "loadlift/default/vehicle/3/alive"
    assert keys.telemetry() == "loadlift/default/vehicle/*/telemetry"
    assert keys.status("*") == "loadlift/default/vehicle/*/status"
    assert keys.command() == "loadlift/default/vehicle/*/command"
    assert keys.alive() == "loadlift/default/vehicle/*/alive"
    assert keys.groundstation_alive == "loadlift/default/groundstation/alive"
    assert keys.groundstation_heartbeat == "loadlift/default/groundstation/heartbeat"


def test_custom_prefix_and_fleet() -> None:
    keys = Keys(prefix="lab-2", fleet="team_A")
    assert keys.telemetry(255) == "lab-2/team_A/vehicle/255/telemetry"
    assert keys.groundstation_heartbeat == "lab-2/team_A/groundstation/heartbeat"
    Keys(prefix="x" * 64, fleet="y")


@pytest.mark.parametrize("name", ["prefix", "fleet"])
@pytest.mark.parametrize(
    "value", ["", "a/b", "a*", "a b", "a$", "**", "x" * 65, "abc\n", "é", None, 3]
)
def test_keys_reject_bad_names(name: str, value: Any) -> None:  # Any: bad types too
    with pytest.raises(ValueError, match=name):
        Keys(**{name: value})


@pytest.mark.parametrize("vehicle_id", [0, 256, -1, 1000, True, 1.0, 2.5, None])
def test_vehicle_id_range(vehicle_id: Any) -> None:  # Any: bad types too
    keys = Keys()
    with pytest.raises(ValueError, match="vehicle_id"):
        keys.vehicle(vehicle_id)
    with pytest.raises(ValueError, match="vehicle_id"):
        keys.telemetry(vehicle_id)


@pytest.mark.parametrize("vehicle_id", ["3", "", "**", "1/telemetry"])
def test_vehicle_id_strings_other_than_wildcard(vehicle_id: str) -> None:
    with pytest.raises(ValueError, match="vehicle_id"):
        Keys().command(vehicle_id)


def test_vehicle_id_of_inverts_every_key() -> None:
    keys = Keys(prefix="lab", fleet="f1")
    for vehicle_id in range(1, 256):
        for make in (keys.telemetry, keys.status, keys.command, keys.alive):
            assert keys.vehicle_id_of(make(vehicle_id)) == vehicle_id


@pytest.mark.parametrize(
    "key",
    [
        "loadlift/default/vehicle/*/telemetry",
        "loadlift/default/vehicle/3",  # the vehicle's root itself, no sub-key
        "loadlift/default/groundstation/alive",
        "loadlift/other/vehicle/3/telemetry",
        "other/default/vehicle/3/telemetry",
        "loadliftX/default/vehicle/3/telemetry",
        "x/loadlift/default/vehicle/3/telemetry",
        "loadlift/default/vehicle/0/telemetry",
        "loadlift/default/vehicle/256/telemetry",
        "loadlift/default/vehicle/007/telemetry",
        "loadlift/default/vehicle/-3/telemetry",
        "loadlift/default/vehicle/\u0663/telemetry",  # a non-ASCII digit
        "",
    ],
)
def test_vehicle_id_of_rejects_foreign_keys(key: str) -> None:
    assert Keys().vehicle_id_of(key) is None


# --- header and framing -------------------------------------------------------------------------

DECODERS = [
    Telemetry.decode,
    Status.decode,
    Command.decode,
    CommandReply.decode,
    Heartbeat.decode,
    SetpointOffset.decode,
    message_type,
]


@pytest.mark.parametrize("decode", DECODERS)
def test_wrong_magic(decode: Any) -> None:
    payload = make_telemetry().encode()
    reject("header", decode, b"XX" + payload[2:])
    reject("header", decode, b"")
    reject("header", decode, MAGIC + bytes((SCHEMA_VERSION,)))


@pytest.mark.parametrize("decode", DECODERS)
@pytest.mark.parametrize("version", [0, SCHEMA_VERSION + 1, 255])
def test_wrong_schema_version(decode: Any, version: int) -> None:
    payload = bytearray(make_status().encode())
    payload[2] = version
    error = reject("header.version", decode, bytes(payload))
    assert str(version) in error.rule


@pytest.mark.parametrize("decode", DECODERS)
@pytest.mark.parametrize("kind", [0, 7, 99, 255])
def test_unknown_message_type(decode: Any, kind: int) -> None:
    error = reject("header.type", decode, frame(kind, b"{}"))
    assert str(kind) in error.rule


@pytest.mark.parametrize("decode", DECODERS)
def test_payload_must_be_bytes(decode: Any) -> None:
    reject("payload", decode, "LL\x01\x01")
    reject("payload", decode, None)


def test_payload_size_limit() -> None:
    from vehicle.interface import MAX_PAYLOAD_BYTES

    reject("payload", Command.decode, frame(MessageType.COMMAND, b" " * MAX_PAYLOAD_BYTES))


ENCODED = {
    MessageType.TELEMETRY: make_telemetry().encode(),
    MessageType.STATUS: make_status().encode(),
    MessageType.COMMAND: Command(CommandKind.ARM).encode(),
    MessageType.REPLY: CommandReply(True, "", "arm").encode(),
    MessageType.HEARTBEAT: Heartbeat(1.0, 1).encode(),
}
TYPED_DECODERS = {
    MessageType.TELEMETRY: Telemetry.decode,
    MessageType.STATUS: Status.decode,
    MessageType.COMMAND: Command.decode,
    MessageType.REPLY: CommandReply.decode,
    MessageType.HEARTBEAT: Heartbeat.decode,
}


@pytest.mark.parametrize("wanted", list(TYPED_DECODERS))
@pytest.mark.parametrize("sent", list(ENCODED))
def test_wrong_message_type_for_decoder(wanted: MessageType, sent: MessageType) -> None:
    if wanted == sent:
        TYPED_DECODERS[wanted](ENCODED[sent])
        return
    error = reject("header.type", TYPED_DECODERS[wanted], ENCODED[sent])
    assert wanted.name in error.rule and sent.name in error.rule


# --- telemetry rejects --------------------------------------------------------------------------


def test_truncated_or_padded_telemetry() -> None:
    payload = make_telemetry().encode()
    for cut in (1, 8, len(payload) - 4):
        error = reject("telemetry", Telemetry.decode, payload[:-cut])
        assert "bytes" in error.rule
    reject("telemetry", Telemetry.decode, payload + b"\x00")
    reject("telemetry", Telemetry.decode, payload[:4])


def test_telemetry_rejects_vehicle_id_zero() -> None:
    reject("telemetry.vehicle_id", Telemetry.decode, make_telemetry(vehicle_id=0).encode())


def test_telemetry_rejects_unknown_mode() -> None:
    payload = make_telemetry(mode=200).encode()
    reject("telemetry.mode", Telemetry.decode, payload)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize(
    ("name", "size"),
    [
        ("position_ned_m", 3),
        ("velocity_ned_m_s", 3),
        ("quaternion_wxyz", 4),
        ("rates_frd_rad_s", 3),
    ],
)
def test_telemetry_rejects_non_finite_vectors(name: str, size: int, value: float) -> None:
    for index in range(size):
        vector = [0.5] * size
        vector[index] = value
        payload = make_telemetry(**{name: tuple(vector)}).encode()
        reject(f"telemetry.{name}[{index}]", Telemetry.decode, payload)


@pytest.mark.parametrize("name", ["t_s", "sample_unix_s"])
def test_telemetry_rejects_non_finite_times(name: str) -> None:
    reject(f"telemetry.{name}", Telemetry.decode, make_telemetry(**{name: math.nan}).encode())


def test_heartbeat_rejects() -> None:
    payload = Heartbeat(1.0, 2).encode()
    reject("heartbeat", Heartbeat.decode, payload[:-1])
    reject("heartbeat", Heartbeat.decode, payload + b"\x00")
    reject("heartbeat.sent_unix_s", Heartbeat.decode, Heartbeat(math.inf, 2).encode())


# --- JSON bodies --------------------------------------------------------------------------------

JSON_DECODERS = {
    MessageType.STATUS: Status.decode,
    MessageType.COMMAND: Command.decode,
    MessageType.REPLY: CommandReply.decode,
}


@pytest.mark.parametrize("kind", list(JSON_DECODERS))
@pytest.mark.parametrize(
    "body",
    [
        b"",
        b"{",
        b"{not json}",
        b"\xff\xfe{}",
        b"{'kind': 'arm'}",
        b'{"kind": "arm"} x',
        b"[" * 100_000,
        b'{"a":' + b"9" * 5000 + b"}",
    ],
    ids=["empty", "open", "garbage", "not-utf8", "single-quotes", "trailing", "deep", "bigint"],
)
def test_non_json_body(kind: MessageType, body: bytes) -> None:
    reject("body", JSON_DECODERS[kind], frame(kind, body))


@pytest.mark.parametrize("kind", list(JSON_DECODERS))
@pytest.mark.parametrize("body", [b"[]", b"1", b'"text"', b"null", b"true"])
def test_json_body_must_be_object(kind: MessageType, body: bytes) -> None:
    reject("body", JSON_DECODERS[kind], frame(kind, body))


@pytest.mark.parametrize("constant", ["NaN", "Infinity", "-Infinity"])
def test_json_non_finite_constants(constant: str) -> None:
    body = f'{{"kind": "takeoff", "altitude_m": {constant}}}'.encode()
    error = reject("body", Command.decode, frame(MessageType.COMMAND, body))
    assert constant in error.rule
    trajectory = (
        f'{{"kind": "load_trajectory", "trajectory": {{"kind": "sampled", "id": "a", '
        f'"t_s": [0, {constant}], "position_ned_m": [[0, 0, 0], [0, 0, 0]]}}}}'
    )
    reject("body", Command.decode, frame(MessageType.COMMAND, trajectory.encode()))
    status = (
        make_status().encode().replace(b'"vehicle_id": 2', f'"vehicle_id": {constant}'.encode())
    )
    reject("body", Status.decode, status)


def test_json_overflowing_numbers_are_not_finite() -> None:
    # 1e400 parses to inf and 10**400 does not fit a float: both are non-finite input.
    for text, index in (("1e400", "[1,1]"), ("-1e400", "[1,1]"), ("1" + "0" * 400, "")):
        body = f'{{"kind": "takeoff", "altitude_m": {text}}}'.encode()
        reject("command.altitude_m", Command.decode, frame(MessageType.COMMAND, body))
        body = (
            f'{{"kind": "load_trajectory", "trajectory": {{"kind": "sampled", "id": "a", '
            f'"t_s": [0, 1], "position_ned_m": [[0, 0, 0], [0, {text}, 0]]}}}}'
        ).encode()
        reject(
            f"trajectory.position_ned_m{index}", Command.decode, frame(MessageType.COMMAND, body)
        )
    status = make_status().encode()
    reject(
        "status.vehicle_id",
        Status.decode,
        status.replace(b'"vehicle_id": 2', b'"vehicle_id": 1e400'),
    )
    huge = b'"vehicle_id": 1' + b"0" * 400
    reject("status.vehicle_id", Status.decode, status.replace(b'"vehicle_id": 2', huge))
    raw = status.replace(b'"rejected_inputs": 2', b'"rejected_inputs": 1e400')
    reject("status.counters.rejected_inputs", Status.decode, raw)


# --- status and reply rejects -------------------------------------------------------------------


@pytest.mark.parametrize(
    "name",
    [
        "vehicle_id",
        "mode",
        "reason",
        "failsafe",
        "active_trajectory",
        "loaded_trajectories",
        "autopilot_connected",
    ],
)
def test_status_missing_fields(name: str) -> None:
    body = json.loads(make_status().encode()[4:])
    del body[name]
    error = reject(f"status.{name}", Status.decode, json_frame(MessageType.STATUS, body))
    assert error.rule == "missing"


@pytest.mark.parametrize("mode", ["FLYING", "hover", 4, None, ""])
def test_status_unknown_mode(mode: object) -> None:
    body = json.loads(make_status().encode()[4:])
    body["mode"] = mode
    error = reject("status.mode", Status.decode, json_frame(MessageType.STATUS, body))
    assert "HOVER" in error.rule


@pytest.mark.parametrize(
    ("name", "value", "field"),
    [
        ("vehicle_id", "two", "status.vehicle_id"),
        ("vehicle_id", None, "status.vehicle_id"),
        ("vehicle_id", 0, "status.vehicle_id"),
        ("vehicle_id", 256, "status.vehicle_id"),
        ("vehicle_id", 2.7, "status.vehicle_id"),
        ("vehicle_id", True, "status.vehicle_id"),
        ("counters", {"a": "x"}, "status.counters.a"),
        ("counters", {"a": 1.5}, "status.counters.a"),
        ("counters", {"a": -1}, "status.counters.a"),
        ("counters", 3, "status.counters"),
        ("loaded_trajectories", 5, "status.loaded_trajectories"),
        ("loaded_trajectories", ["ok", 7], "status.loaded_trajectories[1]"),
        ("loaded_trajectories", ["t"] * 65, "status.loaded_trajectories"),
        ("reason", ["a list"], "status.reason"),
        ("reason", "x" * 513, "status.reason"),
        ("failsafe", None, "status.failsafe"),
        ("autopilot_connected", "false", "status.autopilot_connected"),
        ("autopilot_connected", 0, "status.autopilot_connected"),
    ],
)
def test_status_wrong_types(name: str, value: object, field: str) -> None:
    body = json.loads(make_status().encode()[4:])
    body[name] = value
    reject(field, Status.decode, json_frame(MessageType.STATUS, body))


def test_status_missing_fields_are_named() -> None:
    body = json.loads(make_status().encode()[4:])
    del body["failsafe"]
    error = reject("status.failsafe", Status.decode, json_frame(MessageType.STATUS, body))
    assert error.rule == "missing"


def test_status_cuts_long_texts_so_it_stays_decodable() -> None:
    status = make_status(reason="why " * 500)
    decoded = Status.decode(status.encode())
    assert decoded.reason == status.reason[:512]


@pytest.mark.parametrize("accepted", [None, "yes", 1, 0, []])
def test_reply_accepted_must_be_bool(accepted: object) -> None:
    body: dict[str, Any] = {"reason": "", "command": "arm"}
    if accepted is not None:
        body["accepted"] = accepted
    reject("reply.accepted", CommandReply.decode, json_frame(MessageType.REPLY, body))


# --- command rejects ----------------------------------------------------------------------------


@pytest.mark.parametrize("kind", [None, "fly", "ARM", 3, [], {}, True])
def test_command_unknown_kind(kind: object) -> None:
    body = {} if kind is None else {"kind": kind}
    error = reject("command.kind", Command.decode, command_payload(body))
    assert "load_trajectory" in error.rule


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"kind": "takeoff"}, "command.altitude_m"),
        ({"kind": "takeoff", "altitude_m": "1.5"}, "command.altitude_m"),
        ({"kind": "takeoff", "altitude_m": True}, "command.altitude_m"),
        ({"kind": "takeoff", "altitude_m": 0.05}, "command.altitude_m"),
        ({"kind": "takeoff", "altitude_m": 101.0}, "command.altitude_m"),
        ({"kind": "load_trajectory"}, "command.trajectory"),
        ({"kind": "load_trajectory", "trajectory": None}, "trajectory"),
        ({"kind": "load_trajectory", "trajectory": [1, 2]}, "trajectory"),
        ({"kind": "start_trajectory", "start_unix_s": 1.0}, "command.trajectory_id"),
        ({"kind": "start_trajectory", "trajectory_id": "a"}, "command.start_unix_s"),
        (
            {"kind": "start_trajectory", "trajectory_id": "a", "start_unix_s": -1.0},
            "command.start_unix_s",
        ),
        (
            {"kind": "start_trajectory", "trajectory_id": "a", "start_unix_s": "now"},
            "command.start_unix_s",
        ),
        (
            {"kind": "start_trajectory", "trajectory_id": "a/b", "start_unix_s": 1.0},
            "command.trajectory_id",
        ),
        (
            {"kind": "start_trajectory", "trajectory_id": "a\n", "start_unix_s": 1.0},
            "command.trajectory_id",
        ),
        (
            {"kind": "start_trajectory", "trajectory_id": 7, "start_unix_s": 1.0},
            "command.trajectory_id",
        ),
        ({"kind": "arm", "trajectory_id": ""}, "command.trajectory_id"),
        ({"kind": "arm", "altitude_m": [1]}, "command.altitude_m"),
    ],
)
def test_command_bad_fields(body: dict[str, Any], field: str) -> None:
    reject(field, Command.decode, command_payload(body))


@pytest.mark.parametrize(
    ("trajectory", "field"),
    [
        ({"id": "a", "t_s": [0, 1]}, "trajectory.kind"),
        (sampled_body(kind="spline"), "trajectory.kind"),
        (sampled_body(kind=None), "trajectory.kind"),
        ({k: v for k, v in sampled_body().items() if k != "id"}, "trajectory.id"),
        ({k: v for k, v in sampled_body().items() if k != "t_s"}, "trajectory.t_s"),
        (
            {k: v for k, v in sampled_body().items() if k != "position_ned_m"},
            "trajectory.position_ned_m",
        ),
        (
            {"kind": "polynomial", "id": "p", "coefficients": [[[0], [0], [0]]]},
            "trajectory.breaks_s",
        ),
        ({"kind": "polynomial", "id": "p", "breaks_s": [0, 1]}, "trajectory.coefficients"),
        (sampled_body(id=""), "trajectory.id"),
        (sampled_body(id="x" * 65), "trajectory.id"),
        (sampled_body(id="a b"), "trajectory.id"),
        (sampled_body(id=5), "trajectory.id"),
        (sampled_body(t_s=["0", "1", "2"]), "trajectory.t_s"),
        (sampled_body(t_s=[False, True, True]), "trajectory.t_s"),
        (sampled_body(t_s=[0, None, 2]), "trajectory.t_s"),
        (sampled_body(t_s="012"), "trajectory.t_s"),
        (sampled_body(t_s={"0": 0}), "trajectory.t_s"),
        (sampled_body(position_ned_m=[[0, 0, 0], [0, 0], [0, 0, 0]]), "trajectory.position_ned_m"),
        (sampled_body(position_ned_m=[[0, 0, "x"]] * 3), "trajectory.position_ned_m"),
    ],
)
def test_trajectory_bad_fields(trajectory: dict[str, Any], field: str) -> None:
    reject(field, Command.decode, load_payload(trajectory))


# --- sampled trajectory rules -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("t_s", "field"),
    [
        ([0.0, 1.0, 1.0, 2.0], "trajectory.t_s[2]"),
        ([0.0, 2.0, 1.0, 3.0], "trajectory.t_s[2]"),
        ([0.0, 1.0, 2.0, 2.0 - 1e-9], "trajectory.t_s[3]"),
        ([0.0, 0.0, 1.0, 2.0], "trajectory.t_s[1]"),
    ],
)
def test_sampled_time_must_increase(t_s: list[float], field: str) -> None:
    body = sampled_body(t_s=t_s, position_ned_m=[[0, 0, -1]] * 4)
    error = reject(field, Command.decode, load_payload(body))
    assert "increase" in error.rule


@pytest.mark.parametrize("start", [0.5, -0.1, 1e-9])
def test_sampled_time_must_start_at_zero(start: float) -> None:
    body = sampled_body(t_s=[start, 1.0, 2.0])
    reject("trajectory.t_s[0]", Command.decode, load_payload(body))


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"t_s": [0.0]}, "trajectory.t_s"),
        ({"t_s": []}, "trajectory.t_s"),
        ({"t_s": 0.0}, "trajectory.t_s"),
        ({"t_s": [[0.0, 1.0, 2.0]]}, "trajectory.t_s"),
        ({"position_ned_m": [[0, 0], [0, 0], [0, 0]]}, "trajectory.position_ned_m"),
        ({"position_ned_m": [[0, 0, 0]] * 2}, "trajectory.position_ned_m"),
        ({"position_ned_m": [[0, 0, 0, 0]] * 3}, "trajectory.position_ned_m"),
        ({"position_ned_m": [0, 0, 0]}, "trajectory.position_ned_m"),
        ({"velocity_ned_m_s": [[0, 0, 0]] * 4}, "trajectory.velocity_ned_m_s"),
        ({"velocity_ned_m_s": [0, 0, 0]}, "trajectory.velocity_ned_m_s"),
        ({"acceleration_ned_m_s2": [[0, 0]] * 3}, "trajectory.acceleration_ned_m_s2"),
        ({"yaw_rad": [0, 0]}, "trajectory.yaw_rad"),
        ({"yaw_rad": [[0], [0], [0]]}, "trajectory.yaw_rad"),
    ],
)
def test_sampled_shapes(overrides: dict[str, Any], field: str) -> None:
    error = reject(field, Command.decode, load_payload(sampled_body(**overrides)))
    assert "shape" in error.rule or "samples" in error.rule


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_sampled_non_finite_entries_name_the_index(bad: float) -> None:
    n = 4
    t = np.arange(n, dtype=float)
    cases = {
        "t_s": (2,),
        "position_ned_m": (3, 1),
        "velocity_ned_m_s": (1, 2),
        "acceleration_ned_m_s2": (0, 0),
        "yaw_rad": (1,),
    }
    for name, index in cases.items():
        arrays: dict[str, Any] = {
            "t_s": t.copy(),
            "position_ned_m": np.zeros((n, 3)),
            "velocity_ned_m_s": np.zeros((n, 3)),
            "acceleration_ned_m_s2": np.zeros((n, 3)),
            "yaw_rad": np.zeros(n),
        }
        arrays[name][index] = bad
        field = f"trajectory.{name}[{','.join(map(str, index))}]"
        with pytest.raises(MessageError) as info:
            SampledTrajectory("nf", **arrays)
        assert info.value.field == field and info.value.rule == "must be finite"


def test_non_finite_on_the_wire_names_the_index() -> None:
    body = sampled_body(velocity_ned_m_s=[[0, 0, 0], [0, 0, 0], [0, 12345, 0]])
    payload = load_payload(body).replace(b"12345", b"1e999")  # parses to inf
    reject("trajectory.velocity_ned_m_s[2,1]", Command.decode, payload)


def test_too_many_samples() -> None:
    n = MAX_TRAJECTORY_SAMPLES + 1
    with pytest.raises(MessageError) as info:
        SampledTrajectory("big", np.arange(n, dtype=float), np.zeros((n, 3)))
    assert info.value.field == "trajectory.t_s" and str(MAX_TRAJECTORY_SAMPLES) in info.value.rule
    body = sampled_body(t_s=list(range(n)), position_ned_m=[])
    reject("trajectory.t_s", Command.decode, load_payload(body))
    n = MAX_TRAJECTORY_SAMPLES
    SampledTrajectory("biggest", np.arange(n) * 0.004, np.zeros((n, 3)))  # 800 s, under the cap


def test_too_long_a_trajectory() -> None:
    with pytest.raises(MessageError) as info:
        SampledTrajectory("long", np.array([0.0, 901.0]), np.zeros((2, 3)))
    assert info.value.field == "trajectory.t_s" and "900" in info.value.rule
    with pytest.raises(MessageError) as info:
        PolynomialTrajectory("long", np.array([0.0, 901.0]), np.zeros((1, 3, 1)))
    assert info.value.field == "trajectory.breaks_s"


# --- polynomial trajectory rules ----------------------------------------------------------------


@pytest.mark.parametrize("axes", [1, 2, 5])
def test_polynomial_axis_count(axes: int) -> None:
    with pytest.raises(MessageError) as info:
        PolynomialTrajectory("p", np.array([0.0, 1.0]), np.zeros((1, axes, 4)))
    assert info.value.field == "trajectory.coefficients" and "axes" in info.value.rule


@pytest.mark.parametrize("count", [0, MAX_POLYNOMIAL_DEGREE + 2, 40])
def test_polynomial_degree(count: int) -> None:
    with pytest.raises(MessageError) as info:
        PolynomialTrajectory("p", np.array([0.0, 1.0]), np.zeros((1, 3, count)))
    assert info.value.field == "trajectory.coefficients" and "degree" in info.value.rule
    body = {
        "kind": "polynomial",
        "id": "p",
        "breaks_s": [0, 1],
        "coefficients": np.zeros((1, 3, count)).tolist(),
    }
    reject("trajectory.coefficients", Command.decode, load_payload(body))


@pytest.mark.parametrize(
    ("breaks", "coefficients", "field"),
    [
        ([0.0], np.zeros((0, 3, 2)), "trajectory.breaks_s"),
        ([0.5, 1.0], np.zeros((1, 3, 2)), "trajectory.breaks_s[0]"),
        ([0.0, 1.0, 1.0], np.zeros((2, 3, 2)), "trajectory.breaks_s"),
        ([0.0, 2.0, 1.0], np.zeros((2, 3, 2)), "trajectory.breaks_s"),
        ([[0.0, 1.0]], np.zeros((1, 3, 2)), "trajectory.breaks_s"),
        ([0.0, 1.0, 2.0], np.zeros((1, 3, 2)), "trajectory.coefficients"),
        ([0.0, 1.0], np.zeros((3, 2)), "trajectory.coefficients"),
        ([0.0, 1.0], np.zeros((1, 3, 2, 1)), "trajectory.coefficients"),
        ([0.0, math.nan], np.zeros((1, 3, 2)), "trajectory.breaks_s[1]"),
    ],
)
def test_polynomial_structure(breaks: Any, coefficients: np.ndarray, field: str) -> None:
    with pytest.raises(MessageError) as info:
        PolynomialTrajectory("p", breaks, coefficients)
    assert info.value.field == field, str(info.value)


def test_polynomial_too_many_segments() -> None:
    m = MAX_TRAJECTORY_SEGMENTS + 1
    with pytest.raises(MessageError) as info:
        PolynomialTrajectory("p", np.arange(m + 1, dtype=float), np.zeros((m, 3, 1)))
    assert info.value.field == "trajectory.breaks_s"


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_polynomial_non_finite_coefficient_names_the_index(bad: float) -> None:
    coefficients = np.zeros((2, 4, 3))
    coefficients[1, 3, 2] = bad
    with pytest.raises(MessageError) as info:
        PolynomialTrajectory("p", np.array([0.0, 1.0, 2.0]), coefficients)
    assert info.value.field == "trajectory.coefficients[1,3,2]"


# --- sampling -----------------------------------------------------------------------------------


def test_sampled_endpoints_hold_at_rest() -> None:
    trajectory = reference_sampled()
    first, last = trajectory.position_ned_m[0], trajectory.position_ned_m[-1]
    for t, point, yaw in (
        (-5.0, first, 0.0),
        (0.0, first, 0.0),
        (4.0, last, 0.1),
        (100.0, last, 0.1),
    ):
        sample = trajectory.sample(t)
        assert_array_equal(sample.position_ned_m, point)
        assert_array_equal(sample.velocity_ned_m_s, np.zeros(3))
        assert_array_equal(sample.acceleration_ned_m_s2, np.zeros(3))
        assert sample.yaw_rad == pytest.approx(yaw, abs=1e-15)
    # Endpoints are copies, not views into the (read-only) trajectory.
    trajectory.sample(0.0).position_ned_m[0] = 99.0
    assert trajectory.position_ned_m[0, 0] == 0.0


def test_hermite_reproduces_a_cubic_exactly() -> None:
    rng = np.random.default_rng(7)
    coefficients = rng.normal(size=(3, 4))  # per axis, ascending powers

    def position(t: np.ndarray | float) -> np.ndarray:
        return np.array([npoly.polyval(t, c) for c in coefficients]).T

    def velocity(t: np.ndarray | float) -> np.ndarray:
        return np.array([npoly.polyval(t, npoly.polyder(c)) for c in coefficients]).T

    t_s = np.array([0.0, 0.3, 0.35, 1.1, 2.0, 2.05, 3.7])  # deliberately uneven
    trajectory = SampledTrajectory("cubic", t_s, position(t_s), velocity(t_s))
    for t in np.linspace(1e-6, t_s[-1] - 1e-6, 301):
        sample = trajectory.sample(float(t))
        assert_allclose(sample.position_ned_m, position(t), rtol=1e-12, atol=1e-12)
        assert_allclose(sample.velocity_ned_m_s, velocity(t), rtol=1e-10, atol=1e-10)
        assert_array_equal(sample.acceleration_ned_m_s2, np.zeros(3))
        assert sample.yaw_rad == 0.0
    # At interior sample points the spline passes through the samples.
    for k in range(1, len(t_s) - 1):
        sample = trajectory.sample(float(t_s[k]))
        assert_allclose(sample.position_ned_m, position(t_s[k]), rtol=0, atol=1e-12)
        assert_allclose(sample.velocity_ned_m_s, velocity(t_s[k]), rtol=0, atol=1e-12)


def test_linear_without_velocities() -> None:
    t_s = np.array([0.0, 1.0, 3.0])
    points = np.array([[0.0, 0.0, -1.0], [1.0, 2.0, -1.0], [1.0, 0.0, -2.0]])
    trajectory = SampledTrajectory("lin", t_s, points, yaw_rad=np.array([0.0, 1.0, -1.0]))
    cases = [
        (0.25, [0.25, 0.5, -1.0], [1.0, 2.0, 0.0], 0.25),
        (1.0, [1.0, 2.0, -1.0], [0.0, -1.0, -0.5], 1.0),
        (2.0, [1.0, 1.0, -1.5], [0.0, -1.0, -0.5], 0.0),
        (2.5, [1.0, 0.5, -1.75], [0.0, -1.0, -0.5], -0.5),
    ]
    for t, position, velocity, yaw in cases:
        sample = trajectory.sample(t)
        assert_allclose(sample.position_ned_m, position, atol=1e-15)
        assert_allclose(sample.velocity_ned_m_s, velocity, atol=1e-15)
        assert_array_equal(sample.acceleration_ned_m_s2, np.zeros(3))
        assert sample.yaw_rad == pytest.approx(yaw, abs=1e-15)


def test_sampled_acceleration_is_linear() -> None:
    trajectory = SampledTrajectory(
        "acc",
        np.array([0.0, 2.0]),
        np.array([[0.0, 0.0, -1.0]] * 2),
        acceleration_ned_m_s2=np.array([[0.0, 1.0, 2.0], [4.0, -1.0, 2.0]]),
    )
    assert_allclose(trajectory.sample(0.5).acceleration_ned_m_s2, [1.0, 0.5, 2.0], atol=1e-15)


def test_polynomial_matches_numpy() -> None:
    rng = np.random.default_rng(11)
    breaks = np.array([0.0, 0.7, 1.0, 2.5])
    coefficients = rng.normal(size=(3, 4, 6))
    trajectory = PolynomialTrajectory("poly", breaks, coefficients)
    for t in np.concatenate([np.linspace(1e-3, 2.5 - 1e-3, 97), breaks[1:-1]]):
        i = int(np.searchsorted(breaks, t, side="right")) - 1
        tau = t - breaks[i]
        c = coefficients[i]
        sample = trajectory.sample(float(t))
        want = [npoly.polyval(tau, c[a]) for a in range(4)]
        want_v = [npoly.polyval(tau, npoly.polyder(c[a])) for a in range(3)]
        want_a = [npoly.polyval(tau, npoly.polyder(c[a], 2)) for a in range(3)]
        assert_allclose(sample.position_ned_m, want[:3], rtol=1e-12, atol=1e-12)
        assert sample.yaw_rad == pytest.approx(want[3], rel=1e-12, abs=1e-12)
        assert_allclose(sample.velocity_ned_m_s, want_v, rtol=1e-12, atol=1e-12)
        assert_allclose(sample.acceleration_ned_m_s2, want_a, rtol=1e-12, atol=1e-12)


def test_polynomial_endpoints_hold_at_rest() -> None:
    trajectory = reference_polynomial(with_yaw=True)
    for t, north, yaw in ((-1.0, 0.0, 0.0), (0.0, 0.0, 0.0), (9.0, 2.0, 0.4), (50.0, 2.0, 0.4)):
        sample = trajectory.sample(t)
        assert_allclose(sample.position_ned_m, [north, 0.0, -1.5], atol=1e-15)
        assert_array_equal(sample.velocity_ned_m_s, np.zeros(3))
        assert_array_equal(sample.acceleration_ned_m_s2, np.zeros(3))
        assert sample.yaw_rad == pytest.approx(yaw)
    mid = trajectory.sample(2.0)
    assert_allclose(mid.position_ned_m, [1.0, 0.0, -1.5], atol=1e-15)
    assert_allclose(mid.velocity_ned_m_s, [0.75, 0.0, 0.0], atol=1e-15)
    assert_allclose(mid.acceleration_ned_m_s2, [0.0, 0.0, 0.0], atol=1e-15)


@pytest.mark.parametrize("count", [1, 2])
def test_low_degree_polynomials(count: int) -> None:
    coefficients = np.arange(1.0, 1.0 + 3 * count).reshape(1, 3, count)
    sample = PolynomialTrajectory("low", np.array([0.0, 2.0]), coefficients).sample(1.0)
    assert_allclose(sample.position_ned_m, coefficients[0].sum(axis=1))
    assert_allclose(sample.velocity_ned_m_s, coefficients[0, :, 1] if count > 1 else np.zeros(3))
    assert_array_equal(sample.acceleration_ned_m_s2, np.zeros(3))


# --- properties ---------------------------------------------------------------------------------

HEADERS = st.sampled_from(
    [b"", MAGIC + bytes((SCHEMA_VERSION,))]
    + [MAGIC + bytes((SCHEMA_VERSION, int(kind))) for kind in MessageType]
)


@PROPERTY
@given(header=HEADERS, body=st.binary(max_size=300), decode=st.sampled_from(DECODERS))
def test_random_bytes_raise_only_message_error(header: bytes, body: bytes, decode: Any) -> None:
    with contextlib.suppress(MessageError):
        decode(header + body)


JSON_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=8)
    | st.sampled_from(
        ["sampled", "polynomial", "HOVER", "a", "arm", *(k.value for k in CommandKind)]
    ),
    lambda children: (
        st.lists(children, max_size=5)
        | st.dictionaries(
            st.sampled_from(
                [
                    "kind",
                    "id",
                    "t_s",
                    "position_ned_m",
                    "velocity_ned_m_s",
                    "yaw_rad",
                    "breaks_s",
                    "coefficients",
                    "trajectory",
                    "altitude_m",
                    "trajectory_id",
                    "start_unix_s",
                    "mode",
                    "vehicle_id",
                    "counters",
                    "accepted",
                    "reason",
                    "x",
                ]
            ),
            children,
            max_size=6,
        )
    ),
    max_leaves=30,
)


@PROPERTY
@given(body=JSON_VALUES, kind=st.sampled_from(list(JSON_DECODERS)))
def test_random_json_raises_only_message_error(body: object, kind: MessageType) -> None:
    with contextlib.suppress(MessageError):
        JSON_DECODERS[kind](json_frame(kind, body))


def finite_floats() -> st.SearchStrategy[float]:
    return st.floats(allow_nan=False, allow_infinity=False)


def vectors(n: int, elements: st.SearchStrategy[float]) -> st.SearchStrategy[tuple[float, ...]]:
    return st.tuples(*([elements] * n))


ANY_FLOAT = st.floats()  # NaN, infinities, subnormals, -0.0
TELEMETRY = st.builds(
    Telemetry,
    vehicle_id=st.integers(1, 255),
    seq=st.integers(0, 2**32 - 1),
    t_s=finite_floats(),
    sample_unix_s=finite_floats(),
    position_ned_m=vectors(3, finite_floats()),
    velocity_ned_m_s=vectors(3, finite_floats()),
    quaternion_wxyz=vectors(4, finite_floats()),
    rates_frd_rad_s=vectors(3, finite_floats()),
    load_angles_rad=vectors(2, ANY_FLOAT),
    load_rates_rad_s=vectors(2, ANY_FLOAT),
    load_position_ned_m=vectors(3, ANY_FLOAT),
    reference_position_ned_m=vectors(3, ANY_FLOAT),
    armed=st.booleans(),
    mode=st.sampled_from(list(VehicleMode)),
    flight_mode=st.integers(0, 255),
    load_valid=st.booleans(),
    autopilot_connected=st.booleans(),
    battery_remaining=st.floats(width=32),
    battery_voltage_v=st.floats(width=32),
)


def same_float32(a: float, b: float) -> bool:
    if math.isnan(a):
        return math.isnan(b)
    return struct.pack("<f", a) == struct.pack("<f", b)


@PROPERTY
@given(telemetry=TELEMETRY)
def test_random_telemetry_round_trips_bitwise(telemetry: Telemetry) -> None:
    decoded = Telemetry.decode(telemetry.encode())
    for name in (
        "vehicle_id",
        "seq",
        "armed",
        "mode",
        "flight_mode",
        "load_valid",
        "autopilot_connected",
    ):
        assert getattr(decoded, name) == getattr(telemetry, name), name
    for name in ("t_s", "sample_unix_s"):
        assert bits(getattr(decoded, name)) == bits(getattr(telemetry, name)), name
    for name in (
        "position_ned_m",
        "velocity_ned_m_s",
        "quaternion_wxyz",
        "rates_frd_rad_s",
        "load_angles_rad",
        "load_rates_rad_s",
        "load_position_ned_m",
        "reference_position_ned_m",
    ):
        got, want = getattr(decoded, name), getattr(telemetry, name)
        assert [bits(v) for v in got] == [bits(v) for v in want], name
    for name in ("battery_remaining", "battery_voltage_v"):
        assert same_float32(getattr(decoded, name), getattr(telemetry, name)), name
    assert decoded.mode is telemetry.mode


@st.composite
def sampled_trajectories(draw: st.DrawFn) -> SampledTrajectory:
    n = draw(st.integers(2, 8))
    steps = draw(st.lists(st.floats(1e-3, 10.0), min_size=n - 1, max_size=n - 1))
    t_s = np.concatenate([[0.0], np.cumsum(steps)])
    values = st.floats(-1e6, 1e6)
    arrays = st.lists(st.lists(values, min_size=3, max_size=3), min_size=n, max_size=n).map(
        np.array
    )
    optional = st.none() | arrays
    return SampledTrajectory(
        draw(st.from_regex(r"[A-Za-z0-9_\-]{1,64}", fullmatch=True)),
        t_s,
        draw(arrays),
        draw(optional),
        draw(optional),
        draw(st.none() | st.lists(values, min_size=n, max_size=n).map(np.array)),
    )


@st.composite
def polynomial_trajectories(draw: st.DrawFn) -> PolynomialTrajectory:
    m = draw(st.integers(1, 4))
    steps = draw(st.lists(st.floats(1e-2, 10.0), min_size=m, max_size=m))
    axes = draw(st.sampled_from([3, 4]))
    count = draw(st.integers(1, MAX_POLYNOMIAL_DEGREE + 1))
    flat = draw(
        st.lists(st.floats(-1e3, 1e3), min_size=m * axes * count, max_size=m * axes * count)
    )
    return PolynomialTrajectory(
        "poly", np.concatenate([[0.0], np.cumsum(steps)]), np.array(flat).reshape(m, axes, count)
    )


COMMANDS = st.one_of(
    st.sampled_from([command_of(kind) for kind in CommandKind]),
    st.builds(lambda a: Command(CommandKind.TAKEOFF, altitude_m=a), st.floats(0.1, 100.0)),
    st.builds(
        lambda t: Command(CommandKind.LOAD_TRAJECTORY, trajectory=t),
        sampled_trajectories() | polynomial_trajectories(),
    ),
)


@PROPERTY
@given(command=COMMANDS)
def test_random_commands_round_trip(command: Command) -> None:
    assert_commands_equal(Command.decode(command.encode()), command)


@PROPERTY
@given(command=COMMANDS, data=st.data())
def test_mutated_commands_decode_or_raise_message_error(command: Command, data: Any) -> None:
    payload = bytearray(command.encode())
    flips = data.draw(
        st.lists(
            st.tuples(st.integers(0, len(payload) - 1), st.integers(1, 255)), min_size=1, max_size=4
        )
    )
    for index, mask in flips:
        payload[index] ^= mask
    try:
        decoded = Command.decode(bytes(payload))
    except MessageError:
        return
    # Whatever got through is a well-formed command that survives another round trip.
    assert isinstance(decoded.kind, CommandKind)
    again = Command.decode(decoded.encode())
    assert_commands_equal(again, decoded)
    if decoded.kind == CommandKind.TAKEOFF:
        assert decoded.altitude_m is not None and 0.1 <= decoded.altitude_m <= 100.0
    if decoded.trajectory is not None:
        body = decoded.trajectory.to_json()
        for value in body.values():
            if isinstance(value, list):
                assert np.all(np.isfinite(np.asarray(value, dtype=float)))


def test_zenoh_settings_are_checked_before_a_session_opens(tmp_path: Path) -> None:
    from vehicle.interface import zenoh_settings_problem

    good = tmp_path / "zenoh.json5"
    good.write_text("{}")
    assert zenoh_settings_problem(good, ["tcp/127.0.0.1:7447"], ["tls/host:7447?x=1#y=2"]) == ""
    assert "no such file" in zenoh_settings_problem(tmp_path / "missing.json5", [], [])
    text = tmp_path / "zenoh.txt"
    text.write_text("{}")
    assert ".json5" in zenoh_settings_problem(text, [], [])
    problem = zenoh_settings_problem(None, [], ["127.0.0.1:7447"])
    assert problem.startswith("--zenoh-connect '127.0.0.1:7447'") and "PROTOCOL/ADDRESS" in problem
    assert zenoh_settings_problem(None, ["tcp/"], []).startswith("--zenoh-listen")


# --- frames -------------------------------------------------------------------------------


def test_a_shared_fleet_frame_round_trips_without_an_origin() -> None:
    command = Command(CommandKind.SET_FRAME, frame=FleetFrame(FrameMode.SHARED))
    decoded = Command.decode(command.encode())
    assert decoded.frame == FleetFrame(FrameMode.SHARED)


@pytest.mark.parametrize(
    ("frame_body", "field"),
    [
        (None, "command.frame"),
        ("gps", "frame"),
        ({"mode": "utm"}, "frame.mode"),
        ({"mode": "gps"}, "frame.origin"),
        ({"mode": "shared", "origin": [47.0, 8.0, 400.0]}, "frame.origin"),
        ({"mode": "gps", "origin": [47.0, 8.0]}, "frame.origin"),
        ({"mode": "gps", "origin": [95.0, 8.0, 400.0]}, "frame.origin"),
        ({"mode": "gps", "origin": [47.0, 8.0, "high"]}, "frame.origin[2]"),
    ],
)
def test_set_frame_rejects_bad_frames_naming_the_field(frame_body: object, field: str) -> None:
    body: dict[str, Any] = {"kind": "set_frame"}
    if frame_body is not None:
        body["frame"] = frame_body
    reject(field, Command.decode, command_payload(body))


def test_status_frame_round_trips_and_defaults_to_the_own_frame() -> None:
    frame = FrameStatus(
        mode="gps",
        fleet_origin=Geodetic(47.0, 8.0, 400.0),
        local_origin=Geodetic(47.00001, 8.00002, 401.5),
        home=Geodetic(47.00001, 8.00002, 401.5),
        gps_fix_type=3,
    )
    status = make_status()
    with_frame = Status(**{**status.__dict__, "frame": frame})
    assert Status.decode(with_frame.encode()).frame == frame
    body = json.loads(status.encode()[4:])
    del body["frame"]
    assert Status.decode(json_frame(MessageType.STATUS, body)).frame == FrameStatus()


@pytest.mark.parametrize(
    ("frame_body", "field"),
    [
        ({"mode": "mocap"}, "status.frame.mode"),
        ({"mode": "own", "gps_fix_type": 9}, "status.frame.gps_fix_type"),
        ({"mode": "own", "gps_fix_type": 2.5}, "status.frame.gps_fix_type"),
        ({"mode": "gps", "local_origin": [47.0, 200.0, 0.0]}, "status.frame.local_origin"),
        ({"mode": "gps", "home": "here"}, "status.frame.home"),
        ([], "status.frame"),
    ],
)
def test_status_frame_rejects_bad_fields(frame_body: object, field: str) -> None:
    body = json.loads(make_status().encode()[4:])
    body["frame"] = frame_body
    reject(field, Status.decode, json_frame(MessageType.STATUS, body))

"""Streamed setpoint offsets: the wire message, the plan, and the vehicle-side checks (every
bad offset rejected with its field and limit, counted, never turned into a setpoint; a silent
stream goes stale)."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from vehicle.interface import (
    MAGIC,
    SCHEMA_VERSION,
    Command,
    CommandKind,
    Keys,
    Limits,
    MessageError,
    MessageType,
    OffsetStreamPlan,
    SetpointOffset,
)
from vehicle.offset_stream import FIRST_OFFSET_GRACE_S, OffsetStream

pytestmark = pytest.mark.untimed

ANCHOR = np.array([1.0, -2.0, -1.5])


def offset(
    seq: int = 1,
    position: tuple[float, float, float] = (0.1, -0.2, 0.0),
    velocity: tuple[float, float, float] = (0.5, 0.0, 0.0),
    acceleration: tuple[float, float, float] = (0.0, 1.0, 0.0),
) -> SetpointOffset:
    return SetpointOffset(seq, 1.7e9, position, velocity, acceleration)


def stream(now: float = 100.0, **plan: float) -> OffsetStream:
    settings = {"max_offset_m": 2.0, "stale_after_s": 0.2, **plan}
    return OffsetStream(OffsetStreamPlan("lspi", **settings), ANCHOR, 0.3, Limits(), now)


def test_offset_round_trip() -> None:
    sent = offset(seq=41)
    decoded = SetpointOffset.decode(sent.encode())
    assert decoded == sent
    assert sent.encode()[:4] == MAGIC + bytes((SCHEMA_VERSION, int(MessageType.OFFSET)))


def test_offset_key() -> None:
    assert Keys("loadlift", "lab").offset(3) == "loadlift/lab/vehicle/3/offset"


def test_start_offsets_command_round_trip() -> None:
    command = Command(CommandKind.START_OFFSETS, offsets=OffsetStreamPlan("run-1", 1.5, 0.1))
    decoded = Command.decode(command.encode())
    assert decoded.kind == CommandKind.START_OFFSETS
    assert decoded.offsets == OffsetStreamPlan("run-1", 1.5, 0.1)


@pytest.mark.parametrize(
    ("settings", "field", "limit"),
    [
        ({"max_offset_m": 0.0}, "offsets.max_offset_m", "0.01"),
        ({"max_offset_m": 80.0}, "offsets.max_offset_m", "50"),
        ({"max_offset_m": math.nan}, "offsets.max_offset_m", ""),
        ({"stale_after_s": 0.001}, "offsets.stale_after_s", "0.02"),
        ({"stale_after_s": 5.0}, "offsets.stale_after_s", "2"),
    ],
)
def test_plan_out_of_range(settings: dict[str, float], field: str, limit: str) -> None:
    with pytest.raises(MessageError) as caught:
        OffsetStreamPlan("lspi", **settings)
    assert caught.value.field == field
    assert limit in caught.value.rule


def test_start_offsets_without_plan_is_rejected() -> None:
    with pytest.raises(MessageError) as caught:
        Command(CommandKind.START_OFFSETS)
    assert caught.value.field == "command.offsets"
    body = b'{"kind": "start_offsets"}'
    with pytest.raises(MessageError) as caught:
        Command.decode(MAGIC + bytes((SCHEMA_VERSION, int(MessageType.COMMAND))) + body)
    assert caught.value.field == "command.offsets"


def _raw(*values: float, seq: int = 1) -> bytes:
    header = MAGIC + bytes((SCHEMA_VERSION, int(MessageType.OFFSET)))
    return header + struct.pack("<Id9d", seq, 1.7e9, *values)


@pytest.mark.parametrize(
    ("index", "value", "field"),
    [
        (0, math.nan, "offset.offset_ned_m[0]"),
        (2, math.inf, "offset.offset_ned_m[2]"),
        (4, -math.inf, "offset.velocity_ned_m_s[1]"),
        (8, math.nan, "offset.acceleration_ned_m_s2[2]"),
        (1, 1e9, "offset.offset_ned_m[1]"),
    ],
)
def test_non_finite_or_huge_offset_is_rejected_on_decode(
    index: int, value: float, field: str
) -> None:
    values = [0.0] * 9
    values[index] = value
    with pytest.raises(MessageError) as caught:
        SetpointOffset.decode(_raw(*values))
    assert caught.value.field == field


def test_truncated_offset_is_rejected() -> None:
    with pytest.raises(MessageError) as caught:
        SetpointOffset.decode(_raw(*([0.0] * 9))[:-3])
    assert caught.value.field == "offset"
    assert "bytes" in caught.value.rule


def test_valid_offset_becomes_anchor_plus_offset() -> None:
    s = stream()
    before = s.setpoint()  # nothing received yet: the anchor, at rest
    np.testing.assert_array_equal(before.position_ned_m, ANCHOR)
    np.testing.assert_array_equal(before.velocity_ned_m_s, np.zeros(3))
    assert s.receive(offset().encode(), 100.5) == ""
    setpoint = s.setpoint()
    np.testing.assert_allclose(setpoint.position_ned_m, ANCHOR + [0.1, -0.2, 0.0])
    np.testing.assert_allclose(setpoint.velocity_ned_m_s, [0.5, 0.0, 0.0])
    np.testing.assert_allclose(setpoint.acceleration_ned_m_s2, [0.0, 1.0, 0.0])
    assert setpoint.yaw_rad == 0.3
    assert (s.accepted, s.rejected) == (1, 0)


@pytest.mark.parametrize(
    ("bad", "field", "limit"),
    [
        (offset(position=(1.8, 1.0, 0.0)), "offset.offset_ned_m", "max_offset_m 2.0"),
        (offset(velocity=(0.0, 3.5, 0.0)), "offset.velocity_ned_m_s", "max_speed_m_s 3.0"),
        (
            offset(acceleration=(4.0, 4.0, 0.0)),
            "offset.acceleration_ned_m_s2",
            "max_acceleration_m_s2 5.0",
        ),
        # 1.5 m up plus 1.3 m down: below min_altitude_m, though within max_offset_m.
        (offset(position=(0.0, 0.0, 1.3)), "offset.offset_ned_m", "min_altitude_m 0.3"),
    ],
)
def test_out_of_limits_offset_is_rejected_and_counted(
    bad: SetpointOffset, field: str, limit: str
) -> None:
    s = stream()
    s.receive(offset(seq=1).encode(), 100.1)
    good = s.setpoint()
    reason = s.receive(SetpointOffset(2, *list(vars(bad).values())[1:]).encode(), 100.12)
    assert reason.startswith(field + ":")
    assert limit in reason
    assert s.rejected == 1 and s.accepted == 1
    assert limit in s.last_rejection and limit in s.describe()
    # The rejected offset never becomes the setpoint: the last good one stays.
    np.testing.assert_array_equal(s.setpoint().position_ned_m, good.position_ned_m)
    np.testing.assert_array_equal(s.setpoint().velocity_ned_m_s, good.velocity_ned_m_s)


def test_nan_payload_is_rejected_and_counted() -> None:
    s = stream()
    reason = s.receive(_raw(math.nan, *([0.0] * 8)), 100.1)
    assert reason.startswith("offset.offset_ned_m[0]:")
    assert s.rejected == 1 and s.accepted == 0
    np.testing.assert_array_equal(s.setpoint().position_ned_m, ANCHOR)
    assert s.receive(b"garbage", 100.1).startswith("header")
    assert s.rejected == 2


def test_old_and_repeated_offsets_are_dropped() -> None:
    s = stream()
    s.receive(offset(seq=5, position=(0.5, 0.0, 0.0)).encode(), 100.1)
    s.receive(offset(seq=4, position=(0.9, 0.0, 0.0)).encode(), 100.12)
    s.receive(offset(seq=5, position=(0.9, 0.0, 0.0)).encode(), 100.14)
    assert (s.accepted, s.dropped_old, s.rejected) == (1, 2, 0)
    np.testing.assert_allclose(s.setpoint().position_ned_m, ANCHOR + [0.5, 0.0, 0.0])


def test_stream_goes_stale_without_valid_offsets() -> None:
    s = stream(now=100.0, stale_after_s=0.2)
    # Before the first offset: a grace for the ground station to start sending.
    assert not s.stale(100.0 + FIRST_OFFSET_GRACE_S + 0.19)
    assert s.stale(100.0 + FIRST_OFFSET_GRACE_S + 0.21)
    s.receive(offset(seq=1).encode(), 102.0)
    assert not s.stale(102.19)
    # Rejected offsets do not keep a stream alive.
    s.receive(offset(seq=2, velocity=(9.0, 0.0, 0.0)).encode(), 102.1)
    assert s.stale(102.21)
    assert s.silent_for(102.21) == pytest.approx(0.21)

"""A small run of the plant-side MAVLink fuzzing (the bench runs it at scale), and the bug it
found: a BODY_NED setpoint with only a position reached the controller with nothing to fly."""

from __future__ import annotations

import math
import os

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

from sim_link.fuzz import EndpointFuzzer


@pytest.fixture
def fuzzer():
    fuzzer = EndpointFuzzer(derandomize=True)
    yield fuzzer
    fuzzer.close()


def test_endpoint_survives_random_and_corrupted_frames(fuzzer: EndpointFuzzer) -> None:
    counts = fuzzer.run(500)
    assert counts.crashes == 0, "\n".join(counts.crash_examples)
    assert counts.nonfinite_setpoints_sent == 0
    assert counts.nonfinite_plant_states == 0
    assert counts.cases == 500
    # Both kinds of input got exercised: setpoints accepted, garbage counted and dropped.
    assert counts.setpoints_accepted > 20 and counts.rejected_setpoints > 20
    assert counts.bad_packets > 50


def test_body_ned_position_only_setpoint_is_rejected(fuzzer: EndpointFuzzer) -> None:
    position_only = 0b110111111000  # x, y, z used; velocity, acceleration, yaw rate ignored
    message = mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_BODY_NED, position_only,
        1.0, 0.0, -1.0, *([math.nan] * 6), 0.0, 0.0,
    )  # fmt: skip
    frame = bytes(message.pack(mavlink.MAVLink(None, 245, 190)))
    fuzzer.feed(frame, 0)
    assert fuzzer.counts.setpoints_accepted == 0
    assert fuzzer.endpoint.links[0].stats.rejected_setpoints == 1

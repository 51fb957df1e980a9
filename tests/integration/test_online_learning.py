"""Online LSPI through the running stack: ``python -m sim_link`` and ``python -m vehicle`` as
their own processes (``OnlineStack``), the ground station streaming setpoint offsets over real
Zenoh. First the vehicle's side of the stream (bad offsets refused and counted, never flown; a
silent stream makes it hover), then a short learning run at the vehicle's 50 Hz."""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import struct
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from groundstation.learning.cli_learn import _learn_lspi
from groundstation.learning.online import VEHICLE_ID, OnlineStack
from tests.helpers import latest_telemetry, mode_is, status_of, wait_until
from vehicle.interface import (
    MAGIC,
    SCHEMA_VERSION,
    Command,
    CommandKind,
    MessageType,
    OffsetStreamPlan,
    SetpointOffset,
    VehicleMode,
)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[OnlineStack]:
    with OnlineStack(tmp_path_factory.mktemp("online")) as running:
        running.take_off()
        yield running
        running.check_children()  # neither process died during the tests


def _nan_offset(seq: int) -> bytes:
    header = MAGIC + bytes((SCHEMA_VERSION, int(MessageType.OFFSET)))
    return header + struct.pack("<Id9d", seq, time.time(), math.nan, *([0.0] * 8))


def test_offset_stream_validated_and_stale_stream_holds(stack: OnlineStack) -> None:
    link = stack.link
    assert link is not None
    publish = link.offset_publisher(VEHICLE_ID)
    # Hovering is reported as soon as offboard starts; the hover setpoint shows in the next
    # telemetry sample. The stream is anchored there.
    assert wait_until(
        lambda: (
            (record := link.latest(VEHICLE_ID)) is not None
            and all(math.isfinite(v) for v in record.telemetry.reference_position_ned_m)
        ),
        5.0,
    )
    plan = OffsetStreamPlan("validation", max_offset_m=1.0, stale_after_s=0.2)
    reply = link.send(VEHICLE_ID, Command(CommandKind.START_OFFSETS, offsets=plan))
    assert reply.accepted, reply.reason
    anchor = np.array(latest_telemetry(link, VEHICLE_ID).reference_position_ned_m)
    # A second stream while one runs is refused: it needs the vehicle hovering.
    again = link.send(VEHICLE_ID, Command(CommandKind.START_OFFSETS, offsets=plan))
    assert not again.accepted and "hovering" in again.reason

    good = (0.3, 0.0, 0.0)
    bad = [
        _nan_offset,  # NaN
        lambda n: SetpointOffset(n, time.time(), (1.5, 0.0, 0.0), (0.0,) * 3, (0.0,) * 3).encode(),
        lambda n: SetpointOffset(n, time.time(), good, (4.0, 0.0, 0.0), (0.0,) * 3).encode(),
    ]
    references = []
    for step in range(60):  # 1.2 s at 50 Hz, the bad ones in between the good
        seq = step + 1
        if step in (20, 30, 40):
            publish(bad[(step - 20) // 10](seq))
        else:
            publish(SetpointOffset(seq, time.time(), good, (0.0,) * 3, (0.0,) * 3).encode())
        time.sleep(0.02)
        record = link.latest(VEHICLE_ID)
        if record is not None and step > 10:
            references.append(record.telemetry.reference_position_ned_m)
    # What the vehicle flew: the anchor plus the good offset, never a bad one.
    np.testing.assert_allclose(
        np.array(references), np.tile(anchor + good, (len(references), 1)), atol=1e-6
    )
    assert wait_until(
        lambda: status_of(link, VEHICLE_ID).counters.get("offsets_rejected", 0) == 3,
        2.0,
    )
    status = link.status(VEHICLE_ID)
    assert status is not None and status.mode == VehicleMode.TRACKING
    assert "max_speed_m_s 3.0" in status.offsets  # the last rejection, field and limit

    # Silence: after stale_after_s the vehicle ends the stream and hovers where it is.
    silent_from = time.monotonic()
    assert wait_until(lambda: mode_is(link, VEHICLE_ID, VehicleMode.HOVER), 3.0)
    held_after_s = time.monotonic() - silent_from
    status = link.status(VEHICLE_ID)
    assert status is not None
    assert "stale" in status.reason and "stale_after_s 0.2" in status.reason
    assert status.offsets.startswith("stale")
    assert status.counters["offset_streams_stale"] == 1
    assert status.counters["offsets_accepted"] >= 50
    assert 0.15 < held_after_s < 2.0
    position = np.array(latest_telemetry(link, VEHICLE_ID).position_ned_m)
    assert np.linalg.norm(position - (anchor + good)) < 0.3  # hovering near its last setpoint


def test_online_learning_through_the_stack(stack: OnlineStack) -> None:
    steps = 300
    args = argparse.Namespace(
        reference="line",
        steps=steps,
        seed=0,
        gamma=None,
        k_theta=7,
        step_s=None,  # online: the vehicle's 50 Hz
        plot=None,
        save_policy=None,
        save_trajectory=None,
        trajectory_s=None,
        json=True,
    )
    output = io.StringIO()
    with contextlib.redirect_stdout(output):
        code = _learn_lspi(args, stack)
    assert code == 0
    summary = json.loads(output.getvalue().strip().splitlines()[-1])
    assert summary["online"] is True and summary["step_s"] == 0.02
    assert summary["steps"] == steps
    # The learner updated: one policy improvement every k_theta steps.
    assert summary["improvements"] == steps // 7
    # The error is reported, and the load stayed near its reference (the 1 m line is
    # +-0.5 m about the hover point; a run that lost the load would be metres off).
    assert 0.0 < summary["load_rms_error_m"] < 1.0
    assert math.isfinite(summary["load_peak_error_m"])
    # Real time: 300 steps of 20 ms took about 6 s (not an in-process sprint).
    assert 5.5 < summary["wall_s"] < 12.0
    # The vehicle took (nearly) every step's offset and refused none.
    assert summary["vehicle_offsets_rejected"] == 0
    assert summary["vehicle_offsets_accepted"] >= 0.9 * steps
    assert summary["vehicle_offsets_state"].startswith("ended")
    assert summary["vehicle_mode_after"] == "HOVER"
    assert Path(summary["logs"]).is_dir()

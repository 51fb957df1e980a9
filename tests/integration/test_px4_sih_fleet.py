"""Four real PX4 instances (``../shared/px4-sitl`` or ``$LOADLIFT_PX4_DIR``) with their own SIH
physics, spawned 2 m apart, each with its own local frame (EKF2's origin where it booted), fly
the consensus mission in the fleet frame through the whole stack."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import needs_px4, px4_dir, wait_until
from tests.integration.test_launcher import loadlift_processes, marked_env

ROOT = Path(__file__).resolve().parents[2]
PX4_DIR = px4_dir()

pytestmark = [pytest.mark.integration, needs_px4()]

SPACING_M = 2.0  # the launcher spawns SIH instance i 2 m * i east of home
# PX4 SIH by itself, hovering in its own Hold (no loadlift in the loop), drifts about 2 m over
# 20 s here and its estimate is up to 0.65 m off the truth (docs/fleet-frames.md): the bounds
# below are what a fleet of such vehicles can hold, not the sim_link targets.
# Two vehicles each drifting up to 0.8 m can be 1.5 m out of step: measured 0.57-1.07 m.
MIN_SEPARATION_M = 0.5
MAX_SYNC_ERROR_M = 1.5
# SIH's GPS is off by 0.2 m (north) and 0.3 m (east) rms per sample (PX4's sensor_gps_sim), and
# EKF2 takes its origin from the first fixes: each local frame is placed that well.
ORIGIN_TOLERANCE_M = 1.0


# Four PX4 instances and four vehicle processes fill both cores: the consensus start (a few
# seconds ahead) and the neighbours' 0.5 s staleness limit need them to themselves.
@pytest.mark.alone
@pytest.mark.timeout(420)
def test_four_sih_vehicles_with_their_own_frames_fly_consensus_in_the_fleet_frame(
    tmp_path: Path,
) -> None:
    before = loadlift_processes()
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "groundstation",
            "sitl",
            "--autopilot",
            "px4-sih",
            "--px4-dir",
            str(PX4_DIR),
            "--mission",
            "consensus",
            "--vehicles",
            "4",
            "--json",
            "--logs",
            str(tmp_path / "logs"),
        ],
        cwd=ROOT,
        env=marked_env(),
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["ok"] is True and summary["autopilot"] == "px4-sih", summary
    frame = summary["frame"]
    assert frame["mode"] == "gps" and frame["origin_from"] == "vehicle 1 home", frame
    # Each vehicle's own local frame starts where it booted: 2 m apart east, as spawned, and
    # so the fleet frame had real work to do (without it, all four report about (0, 0)).
    origins = frame["local_origins_ned_m"]
    for index in range(4):
        north, east, _down = origins[str(index + 1)]
        assert math.hypot(north, east - SPACING_M * index) < ORIGIN_TOLERANCE_M, origins
    assert summary["min_separation_m"] >= MIN_SEPARATION_M, summary
    followers = [v for v in summary["vehicles"] if v["role"] == "follower"]
    assert len(followers) == 3
    for follower in followers:
        # In the fleet frame, from 3 s after the start.
        assert follower["sync_error_max_after_3s_m"] <= MAX_SYNC_ERROR_M, follower
        assert follower["consensus"] == "done", follower
    assert wait_until(lambda: not (loadlift_processes() - before), 10.0), (
        loadlift_processes() - before
    )

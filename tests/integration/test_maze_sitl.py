"""``loadlift sitl --mission maze``: the mid-level planner's trajectory (seven segments)
through the real processes, collisions checked on the flown telemetry, obstacles and the
load's swept path in the recording."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.helpers import wait_until
from tests.integration.test_launcher import ROOT, loadlift_processes, marked_env

pytestmark = [pytest.mark.integration]


@pytest.mark.timeout(300)
def test_sitl_flies_the_maze_without_collisions(tmp_path: Path) -> None:
    recording = tmp_path / "maze.rrd"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "groundstation",
            "sitl",
            "--mission",
            "maze",
            "--json",
            "--record",
            str(recording),
            "--logs",
            str(tmp_path / "logs"),
        ],
        cwd=ROOT,
        env=marked_env(),
        capture_output=True,
        text=True,
        timeout=280,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["ok"] is True and summary["mission"] == "maze", summary
    (vehicle,) = summary["vehicles"]
    assert vehicle["vehicle_collisions"] == 0 and vehicle["load_collisions"] == 0, vehicle
    assert vehicle["min_clearance_m"] > 0.0
    assert vehicle["failsafe_events"] == 0 and vehicle["rejected_inputs"] == 0
    assert vehicle["clamped_setpoints"] == 0  # planned within the vehicle's limits

    from groundstation.viz.rerun_sink import read_recording

    contents = read_recording(recording)
    (boxes,) = contents.components[("/world/obstacles", "Boxes3D:centers")].rows
    assert len(boxes) == 6
    swept = contents.components[("/world/vehicle1/load_path", "LineStrips3D:strips")].rows
    assert len(np.array(swept[-1][0])) > 50  # the load's path through the maze
    plan_rows = contents.components[("/world/vehicle1/plan", "LineStrips3D:strips")].rows
    plan = np.array(plan_rows[0][0])
    # The plan visits every lane of the maze: east from 0 to 4.5 m, north from 0 to 3 m.
    assert plan[:, 1].min() == pytest.approx(0.0, abs=0.1)
    assert plan[:, 1].max() == pytest.approx(4.5, abs=0.1)
    assert plan[:, 0].max() == pytest.approx(3.0, abs=0.1)
    assert wait_until(lambda: not loadlift_processes(), 5.0), loadlift_processes()

"""``loadlift sitl`` end to end: separate processes, the summary, the recording, no orphans."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.helpers import wait_until
from tests.integration.conftest import (  # noqa: F401 (re-exported to the other flights)
    fly_sitl,
    fly_sitl_together,
    loadlift_processes,
    marked_env,
)

ROOT = Path(__file__).resolve().parents[2]
pytestmark = [pytest.mark.integration]


@pytest.mark.timeout(300)
def test_sitl_default_mission_json_summary_recording_and_no_orphans(tmp_path: Path) -> None:
    before: set[int] = set()
    recording = tmp_path / "flight.rrd"
    summary, _stderr = fly_sitl(tmp_path / "logs", "--record", str(recording))
    assert summary["ok"] is True and summary["mission"] == "default"
    (vehicle,) = summary["vehicles"]
    for key in (
        "id",
        "residual_swing_deg",
        "tracking_rms_m",
        "duration_s",
        "failsafe_events",
        "rejected_inputs",
    ):
        assert key in vehicle
    assert vehicle["id"] == 1
    assert 0.0 < vehicle["residual_swing_deg"] < 20.0
    assert vehicle["tracking_rms_m"] < 0.3
    assert vehicle["failsafe_events"] == 0 and vehicle["rejected_inputs"] == 0
    assert recording.stat().st_size > 10_000
    from groundstation.viz.rerun_sink import recorded_entity_paths

    paths = recorded_entity_paths(recording)
    for entity in ("/world/vehicle1", "/world/vehicle1/load", "/world/vehicle1/plan"):
        assert entity in paths, sorted(paths)
    assert wait_until(lambda: not (loadlift_processes() - before), 5.0), (
        loadlift_processes() - before
    )


@pytest.mark.timeout(60)
def test_bad_mission_fails_fast_naming_the_field(tmp_path: Path) -> None:
    before: set[int] = set()
    bad = tmp_path / "bad.toml"
    bad.write_text(
        "name = 'bad'\n[trajectory]\nwaypoints_ned_m = [[2.0, 0.0, 0.0]]\nsegment_duration_s = -4\n"
    )
    started = time.monotonic()
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "groundstation",
            "sitl",
            "--mission",
            str(bad),
            "--logs",
            str(tmp_path / "logs"),
        ],
        cwd=ROOT,
        env=marked_env(),
        capture_output=True,
        text=True,
        timeout=50,
    )
    assert result.returncode == 2
    assert f"{bad}: trajectory.segment_duration_s: must be in [0.2, 600.0]" in result.stderr
    assert time.monotonic() - started < 20
    assert not (tmp_path / "logs").exists()  # nothing was started
    assert not (loadlift_processes() - before)


@pytest.mark.timeout(200)
def test_a_dying_vehicle_ends_the_run_cleanly(tmp_path: Path) -> None:
    before: set[int] = set()
    launcher = subprocess.Popen(
        [sys.executable, "-m", "groundstation", "sitl", "--json", "--logs", str(tmp_path / "logs")],
        cwd=ROOT,
        env=marked_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:

        def vehicle_pids() -> set[int]:
            pids = set()
            for pid in loadlift_processes() - before:
                text = Path(f"/proc/{pid}/cmdline").read_bytes()
                if b"-m\0vehicle" in text:
                    pids.add(pid)
            return pids

        assert wait_until(lambda: bool(vehicle_pids()), 60)
        # Mid-mission. The launcher's children log to files that say nothing of the mission's
        # phase, and its ground station's Zenoh endpoint is its own: timed from the start.
        time.sleep(8.0)
        for pid in vehicle_pids():
            os.kill(pid, signal.SIGKILL)
        out, _ = launcher.communicate(timeout=120)
    finally:
        if launcher.poll() is None:
            launcher.kill()
            launcher.wait()
    assert launcher.returncode == 1
    summary = json.loads(out.strip().splitlines()[-1])
    assert summary["ok"] is False
    assert "vehicle 1 exited" in summary["error"]
    assert wait_until(lambda: not (loadlift_processes() - before), 10.0)

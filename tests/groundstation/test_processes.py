"""The launcher waits for the plant before it starts vehicles (real child processes)."""

from __future__ import annotations

from pathlib import Path

import pytest

from groundstation.processes import PLANT_READY_MARK, spawn, wait_plant_ready


def test_waits_for_the_ready_line(tmp_path: Path) -> None:
    script = (
        "import sys, time; time.sleep(0.5); "
        f"print('sim_link: 1 vehicle(s){PLANT_READY_MARK}0.5 s', file=sys.stderr, flush=True); "
        "time.sleep(30)"
    )
    child = spawn("sim_link", ["-c", script], tmp_path)
    try:
        wait_plant_ready(child, timeout_s=20.0)
        assert child.popen.poll() is None
    finally:
        child.stop()
    assert child.popen.returncode is not None


def test_a_plant_that_dies_while_starting_is_reported(tmp_path: Path) -> None:
    script = "import sys; print('sim_link: error: port in use', file=sys.stderr); sys.exit(1)"
    child = spawn("sim_link", ["-c", script], tmp_path)
    try:
        with pytest.raises(RuntimeError, match=r"exited with code 1 while starting(.|\n)*port"):
            wait_plant_ready(child, timeout_s=20.0)
    finally:
        child.stop()


def test_a_plant_that_never_gets_ready_times_out(tmp_path: Path) -> None:
    child = spawn("sim_link", ["-c", "import time; time.sleep(30)"], tmp_path)
    try:
        with pytest.raises(RuntimeError, match="not ready within 1 s"):
            wait_plant_ready(child, timeout_s=1.0)
    finally:
        child.stop()

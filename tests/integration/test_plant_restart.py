"""The plant restarted mid-trajectory (``loadlift sitl --fault restart:plant@t=T``): sim_link is
SIGKILLed and a fresh one starts on the same ports, its vehicle disarmed on the ground. The
vehicle process must see its autopilot go, say so, reconnect to the fresh one and report it
as it is (on the ground, disarmed) without commanding it; the ground station reports the
mission failed; nothing flies the fresh plant. Real processes: sim_link (twice), the vehicle,
the ground station and the launcher; the plants' event logs are the ground truth."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.integration.test_failsafes import LONG_MISSION

pytestmark = [pytest.mark.integration]
ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.timeout(300)
def test_plant_restarted_mid_trajectory_is_reported_and_never_flown(tmp_path: Path) -> None:
    mission = tmp_path / "long.toml"
    mission.write_text(LONG_MISSION)
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "groundstation",
            "sitl",
            "--mission",
            str(mission),
            "--fault",
            "restart:plant@t=7",  # first arm + 7 s: about 2 s into the 8 s move
            "--json",
            "--viewer",
            "none",
            "--logs",
            str(tmp_path / "logs"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=280,
    )
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    # The mission cannot go on: reported as failed, naming the vehicle and its lost autopilot
    # (not a crashed child: the launcher checks that every process outlived the fault).
    assert result.returncode == 1 and not summary["ok"], result.stdout + result.stderr
    assert "vehicle 1" in summary["error"] and "autopilot" in summary["error"], summary
    (fault,) = summary["faults"]
    assert fault["result"] == "ok", fault
    effects = fault["vehicles"]["1"]
    assert effects["speed_at_fault_m_s"] > 0.3  # it was moving when its autopilot died
    # The fresh plant's HOLD on the ground is no failsafe hold of the one that flew.
    assert "hold_after_s" not in effects and "disarmed_after_s" not in effects, effects
    vehicle = [e for e in effects["transitions"] if e["source"] == "vehicle"]
    lost = next(e for e in vehicle if e["mode"] == "AUTOPILOT_LOST")
    assert lost["after_s"] <= 6.0  # MAVSDK: 3 s without a HEARTBEAT
    # Reconnected to the fresh plant and reports it as it is, on the ground; never a mode that
    # takes control of it.
    after = [e for e in vehicle if e["after_s"] > lost["after_s"]]
    assert after and after[-1]["mode"] == "IDLE", vehicle
    assert "disarmed on the ground" in after[-1]["reason"] and "restarted" in after[-1]["reason"]
    assert not any(
        e["mode"] in ("TAKING_OFF", "HOVER", "TRACKING", "ARMED", "HOLD") for e in after
    ), vehicle
    fresh = fault["fresh_plant"]
    assert fresh["plant_start"] == 1
    # Down 4 s (the default down_s), then sim_link's start-up.
    assert fresh["1"]["up_after_s"] is not None and 4.0 <= fresh["1"]["up_after_s"] < 30.0
    assert not fresh["1"]["armed"], fresh
    assert fresh["1"]["modes"] == ["HOLD"], fresh  # PX4's mode on the ground, never offboard
    assert fresh["1"]["max_speed_m_s"] < 0.05 and fresh["1"]["max_height_m"] < 0.05, fresh
    logs = tmp_path / "logs"
    assert (logs / "plant_events.restart1.jsonl").exists()
    assert (logs / "sim_link_restart_1.log").exists()

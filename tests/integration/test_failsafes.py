"""Expected behaviour under process faults, each with real processes: the ground station killed
mid-trajectory (through ``loadlift sitl --fault``), and a vehicle process killed and restarted
next to a flying plant. The plant's event log (sim_link --events) is the ground truth."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from groundstation.fault_run import PlantLog
from groundstation.link import FleetLink, GroundZenohSettings
from tests.helpers import (
    SimLinkProcess,
    VehicleProcess,
    free_tcp_port,
    latest_telemetry,
    telemetry_at_rest,
    wait_until,
)
from vehicle.interface import Command, CommandKind, Keys, SampledTrajectory, VehicleMode

pytestmark = [pytest.mark.integration]
ROOT = Path(__file__).resolve().parents[2]

# A long, slow move so a kill lands mid-trajectory with the vehicle clearly moving: 4 m in 8 s.
LONG_MISSION = """
name = "long"
[plant]
load = "slung"
load_mass_kg = 0.1
cable_length_m = 0.6
[trajectory]
method = "cubic"
altitude_m = 1.5
segment_duration_s = 8.0
hold_s = 2.0
waypoints_ned_m = [[4.0, 0.0, 0.0]]
[[vehicles]]
id = 1
[limits]
max_speed_m_s = 3.0
max_acceleration_m_s2 = 5.0
"""


@pytest.mark.timeout(240)
def test_ground_station_killed_mid_trajectory_holds_lands_and_keeps_the_recording(
    tmp_path: Path,
) -> None:
    mission = tmp_path / "long.toml"
    mission.write_text(LONG_MISSION)
    recording = tmp_path / "cut.rrd"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "groundstation",
            "sitl",
            "--mission",
            str(mission),
            "--fault",
            "kill:groundstation@t=7",  # first arm + 7 s: about 2 s into the 8 s move
            "--record",
            str(recording),
            "--json",
            "--logs",
            str(tmp_path / "logs"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=220,
    )
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert result.returncode == 0 and summary["ok"], result.stdout + result.stderr
    (fault,) = summary["faults"]
    assert fault["result"] == "ok"
    effects = fault["vehicles"]["1"]
    # The kill came mid-trajectory: moving, well short of the 4 m.
    assert effects["speed_at_fault_m_s"] > 0.3
    hold = next(e for e in effects["transitions"] if e["mode"] == "HOLD")
    assert hold["source"] == "vehicle" and hold["failsafe"] == "groundstation_lost"
    assert effects["hold_after_s"] <= 1.0
    assert effects["hold_drift_m"] <= 0.5
    # Lands after the vehicle's delay (--land-delay-s, 5 s by default), then disarms.
    assert 4.8 <= effects["land_after_s"] <= 6.5
    assert effects["disarmed_after_s"] > effects["land_after_s"]
    assert not any(
        e["mode"] == "OFFBOARD" and e["after_s"] > effects["land_after_s"]
        for e in effects["transitions"]
    )
    # The recording up to the cut: readable, no sample missing, only the last batch lost.
    record = summary["data_lost"]["recording"]
    assert record["readable"], record
    written = record["vehicles"]["1"]
    assert written["recorded"] > 200
    assert written["missing_before_last_recorded"] == 0
    assert 0.0 <= written["tail_lost_s"] <= 1.5  # the file is written in 1 s batches


def _cubic(start: np.ndarray, distance_m: float, duration_s: float) -> SampledTrajectory:
    t = np.linspace(0.0, duration_s, int(duration_s * 50) + 1)
    s = t / duration_s
    position = np.tile(start, (len(t), 1))
    position[:, 0] += distance_m * (3 * s**2 - 2 * s**3)
    velocity = np.zeros_like(position)
    velocity[:, 0] = distance_m * (6 * s - 6 * s**2) / duration_s
    acceleration = np.zeros_like(position)
    acceleration[:, 0] = distance_m * (6 - 12 * s) / duration_s**2
    return SampledTrajectory("long", t, position, velocity, acceleration)


@pytest.mark.timeout(240)
def test_vehicle_killed_plant_holds_then_lands_and_a_restart_reports_without_moving(
    sim_factory: Callable[..., SimLinkProcess], tmp_path: Path
) -> None:
    events = tmp_path / "plant.jsonl"
    sim = sim_factory("--events", str(events))
    plant = PlantLog(events)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    vehicles: list[VehicleProcess] = []
    with FleetLink(Keys(), GroundZenohSettings(listen=(endpoint,))) as link:
        try:

            def mode() -> VehicleMode | None:
                status = link.status(1)
                return status.mode if status else None

            vehicles.append(VehicleProcess(1, sim.ports.offboard_remote(0), endpoint))
            assert wait_until(lambda: mode() == VehicleMode.IDLE, 90), vehicles[0].output
            assert link.send(1, Command(CommandKind.ARM)).accepted
            assert link.send(1, Command(CommandKind.TAKEOFF, altitude_m=1.5)).accepted
            assert wait_until(lambda: mode() == VehicleMode.HOVER, 30), link.status(1)
            assert telemetry_at_rest(link, 1), "not at rest after the take-off"
            record = link.latest(1)
            assert record is not None
            trajectory = _cubic(np.array(record.telemetry.position_ned_m), 4.0, 8.0)
            assert link.send(
                1, Command(CommandKind.LOAD_TRAJECTORY, trajectory=trajectory)
            ).accepted
            start = Command(
                CommandKind.START_TRAJECTORY, trajectory_id="long", start_unix_s=time.time()
            )
            assert link.send(1, start).accepted
            # Kill it mid-move, where the cubic is 2.5 s in.
            mid_move = trajectory.sample(2.5).position_ned_m
            assert wait_until(
                lambda: (
                    (r := link.latest(1)) is not None
                    and r.telemetry.position_ned_m[0] >= mid_move[0]
                ),
                8.0,
            ), link.latest(1)

            killed = time.time()
            os.killpg(vehicles[0].proc.pid, signal.SIGKILL)
            vehicles[0].proc.wait()

            def plant_mode_after(name: str, since: float) -> dict | None:
                plant.read()
                return next(
                    (m for m in plant.modes(1) if m["mode"] == name and m["unix_s"] >= since), None
                )

            assert wait_until(lambda: plant_mode_after("HOLD", killed) is not None, 5.0)
            hold = plant_mode_after("HOLD", killed)
            assert hold is not None and hold["failsafe"]
            assert 0.9 <= hold["unix_s"] - killed <= 1.3  # COM_OF_LOSS_T = 1 s

            # The new vehicle comes 2 s after the old one died, while the plant holds (it
            # lands after COM_OBL_LAND_T): a point in time the scenario sets, nothing to await.
            time.sleep(max(0.0, killed + 2.0 - time.time()))
            restarted = time.time()
            vehicles.append(VehicleProcess(1, sim.ports.offboard_remote(0), endpoint))
            # It reconnects and reports the autopilot's state: armed, in the air, holding.
            assert wait_until(
                lambda: (
                    (status := link.status(1)) is not None
                    and status.mode == VehicleMode.HOLD
                    and status.autopilot_connected
                    and time.time() > restarted
                ),
                15.0,
            ), (link.status(1), vehicles[1].output)
            reported = link.status(1)
            assert reported is not None and "send a command" in reported.reason

            land = None
            assert wait_until(lambda: plant_mode_after("LAND", killed) is not None, 10.0), (
                plant.modes(1)
            )
            land = plant_mode_after("LAND", killed)
            assert land is not None
            # The plant's own timer: COM_OBL_LAND_T = 5 s of hold, then land.
            assert 4.8 <= land["unix_s"] - hold["unix_s"] <= 5.4
            # Nothing moved it during the hold; it never went back to offboard.
            times, positions, _ = plant.poses(1)
            window = (times >= hold["unix_s"]) & (times <= land["unix_s"])
            drift = np.linalg.norm(positions[window] - positions[np.argmax(window)], axis=1)
            assert window.sum() > 60 and drift.max() <= 0.5
            assert plant_mode_after("OFFBOARD", killed) is None
            assert wait_until(lambda: mode() == VehicleMode.IDLE, 20.0), link.status(1)
            down_m = latest_telemetry(link, 1).position_ned_m[2]
            assert math.isclose(down_m, 0.0, abs_tol=0.05)
        finally:
            codes = [v.stop() for v in vehicles]
    assert codes[-1] == 0, vehicles[-1].output

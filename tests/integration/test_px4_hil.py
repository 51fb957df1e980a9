"""Real PX4 firmware (``../shared/px4-sitl`` or ``$LOADLIFT_PX4_DIR``) flying sim_link's plant
over PX4's simulator interface (``sim_link --hil``), and through the whole stack."""

from __future__ import annotations

import asyncio
import json
import math
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from groundstation import px4_sitl
from sim_link.physics.plant import quaternion_to_euler
from tests.helpers import needs_px4, px4_dir, wait_until
from tests.integration.test_launcher import loadlift_processes, marked_env
from vehicle.autopilot import AutopilotLink

ROOT = Path(__file__).resolve().parents[2]
PX4_DIR = px4_dir()

pytestmark = [pytest.mark.integration, needs_px4()]


def _marker() -> dict[str, str]:
    """This module's process marker alone (PX4 gets the rest of the environment anyway)."""
    env = marked_env()
    return {k: v for k, v in env.items() if os.environ.get(k) != v}


@contextmanager
def px4_flying_the_plant(tmp_path: Path, *, speed: float = 1.0) -> Iterator[px4_sitl.Px4Instance]:
    """sim_link --hil and one real PX4 flying it, its local frame on the arena's."""
    with px4_sitl.px4_on_the_plant(PX4_DIR, tmp_path, speed=speed, extra_env=_marker()) as px4:
        yield px4[0]


def _climb_on_px4_clock(
    instance: px4_sitl.Px4Instance, lift_m: float, after_s: float
) -> list[tuple[float, float]]:
    """Arm, take off (PX4's own take-off, timed by PX4), and record (PX4 time s, altitude m)
    from LOCAL_POSITION_NED until ``after_s`` of PX4 time past the climb's first ``lift_m``."""
    link = mavutil.mavlink_connection(
        f"udpin:0.0.0.0:{px4_sitl.OFFBOARD_PORT_BASE + instance.instance}",
        source_system=245,
        source_component=190,
    )
    try:
        assert link.wait_heartbeat(timeout=10) is not None
        target = link.target_system

        def command(cmd: int, *params: float) -> None:
            padded = [*params, *([0.0] * (7 - len(params)))]
            deadline = time.monotonic() + 10.0
            while time.monotonic() < deadline:
                link.mav.command_long_send(target, 1, cmd, 0, *padded)
                ack = link.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
                if ack is not None and ack.command == cmd:
                    assert ack.result == mavutil.mavlink.MAV_RESULT_ACCEPTED, ack
                    return
            raise AssertionError(f"command {cmd} not acknowledged")

        command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        nan = math.nan
        command(mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, nan, 0, 0, nan, nan, nan, nan)
        samples: list[tuple[float, float]] = []
        crossing = math.inf
        deadline = time.monotonic() + 150.0
        while time.monotonic() < deadline:
            m = link.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=1.0)
            if m is None:
                continue
            samples.append((m.time_boot_ms / 1000.0, -m.z))
            if crossing == math.inf and samples[-1][1] - samples[0][1] >= lift_m:
                crossing = samples[-1][0]
            if samples[-1][0] >= crossing + after_s:
                return samples
        raise AssertionError(f"only {len(samples)} position samples")
    finally:
        link.close()


def _altitude_after(samples: list[tuple[float, float]], lift_m: float, after_s: float) -> float:
    """Altitude ``after_s`` (PX4 time) after the climb first passes ``lift_m``."""
    start_z = samples[0][1]
    crossing = next(t for t, z in samples if z - start_z >= lift_m)
    return next(z - start_z for t, z in samples if t >= crossing + after_s)


@pytest.mark.timeout(300)
def test_lockstep_a_slowed_plant_slows_px4_but_does_not_change_the_flight(
    tmp_path: Path,
) -> None:
    flights = {}
    walls = {}
    for speed in (1.0, 0.4):
        with px4_flying_the_plant(tmp_path / f"x{speed}", speed=speed) as instance:
            started = time.monotonic()
            # Recorded until 3 s past the 0.2 m the comparison below counts from.
            flights[speed] = _climb_on_px4_clock(instance, 0.2, 3.0)
            walls[speed] = time.monotonic() - started
    # The slowed run really ran slower than wall time (its PX4 seconds at most 0.4x)...
    px4_s = flights[0.4][-1][0] - flights[0.4][0][0]
    assert px4_s >= 3.0 and walls[0.4] >= px4_s / 0.4 * 0.9, (px4_s, walls)
    # ...and PX4, clocked by the plant, flew the same climb on its own clock.
    for after_s in (0.5, 1.0, 2.0, 3.0):
        fast = _altitude_after(flights[1.0], 0.2, after_s)
        slow = _altitude_after(flights[0.4], 0.2, after_s)
        assert abs(fast - slow) < 0.15, (after_s, fast, slow)
    assert _altitude_after(flights[1.0], 0.2, 3.0) > 1.0  # it did climb


@pytest.mark.timeout(240)
def test_a_90_deg_yaw_step_is_reached_within_5_deg_in_8_s_on_real_px4(tmp_path: Path) -> None:
    with px4_flying_the_plant(tmp_path) as instance:

        async def fly() -> float:
            async with AutopilotLink(instance.offboard_url) as link:
                await link.wait_healthy(60.0)
                await link.arm()
                await link.takeoff(1.5)
                climbed = time.monotonic() + 30.0
                while -link.state.position_ned_m[2] < 1.3 and time.monotonic() < climbed:
                    await asyncio.sleep(0.05)
                assert -link.state.position_ned_m[2] >= 1.3, link.state.position_ned_m
                hover = tuple(link.state.position_ned_m)
                yaw0 = quaternion_to_euler(link.state.quaternion_wxyz)[2]
                await link.start_offboard(hover, yaw0)
                for _ in range(20):  # settle in offboard at the take-off heading
                    await link.send_trajectory_setpoint(hover, (0, 0, 0), (0, 0, 0), yaw0)
                    await asyncio.sleep(0.05)
                target = yaw0 + math.pi / 2
                stepped = time.monotonic()
                while time.monotonic() - stepped < 12.0:
                    await link.send_trajectory_setpoint(hover, (0, 0, 0), (0, 0, 0), target)
                    yaw = quaternion_to_euler(link.state.quaternion_wxyz)[2]
                    error = math.remainder(yaw - target, 2 * math.pi)
                    if abs(error) < math.radians(5.0):
                        reached = time.monotonic() - stepped
                        await link.land()
                        return reached
                    await asyncio.sleep(0.05)
                await link.land()
                return math.inf

        reached_s = asyncio.run(fly())
    assert reached_s <= 8.0, reached_s


@pytest.mark.timeout(420)
def test_the_default_mission_flown_by_real_px4_with_the_slung_load(tmp_path: Path) -> None:
    before = loadlift_processes()
    # PX4 instance slot taken by someone else: the run moves to the next one, and the load
    # (sent under that instance's system id) must still reach the vehicle process.
    # (Bound while this test holds the slot, so no other run's PX4 is starting on it.)
    held = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    with px4_sitl.reserve_instances(1) as taken:
        held.bind(("0.0.0.0", px4_sitl.OFFBOARD_PORT_BASE + taken.base))
    try:
        result = _sitl_on_px4(tmp_path)
    finally:
        held.close()
    assert result.returncode == 0, result.stdout + result.stderr
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["ok"] is True and summary["autopilot"] == "px4", summary
    (vehicle,) = summary["vehicles"]
    # The load reached the vehicle process (as from motion capture) and swung, but settled.
    assert 0.0 < vehicle["residual_swing_deg"] < 5.0, vehicle
    assert vehicle["tracking_rms_m"] < 0.3, vehicle
    assert vehicle["failsafe_events"] == 0 and vehicle["rejected_inputs"] == 0, vehicle
    # PX4, sim_link and every other child ended with the run.
    assert wait_until(lambda: not (loadlift_processes() - before), 10.0), (
        loadlift_processes() - before
    )


def _sitl_on_px4(
    tmp_path: Path, *args: str, timeout_s: float = 400
) -> subprocess.CompletedProcess[str]:
    """``loadlift sitl --autopilot px4`` with this module's process marker."""
    return subprocess.run(
        [
            sys.executable,
            "-m",
            "groundstation",
            "sitl",
            "--autopilot",
            "px4",
            "--px4-dir",
            str(PX4_DIR),
            "--json",
            "--logs",
            str(tmp_path / "logs"),
            *args,
        ],
        cwd=ROOT,
        env=marked_env(),
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_four_real_px4_reach_consensus_on_the_plant(tmp_path: Path) -> None:
    """Slow tier (about 2 min): the consensus mission with four PX4 instances, each with its
    own slung load, followers in sync within 0.10 m after 3 s (issue target with real PX4)."""
    before = loadlift_processes()
    result = _sitl_on_px4(tmp_path, "--mission", "consensus", "--vehicles", "4", timeout_s=880)
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["ok"] is True and summary["autopilot"] == "px4", summary
    assert summary["sync_error_max_after_3s_m"] <= 0.10, summary
    assert summary["min_separation_m"] >= 1.0, summary
    assert wait_until(lambda: not (loadlift_processes() - before), 10.0), (
        loadlift_processes() - before
    )

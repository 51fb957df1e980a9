"""Run a mission against vehicles that are already running (real PX4 with vehicle processes,
PX4 SITL, or the launcher's sim_link), and summarize how it flew.

Phases: wait for the vehicles, arm and take off, plan and upload each vehicle's trajectory,
start them together, fly and hold, land. The summary per vehicle: residual swing (largest
load angle in the 5 s after the move ends), tracking RMS (position vs the vehicle's own
reference during the move), duration, failsafe events and rejected inputs.

Clocks: the start is one Unix time for every vehicle; from there each vehicle flies its
trajectory on its autopilot's clock (in SITL/HIL lockstep the simulator's, which may run slower
or faster than wall time; on hardware wall time). The runner waits on the wall clock, so the
move, the hold, the load settling and the summary's windows, all plant seconds, are converted
with the slowest autopilot clock rate the vehicles report (``Status.autopilot_clock_rate``,
1.0 while unreported). ``duration_s`` and the start lead stay wall seconds.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from groundstation.fleet import Fleet, FleetError
from groundstation.link import FleetLink
from groundstation.mission import Mission
from groundstation.planning.dispatch import plan_trajectory, shifted
from groundstation.planning.swing import SwingFreeProblem
from sim_link.physics.params import hummingbird
from vehicle.interface import Limits, Trajectory, VehicleMode

if TYPE_CHECKING:
    from groundstation.planning.payload_plant import RingConsensus, SharedPayloadPlant

RESIDUAL_WINDOW_S = 5.0


@dataclass
class Progress:
    """What the terminal shows while a mission runs; updated by the runner."""

    phase: str = "starting"
    started_monotonic_s: float = field(default_factory=time.monotonic)
    vehicles: str = ""

    def line(self) -> str:
        elapsed = time.monotonic() - self.started_monotonic_s
        return f"{self.phase:<28s} {self.vehicles:<40s} t={elapsed:6.1f} s"


def check_limits(trajectory: Trajectory, limits: Limits, vehicle_id: int) -> None:
    """Refuse, before anything flies, a planned trajectory whose speed or acceleration breaks
    the mission's ``[limits]`` (the vehicle would refuse it only after take-off)."""
    from groundstation.planning.evaluate import limits_violation

    violation = limits_violation(trajectory, limits)
    if violation is not None:
        raise FleetError(
            f"vehicle {vehicle_id}: the planned trajectory's {violation} ([limits]); slow the "
            "mission down (trajectory.segment_duration_s) or raise the limit"
        )


class ProgressRefresher:
    """Keeps ``progress.vehicles`` current from the fleet's modes (5 Hz) until ``stop``."""

    def __init__(self, progress: Progress, fleet: Fleet) -> None:
        self._stop = threading.Event()
        self._progress = progress
        self._fleet = fleet
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(0.2):
            self._progress.vehicles = self._fleet.describe()

    def stop(self) -> None:
        """Stop refreshing, after one last look: the vehicles may have disarmed since."""
        self._stop.set()
        self._thread.join(timeout=1.0)
        with contextlib.suppress(Exception):
            self._progress.vehicles = self._fleet.describe()


def plan(mission: Mission, start_ned_m: np.ndarray, vehicle_id: int) -> Trajectory:
    """The vehicle's trajectory from its hover point with the mission's method; it ends at the
    last waypoint (the hold is flown as a hover after it)."""
    spec = mission.trajectory
    load = mission.plant.make_load()
    trajectory_id = f"{mission.name}-v{vehicle_id}"[:64]
    if spec.method == "file" and spec.file is not None:
        from groundstation.learning.flown import load_trajectory_file

        saved = load_trajectory_file(spec.file)  # relative to its start: move it to ours
        moved = shifted(saved, start_ned_m - saved.position_ned_m[0])
        return replace(moved, trajectory_id=trajectory_id)
    if spec.method == "navigate":
        from groundstation.planning.navigation import plan_mission

        return plan_mission(mission, start_ned_m, trajectory_id).trajectory
    waypoints = [start_ned_m + np.array(w) for w in spec.waypoints_ned_m]
    if mission.plant.load == "shared":
        from groundstation.planning.payload_plant import plan_shared_payload

        problem = SwingFreeProblem(
            tuple(start_ned_m), tuple(tuple(w) for w in waypoints), spec.segment_duration_s
        )
        # With followers in consensus the stack's sync target (<= 0.05 m from 3 s on) binds
        # too: the in-process fleet reproduces the stack's formation error within ~2 mm.
        return plan_shared_payload(
            spec.method,
            problem,
            shared_payload_plant(mission),
            trajectory_id,
            limits=mission.limits,
            sync_error_bound_m=0.045 if mission.consensus is not None else None,
        ).trajectory
    tracking = None
    if spec.tracking_model is not None:
        from groundstation.planning.identify import load_model

        tracking = load_model(spec.tracking_model)
    result = plan_trajectory(
        spec.method,
        start_ned_m,
        waypoints,
        spec.segment_duration_s,
        hummingbird,
        load,
        dp_model=spec.dp_model,
        trajectory_id=trajectory_id,
        tracking=tracking,
    )
    return result.trajectory


def shared_payload_plant(mission: Mission) -> SharedPayloadPlant:
    """The in-process fleet of a shared-payload mission (planning and its cubic baseline)."""
    from groundstation.planning.payload_plant import SharedPayloadPlant

    payload = mission.plant.shared_payload()
    assert payload is not None
    return SharedPayloadPlant(
        hummingbird,
        payload,
        vehicles=len(mission.vehicles),
        ring_radius_m=mission.plant.payload_ring_radius_m,
        consensus=ring_consensus(mission),
    )


def ring_consensus(mission: Mission) -> RingConsensus | None:
    """The followers' consensus of a shared-payload mission for the in-process fleet (None
    without a ``[consensus]`` table)."""
    from groundstation.planning.payload_plant import LEADER, VIRTUAL, RingConsensus

    spec = mission.consensus
    if spec is None:
        return None
    slots = {v.id: index for index, v in enumerate(mission.vehicles)}

    def parent_slot(vehicle_id: int) -> int:
        if vehicle_id == spec.leader_id:
            return LEADER
        parent = spec.parents[vehicle_id]
        return VIRTUAL if parent == spec.leader_id and spec.virtual else slots[parent]

    return RingConsensus(
        parents=tuple(parent_slot(v.id) for v in mission.vehicles),
        s1_m_s2=spec.s1_m_s2,
        s2_m_s2=spec.s2_m_s2,
        boundary_position_m=spec.boundary_position_m,
        boundary_velocity_m_s=spec.boundary_velocity_m_s,
        max_acceleration_m_s2=mission.limits.max_acceleration_m_s2,
    )


SETTLED_SWING_DEG = 0.3
SETTLED_FOR_S = 1.0
SETTLE_TIMEOUT_S = 15.0
START_SWING_WINDOW_S = 1.0  # the summary's start_swing_deg: the swing the move started with


def clock_rate(link: FleetLink, ids: list[int]) -> float:
    """The slowest autopilot clock among ``ids`` (autopilot seconds per wall second), as the
    vehicles report it; 1.0 when none reports one."""
    rates = []
    for i in ids:
        status = link.status(i)
        if status is not None and math.isfinite(status.autopilot_clock_rate):
            rates.append(status.autopilot_clock_rate)
    return min(rates, default=1.0)


def wait_loads_settled(
    link: FleetLink,
    ids: list[int],
    swing_deg: float = SETTLED_SWING_DEG,
    for_s: float = SETTLED_FOR_S,
    timeout_s: float = SETTLE_TIMEOUT_S,
    clock_rate: float = 1.0,
) -> list[int]:
    """Wait until every vehicle's load has hung within ``swing_deg`` for ``for_s`` (a move that
    starts with the take-off's swing still in the load carries it into the residual); returns
    the vehicles still swinging at ``timeout_s`` (vehicles without a load count as settled).
    Both are plant seconds: wall seconds divided by ``clock_rate``."""
    for_s /= clock_rate
    timeout_s /= clock_rate
    still_since = {i: math.inf for i in ids}
    deadline = time.monotonic() + timeout_s
    while True:
        now = time.monotonic()
        for i in ids:
            record = link.latest(i)
            t = record.telemetry if record is not None else None
            if t is None or not t.load_valid:
                still_since[i] = min(still_since[i], now - for_s)
            elif max(abs(a) for a in t.load_angles_rad) <= math.radians(swing_deg):
                still_since[i] = min(still_since[i], now)
            else:
                still_since[i] = math.inf
        swinging = [i for i in ids if now - still_since[i] < for_s]
        if not swinging or now >= deadline:
            return swinging
        time.sleep(0.05)


def summarize(
    link: FleetLink,
    vehicle_id: int,
    start_unix_s: float,
    move_end_unix_s: float,
    first_unix_s: float,
    landed_unix_s: float,
    clock_rate: float = 1.0,
) -> dict[str, Any]:
    """Residual swing in the 5 s (plant seconds: wall / ``clock_rate``) after
    ``move_end_unix_s``, tracking during the move."""
    history = link.history(vehicle_id)
    samples = [r.telemetry for r in history]
    move_end = move_end_unix_s
    residual_window_s = RESIDUAL_WINDOW_S / clock_rate
    start_window_s = START_SWING_WINDOW_S / clock_rate
    window = [
        t
        for t in samples
        if move_end <= t.sample_unix_s <= move_end + residual_window_s and t.load_valid
    ]
    swing = max((max(abs(a) for a in t.load_angles_rad) for t in window), default=math.nan)
    before_start = [
        t
        for t in samples
        if start_unix_s - start_window_s <= t.sample_unix_s <= start_unix_s and t.load_valid
    ]
    start_swing = max(
        (max(abs(a) for a in t.load_angles_rad) for t in before_start), default=math.nan
    )
    tracking = [
        float(np.linalg.norm(np.subtract(t.position_ned_m, t.reference_position_ned_m)))
        for t in samples
        if start_unix_s <= t.sample_unix_s <= move_end
        and all(math.isfinite(v) for v in t.reference_position_ned_m)
    ]
    status = link.status(vehicle_id)
    counters = status.counters if status else {}
    return {
        "id": vehicle_id,
        "residual_swing_deg": rounded(math.degrees(swing), 3),
        "start_swing_deg": rounded(math.degrees(start_swing), 3),
        "tracking_rms_m": rounded(math.sqrt(float(np.mean(np.square(tracking)))), 4)
        if tracking
        else None,
        "tracking_max_m": rounded(max(tracking), 4) if tracking else None,
        "duration_s": rounded(landed_unix_s - first_unix_s, 2),
        "failsafe_events": int(counters.get("failsafe_events", 0)),
        "rejected_inputs": int(counters.get("rejected_inputs", 0)),
        "clamped_setpoints": int(counters.get("clamped_setpoints", 0)),
        # The autopilot link's one-way latency the vehicle measured (TIMESYNC) and flies ahead by.
        "link_latency_ms": counters.get("link_latency_ms"),
        "lookahead_ms": counters.get("lookahead_ms"),
        # Autopilot seconds per wall second: the clock the vehicle flew the trajectory on.
        "autopilot_clock_rate": rounded(status.autopilot_clock_rate, 3) if status else None,
        "telemetry_samples": len(samples),
    }


def rounded(value: float, digits: int) -> float | None:
    """``value`` rounded, None for NaN or infinity (JSON has no such numbers)."""
    return round(value, digits) if math.isfinite(value) else None


def run_mission(
    mission: Mission,
    link: FleetLink,
    progress: Progress | None = None,
    *,
    on_plan: Callable[[int, Trajectory], None] | None = None,
    discovery_timeout_s: float = 90.0,
) -> dict[str, Any]:
    """Fly ``mission``; returns the summary (``ok`` False with ``error`` on a failure, after
    trying to land every vehicle)."""
    if mission.consensus is not None:
        from groundstation.consensus.runner import run_consensus_mission

        return run_consensus_mission(
            mission, link, progress, on_plan=on_plan, discovery_timeout_s=discovery_timeout_s
        )
    progress = progress or Progress()
    ids = [v.id for v in mission.vehicles]
    fleet = Fleet(link, ids)
    refresher = ProgressRefresher(progress, fleet)
    first = time.time()
    start = math.nan
    move_end = math.nan
    rate = 1.0
    summary: dict[str, Any] = {"ok": False, "mission": mission.name}
    try:
        progress.phase = "waiting for vehicles"
        fleet.wait_present(discovery_timeout_s)
        fleet.wait_mode([VehicleMode.IDLE], 30.0, "every vehicle ready on the ground (IDLE)")
        progress.phase = f"fleet frame ({mission.fleet.frame.value})"
        frame_summary = fleet.establish_frame(
            mission.fleet.frame, mission.fleet.origin, mission.fleet.altitude
        )
        first = time.time()
        # Plan on the ground: planning can take seconds (Nelder-Mead, a cold numba cache) and
        # must not delay the heartbeat while the vehicles hover. Each plan starts at the
        # vehicle's predicted hover point and is moved to the point it really reaches.
        progress.phase = f"planning ({mission.trajectory.method})"
        predicted: dict[int, np.ndarray] = {}
        trajectories: dict[int, Trajectory] = {}
        for i in ids:
            record = link.latest(i)
            if record is None:
                raise FleetError(f"vehicle {i}: no telemetry")
            predicted[i] = np.array(record.telemetry.position_ned_m)
            predicted[i][2] -= mission.trajectory.altitude_m
            trajectories[i] = plan(mission, predicted[i], i)
            check_limits(trajectories[i], mission.limits, i)
        progress.phase = f"take-off to {mission.trajectory.altitude_m:.1f} m"
        fleet.take_off(mission.trajectory.altitude_m)
        progress.phase = "waiting for the loads to settle"
        unsettled = wait_loads_settled(link, ids, clock_rate=clock_rate(link, ids))
        progress.phase = "uploading"
        for i in ids:
            record = link.latest(i)
            if record is None:
                raise FleetError(f"vehicle {i}: no telemetry")
            # North and east from where the vehicle hovers; down stays the take-off altitude,
            # which the vehicle holds (its climb may still be closing the last centimetres).
            drift = np.array(record.telemetry.position_ned_m) - predicted[i]
            drift[2] = 0.0
            trajectories[i] = shifted(trajectories[i], drift)
            if on_plan is not None:
                on_plan(i, trajectories[i])
        fleet.upload(trajectories)
        start = fleet.start_together({i: t.trajectory_id for i, t in trajectories.items()})
        start_margin_s = start - time.time()  # < 0: the vehicles joined the trajectory late
        progress.phase = "flying the trajectory"
        duration = max(t.duration_s for t in trajectories.values())
        while True:
            # Plant seconds to wall seconds at the rate reported now (it can drift in lockstep).
            rate = clock_rate(link, ids)
            move_end = start + duration / rate
            if time.time() >= move_end + mission.trajectory.hold_s / rate:
                break
            for i in ids:
                if fleet.mode(i) not in (VehicleMode.TRACKING, VehicleMode.HOVER):
                    raise FleetError(f"vehicle {i} left the trajectory: {fleet._reason(i)}")
            time.sleep(0.05)
            if time.time() > move_end:
                progress.phase = "holding (residual swing)"
        progress.phase = "landing"
        fleet.land()
        landed = time.time()
        summary = {
            "ok": True,
            "mission": mission.name,
            "vehicles": [summarize(link, i, start, move_end, first, landed, rate) for i in ids],
            "start_margin_s": round(start_margin_s, 3),
            "frame": frame_summary,
        }
        warnings = []
        if unsettled:
            warnings.append(
                f"vehicles {unsettled}: the load still swung more than {SETTLED_SWING_DEG} deg "
                f"{SETTLE_TIMEOUT_S:g} s after take-off; the residual swing includes it"
            )
        if start_margin_s < 0.0:
            warnings.append(
                f"the start was {-start_margin_s:.2f} s past before every vehicle had it: they "
                "joined the trajectory late (a busy machine or link)"
            )
        if warnings:
            summary["warnings"] = warnings
    except (FleetError, ValueError, RuntimeError) as error:
        summary = {"ok": False, "mission": mission.name, "error": str(error)}
        progress.phase = "failed; landing"
        try:
            fleet.land(timeout_s=30.0)
        except FleetError as land_error:
            summary["land_error"] = str(land_error)
        landed = time.time()
        if math.isfinite(start):
            summary["vehicles"] = [
                summarize(link, i, start, move_end, first, landed, rate) for i in ids
            ]
    except BaseException:
        # Interrupted or an unexpected error: never leave the vehicles in the air on purpose.
        with contextlib.suppress(Exception):
            fleet.land(timeout_s=30.0)
        raise
    finally:
        refresher.stop()
    if mission.obstacles:
        _add_collisions(mission, link, summary)
    progress.phase = "done" if summary["ok"] else "failed"
    return summary


def _add_collisions(mission: Mission, link: FleetLink, summary: dict[str, Any]) -> None:
    """Collisions of the flown vehicle and load (telemetry) with the mission's obstacles."""
    from groundstation.planning.navigation import flown_collisions

    for entry in summary.get("vehicles", []):
        samples = [r.telemetry for r in link.history(entry["id"])]
        if samples:
            entry.update(
                flown_collisions(
                    mission,
                    np.array([t.position_ned_m for t in samples]),
                    np.array([t.load_position_ned_m for t in samples]),
                )
            )

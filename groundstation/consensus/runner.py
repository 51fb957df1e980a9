"""Fly a consensus mission: the leader (a vehicle, or virtual) flies the swing-free trajectory;
every follower gets one consensus command (graph edge, b_i, gains, its formation offset, the
leader's trajectory, the start time) and from then on synchronizes by itself from its parent's
telemetry. The ground station only watches, and summarizes:

per vehicle ``sync_error_rms_m`` (|p_i - (p_leader + d_i)| over the consensus run) and
``sync_error_max_after_3s_m`` (its largest value from 3 s after the start), the residual swing
and its ratio to the leader's; for the fleet ``min_separation_m`` over the whole flight.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from groundstation.consensus.leader import VirtualLeader
from groundstation.consensus.metrics import (
    min_separation,
    payload_swing_rad,
    sync_error_vectors,
    sync_errors,
)
from groundstation.consensus.spec import ConsensusSpec
from groundstation.fleet import Fleet, FleetError
from groundstation.link import FleetLink
from groundstation.mission import Mission
from groundstation.planning.dispatch import shifted
from groundstation.planning.evaluate import RESIDUAL_WINDOW_S, sample_trajectory
from groundstation.runner import (
    Progress,
    ProgressRefresher,
    check_limits,
    clock_rate,
    plan,
    rounded,
    shared_payload_plant,
    summarize,
    wait_loads_settled,
)
from sim_link.physics.shared_payload import ring_positions_ned_m
from vehicle.interface import (
    Command,
    CommandKind,
    ConsensusNeighbour,
    ConsensusPlan,
    PolynomialTrajectory,
    SampledTrajectory,
    Trajectory,
    VehicleMode,
)

SYNC_SETTLE_S = 3.0
# How long past the planned end the fleet may still be tracking before it lands anyway.
END_GRACE_S = 5.0
SyncHook = Callable[[int, np.ndarray, np.ndarray], None]


def with_hold(trajectory: Trajectory, hold_s: float) -> Trajectory:
    """The trajectory followed by ``hold_s`` at rest at its end point, so the consensus keeps
    running (and is measured) through the hold."""
    if hold_s <= 0.0:
        return trajectory
    end = trajectory.duration_s
    if isinstance(trajectory, SampledTrajectory):

        def extend(values: np.ndarray | None, rest: bool) -> np.ndarray | None:
            if values is None:
                return None
            last = np.zeros_like(values[-1]) if rest else values[-1]
            return np.concatenate([values, last[None]])

        return SampledTrajectory(
            trajectory.trajectory_id,
            np.append(trajectory.t_s, end + hold_s),
            np.concatenate([trajectory.position_ned_m, trajectory.position_ned_m[-1:]]),
            extend(trajectory.velocity_ned_m_s, True),
            extend(trajectory.acceleration_ned_m_s2, True),
            extend(trajectory.yaw_rad, False),
        )
    last = trajectory.sample(end)
    coefficients = np.zeros((1, *trajectory.coefficients.shape[1:]))
    coefficients[0, :3, 0] = last.position_ned_m
    if coefficients.shape[1] == 4:
        coefficients[0, 3, 0] = last.yaw_rad
    return PolynomialTrajectory(
        trajectory.trajectory_id,
        np.append(trajectory.breaks_s, end + hold_s),
        np.concatenate([trajectory.coefficients, coefficients]),
    )


def consensus_plan(
    spec: ConsensusSpec,
    follower_id: int,
    leader_trajectory: Trajectory,
    start_unix_s: float,
    consensus_id: str,
) -> ConsensusPlan:
    """The consensus command of one follower: its one parent on the tree (the leader: b_i = 1,
    else a_ij = 1)."""
    parent = spec.parents[follower_id]
    neighbours: tuple[ConsensusNeighbour, ...] = ()
    if parent != spec.leader_id:
        neighbours = (ConsensusNeighbour(parent, 1.0, spec.offsets_ned_m[parent]),)
    return ConsensusPlan(
        consensus_id=consensus_id,
        vehicle_id=follower_id,
        offset_ned_m=spec.offsets_ned_m[follower_id],
        leader_id=spec.leader_id,
        leader_weight=1.0 if parent == spec.leader_id else 0.0,
        neighbours=neighbours,
        s1_m_s2=spec.s1_m_s2,
        s2_m_s2=spec.s2_m_s2,
        leader_max_acceleration_m_s2=spec.leader_max_acceleration_m_s2,
        boundary_position_m=spec.boundary_position_m,
        boundary_velocity_m_s=spec.boundary_velocity_m_s,
        leader_trajectory=leader_trajectory,
        start_unix_s=start_unix_s,
        stale_after_s=spec.stale_after_s,
    )


class SyncMonitor:
    """Feeds ``on_sync`` with each follower's sync error while the fleet flies (every call to
    ``update`` handles the samples that arrived since the last one), so Rerun shows the
    synchronization live."""

    def __init__(
        self,
        spec: ConsensusSpec,
        link: FleetLink,
        leader: Callable[[], tuple[np.ndarray, np.ndarray]],
        on_sync: SyncHook,
    ) -> None:
        self.spec = spec
        self.link = link
        self.leader = leader
        self.on_sync = on_sync
        self.done_until = {i: -math.inf for i in spec.parents}

    def update(self) -> None:
        leader_t, leader_p = self.leader()
        if len(leader_t) < 2:
            return
        for i, since in self.done_until.items():
            t, p = _track(self.link, i)
            new = (t > since) & (t <= leader_t.max())
            if not new.any():
                continue
            times, errors = sync_errors(
                t[new], p[new], leader_t, leader_p, np.array(self.spec.offsets_ned_m[i])
            )
            if len(times):
                self.on_sync(i, times, errors)
                self.done_until[i] = float(times.max())


def _track(link: FleetLink, vehicle_id: int) -> tuple[np.ndarray, np.ndarray]:
    records = link.history(vehicle_id)
    t = np.array([r.telemetry.sample_unix_s for r in records])
    p = np.array([r.telemetry.position_ned_m for r in records]).reshape(-1, 3)
    return t, p


def peak_acceleration_m_s2(trajectory: Trajectory, sample_period_s: float = 0.01) -> float:
    """The largest acceleration magnitude along ``trajectory``."""
    t = np.arange(0.0, trajectory.duration_s + sample_period_s, sample_period_s)
    _, _, acceleration = sample_trajectory(trajectory, t)
    return float(np.max(np.linalg.norm(acceleration, axis=1)))


def run_consensus_mission(
    mission: Mission,
    link: FleetLink,
    progress: Progress | None = None,
    *,
    on_plan: Callable[[int, Trajectory], None] | None = None,
    on_sync: SyncHook | None = None,
    discovery_timeout_s: float = 90.0,
) -> dict[str, Any]:
    """Fly ``mission`` (which has a ``[consensus]`` table); returns the summary."""
    spec = mission.consensus
    assert spec is not None
    progress = progress or Progress()
    ids = [v.id for v in mission.vehicles]
    fleet = Fleet(link, ids)
    refresher = ProgressRefresher(progress, fleet)
    virtual: VirtualLeader | None = None
    first = time.time()
    start = math.nan
    summary: dict[str, Any] = {"ok": False, "mission": mission.name}
    consensus_id = f"{mission.name}-consensus"[:64]
    try:
        progress.phase = "waiting for vehicles"
        fleet.wait_present(discovery_timeout_s)
        fleet.wait_mode([VehicleMode.IDLE], 30.0, "every vehicle ready on the ground (IDLE)")
        progress.phase = f"fleet frame ({mission.fleet.frame.value})"
        frame_summary = fleet.establish_frame(
            mission.fleet.frame, mission.fleet.origin, mission.fleet.altitude
        )
        first = time.time()
        # The leader's hover point: the physical leader's own, or (virtual) the first
        # follower's less its offset. Planned on the ground, moved to where it really is.
        anchor = spec.leader_id if not spec.virtual else spec.followers[0]

        shared = mission.plant.load == "shared"

        def leader_hover() -> np.ndarray:
            record = link.latest(anchor)
            if record is None:
                raise FleetError(f"vehicle {anchor}: no telemetry")
            # The hover point (the setpoint), not where the vehicle is: a shared payload's
            # cables pull every vehicle inwards off it until its integrators take the pull up,
            # and a GPS fleet's vehicles wander about it (PX4 SIH: 2 m in 20 s). The slots are
            # laid out from the hover points, so no reference jumps when the consensus starts.
            hover = record.telemetry.reference_position_ned_m
            if not np.all(np.isfinite(hover)):
                hover = record.telemetry.position_ned_m
            return np.array(hover) - np.array(spec.offsets_ned_m.get(anchor, (0.0, 0.0, 0.0)))

        progress.phase = f"planning ({mission.trajectory.method})"
        predicted = leader_hover()
        predicted[2] -= mission.trajectory.altitude_m
        trajectory = plan(mission, predicted, spec.leader_id)
        check_limits(trajectory, mission.limits, spec.leader_id)
        leader_peak = peak_acceleration_m_s2(trajectory)
        progress.phase = f"take-off to {mission.trajectory.altitude_m:.1f} m"
        fleet.take_off(mission.trajectory.altitude_m)
        progress.phase = "waiting for the load to settle"
        formed_up: dict[str, float] = {}
        if shared:
            _square_up_ring(mission, link, fleet, ids)
            unsettled = _wait_payload_settled(link, ids)
        else:
            formed_up = _form_up(link, fleet, ids, anchor, spec.offsets_ned_m)
            unsettled = [] if wait_loads_settled(link, ids) == [] else ["loads"]
        progress.phase = "consensus set-up"
        move_duration = trajectory.duration_s
        leader_trajectory = with_hold(
            shifted(trajectory, leader_hover() - predicted), mission.trajectory.hold_s
        )
        if on_plan is not None:
            for i in ids:
                offset = np.array(spec.offsets_ned_m[i])
                on_plan(i, shifted(leader_trajectory, offset))
        start = time.time() + 1.5 + 0.5 * len(ids)
        if spec.virtual:
            followers = [i for i in ids if i != spec.leader_id]
            virtual = VirtualLeader(
                spec.leader_id,
                leader_trajectory,
                start,
                link.telemetry_publisher(spec.leader_id),
                clock_rate=lambda: clock_rate(link, followers),
            )
        else:
            reply = link.send(
                spec.leader_id,
                Command(CommandKind.LOAD_TRAJECTORY, trajectory=leader_trajectory),
                fleet.command_timeout_s,
            )
            if not reply.accepted:
                raise FleetError(f"leader {spec.leader_id} rejected its trajectory: {reply.reason}")
            reply = link.send(
                spec.leader_id,
                Command(
                    CommandKind.START_TRAJECTORY,
                    trajectory_id=leader_trajectory.trajectory_id,
                    start_unix_s=start,
                ),
                fleet.command_timeout_s,
            )
            if not reply.accepted:
                raise FleetError(f"leader {spec.leader_id} rejected the start: {reply.reason}")
        for follower in spec.followers:  # parents first: a child needs its parent's telemetry
            command = Command(
                CommandKind.START_CONSENSUS,
                consensus=consensus_plan(spec, follower, leader_trajectory, start, consensus_id),
            )
            reply = link.send(follower, command, fleet.command_timeout_s)
            if not reply.accepted:
                raise FleetError(f"vehicle {follower} rejected the consensus: {reply.reason}")
        progress.phase = "flying in consensus"
        move_end = start + move_duration
        consensus_end = start + leader_trajectory.duration_s
        monitor = None
        if on_sync is not None:

            def leader_track() -> tuple[np.ndarray, np.ndarray]:
                if not spec.virtual:
                    return _track(link, spec.leader_id)
                times = np.arange(start - 1.0, time.time(), 0.01)
                return times, np.array(
                    [leader_trajectory.sample(t - start).position_ned_m for t in times]
                ).reshape(-1, 3)

            monitor = SyncMonitor(spec, link, leader_track, on_sync)
        next_sync = time.monotonic()
        # Each vehicle times the trajectory on its autopilot's clock, which may lag the ground
        # station's: land once every one has ended it, or at the grace's end.
        while time.time() < consensus_end + 0.5 or (
            time.time() < consensus_end + END_GRACE_S
            and any(fleet.mode(i) == VehicleMode.TRACKING for i in ids)
        ):
            if monitor is not None and time.monotonic() >= next_sync:
                monitor.update()
                next_sync = time.monotonic() + 0.5
            for i in ids:
                if fleet.mode(i) not in (VehicleMode.TRACKING, VehicleMode.HOVER):
                    raise FleetError(f"vehicle {i} left the consensus: {fleet._reason(i)}")
            time.sleep(0.05)
            if time.time() > move_end:
                progress.phase = "holding in consensus"
        if monitor is not None:
            monitor.update()
        holds = {
            i: status.consensus
            for i in spec.followers
            if (status := link.status(i)) is not None and status.consensus.startswith("holding")
        }
        progress.phase = "landing"
        fleet.land()
        landed = time.time()
        summary = {
            "ok": not holds,
            "mission": mission.name,
            **({"error": f"consensus holds: {holds}"} if holds else {}),
            **_consensus_summary(
                mission, link, virtual, start, move_end, consensus_end, first, landed
            ),
            "frame": frame_summary | {"formed_up_m": formed_up},
        }
        if shared:
            summary.update(_payload_summary(mission, link, ids, start, move_end, predicted))
            # Each vehicle's own "load angle" is its cable's, slanted by the ring: the payload's
            # swing replaces the per-vehicle swing target.
            summary["targets"].pop("follower_residual_swing<=2x_leader", None)
            ratio = summary["payload_residual_vs_cubic"]
            summary["targets"]["payload_residual<=0.05x_cubic"] = bool(
                ratio is not None and ratio <= 0.05
            )
        warnings = []
        if unsettled:
            warnings.append(
                f"the load still swung more than {PAYLOAD_SETTLED_DEG if shared else 0.3} deg "
                "when the move started; the residual swing includes it"
            )
        if not (spec.s2_m_s2 > leader_peak and spec.s1_m_s2 > spec.s2_m_s2 + leader_peak):
            # Eq. 7.4 synchronizes only if s2 > a_max and s1 > s2 + a_max for the leader's
            # real acceleration, not only the declared leader_max_acceleration_m_s2.
            warnings.append(
                f"the leader's trajectory peaks at {leader_peak:.2f} m/s^2: the gain conditions "
                f"s2 > a_max, s1 > s2 + a_max do not hold for it (s1 {spec.s1_m_s2}, "
                f"s2 {spec.s2_m_s2}); followers may not keep up"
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
    except BaseException:
        with contextlib.suppress(Exception):
            fleet.land(timeout_s=30.0)
        raise
    finally:
        if virtual is not None:
            virtual.stop()
        refresher.stop()
    progress.phase = "done" if summary["ok"] else "failed"
    return summary


# The payload counts as still when it hangs within this of the vertical below the vehicles and
# every vehicle is this close to its hover point. The residual swing target is a few hundredths
# of a degree, so the start must be that still; the PX4-like velocity integrators take the
# cables' pull up with a time constant of ~7 s, so this takes 25-40 s after take-off.
PAYLOAD_SETTLED_DEG = 0.02
PAYLOAD_IN_PLACE_M = 0.005
PAYLOAD_SETTLE_TIMEOUT_S = 60.0


RING_MOVE_S = 4.0
# A vehicle hovering further than this from its formation slot flies there before the start.
FORM_UP_THRESHOLD_M = 0.1
FORM_UP_MOVE_S = 4.0


def _form_up(
    link: FleetLink,
    fleet: Fleet,
    ids: list[int],
    anchor: int,
    offsets_ned_m: dict[int, tuple[float, float, float]],
) -> dict[str, float]:
    """Fly every vehicle from where its take-off ended to its formation slot (the anchor's
    hover point less its offset, plus the vehicle's), so the consensus starts in formation.
    On a GPS fleet each vehicle's fleet position carries its GPS origin's error (SIH: 0.2-0.3 m
    per axis) and its take-off's drift, so the vehicles hover that far off their slots; with
    one shared frame they are already there. Returns each moved vehicle's distance (m) by id."""
    from groundstation.planning.cubic import cubic_chain

    def hover_point(i: int) -> np.ndarray:
        record = link.latest(i)
        if record is None:
            raise FleetError(f"vehicle {i}: no telemetry")
        point = np.array(record.telemetry.reference_position_ned_m, dtype=float)
        if not np.all(np.isfinite(point)):
            point = np.array(record.telemetry.position_ned_m, dtype=float)
        return point

    def offset(i: int) -> np.ndarray:
        return np.array(offsets_ned_m.get(i, (0.0, 0.0, 0.0)))

    leader_point = hover_point(anchor) - offset(anchor)
    moves: dict[int, Trajectory] = {}
    distances: dict[str, float] = {}
    for i in ids:
        here = hover_point(i)
        slot = leader_point + offset(i)
        distance = float(np.linalg.norm(slot - here))
        if distance > FORM_UP_THRESHOLD_M:
            moves[i] = cubic_chain(here, [slot], FORM_UP_MOVE_S, trajectory_id=f"form-up-v{i}")
            distances[str(i)] = round(distance, 3)
    if moves:
        mover = Fleet(link, list(moves), fleet.command_timeout_s)
        mover.upload(moves)
        mover.start_together({i: t.trajectory_id for i, t in moves.items()}, lead_s=0.5)
        time.sleep(FORM_UP_MOVE_S + 0.5 + 0.5 * len(moves))
        mover.wait_mode([VehicleMode.HOVER], 10.0, "every vehicle hovering in its formation slot")
    return distances


def _square_up_ring(mission: Mission, link: FleetLink, fleet: Fleet, ids: list[int]) -> None:
    """Move every vehicle's hover point onto the ring, level, around the hover points' centre.
    Each vehicle holds where its take-off ended, and the cables had pulled each inwards (and
    down) by a different few centimetres: left there, the payload hangs off the centroid and a
    follower's slot (the leader's hover point plus its offset) is not where it hovers."""
    from groundstation.planning.cubic import cubic_chain

    def hover_points() -> dict[int, np.ndarray]:
        points = {}
        for i in ids:
            record = link.latest(i)
            if record is not None:
                points[i] = np.array(record.telemetry.reference_position_ned_m, dtype=float)
        return points

    # HOVER is reported as offboard starts; the first telemetry with its setpoint may follow.
    deadline = time.monotonic() + 5.0
    holds = hover_points()
    while not (len(holds) == len(ids) and all(np.all(np.isfinite(h)) for h in holds.values())):
        if time.monotonic() > deadline:
            missing = sorted(set(ids) - {i for i, h in holds.items() if np.all(np.isfinite(h))})
            raise FleetError(
                f"vehicles {missing} report no hover point 5 s after take-off; cannot square up "
                "the payload ring"
            )
        time.sleep(0.1)
        holds = hover_points()
    centre = np.mean(list(holds.values()), axis=0)
    ring = ring_positions_ned_m(len(ids), mission.plant.payload_ring_radius_m)
    trajectories: dict[int, Trajectory] = {
        i: cubic_chain(
            holds[i],
            [centre + ring[index] - ring.mean(axis=0)],
            RING_MOVE_S,
            trajectory_id=f"{mission.name}-ring-v{i}"[:64],
        )
        for index, i in enumerate(ids)
    }
    fleet.upload(trajectories)
    fleet.start_together({i: t.trajectory_id for i, t in trajectories.items()}, lead_s=0.5)
    time.sleep(RING_MOVE_S + 0.5 + 0.5 * len(ids))
    fleet.wait_mode([VehicleMode.HOVER], 10.0, "every vehicle hovering on the payload ring")


def _payload_track(link: FleetLink, vehicle_id: int) -> tuple[np.ndarray, np.ndarray]:
    records = link.history(vehicle_id)
    valid = [r.telemetry for r in records if r.telemetry.load_valid]
    t = np.array([r.sample_unix_s for r in valid])
    p = np.array([r.load_position_ned_m for r in valid]).reshape(-1, 3)
    return t, p


def _wait_payload_settled(link: FleetLink, ids: list[int]) -> list[str]:
    """Wait until the shared payload has hung within ``PAYLOAD_SETTLED_DEG`` of the vertical
    below the vehicles, and every vehicle is back within ``PAYLOAD_IN_PLACE_M`` of its hover
    point (the cables pull the ring inwards until the velocity integrators take the pull up),
    for 2 s; returns ["payload"] if not at the timeout."""
    deadline = time.monotonic() + PAYLOAD_SETTLE_TIMEOUT_S
    still_since = math.inf
    while time.monotonic() < deadline:
        now = time.time()
        tracks = {i: _track(link, i) for i in ids}
        payload_t, payload_p = _payload_track(link, ids[0])
        recent = payload_t >= now - 0.5
        _, angles = payload_swing_rad(payload_t[recent], payload_p[recent], tracks)
        in_place = all(
            (record := link.latest(i)) is not None
            and float(
                np.linalg.norm(
                    np.subtract(
                        record.telemetry.position_ned_m, record.telemetry.reference_position_ned_m
                    )
                )
            )
            < PAYLOAD_IN_PLACE_M
            for i in ids
        )
        if in_place and len(angles) and float(np.degrees(angles).max()) <= PAYLOAD_SETTLED_DEG:
            still_since = min(still_since, now)
            if now - still_since >= 2.0:
                return []
        else:
            still_since = math.inf
        time.sleep(0.2)
    return ["payload"]


def _payload_summary(
    mission: Mission,
    link: FleetLink,
    ids: list[int],
    start: float,
    move_end: float,
    start_ned_m: np.ndarray,
) -> dict[str, Any]:
    """The shared payload's residual swing through the stack, against the cubic's on the
    in-process fleet (the issue's baseline)."""
    from groundstation.planning.cubic import cubic_chain
    from groundstation.planning.evaluate import evaluate_log

    tracks = {i: _track(link, i) for i in ids}
    payload_t, payload_p = _payload_track(link, ids[0])
    times, angles = payload_swing_rad(payload_t, payload_p, tracks)
    window = (times > move_end) & (times <= move_end + RESIDUAL_WINDOW_S)
    residual = float(np.degrees(angles[window]).max()) if window.any() else math.nan
    before = (times > start - 2.0) & (times <= start)
    still = float(np.degrees(angles[before]).max()) if before.any() else math.nan
    waypoints = np.array([start_ned_m + np.array(w) for w in mission.trajectory.waypoints_ned_m])
    cubic = cubic_chain(start_ned_m, waypoints, mission.trajectory.segment_duration_s)
    plant = shared_payload_plant(mission)
    cubic_residual = evaluate_log(plant.evaluate([cubic], RESIDUAL_WINDOW_S)[0]).residual_swing_deg
    ratio = residual / cubic_residual if cubic_residual > 0 else math.nan
    return {
        "payload_residual_swing_deg": rounded(residual, 3),
        "payload_swing_before_start_deg": rounded(still, 3),
        "payload_cubic_residual_swing_deg": rounded(cubic_residual, 3),
        "payload_residual_vs_cubic": rounded(ratio, 3),
    }


def _consensus_summary(
    mission: Mission,
    link: FleetLink,
    virtual: VirtualLeader | None,
    start: float,
    move_end: float,
    consensus_end: float,
    first: float,
    landed: float,
) -> dict[str, Any]:
    spec = mission.consensus
    assert spec is not None
    ids = [v.id for v in mission.vehicles]
    tracks = {i: _track(link, i) for i in ids}
    if virtual is not None:
        leader_t = np.arange(start - 1.0, consensus_end + 1.0, 0.01)
        leader_p = np.array([virtual.trajectory.sample(t - start).position_ned_m for t in leader_t])
    else:
        leader_t, leader_p = tracks[spec.leader_id]
    vehicles = []
    leader_swing = math.nan
    for i in ids:
        row = summarize(link, i, start, move_end, first, landed)
        if i == spec.leader_id:
            row["role"] = "leader"
            leader_swing = row["residual_swing_deg"] or math.nan
        else:
            row["role"] = "follower"
            row["parent"] = spec.parents[i]
            t, p = tracks[i]
            window = (t >= start) & (t <= consensus_end)
            times, vectors = sync_error_vectors(
                t[window], p[window], leader_t, leader_p, np.array(spec.offsets_ned_m[i])
            )
            errors = np.linalg.norm(vectors, axis=1)
            after = times >= start + SYNC_SETTLE_S
            late = errors[after]
            if after.any():
                # What of it is horizontal (GPS, consensus) and vertical (altitude estimates).
                row["sync_error_max_after_3s_horizontal_m"] = rounded(
                    float(np.linalg.norm(vectors[after, :2], axis=1).max()), 4
                )
                row["sync_error_max_after_3s_vertical_m"] = rounded(
                    float(np.abs(vectors[after, 2]).max()), 4
                )
            row["sync_error_rms_m"] = (
                rounded(float(np.sqrt(np.mean(errors**2))), 4) if len(errors) else None
            )
            row["sync_error_max_after_3s_m"] = rounded(float(late.max()), 4) if len(late) else None
            status = link.status(i)
            row["consensus"] = status.consensus if status else ""
        vehicles.append(row)
    for row in vehicles:
        if row["role"] == "follower":
            swing = row["residual_swing_deg"]
            row["residual_swing_vs_leader"] = (
                rounded(swing / leader_swing, 3)
                if swing is not None and math.isfinite(leader_swing) and leader_swing > 0
                else None
            )
    separation, pair, when = min_separation(tracks, first, landed)
    followers = [r for r in vehicles if r["role"] == "follower"]

    def worst(key: str) -> float:  # a follower without the number counts as failing
        values = [r[key] for r in followers]
        return max((math.inf if v is None else v for v in values), default=math.nan)

    worst_sync = worst("sync_error_max_after_3s_m")
    worst_ratio = worst("residual_swing_vs_leader")
    targets = {  # issue 8's targets, checked on this flight
        "sync_error_max_after_3s_m<=0.05": bool(worst_sync <= 0.05),
        "follower_residual_swing<=2x_leader": bool(virtual is None and worst_ratio <= 2.0),
        "min_separation_m>=1": bool(separation >= 1.0),
    }
    return {
        "targets": targets,
        "leader": "virtual" if virtual is not None else spec.leader_id,
        "vehicles": vehicles,
        "min_separation_m": rounded(separation, 3),
        "min_separation_pair": list(pair) if pair else None,
        "min_separation_at_s": rounded(when - start, 2) if pair else None,
        "sync_error_max_after_3s_m": rounded(worst_sync, 4),
    }

"""The mid-level planner: carry a swinging load through obstacles as fast as is safe (seed
sections 1.2.4 and 7.1).

A high-level path is a list of waypoints whose straight segments are collision-free for the
vehicle. Obstacles are axis-aligned boxes (NED, metres). For each segment the planner finds

1. the clearance of the segment: the minimum distance to every obstacle, for the vehicle's
   path and for the load's path (the segment ``cable_length_m`` lower, where the load hangs
   at rest);
2. the largest allowed load angle: a load swung by ``eta`` from the vertical moves at most the
   chord ``2 l sin(eta / 2)`` away from its rest point below the vehicle (anywhere on the
   spherical cap below and around the suspension point), so the load stays ``delta_safe`` plus
   its own radius away from every obstacle when
   ``2 l sin(eta / 2) <= load_clearance - delta_safe - load_radius``;
3. the fastest segment that keeps the load within that angle: the vehicle flies the segment
   rest to rest on a minimum-jerk (quintic) profile of duration ``T``, and the planner takes
   the smallest ``T`` (vehicle limits first) for which the predicted load angle stays within
   the allowed angle during the segment and the swing it arrives with (amplitude
   ``sqrt(angle^2 + (rate / omega)^2)``) does too. The prediction is ``swing.TrackingModel``
   (the vehicle with its PX4-like cascade and the load, linear, per horizontal axis), chained
   from segment to segment, so each segment starts from the swing the previous one left.

A deviation from Palunko: it generates each segment with its DP (section 5.2), the allowed
angle entering the terminal target x_F of (5.12). Here the segment is a minimum-jerk profile
whose duration is searched on the 50 Hz grid against the predicted swing: the constraint is on
the whole segment, not only its end, and the search is a few milliseconds per segment. The
same prediction gives the vehicle's position: a candidate is also refused when the vehicle's
body (the load pulls it off the line, it overshoots corners) comes within ``VEHICLE_MARGIN_M``
of an obstacle (on the maze this never binds: the gaps leave the vehicle 0.04 m predicted,
0.039 m flown).

Palunko found (section 7.1, its third and fourth cases) that the allowed angle of a segment
must account for the next segment: the load arrives at the waypoint swinging and keeps that
swing into the next corridor. ``planner-current`` limits segment i by its own angle;
``planner-next`` by ``min(angle_i, angle_i+1)`` (Palunko's text says "the next segment, not
the current one"; the minimum keeps the current corridor safe as well).

Four cases (Palunko's figures 7.4-7.5):

- ``swing-free``: the closed-loop DP (``dp.plan_dp_closed_loop``), each segment in the
  mission's ``segment_duration_s``, load at rest at every waypoint;
- ``fastest``: quintic segments at the vehicle's speed and acceleration limits, obstacles
  ignored (stable, not safe);
- ``planner-current`` and ``planner-next``: as above.

``fly_cases`` flies the trajectories on the full in-process plant (``BatchRollout``:
quadrotor, slung load, PX4-like controller) and checks collisions on the flown paths with the
vehicle and the load as spheres: ``Bodies.vehicle_radius_m`` 0.27 m (the Hummingbird's
0.17 m arm plus a 0.10 m rotor radius) and ``Bodies.load_radius_m`` 0.05 m. A collision is one
contact episode (a body's clearance going below zero and coming back counts once).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum
from itertools import pairwise
from typing import TYPE_CHECKING, Any

import numpy as np

from groundstation.planning.swing import (
    TRACK_ANGLE,
    TRACK_ANGLE_RATE,
    TRACK_NX,
    TRACK_POS,
    TrackingModel,
)
from sim_link.physics.params import QuadrotorParams, SlungLoad
from vehicle.interface import PolynomialTrajectory, Trajectory

if TYPE_CHECKING:
    from groundstation.mission import Mission

SAMPLE_PERIOD_S = 0.02  # the vehicle's offboard loop: the plan is predicted and flown at 50 Hz
# Minimum-jerk profile s(u) = 10 u^3 - 15 u^4 + 6 u^5: peak speed and acceleration per L / T^k.
QUINTIC_PEAK_SPEED = 1.875
QUINTIC_PEAK_ACCELERATION = 10.0 / math.sqrt(3.0)
LIMIT_USE = 0.95  # plan at 95% of the vehicle's limits, so its own checks never clamp
MAX_ALLOWED_ANGLE_RAD = math.radians(60.0)  # beyond this the linear prediction is meaningless
VEHICLE_MARGIN_M = 0.03  # the vehicle body's predicted clearance must exceed this (model error)


class NavigationCase(Enum):
    SWING_FREE = "swing-free"
    FASTEST = "fastest"
    PLANNER_CURRENT = "planner-current"
    PLANNER_NEXT = "planner-next"


CASES = tuple(case.value for case in NavigationCase)


# --- geometry -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Box:
    """Axis-aligned box, NED [m]."""

    min_ned_m: tuple[float, float, float]
    max_ned_m: tuple[float, float, float]

    def __post_init__(self) -> None:
        low = np.asarray(self.min_ned_m, float)
        high = np.asarray(self.max_ned_m, float)
        if low.shape != (3,) or high.shape != (3,):
            raise ValueError("a box needs min_ned_m and max_ned_m as [north, east, down]")
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
            raise ValueError("a box's corners must be finite")
        if np.any(low >= high):
            raise ValueError(f"box min_ned_m {tuple(low)} must be < max_ned_m {tuple(high)}")


def point_box_distance(points_ned_m: np.ndarray, box: Box) -> np.ndarray:
    """Euclidean distance from each point (..., 3) to the box (0 inside)."""
    p = np.asarray(points_ned_m, float)
    low = np.asarray(box.min_ned_m)
    high = np.asarray(box.max_ned_m)
    outside = np.maximum(np.maximum(low - p, p - high), 0.0)
    return np.asarray(np.linalg.norm(outside, axis=-1))


def segment_box_distance(a_ned_m: Sequence[float], b_ned_m: Sequence[float], box: Box) -> float:
    """Minimum distance between the segment a-b and the box (0 if they touch).

    The distance to a convex set is convex along a line, so a golden-section search over the
    segment parameter finds the minimum; 80 iterations shrink the interval below 1e-16.
    """
    a = np.asarray(a_ned_m, float)
    d = np.asarray(b_ned_m, float) - a

    def distance(s: float) -> float:
        return float(point_box_distance(a + s * d, box))

    ratio = (math.sqrt(5.0) - 1.0) / 2.0
    lo, hi = 0.0, 1.0
    x1, x2 = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    f1, f2 = distance(x1), distance(x2)
    for _ in range(80):
        if f1 <= f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - ratio * (hi - lo)
            f1 = distance(x1)
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + ratio * (hi - lo)
            f2 = distance(x2)
    return min(f1, f2, distance(0.0), distance(1.0))


def segment_clearance_m(
    a_ned_m: Sequence[float], b_ned_m: Sequence[float], obstacles: Sequence[Box]
) -> float:
    """Minimum distance from the segment to any obstacle (inf without obstacles)."""
    return min((segment_box_distance(a_ned_m, b_ned_m, box) for box in obstacles), default=math.inf)


def allowed_load_angle_rad(
    load_clearance_m: float,
    cable_length_m: float,
    delta_safe_m: float,
    load_radius_m: float = 0.0,
    max_angle_rad: float = MAX_ALLOWED_ANGLE_RAD,
) -> float:
    """Largest swing ``eta`` from the vertical that keeps the load ``delta_safe_m`` (plus its
    radius) from the obstacles, given the clearance of the load's rest path:
    ``2 l sin(eta / 2) = load_clearance - delta_safe - load_radius``, capped at
    ``max_angle_rad``; 0 when even the hanging load has no room."""
    if not (math.isfinite(cable_length_m) and cable_length_m > 0.0):
        raise ValueError(f"cable_length_m must be finite and > 0, got {cable_length_m!r}")
    margin = load_clearance_m - delta_safe_m - load_radius_m
    if margin <= 0.0:
        return 0.0
    chord = margin / (2.0 * cable_length_m)
    if chord >= 1.0:
        return max_angle_rad
    return min(2.0 * math.asin(chord), max_angle_rad)


# --- the problem and its plan --------------------------------------------------------------


@dataclass(frozen=True)
class Bodies:
    """Collision sizes: spheres around the vehicle's origin and the load's point mass."""

    vehicle_radius_m: float = 0.27  # Hummingbird: 0.17 m arm + 0.10 m rotor radius
    load_radius_m: float = 0.05

    def __post_init__(self) -> None:
        for name in ("vehicle_radius_m", "load_radius_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")


@dataclass(frozen=True)
class NavigationProblem:
    """Fly from ``start_ned_m`` through every waypoint (absolute NED) among ``obstacles``."""

    start_ned_m: tuple[float, float, float]
    waypoints_ned_m: tuple[tuple[float, float, float], ...]
    obstacles: tuple[Box, ...]
    delta_safe_m: float
    swing_free_duration_s: float  # per segment, for the swing-free case
    max_speed_m_s: float
    max_acceleration_m_s2: float
    bodies: Bodies = field(default_factory=Bodies)

    def __post_init__(self) -> None:
        if not self.waypoints_ned_m:
            raise ValueError("waypoints_ned_m must hold at least one waypoint")
        for name in ("swing_free_duration_s", "max_speed_m_s", "max_acceleration_m_s2"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        if not (math.isfinite(self.delta_safe_m) and self.delta_safe_m >= 0.0):
            raise ValueError(f"delta_safe_m must be finite and >= 0, got {self.delta_safe_m!r}")
        points = self.points()
        if not np.all(np.isfinite(points)):
            raise ValueError("start and waypoints must be finite")
        for i, (a, b) in enumerate(pairwise(points)):
            if np.linalg.norm(b - a) < 1e-6:
                raise ValueError(f"segment {i}: waypoints {i} and {i + 1} coincide")

    def points(self) -> np.ndarray:
        return np.array([self.start_ned_m, *self.waypoints_ned_m], dtype=float)


@dataclass(frozen=True)
class SegmentPlan:
    index: int
    length_m: float
    vehicle_clearance_m: float  # segment to obstacles
    load_clearance_m: float  # the load's rest path (the segment l lower) to obstacles
    allowed_angle_rad: float  # from this segment's clearance
    limit_angle_rad: float  # what the case planned with (nan for swing-free and fastest)
    duration_s: float
    predicted_peak_angle_rad: float
    predicted_end_amplitude_rad: float
    predicted_vehicle_clearance_m: float  # the vehicle body's smallest predicted clearance
    feasible: bool  # the prediction keeps the load within the limit

    def as_dict(self) -> dict[str, Any]:
        def r(value: float, digits: int = 4) -> float | None:
            return round(value, digits) if math.isfinite(value) else None

        return {
            "index": self.index,
            "length_m": r(self.length_m),
            "vehicle_clearance_m": r(self.vehicle_clearance_m),
            "load_clearance_m": r(self.load_clearance_m),
            "allowed_angle_deg": r(math.degrees(self.allowed_angle_rad), 2),
            "limit_angle_deg": r(math.degrees(self.limit_angle_rad), 2),
            "duration_s": r(self.duration_s, 3),
            "predicted_peak_angle_deg": r(math.degrees(self.predicted_peak_angle_rad), 2),
            "predicted_end_amplitude_deg": r(math.degrees(self.predicted_end_amplitude_rad), 2),
            "predicted_vehicle_clearance_m": r(self.predicted_vehicle_clearance_m),
            "feasible": self.feasible,
        }


@dataclass(frozen=True)
class NavigationPlan:
    case: NavigationCase
    trajectory: Trajectory
    segments: tuple[SegmentPlan, ...]

    @property
    def total_time_s(self) -> float:
        return self.trajectory.duration_s


def analyse_segments(
    problem: NavigationProblem, cable_length_m: float
) -> list[tuple[float, float, float, float]]:
    """Per segment: (length, vehicle clearance, load clearance, allowed angle). Raises when a
    segment is not collision-free for the vehicle itself (the high-level path's promise)."""
    points = problem.points()
    down = np.array([0.0, 0.0, cable_length_m])
    out = []
    for i, (a, b) in enumerate(pairwise(points)):
        vehicle = segment_clearance_m(a, b, problem.obstacles)
        if vehicle < problem.bodies.vehicle_radius_m:
            raise ValueError(
                f"segment {i} ({_fmt(a)} -> {_fmt(b)}) passes {vehicle:.3f} m from an obstacle, "
                f"closer than the vehicle's radius {problem.bodies.vehicle_radius_m} m: the "
                "waypoints must leave the vehicle's straight path free"
            )
        load = segment_clearance_m(a + down, b + down, problem.obstacles)
        angle = allowed_load_angle_rad(
            load, cable_length_m, problem.delta_safe_m, problem.bodies.load_radius_m
        )
        out.append((float(np.linalg.norm(b - a)), vehicle, load, angle))
    return out


def _fmt(p: np.ndarray) -> str:
    return "[" + ", ".join(f"{v:.2f}" for v in p) + "]"


# --- prediction of the swing ----------------------------------------------------------------


@dataclass(frozen=True)
class Prediction:
    """What ``SwingPredictor.candidates`` predicts per candidate duration j: the peak swing
    angle from the vertical during the segment, the swing amplitude at its end, the state at
    its end (J, 2, TRACK_NX), and the vehicle's (its origin's) smallest distance to the
    obstacles during the segment."""

    peak_angle_rad: np.ndarray
    end_amplitude_rad: np.ndarray
    end_state: np.ndarray
    vehicle_distance_m: np.ndarray


class SwingPredictor:
    """``TrackingModel`` per horizontal axis (north, east), zero-order hold at the sample
    period, over many candidate durations at once."""

    def __init__(
        self, params: QuadrotorParams, load: SlungLoad, model: TrackingModel | None = None
    ) -> None:
        self.model = model or TrackingModel.from_plant(params, load)
        self.phi, self.gamma = self.model.discrete(SAMPLE_PERIOD_S)
        m, M = load.mass_kg, params.mass_kg
        self.omega_rad_s = math.sqrt((1.0 + m / M) * self.model.gravity_m_s2 / load.cable_length_m)

    def rest_state(self, position_ne_m: np.ndarray) -> np.ndarray:
        """(2, TRACK_NX): hovering at ``position_ne_m``, load at rest."""
        x = np.zeros((2, TRACK_NX))
        x[:, TRACK_POS] = position_ne_m
        return x

    def candidates(
        self,
        state: np.ndarray,
        a_ned_m: np.ndarray,
        b_ned_m: np.ndarray,
        steps: np.ndarray,
        obstacles: Sequence[Box] = (),
    ) -> Prediction:
        """Fly a quintic a -> b lasting ``steps[j]`` samples from ``state``, for every j (see
        ``Prediction``). The swing is predicted on north and east; down follows the
        reference."""
        J = len(steps)
        n_max = int(steps.max())
        x = np.broadcast_to(state, (J, 2, TRACK_NX)).copy()
        a_3, b_3 = np.asarray(a_ned_m, float), np.asarray(b_ned_m, float)
        a_m, b_m = a_3[:2], b_3[:2]
        d = (b_m - a_m)[None, :]
        T = steps[:, None] * SAMPLE_PERIOD_S
        peak = np.zeros(J)
        clearance = np.full(J, math.inf)
        end_state = np.empty((J, 2, TRACK_NX))
        for k in range(n_max + 1):
            u = np.clip(k / steps, 0.0, 1.0)[:, None]
            s = u**3 * (10.0 - 15.0 * u + 6.0 * u**2)
            ds = 30.0 * u**2 * (1.0 - u) ** 2 / T
            dds = 60.0 * u * (1.0 - u) * (1.0 - 2.0 * u) / T**2
            done = k >= steps
            if np.any(k == steps):
                end_state[k == steps] = x[k == steps]
            angle = np.hypot(x[:, 0, TRACK_ANGLE], x[:, 1, TRACK_ANGLE])
            peak = np.where(k <= steps, np.maximum(peak, angle), peak)
            if obstacles:
                down = a_3[2] + (b_3[2] - a_3[2]) * s[:, 0]
                vehicle = np.column_stack([x[:, 0, TRACK_POS], x[:, 1, TRACK_POS], down])
                near = np.min([point_box_distance(vehicle, box) for box in obstacles], axis=0)
                clearance = np.where(k <= steps, np.minimum(clearance, near), clearance)
            if k == n_max:
                break
            ref = np.stack([a_m[None, :] + d * s, d * ds, d * dds], axis=-1)  # (J, 2, 3)
            ref[done] = np.stack([b_m, np.zeros(2), np.zeros(2)], axis=-1)
            x = x @ self.phi.T + ref @ self.gamma.T
        return Prediction(peak, self.amplitude(end_state), end_state, clearance)

    def amplitude(self, state: np.ndarray) -> np.ndarray:
        """Swing amplitude sqrt(angle^2 + (rate / omega)^2) over both axes (..., 2, NX)."""
        angle = state[..., TRACK_ANGLE]
        rate = state[..., TRACK_ANGLE_RATE] / self.omega_rad_s
        return np.asarray(np.sqrt(np.sum(angle**2 + rate**2, axis=-1)))


# --- the planner -----------------------------------------------------------------------------


def minimum_duration_s(
    length_m: float, max_speed_m_s: float, max_acceleration_m_s2: float
) -> float:
    """Shortest quintic rest-to-rest segment within the vehicle's speed and acceleration limits
    (at ``LIMIT_USE`` of them), rounded up to whole samples."""
    speed = QUINTIC_PEAK_SPEED * length_m / (LIMIT_USE * max_speed_m_s)
    acceleration = math.sqrt(
        QUINTIC_PEAK_ACCELERATION * length_m / (LIMIT_USE * max_acceleration_m_s2)
    )
    return math.ceil(max(speed, acceleration) / SAMPLE_PERIOD_S - 1e-9) * SAMPLE_PERIOD_S


def plan_navigation(
    problem: NavigationProblem,
    case: NavigationCase | str,
    params: QuadrotorParams,
    load: SlungLoad,
    trajectory_id: str | None = None,
    tracking: TrackingModel | None = None,
) -> NavigationPlan:
    """Plan ``problem`` for one of the four cases (see the module docstring); ``tracking``
    replaces the stand-in's tracking model (an identified one, see ``identify``)."""
    case = NavigationCase(case)
    if not isinstance(load, SlungLoad):
        raise ValueError("the mid-level planner carries a slung load; the mission has none")
    trajectory_id = trajectory_id or case.value
    geometry = analyse_segments(problem, load.cable_length_m)
    points = problem.points()
    predictor = SwingPredictor(params, load, tracking)
    if case is NavigationCase.SWING_FREE:
        from groundstation.planning.dispatch import plan_trajectory

        result = plan_trajectory(
            "dp",
            problem.start_ned_m,
            problem.waypoints_ned_m,
            problem.swing_free_duration_s,
            params,
            load,
            dp_model="closed-loop",
            trajectory_id=trajectory_id,
            tracking=tracking,
        )
        nan = math.nan
        segments = tuple(
            SegmentPlan(i, L, v, c, eta, nan, problem.swing_free_duration_s, nan, nan, nan, True)
            for i, (L, v, c, eta) in enumerate(geometry)
        )
        return NavigationPlan(case, result.trajectory, segments)

    allowed = [g[3] for g in geometry]
    state = predictor.rest_state(points[0, :2])
    durations = []
    plans = []
    for i, (a, b) in enumerate(pairwise(points)):
        length = geometry[i][0]
        shortest = round(
            minimum_duration_s(length, problem.max_speed_m_s, problem.max_acceleration_m_s2)
            / SAMPLE_PERIOD_S
        )
        if case is NavigationCase.FASTEST:
            steps = np.array([shortest])
            limit = math.nan
        else:
            longest = max(shortest, round(2.0 * problem.swing_free_duration_s / SAMPLE_PERIOD_S))
            steps = np.arange(shortest, longest + 1)
            limit = allowed[i]
            if case is NavigationCase.PLANNER_NEXT and i + 1 < len(allowed):
                limit = min(limit, allowed[i + 1])
        L, v, c, eta = geometry[i]
        if case is NavigationCase.FASTEST:
            predicted = predictor.candidates(state, a, b, steps, problem.obstacles)
            j, feasible = 0, True
        else:
            predicted = predictor.candidates(state, a, b, steps, problem.obstacles)
            # The vehicle's body must stay out too: the load's pull and the swing it arrives
            # with push it off the line, and it overshoots the corners.
            vehicle_excess = (
                problem.bodies.vehicle_radius_m + VEHICLE_MARGIN_M - predicted.vehicle_distance_m
            )
            worst = np.maximum(
                np.maximum(predicted.peak_angle_rad, predicted.end_amplitude_rad) / max(limit, 1e-9)
                - 1.0,
                vehicle_excess,
            )
            ok = np.flatnonzero(worst <= 0.0)
            feasible = ok.size > 0
            # Nothing fits (the load arrived swinging more than this corridor allows): the
            # duration that violates the limits least.
            j = int(ok[0]) if feasible else int(np.argmin(worst))
        state = predicted.end_state[j]
        duration = float(steps[j]) * SAMPLE_PERIOD_S
        durations.append(duration)
        plans.append(
            SegmentPlan(
                i,
                L,
                v,
                c,
                eta,
                limit,
                duration,
                float(predicted.peak_angle_rad[j]),
                float(predicted.end_amplitude_rad[j]),
                float(predicted.vehicle_distance_m[j] - problem.bodies.vehicle_radius_m),
                feasible,
            )
        )
    trajectory = quintic_chain(points, durations, trajectory_id)
    return NavigationPlan(case, trajectory, tuple(plans))


def quintic_chain(
    points_ned_m: np.ndarray, durations_s: Sequence[float], trajectory_id: str
) -> PolynomialTrajectory:
    """Rest-to-rest minimum-jerk segments through the points, one duration each."""
    segments = []
    for (a, b), T in zip(pairwise(points_ned_m), durations_s, strict=True):
        d = b - a
        zero = np.zeros(3)
        segments.append(np.stack([a, zero, zero, 10 * d / T**3, -15 * d / T**4, 6 * d / T**5], 1))
    breaks = np.concatenate([[0.0], np.cumsum(durations_s)])
    return PolynomialTrajectory(trajectory_id, breaks, np.array(segments))


# --- flying on the full plant and checking collisions -------------------------------------


@dataclass(frozen=True)
class FlownPath:
    t_s: np.ndarray  # (K,)
    vehicle_ned_m: np.ndarray  # (K, 3)
    load_ned_m: np.ndarray  # (K, 3)
    reference_ned_m: np.ndarray  # (K, 3)


def fly_on_plant(
    trajectories: Sequence[Trajectory],
    params: QuadrotorParams,
    load: SlungLoad,
    hold_s: float = 3.0,
    controller: str = "cascade",
) -> list[FlownPath]:
    """Fly every trajectory (in parallel) on the full in-process plant from a hover at its
    start, then hold its end for ``hold_s``."""
    from groundstation.planning.evaluate import sample_trajectory
    from sim_link.autopilot import controller as ctl
    from sim_link.autopilot.vehicle_sim import BatchRollout, trajectory_setpoints

    rollout = BatchRollout(params, load, sample_period_s=SAMPLE_PERIOD_S, controller=controller)
    longest = max(t.duration_s for t in trajectories)
    samples = math.ceil((longest + hold_s) / SAMPLE_PERIOD_S - 1e-9) + 1
    t_ref = np.arange(samples) * SAMPLE_PERIOD_S
    references, starts, refs = [], [], []
    for trajectory in trajectories:
        position, velocity, acceleration = sample_trajectory(trajectory, t_ref)
        references.append(trajectory_setpoints(position, velocity, acceleration))
        starts.append(position[0])
        refs.append(position)
    x0 = np.vstack([rollout.initial_states(1, start) for start in starts])
    log = rollout.fly(np.stack(references), x0)
    t_log = (np.arange(samples) + 1) * SAMPLE_PERIOD_S  # the state after each held sample
    return [
        FlownPath(
            t_log,
            log[b, :, ctl.LOG_POS : ctl.LOG_POS + 3].copy(),
            log[b, :, ctl.LOG_LOAD_POS : ctl.LOG_LOAD_POS + 3].copy(),
            refs[b],
        )
        for b in range(len(trajectories))
    ]


@dataclass(frozen=True)
class CollisionReport:
    vehicle_collisions: int
    load_collisions: int
    vehicle_min_clearance_m: float
    load_min_clearance_m: float

    @property
    def min_clearance_m(self) -> float:
        return min(self.vehicle_min_clearance_m, self.load_min_clearance_m)


def clearance_m(points_ned_m: np.ndarray, obstacles: Sequence[Box], radius_m: float) -> np.ndarray:
    """Surface-to-surface distance of a sphere at each point to the nearest obstacle."""
    if not obstacles:
        return np.full(len(points_ned_m), math.inf)
    distance = np.min([point_box_distance(points_ned_m, box) for box in obstacles], axis=0)
    return np.asarray(distance - radius_m)


def contact_episodes(clearance: np.ndarray) -> int:
    """How many times the clearance goes below zero."""
    inside = clearance < 0.0
    return int(inside[0]) + int(np.count_nonzero(inside[1:] & ~inside[:-1]))


def check_collisions(path: FlownPath, obstacles: Sequence[Box], bodies: Bodies) -> CollisionReport:
    vehicle = clearance_m(path.vehicle_ned_m, obstacles, bodies.vehicle_radius_m)
    load = clearance_m(path.load_ned_m, obstacles, bodies.load_radius_m)
    return CollisionReport(
        contact_episodes(vehicle), contact_episodes(load), float(vehicle.min()), float(load.min())
    )


@dataclass(frozen=True)
class CaseResult:
    plan: NavigationPlan
    path: FlownPath
    collisions: CollisionReport

    def as_dict(self) -> dict[str, Any]:
        c = self.collisions

        def metres(value: float) -> float | None:  # None: no obstacle at all (JSON has no inf)
            return round(value, 4) if math.isfinite(value) else None

        return {
            "case": self.plan.case.value,
            "total_time_s": round(self.plan.total_time_s, 3),
            "vehicle_collisions": c.vehicle_collisions,
            "load_collisions": c.load_collisions,
            "min_clearance_m": metres(c.min_clearance_m),
            "vehicle_min_clearance_m": metres(c.vehicle_min_clearance_m),
            "load_min_clearance_m": metres(c.load_min_clearance_m),
            "max_load_swing_deg": round(max_swing_deg(self.path), 2),
            "segments": [s.as_dict() for s in self.plan.segments],
        }


def max_swing_deg(path: FlownPath) -> float:
    """Largest angle of the cable from the world vertical during the flight."""
    offset = path.load_ned_m - path.vehicle_ned_m
    horizontal = np.hypot(offset[:, 0], offset[:, 1])
    return float(np.degrees(np.max(np.arctan2(horizontal, offset[:, 2]))))


def fly_cases(
    problem: NavigationProblem,
    params: QuadrotorParams,
    load: SlungLoad,
    cases: Sequence[NavigationCase | str] = CASES,
    hold_s: float = 3.0,
    controller: str = "cascade",
) -> list[CaseResult]:
    """Plan every case, fly them all on the full plant and check collisions on the flights."""
    plans = [plan_navigation(problem, case, params, load) for case in cases]
    paths = fly_on_plant([p.trajectory for p in plans], params, load, hold_s, controller)
    return [
        CaseResult(plan, path, check_collisions(path, problem.obstacles, problem.bodies))
        for plan, path in zip(plans, paths, strict=True)
    ]


# --- missions ------------------------------------------------------------------------------


def problem_from_mission(
    mission: Mission, start_ned_m: Sequence[float] | np.ndarray
) -> NavigationProblem:
    """The mission's path from ``start_ned_m`` (its waypoints are offsets from there) among
    its obstacles (absolute, local NED)."""
    start = np.asarray(start_ned_m, float)
    spec = mission.navigation
    return NavigationProblem(
        start_ned_m=(float(start[0]), float(start[1]), float(start[2])),
        waypoints_ned_m=tuple(
            (float(start[0] + w[0]), float(start[1] + w[1]), float(start[2] + w[2]))
            for w in mission.trajectory.waypoints_ned_m
        ),
        obstacles=tuple(Box(o.min_ned_m, o.max_ned_m) for o in mission.obstacles),
        delta_safe_m=spec.delta_safe_m,
        swing_free_duration_s=mission.trajectory.segment_duration_s,
        max_speed_m_s=mission.limits.max_speed_m_s,
        max_acceleration_m_s2=mission.limits.max_acceleration_m_s2,
        bodies=Bodies(spec.vehicle_radius_m, spec.load_radius_m),
    )


def mission_hover_point(mission: Mission) -> tuple[float, float, float]:
    """Where vehicle 1 hovers before the path: above the origin (where sim_link spawns it),
    at the take-off altitude."""
    return (0.0, 0.0, -mission.trajectory.altitude_m)


def plan_mission(
    mission: Mission,
    start_ned_m: Sequence[float] | np.ndarray,
    trajectory_id: str | None = None,
    case: NavigationCase | str | None = None,
) -> NavigationPlan:
    """Plan a mission's path from ``start_ned_m`` with its ``[navigation]`` case (or ``case``)
    for the Hummingbird with the mission's slung load."""
    from sim_link.physics.params import hummingbird

    load = mission.plant.make_load()
    if not isinstance(load, SlungLoad):
        raise ValueError(f"{mission.source}: the mid-level planner needs plant.load = 'slung'")
    problem = problem_from_mission(mission, start_ned_m)
    tracking = None
    if mission.trajectory.tracking_model is not None:
        from groundstation.planning.identify import load_model

        tracking = load_model(mission.trajectory.tracking_model)
    return plan_navigation(
        problem, case or mission.navigation.case, hummingbird, load, trajectory_id, tracking
    )


def flown_collisions(
    mission: Mission, vehicle_ned_m: np.ndarray, load_ned_m: np.ndarray
) -> dict[str, Any]:
    """Collisions of a flight logged elsewhere (e.g. telemetry through the real processes)
    with the mission's obstacles; load samples that are not finite (no load message) are
    skipped."""
    boxes = [Box(o.min_ned_m, o.max_ned_m) for o in mission.obstacles]
    bodies = Bodies(mission.navigation.vehicle_radius_m, mission.navigation.load_radius_m)
    vehicle = clearance_m(
        np.asarray(vehicle_ned_m, float).reshape(-1, 3), boxes, bodies.vehicle_radius_m
    )
    loads = np.asarray(load_ned_m, float).reshape(-1, 3)
    load = clearance_m(loads[np.isfinite(loads).all(axis=1)], boxes, bodies.load_radius_m)
    both = np.concatenate([vehicle, load])
    return {
        "vehicle_collisions": contact_episodes(vehicle) if vehicle.size else 0,
        "load_collisions": contact_episodes(load) if load.size else 0,
        "min_clearance_m": round(float(both.min()), 4)
        if both.size and np.isfinite(both.min())
        else None,
    }

"""Swing-free moves for a payload shared by several vehicles (Palunko section 7.2), learnt on the
fleet itself and kept inside the vehicles' speed and acceleration limits.

Why not the slung-load planners: the payload hangs from a ring of cables that are all taut, so
it cannot swing as a pendulum of its own; what swings is the whole fleet, a slow, damped mode
(about 1.2 rad/s, damping ratio about 0.35, on the shipped geometries) set by the vehicles'
position controllers and the cables' geometry, plus a slower tail as the velocity integrators
take up the pull. No model in ``swing`` or ``dp`` describes it, so the planner learns from
flights, as Nelder-Mead does, but uses what the flights say more directly:

1. The move is ``X0 + D sigma(t / T)`` along the travel direction with ``sigma`` the
   rest-to-rest quintic plus ``s^3 (1 - s)^3 sum_j b_j P_j(2 s - 1)`` (Legendre ``P_0..P_9``):
   every ``b`` meets the six boundary conditions exactly (degree 15, the interface's most).
2. The closed-loop fleet is linear in its reference for these small swings, so the swing after
   the move (angles and rates / omega, in degrees, sampled over ``window_s``) is close to
   ``y(b) = y0 + J b``. ``J`` comes from ``len(b) + 1`` flights (one batch), and ``b`` from a
   least-squares problem with the trajectory's acceleration and speed held below a fraction of
   the limits at every grid point (SLSQP); further linearizations at the new ``b`` remove what
   the nonlinearity (a few degrees of swing during the move) made the previous one miss.
   With ``sync_error_bound_m`` the followers' formation errors (the flight log's, linearized
   the same way) from ``sync_from_s`` on are held under it too: a move that stills the payload
   with large accelerations late in the move pulls the vehicles apart there.
3. Nelder-Mead then polishes ``b`` on the flights' own cost (mean square of ``y``) plus a
   penalty on any acceleration, speed or formation error over the bounds, from a small simplex
   around it. The answer is the best flight inside every bound (inside the speed and
   acceleration bounds if none met the formation bound).

The linearized start matters: Nelder-Mead from the quintic in the five-parameter basis of
``nelder_mead`` needs ~600 flights to reach 0.055 of the cubic's residual and ends at a
trajectory peaking at 5.1 m/s^2.

The price of stilling a 1.2 rad/s mode in 4 s: the move overshoots the goal by ~0.1 m and back,
peaks at the acceleration bound and swings the payload 5-7 deg while it moves.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.polynomial import Polynomial
from numpy.polynomial import legendre as leg
from scipy.optimize import minimize

from groundstation.planning.evaluate import FlightLog, Plant
from groundstation.planning.swing import PlanResult, SwingFreeProblem
from vehicle.interface import Limits, PolynomialTrajectory

SHAPES = 10  # Legendre shape functions
DEGREE = 5 + SHAPES  # <= the interface's 15


@dataclass(frozen=True)
class PayloadShapingConfig:
    """How the shared-payload move is learnt. ``limit_fraction`` keeps the plan's peak speed
    and acceleration below that share of the mission's limits (the followers' consensus term
    adds to the acceleration they fly)."""

    max_rollouts: int = 150
    window_s: float = 6.0  # the swing is fitted over this long after the move
    swing_frequency_rad_s: float = 1.2  # omega scaling the rates, the fleet's sway mode
    limit_fraction: float = 0.8
    regularization: float = 3e-4  # weight of the mean squared acceleration [deg^2 / (m/s^2)^2]
    probe_step: float = 0.05  # finite-difference step in b
    linearizations: int = 6
    polish_step: float = 0.02
    # The followers' formation error (the stack's sync error, which the in-process fleet with
    # its consensus term reproduces) from sync_from_s on is held under this (None: free).
    sync_error_bound_m: float | None = None
    sync_from_s: float = 3.0

    def __post_init__(self) -> None:
        if self.max_rollouts < 2 * (SHAPES + 1):
            raise ValueError(f"max_rollouts must be >= {2 * (SHAPES + 1)}, got {self.max_rollouts}")
        for name in (
            "window_s",
            "swing_frequency_rad_s",
            "limit_fraction",
            "probe_step",
            "polish_step",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        if self.limit_fraction > 1.0:
            raise ValueError(f"limit_fraction must be <= 1, got {self.limit_fraction}")
        if not (math.isfinite(self.regularization) and self.regularization >= 0.0):
            raise ValueError(f"regularization must be finite and >= 0, got {self.regularization}")
        bound = self.sync_error_bound_m
        if bound is not None and not (math.isfinite(bound) and bound > 0.0):
            raise ValueError(f"sync_error_bound_m must be None or finite and > 0, got {bound!r}")
        if self.linearizations < 1:
            raise ValueError(f"linearizations must be >= 1, got {self.linearizations}")


_QUINTIC = Polynomial([0.0, 0.0, 0.0, 10.0, -15.0, 6.0])
_WINDOW = Polynomial([0.0, 0.0, 0.0, 1.0]) * Polynomial([1.0, -1.0]) ** 3


def _basis() -> list[Polynomial]:
    return [
        _WINDOW * Polynomial(leg.leg2poly(np.eye(SHAPES)[j]))(Polynomial([-1.0, 2.0]))
        for j in range(SHAPES)
    ]


_BASIS = _basis()
_GRID = np.linspace(0.0, 1.0, 201)
# Speed and acceleration of each shape function on the grid, in units of D / T and D / T^2.
_QUINTIC_RATE = np.stack([_QUINTIC.deriv(1)(_GRID), _QUINTIC.deriv(2)(_GRID)])
_BASIS_RATE = np.stack(
    [np.stack([p.deriv(1)(_GRID) for p in _BASIS]), np.stack([p.deriv(2)(_GRID) for p in _BASIS])]
)


def shape(parameters: np.ndarray) -> Polynomial:
    """sigma(s): 0 -> 1 with zero speed and acceleration at both ends, for any parameters."""
    total = _QUINTIC
    for weight, p in zip(parameters, _BASIS, strict=True):
        total = total + float(weight) * p
    return total


class _Move:
    """The straight move of one segment: position X0 + D sigma(t / T)."""

    def __init__(self, start: np.ndarray, goal: np.ndarray, duration_s: float) -> None:
        self.start = np.asarray(start, float)
        self.delta = np.asarray(goal, float) - self.start
        self.distance_m = float(np.linalg.norm(self.delta))
        self.duration_s = duration_s

    def trajectory(self, parameters: np.ndarray, trajectory_id: str) -> PolynomialTrajectory:
        sigma = np.asarray(shape(parameters).coef, dtype=float)
        sigma = np.pad(sigma, (0, max(0, DEGREE + 1 - len(sigma))))[: DEGREE + 1]
        scaled = sigma / self.duration_s ** np.arange(len(sigma))
        coefficients = np.zeros((1, 3, len(sigma)))
        coefficients[0] = self.delta[:, None] * scaled[None, :]
        coefficients[0, :, 0] += self.start
        return PolynomialTrajectory(trajectory_id, np.array([0.0, self.duration_s]), coefficients)

    def peaks(self, parameters: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Speed [m/s] and acceleration [m/s^2] along the move on the grid (signed)."""
        rates = _QUINTIC_RATE + np.einsum("j,kjg->kg", parameters, _BASIS_RATE)
        return (
            rates[0] * self.distance_m / self.duration_s,
            rates[1] * self.distance_m / self.duration_s**2,
        )


def swing_features(log: FlightLog, window_s: float, frequency_rad_s: float) -> np.ndarray:
    """The swing after the move as one vector: angles and rates / omega [deg] in the window,
    scaled so that its squared norm is their mean square (Nelder-Mead's value, Palunko 5.21)."""
    window = (log.t_s > log.move_end_s + 1e-9) & (log.t_s <= log.move_end_s + window_s + 1e-9)
    angles = np.degrees(log.load_angles_rad[window])
    rates = np.degrees(log.load_rates_rad_s[window]) / frequency_rad_s
    features = np.concatenate([angles, rates], axis=1).ravel()
    return features / math.sqrt(max(1, int(window.sum())))


def sync_features(log: FlightLog, from_s: float, every: int = 5) -> np.ndarray:
    """(M, 3) formation errors [m] of every follower from ``from_s`` on (every ``every``-th
    sample); empty for a flight without a formation."""
    if log.formation_error_ned_m is None:
        return np.zeros((0, 3))
    late = np.flatnonzero(log.t_s >= from_s - 1e-9)[::every]
    return np.asarray(log.formation_error_ned_m[late].reshape(-1, 3), dtype=float)


def plan_shared_payload_move(
    problem: SwingFreeProblem,
    plant: Plant,
    limits: Limits,
    trajectory_id: str,
    config: PayloadShapingConfig | None = None,
) -> PlanResult:
    """A swing-free move of ``problem`` (one segment) for the fleet ``plant`` flies, inside
    ``config.limit_fraction`` of ``limits``."""
    config = config or PayloadShapingConfig()
    points = problem.points()
    if len(points) != 2:
        raise ValueError(
            f"the shared payload is planned one move at a time, got {len(points) - 1} segments"
        )
    move = _Move(points[0], points[1], problem.segment_duration_s)
    if move.distance_m < 1e-9:
        raise ValueError("the move has zero length: nothing to plan")
    speed_bound = config.limit_fraction * limits.max_speed_m_s
    acceleration_bound = config.limit_fraction * limits.max_acceleration_m_s2
    speed0, acceleration0 = move.peaks(np.zeros(SHAPES))
    if np.abs(speed0).max() > speed_bound or np.abs(acceleration0).max() > acceleration_bound:
        raise ValueError(
            f"even the quintic breaks {config.limit_fraction:g} x [limits] "
            f"({np.abs(speed0).max():.2f} m/s, {np.abs(acceleration0).max():.2f} m/s^2): "
            "lengthen trajectory.segment_duration_s"
        )
    rollouts = 0
    # (cost, sync error max [m] or nan, parameters) of every flight
    flown: list[tuple[float, float, np.ndarray]] = []

    def fly(candidates: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
        nonlocal rollouts
        logs = plant.evaluate(
            [move.trajectory(c, trajectory_id) for c in candidates], hold_s=config.window_s
        )
        rollouts += len(candidates)
        out = []
        for c, log in zip(candidates, logs, strict=True):
            y = swing_features(log, config.window_s, config.swing_frequency_rad_s)
            e = sync_features(log, config.sync_from_s)
            sync = float(np.linalg.norm(e, axis=1).max()) if len(e) else math.nan
            flown.append((float(y @ y), sync, c))
            out.append((y, e))
        return out

    def violation(b: np.ndarray) -> float:
        speed, acceleration = move.peaks(b)
        return float(
            max(0.0, np.abs(speed).max() - speed_bound)
            + max(0.0, np.abs(acceleration).max() - acceleration_bound)
        )

    b = np.zeros(SHAPES)
    initial_value = math.nan
    for _ in range(config.linearizations):
        if rollouts + SHAPES + 1 > config.max_rollouts:
            break
        probes = [b] + [b + config.probe_step * e for e in np.eye(SHAPES)]
        flights = fly(probes)
        (y0, e0), others = flights[0], flights[1:]
        if math.isnan(initial_value):
            initial_value = float(y0 @ y0)
        jacobian = np.stack([(y - y0) / config.probe_step for y, _ in others], axis=1)
        sync = None
        if config.sync_error_bound_m is not None and len(e0):
            sync_jacobian = np.stack([(e - e0) / config.probe_step for _, e in others], axis=-1)
            sync = (e0, sync_jacobian, config.sync_error_bound_m)
        b = _constrained_step(b, y0, jacobian, move, speed_bound, acceleration_bound, config, sync)
    linearized = b.copy()

    bound = config.sync_error_bound_m
    cache: dict[bytes, float] = {}

    def objective(x: np.ndarray) -> float:
        key = np.asarray(x, float).tobytes()
        if key not in cache:
            if rollouts >= config.max_rollouts:
                raise _BudgetSpent
            fly([np.asarray(x, float)])
            value, sync, _ = flown[-1]
            over = max(0.0, sync - bound) if bound is not None and math.isfinite(sync) else 0.0
            cache[key] = value + 1e3 * (violation(np.asarray(x, float)) + over)
        return cache[key]

    simplex = np.vstack([b, b + config.polish_step * np.eye(SHAPES)])
    with contextlib.suppress(_BudgetSpent):
        minimize(
            objective,
            b,
            method="Nelder-Mead",
            options={
                "initial_simplex": simplex,
                "maxfev": config.max_rollouts,
                "xatol": 1e-4,
                "fatol": 1e-6,
                "adaptive": True,
            },
        )
    feasible = [item for item in flown if violation(item[2]) <= 1e-9]
    synced = [
        item for item in feasible if bound is None or not math.isfinite(item[1]) or item[1] <= bound
    ]
    best_value, best_sync, best = min(synced or feasible, key=lambda item: item[0])
    speed, acceleration = move.peaks(best)
    details: dict[str, Any] = {
        "parametrization": f"quintic + {SHAPES} Legendre shapes (degree {5 + SHAPES})",
        "initial_value_deg2": [initial_value],
        "linearized_value_deg2": [
            min((v for v, _, c in flown if np.array_equal(c, linearized)), default=math.nan)
        ],
        "best_value_deg2": [best_value],
        "sync_error_max_m": round(best_sync, 4) if math.isfinite(best_sync) else None,
        "sync_error_bound_m": bound,
        "peak_speed_m_s": round(float(np.abs(speed).max()), 3),
        "peak_acceleration_m_s2": round(float(np.abs(acceleration).max()), 3),
        "acceleration_bound_m_s2": acceleration_bound,
        "speed_bound_m_s": speed_bound,
    }
    return PlanResult(
        "nelder-mead", move.trajectory(best, trajectory_id), len(flown), rollouts, details
    )


def _constrained_step(
    b: np.ndarray,
    y0: np.ndarray,
    jacobian: np.ndarray,
    move: _Move,
    speed_bound: float,
    acceleration_bound: float,
    config: PayloadShapingConfig,
    sync: tuple[np.ndarray, np.ndarray, float] | None = None,
) -> np.ndarray:
    """argmin |y0 + J (x - b)|^2 + mu mean(a^2) with |v| and |a| under the bounds on the grid
    and, with ``sync`` = (e0 (M, 3), its Jacobian (M, 3, shapes), bound), every formation
    error |e0 + J_e (x - b)| under the bound."""
    scale_v = move.distance_m / move.duration_s
    scale_a = move.distance_m / move.duration_s**2
    a0 = _QUINTIC_RATE[1] * scale_a
    a_basis = _BASIS_RATE[1].T * scale_a  # (grid, shapes)
    v0 = _QUINTIC_RATE[0] * scale_v
    v_basis = _BASIS_RATE[0].T * scale_v
    mu = config.regularization / len(_GRID)

    def cost(x: np.ndarray) -> float:
        r = y0 + jacobian @ (x - b)
        a = a0 + a_basis @ x
        return float(r @ r + mu * (a @ a))

    def gradient(x: np.ndarray) -> np.ndarray:
        r = y0 + jacobian @ (x - b)
        a = a0 + a_basis @ x
        return np.asarray(2.0 * jacobian.T @ r + 2.0 * mu * a_basis.T @ a)

    constraints = [
        {
            "type": "ineq",
            "fun": lambda x: acceleration_bound - (a0 + a_basis @ x),
            "jac": lambda x: -a_basis,
        },
        {
            "type": "ineq",
            "fun": lambda x: acceleration_bound + (a0 + a_basis @ x),
            "jac": lambda x: a_basis,
        },
        {
            "type": "ineq",
            "fun": lambda x: speed_bound - (v0 + v_basis @ x),
            "jac": lambda x: -v_basis,
        },
        {
            "type": "ineq",
            "fun": lambda x: speed_bound + (v0 + v_basis @ x),
            "jac": lambda x: v_basis,
        },
    ]
    if sync is not None:
        e0, e_jacobian, bound = sync

        def sync_margin(x: np.ndarray) -> np.ndarray:
            e = e0 + e_jacobian @ (x - b)
            return np.asarray(bound**2 - np.sum(e * e, axis=1))

        def sync_margin_jacobian(x: np.ndarray) -> np.ndarray:
            e = e0 + e_jacobian @ (x - b)
            return np.asarray(-2.0 * np.einsum("ma,mas->ms", e, e_jacobian))

        constraints.append({"type": "ineq", "fun": sync_margin, "jac": sync_margin_jacobian})
    result = minimize(
        cost,
        b,
        jac=gradient,
        method="SLSQP",
        constraints=constraints,
        options={"maxiter": 500, "ftol": 1e-12},
    )
    return np.asarray(result.x, float)


class _BudgetSpent(Exception):
    pass


__all__ = [
    "PayloadShapingConfig",
    "plan_shared_payload_move",
    "shape",
    "swing_features",
    "sync_features",
]

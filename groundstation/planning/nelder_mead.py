"""Model-free swing-free trajectories: a 10th-order Taylor polynomial per moving axis whose
coefficients Nelder-Mead learns from flights on a plant (Palunko section 5.3, 5.15-5.22).

Each axis that moves is ``f(t) = sum_k f_k t^k / k!`` (5.15) on ``[0, T]``. The cost of a
coefficient vector is the value function (5.21) plus the penalties (5.22, 5.18):

- ``V``: the load's swing after the move, ``eta^T Q eta`` with ``eta = [phi_L, theta_L,
  phi_L' / omega, theta_L' / omega]`` in degrees, ``Q = I``, averaged over the
  ``value_window_s`` after the move ends. Palunko takes ``eta`` at the single instant ``T``;
  on the full plant the vehicle still settles after ``T`` and the plant's angles include its
  tilt, so an average over a window measures what the residual swing measures.
- ``F = P |[f(0) - X0, f(T) - XF, f'(0), f'(T), f''(0), f''(T)]|_1`` (5.22), plus ``P`` times the
  integral of any velocity against the direction of travel (Palunko's f'(t) > 0, 5.18).

The flights come from a ``Plant`` (``evaluate.InProcessPlant`` for offline work, or a live
vehicle behind the same protocol); nothing here knows the plant's equations. Nelder-Mead is
SciPy's; the initial simplex is flown as one batch.

Constraint handling. With ``ConstraintHandling.PENALTY`` all eleven coefficients per axis are
free and the boundary conditions are enforced only by ``F``, as in Palunko. With
``ConstraintHandling.ELIMINATE`` (the default) the six boundary conditions are solved for, as
Palunko does for its initial coefficients: the free parameters ``b`` shape
``f = X0 + D (10 s^3 - 15 s^4 + 6 s^5 + s^3 (1 - s)^3 sum_j b_j P_j(2 s - 1))`` with ``s = t / T``
and Legendre polynomials ``P_0..P_4`` (degree 10, every boundary condition exact), so ``F`` is
zero up to rounding and only the velocity-sign penalty can act. In the 11-dimensional penalized
valley Nelder-Mead does not get off the start within 300 flights on the reference maneuver: every
simplex vertex breaks the boundary conditions and costs more than the swing it could save (it
ends at the quintic, residual ratio 0.30; eliminated: 0.023).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass
from itertools import pairwise
from math import factorial

import numpy as np
from numpy.polynomial import Polynomial
from numpy.polynomial import legendre as leg
from scipy.optimize import minimize

from groundstation.planning.evaluate import FlightLog, Plant
from groundstation.planning.swing import PlanResult, SwingFreeProblem
from vehicle.interface import PolynomialTrajectory

ORDER = 10


class ConstraintHandling(enum.Enum):
    ELIMINATE = "eliminate"
    PENALTY = "penalty"


@dataclass(frozen=True)
class NelderMeadConfig:
    max_rollouts: int = 300  # per segment
    value_window_s: float = 2.0
    penalty_weight: float = 1e3  # P in (5.22), per metre (per m/s, m/s^2) of violation
    swing_frequency_rad_s: float = 4.0  # omega scaling the rates in V; a rough value will do
    initial_step: float = 2.0  # simplex edge, in the free parameters' units
    constraint_handling: ConstraintHandling = ConstraintHandling.ELIMINATE
    xatol: float = 1e-3
    fatol: float = 1e-5  # deg^2

    def __post_init__(self) -> None:
        if self.max_rollouts < 2:
            raise ValueError(f"max_rollouts must be >= 2, got {self.max_rollouts}")
        for name in ("value_window_s", "penalty_weight", "swing_frequency_rad_s", "initial_step"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")


# Monomial coefficients (ascending, in s = t / T) of the rest-to-rest quintic and of the five
# shape functions s^3 (1 - s)^3 P_j(2 s - 1): each vanishes with its first two derivatives at
# s = 0 and s = 1.
_QUINTIC = np.zeros(ORDER + 1)
_QUINTIC[3:6] = (10.0, -15.0, 6.0)
_WINDOW = Polynomial([0.0, 0.0, 0.0, 1.0]) * Polynomial([1.0, -1.0]) ** 3


def _shape_basis() -> np.ndarray:
    basis = np.zeros((5, ORDER + 1))
    for j in range(5):
        legendre = Polynomial(leg.leg2poly(np.eye(5)[j]))
        coefficients = (_WINDOW * legendre(Polynomial([-1.0, 2.0]))).coef
        basis[j, : len(coefficients)] = coefficients
    return basis


_BASIS = _shape_basis()


def normalized_coefficients(parameters: np.ndarray, handling: ConstraintHandling) -> np.ndarray:
    """(ORDER + 1,) ascending coefficients of the normalized shape sigma(s), s = t / T, for
    one axis (position = X0 + D sigma)."""
    if handling is ConstraintHandling.ELIMINATE:
        return _QUINTIC + parameters @ _BASIS
    return np.asarray(parameters, float)


def initial_parameters(handling: ConstraintHandling) -> np.ndarray:
    """The quintic: the lowest-order polynomial meeting all six boundary conditions."""
    return np.zeros(5) if handling is ConstraintHandling.ELIMINATE else _QUINTIC.copy()


def taylor_coefficients(
    sigma: np.ndarray, start_m: float, distance_m: float, duration_s: float
) -> np.ndarray:
    """Palunko's f_k of (5.15), ``f(t) = sum f_k t^k / k!``."""
    k = np.arange(len(sigma))
    f = distance_m * sigma * np.array([factorial(int(i)) for i in k]) / duration_s**k
    f[0] += start_m
    return f


def boundary_violation(
    sigma: np.ndarray, start_m: float, goal_m: float, duration_s: float
) -> np.ndarray:
    """[f(0) - X0, f(T) - XF, f'(0), f'(T), f''(0), f''(T)] of (5.22), physical units."""
    d = goal_m - start_m
    shape = Polynomial(sigma)
    first, second = shape.deriv(1), shape.deriv(2)
    return np.array(
        [
            d * shape(0.0),
            start_m + d * shape(1.0) - goal_m,
            d * first(0.0) / duration_s,
            d * first(1.0) / duration_s,
            d * second(0.0) / duration_s**2,
            d * second(1.0) / duration_s**2,
        ]
    )


def backward_speed_integral(sigma: np.ndarray, distance_m: float, duration_s: float) -> float:
    """Integral over the move of any speed against the direction of travel [m] (5.18)."""
    s = np.linspace(0.0, 1.0, 201)
    speed = distance_m * Polynomial(sigma).deriv(1)(s) / duration_s
    backward = np.maximum(0.0, -math.copysign(1.0, distance_m) * speed)
    return float(np.trapezoid(backward, s * duration_s))


def swing_value(log: FlightLog, window_s: float, frequency_rad_s: float) -> float:
    """V of (5.21): mean of |angles|^2 + |rates / omega|^2 [deg^2] after the move."""
    window = (log.t_s > log.move_end_s + 1e-9) & (log.t_s <= log.move_end_s + window_s + 1e-9)
    angles = np.degrees(log.load_angles_rad[window])
    rates = np.degrees(log.load_rates_rad_s[window]) / frequency_rad_s
    return float(np.mean(np.sum(angles**2, axis=1) + np.sum(rates**2, axis=1)))


def plan_nelder_mead(
    problem: SwingFreeProblem, plant: Plant, config: NelderMeadConfig | None = None
) -> PlanResult:
    """Learn each segment of ``problem`` on ``plant`` and join them."""
    config = config or NelderMeadConfig()
    points = problem.points()
    T = problem.segment_duration_s
    segments = []
    iterations = 0
    rollouts = 0
    histories = []
    for a, b in pairwise(points):
        learned = _learn_segment(a, b, T, plant, config)
        segments.append(learned.coefficients)
        iterations += learned.iterations
        rollouts += learned.rollouts
        histories.append(learned.best_values)
    trajectory = PolynomialTrajectory(
        "nelder-mead", np.arange(len(segments) + 1) * T, np.array(segments)
    )
    return PlanResult(
        method="nelder-mead",
        trajectory=trajectory,
        iterations=iterations,
        rollouts=rollouts,
        details={
            "constraint_handling": config.constraint_handling.value,
            "best_value_deg2": [h[-1] for h in histories],
            "initial_value_deg2": [h[0] for h in histories],
        },
    )


@dataclass(frozen=True)
class _Learned:
    coefficients: np.ndarray  # (3, ORDER + 1), seconds, for PolynomialTrajectory
    iterations: int
    rollouts: int
    best_values: list[float]


def _learn_segment(
    start: np.ndarray, goal: np.ndarray, T: float, plant: Plant, config: NelderMeadConfig
) -> _Learned:
    handling = config.constraint_handling
    moving = [axis for axis in range(3) if abs(goal[axis] - start[axis]) > 1e-9]
    per_axis = len(initial_parameters(handling))
    scale = T ** np.arange(ORDER + 1)

    def coefficients_of(x: np.ndarray) -> np.ndarray:
        c = np.zeros((3, ORDER + 1))
        c[:, 0] = start
        for i, axis in enumerate(moving):
            sigma = normalized_coefficients(x[i * per_axis : (i + 1) * per_axis], handling)
            c[axis] = (goal[axis] - start[axis]) * sigma / scale
            c[axis, 0] += start[axis]
        return c

    def trajectory_of(x: np.ndarray) -> PolynomialTrajectory:
        return PolynomialTrajectory("nelder-mead", np.array([0.0, T]), coefficients_of(x)[None])

    def penalty(x: np.ndarray) -> float:
        total = 0.0
        for i, axis in enumerate(moving):
            sigma = normalized_coefficients(x[i * per_axis : (i + 1) * per_axis], handling)
            d = goal[axis] - start[axis]
            total += float(np.sum(np.abs(boundary_violation(sigma, start[axis], goal[axis], T))))
            total += backward_speed_integral(sigma, d, T)
        return config.penalty_weight * total

    x0 = np.tile(initial_parameters(handling), len(moving))
    if not moving:  # nothing to learn: hold the start
        return _Learned(coefficients_of(x0), 0, 0, [0.0])

    cache: dict[bytes, float] = {}
    best: list[float] = []
    rollouts = 0

    def fly(xs: list[np.ndarray]) -> None:
        nonlocal rollouts
        logs = plant.evaluate([trajectory_of(x) for x in xs], hold_s=config.value_window_s)
        rollouts += len(xs)
        for x, log in zip(xs, logs, strict=True):
            value = swing_value(log, config.value_window_s, config.swing_frequency_rad_s)
            cost = value + penalty(x)
            cache[x.tobytes()] = cost
            best.append(min(cost, best[-1]) if best else cost)

    def objective(x: np.ndarray) -> float:
        key = np.asarray(x, float).tobytes()
        if key not in cache:
            if rollouts >= config.max_rollouts:
                raise _BudgetSpent
            fly([np.asarray(x, float)])
        return cache[key]

    simplex = np.vstack([x0, x0 + config.initial_step * np.eye(len(x0))])
    fly(list(simplex))
    result_x, iterations = _minimize(objective, simplex, config, cache)
    return _Learned(coefficients_of(result_x), iterations, rollouts, best)


class _BudgetSpent(Exception):
    pass


def _minimize(
    objective: Callable[[np.ndarray], float],
    simplex: np.ndarray,
    config: NelderMeadConfig,
    cache: dict[bytes, float],
) -> tuple[np.ndarray, int]:
    iterations = 0

    def count(_: np.ndarray) -> None:
        nonlocal iterations
        iterations += 1

    try:
        result = minimize(
            objective,
            simplex[0],
            method="Nelder-Mead",
            callback=count,
            options={
                "initial_simplex": simplex,
                "maxfev": config.max_rollouts,
                "xatol": config.xatol,
                "fatol": config.fatol,
                "adaptive": len(simplex[0]) > 5,
            },
        )
        return np.asarray(result.x, float), int(result.nit)
    except _BudgetSpent:
        # Every flown point is cached: the best of them is the answer.
        key = min(cache, key=cache.__getitem__)
        return np.frombuffer(key, dtype=float).copy(), iterations

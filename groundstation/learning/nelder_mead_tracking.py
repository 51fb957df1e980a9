"""Load trajectory tracking with unconstrained Nelder-Mead (Palunko section 6.1, figure 6.1).

The vehicle's trajectory along the reference's line is a 10th-order polynomial,
``f(t) = sum_k f_k t^k / k!`` (Palunko's Taylor form), flown with its velocity and
acceleration as feed-forward; SciPy's Nelder-Mead, without constraints, picks the coefficients
that minimize the time-weighted load tracking error (6.1)

    V = mean_t (t / T)^2 e_L(t)^T R e_L(t),   R = I,

over one period T of the reference, each candidate flown on a plant (``BatchRollout``, the
full sim_link plant with the PX4-like cascade). Nothing here knows the plant's equations.

The search runs on Chebyshev coefficients of f in s = 2 t / T - 1 (the same polynomial; the
monomial coefficients of a degree-10 polynomial on [0, 8 s] span twelve orders of magnitude,
so a simplex over them barely moves), started from the least-squares fit of the load's own
reference; the result is reported in Palunko's f_k.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from math import factorial

import numpy as np
from numpy.polynomial import Chebyshev, Polynomial
from scipy.optimize import minimize

from groundstation.learning.references import LoadReference
from sim_link.autopilot import controller as ctl
from sim_link.autopilot.vehicle_sim import BatchRollout, trajectory_setpoints
from sim_link.physics.params import REFERENCE_SLUNG_LOAD, SlungLoad, hummingbird

ORDER = 10


@dataclass(frozen=True)
class TrackingResult:
    """The learned vehicle trajectory and how the load followed it."""

    taylor_coefficients: np.ndarray  # (ORDER + 1,) f_k, along the line, metres and seconds
    direction_ned: np.ndarray  # (3,) unit vector of the line
    initial_cost: float
    cost: float
    iterations: int
    rollouts: int
    t_s: np.ndarray
    load_error_m: np.ndarray  # (K,) |e_L| of the learned trajectory
    initial_load_error_m: np.ndarray  # (K,) of the start (the load's reference flown as is)
    vehicle_position_ned_m: np.ndarray  # (K, 3)
    load_position_ned_m: np.ndarray  # (K, 3)
    reference_ned_m: np.ndarray  # (K, 3)

    @property
    def load_rms_error_m(self) -> float:
        return float(np.sqrt(np.mean(self.load_error_m**2)))

    @property
    def load_rms_error_last_fifth_m(self) -> float:
        """Over the last 20 % of the period (the start includes the load at rest while its
        reference already moves at full speed)."""
        tail = self.load_error_m[-max(1, len(self.load_error_m) // 5) :]
        return float(np.sqrt(np.mean(tail**2)))

    @property
    def initial_load_rms_error_m(self) -> float:
        return float(np.sqrt(np.mean(self.initial_load_error_m**2)))


class LineTrackingProblem:
    """Fly candidate polynomials along the reference's line and score them with (6.1)."""

    def __init__(
        self,
        reference: LoadReference,
        hover_ned_m: tuple[float, float, float],
        load: SlungLoad = REFERENCE_SLUNG_LOAD,
        sample_period_s: float = 0.02,
    ) -> None:
        amplitude = np.array([*reference.amplitude_m, 0.0])
        norm = float(np.linalg.norm(amplitude))
        if norm == 0.0:
            raise ValueError("the reference does not move")
        self.direction = amplitude / norm
        self.reference = reference
        self.hover = np.array(hover_ned_m, float)
        self.period_s = reference.period_s
        self.rollout = BatchRollout(hummingbird, load, sample_period_s=sample_period_s)
        self.samples = round(self.period_s / sample_period_s)
        self.t_s = np.arange(1, self.samples + 1) * sample_period_s  # the state after each sample
        self._t_hold = np.arange(self.samples) * sample_period_s  # each sample is held from here
        self.reference_ned_m = np.array([reference.sample(t)[0] for t in self.t_s])
        self.weights = (self.t_s / self.period_s) ** 2
        self.rollouts = 0

    def along_line(self, chebyshev_coefficients: np.ndarray) -> Chebyshev:
        return Chebyshev(chebyshev_coefficients, domain=[0.0, self.period_s])

    def initial_coefficients(self) -> np.ndarray:
        """Least-squares fit of the load's reference (its coordinate along the line)."""
        t = np.linspace(0.0, self.period_s, 400)
        along = np.array([(self.reference.sample(ti)[0] - self.reference.center_ned_m) for ti in t])
        fit = Chebyshev.fit(t, along @ self.direction, ORDER, domain=[0.0, self.period_s])
        return np.asarray(fit.coef, float)

    def fly(self, candidates: list[np.ndarray]) -> np.ndarray:
        """(len, K, NLOG) logs of each candidate."""
        references = []
        for c in candidates:
            f = self.along_line(c)
            s, v, a = f(self._t_hold), f.deriv(1)(self._t_hold), f.deriv(2)(self._t_hold)
            d = self.direction
            references.append(
                trajectory_setpoints(self.hover + s[:, None] * d, v[:, None] * d, a[:, None] * d)
            )
        x0 = self.rollout.initial_states(len(candidates), tuple(self.hover))
        self.rollouts += len(candidates)
        return self.rollout.fly(np.stack(references), x0)

    def load_errors(self, log: np.ndarray) -> np.ndarray:
        load = log[:, :, ctl.LOG_LOAD_POS : ctl.LOG_LOAD_POS + 3]
        return np.linalg.norm(self.reference_ned_m[None] - load, axis=2)

    def cost(self, log: np.ndarray) -> np.ndarray:
        """(6.1) per candidate [m^2]; a candidate that diverges costs a large finite value."""
        error = self.load_errors(log)
        value = np.mean(self.weights[None] * error**2, axis=1)
        return np.where(np.isfinite(value), value, 1e6)

    def taylor_coefficients(self, chebyshev_coefficients: np.ndarray) -> np.ndarray:
        """Palunko's f_k of f(t) = sum f_k t^k / k!."""
        monomial = self.along_line(chebyshev_coefficients).convert(
            kind=Polynomial, domain=[0.0, self.period_s]
        )
        coefficients = np.zeros(ORDER + 1)
        coefficients[: len(monomial.coef)] = monomial.coef
        return coefficients * np.array([factorial(k) for k in range(ORDER + 1)], float)


def learn_line_tracking(
    problem: LineTrackingProblem,
    max_rollouts: int = 2000,
    initial_step_m: float = 0.05,
    on_rollout: Callable[[int, float], None] | None = None,
) -> TrackingResult:
    """Nelder-Mead from the fitted reference; ``on_rollout(count, best_cost)`` after each."""
    if max_rollouts < ORDER + 2:
        raise ValueError(f"max_rollouts must be >= {ORDER + 2}, got {max_rollouts}")
    x0 = problem.initial_coefficients()
    best = [math.inf]

    def objective(x: np.ndarray) -> float:
        value = float(problem.cost(problem.fly([np.asarray(x, float)]))[0])
        best[0] = min(best[0], value)
        if on_rollout is not None:
            on_rollout(problem.rollouts, best[0])
        return value

    simplex = np.vstack([x0, x0 + initial_step_m * np.eye(len(x0))])
    result = minimize(
        objective,
        x0,
        method="Nelder-Mead",
        options={
            "initial_simplex": simplex,
            "maxfev": max_rollouts,
            "xatol": 1e-5,
            "fatol": 1e-9,
            "adaptive": True,
        },
    )
    x = np.asarray(result.x, float)
    logs = problem.fly([x0, x])
    errors = problem.load_errors(logs)
    costs = problem.cost(logs)
    return TrackingResult(
        taylor_coefficients=problem.taylor_coefficients(x),
        direction_ned=problem.direction,
        initial_cost=float(costs[0]),
        cost=float(costs[1]),
        iterations=int(result.nit),
        rollouts=problem.rollouts,
        t_s=problem.t_s,
        load_error_m=errors[1],
        initial_load_error_m=errors[0],
        vehicle_position_ned_m=logs[1, :, ctl.LOG_POS : ctl.LOG_POS + 3],
        load_position_ned_m=logs[1, :, ctl.LOG_LOAD_POS : ctl.LOG_LOAD_POS + 3],
        reference_ned_m=problem.reference_ned_m,
    )

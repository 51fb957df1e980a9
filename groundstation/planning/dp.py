"""Swing-free trajectories by dynamic programming (Palunko section 5.2, equations 5.1-5.13).

``solve_lq`` is Palunko's backward recursion for a time-varying linear system
``q_{k+1} = A_k q_k + B_k u_k`` (5.1) and the quadratic stage cost (5.3)

    Gamma_k = q_k^T y_k + u_k^T z_k + 1/2 [q_k^T Q_k q_k + 2 q_k^T R_k u_k + u_k^T S_k u_k]

with the value function ``Lambda_i = nu_i^T q + 1/2 q^T W_i q`` (5.4), H_1..h_5 of (5.7), the
input ``u_i = -H_3i^-1 (H_2i^T q_i + h_5i)`` (5.8; Palunko's text has a typo, H_3i for
H_2i^T), and the recursions (5.9) from ``nu_N = y_N``, ``W_N = Q_N`` (5.10).

``plan_dp`` applies it to the load model of ``swing.py``: per segment the state is

    q = [phi_L, theta_L, phi_L', theta_L', position (3), velocity (3), previous acceleration (3)]

and the input is the reference acceleration (5.11): the vehicle is kinematic, a double
integrator. The objective is minimum energy plus the terminal penalty on the final-state error
(5.12): goal position, zero velocity, zero load angles and rates. The previous acceleration in
the state lets the stage cost also weigh the change of acceleration (a cross term R_k, as the
Palunko's 5.14 has one) and the terminal penalty hold the last acceleration at zero: the plant's
load angles are measured from the thrust axis, so an acceleration step at the end of the move
reads as a swing of about ``step / g`` although the load itself is at rest.

The pendulum is nonlinear: each pass linearizes it along the previous pass (the cubic first)
and the next pass starts from the nonlinear rollout of the improved inputs (with the LQ
feedback, as in iterative LQR), until the inputs stop changing. Each segment between waypoints
is planned on its own, rest to rest.

``plan_dp_closed_loop`` is an extension: the same recursion on ``swing.TrackingModel``, the
vehicle with its tracking controller. On the reference plant the kinematic vehicle's plan leaves
the real vehicle about 9 cm past the goal when the move ends, and its correction reads as swing
(residual ratio about 0.27); planning with the controller in the model brings it to about 0.01.
Both are model-based and lose most of that with a 20% wrong cable length (Palunko figure 5.10).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import pairwise

import numpy as np
from scipy.linalg import lapack

from groundstation.planning.swing import (
    TRACK_ANGLE,
    TRACK_ANGLE_RATE,
    TRACK_NX,
    TRACK_POS,
    TRACK_TILT,
    TRACK_TILT_RATE,
    LoadSwingModel,
    PlanResult,
    SwingFreeProblem,
    TrackingModel,
)
from vehicle.interface import SampledTrajectory

# State layout of the per-segment problem.
LOAD = slice(0, 4)  # phi, theta, phi', theta'
POS = slice(4, 7)
VEL = slice(7, 10)
PREV_ACC = slice(10, 13)
NQ = 13
NU = 3


@dataclass(frozen=True)
class LQSolution:
    """Inputs (N, m) and states (N + 1, n) of the optimum, and the policy
    ``u_k = K_k q_k + k_k`` with the value function coefficients ``W`` (N + 1, n, n) and
    ``nu`` (N + 1, n)."""

    u: np.ndarray
    q: np.ndarray
    gain: np.ndarray  # K, (N, m, n)
    offset: np.ndarray  # k, (N, m)
    W: np.ndarray
    nu: np.ndarray


def solve_lq(
    A: np.ndarray,
    B: np.ndarray,
    Q: np.ndarray,
    R: np.ndarray,
    S: np.ndarray,
    y: np.ndarray,
    z: np.ndarray,
    q0: np.ndarray,
) -> LQSolution:
    """Minimize ``sum_{k<N} Gamma_k(q_k, u_k) + q_N^T y_N + 1/2 q_N^T Q_N q_N`` subject to
    ``q_{k+1} = A_k q_k + B_k u_k`` from ``q0``.

    Shapes: A (N, n, n), B (N, n, m), Q (N + 1, n, n), R (N, n, m), S (N, m, m), y (N + 1, n),
    z (N, m). Every ``S_k + B_k^T W_{k+1} B_k`` must be positive definite.
    """
    N, n, m = B.shape
    W = np.empty((N + 1, n, n))
    nu = np.empty((N + 1, n))
    gain = np.empty((N, m, n))
    offset = np.empty((N, m))
    W[N] = Q[N]
    nu[N] = y[N]
    # Blocks: AB = [A B], so AB^T W AB holds A^T W A, A^T W B and B^T W B at once, and the
    # stage cost matrix [[Q, R], [R^T, S]] adds to it: H = [[H1, H2], [H2^T, H3]] of (5.7).
    AB = np.concatenate([A, B], axis=2)
    cost = np.empty((N, n + m, n + m))
    cost[:, :n, :n] = Q[:N]
    cost[:, :n, n:] = R
    cost[:, n:, :n] = np.swapaxes(R, 1, 2)
    cost[:, n:, n:] = S
    linear = np.concatenate([y[:N], z], axis=1)
    for i in range(N - 1, -1, -1):
        ABt = AB[i].T
        H = cost[i] + ABt @ W[i + 1] @ AB[i]
        h = linear[i] + ABt @ nu[i + 1]  # [h4; h5]
        H2 = H[:n, n:]
        solved = _solve_spd(H[n:, n:], np.column_stack([H2.T, h[n:]]))  # H3^-1 [H2^T, h5]
        gain[i] = -solved[:, :n]
        offset[i] = -solved[:, n]
        W_i = H[:n, :n] + H2 @ gain[i]  # H1 - H2 H3^-1 H2^T
        W[i] = 0.5 * (W_i + W_i.T)
        nu[i] = h[:n] + H2 @ offset[i]  # h4 - H2 H3^-1 h5
    q = np.empty((N + 1, n))
    u = np.empty((N, m))
    q[0] = q0
    for i in range(N):
        u[i] = gain[i] @ q[i] + offset[i]
        q[i + 1] = A[i] @ q[i] + B[i] @ u[i]
    return LQSolution(u=u, q=q, gain=gain, offset=offset, W=W, nu=nu)


def _solve_spd(matrix: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """``matrix^-1 rhs`` for a small symmetric positive definite matrix (LAPACK's posv: a
    tenth of ``np.linalg.solve``'s call overhead, which dominates at this size)."""
    _, solution, info = lapack.dposv(matrix, rhs)
    if info != 0:
        raise np.linalg.LinAlgError(
            "the DP's input Hessian S + B^T W B is not positive definite; check the weights"
        )
    return np.asarray(solution)


@dataclass(frozen=True)
class DPWeights:
    """Stage cost ``1/2 dt (acceleration |u|^2 + jerk |(u_k - u_{k-1}) / dt|^2)`` and the
    terminal penalty ``1/2 sum p_i (x_F - q_N)_i^2`` (5.12) per state group."""

    acceleration: float = 1.0
    jerk: float = 1.0
    load_angle: float = 0.0  # running 1/2 dt w |angles|^2: less swing during the move
    terminal_load_angle: float = 1e6
    terminal_load_rate: float = 1e6
    terminal_position: float = 1e6
    terminal_velocity: float = 1e6
    terminal_acceleration: float = 1e6

    def __post_init__(self) -> None:
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"DP weight {name} must be finite and >= 0, got {value!r}")
        if self.acceleration + self.jerk <= 0.0:
            raise ValueError("DP weights acceleration and jerk must not both be 0")

    def terminal(self) -> np.ndarray:
        p = np.empty(NQ)
        p[0:2] = self.terminal_load_angle
        p[2:4] = self.terminal_load_rate
        p[POS] = self.terminal_position
        p[VEL] = self.terminal_velocity
        p[PREV_ACC] = self.terminal_acceleration
        return p


@dataclass(frozen=True)
class DPConfig:
    dt_s: float = 0.02
    max_passes: int = 10
    tolerance_m_s2: float = 1e-4  # converged when no input changes more than this in a pass
    weights: DPWeights = field(default_factory=DPWeights)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt_s) and 0.0 < self.dt_s <= 0.1):
            raise ValueError(f"dt_s must be in (0, 0.1], got {self.dt_s!r}")
        if self.max_passes < 1:
            raise ValueError(f"max_passes must be >= 1, got {self.max_passes}")
        if not (math.isfinite(self.tolerance_m_s2) and self.tolerance_m_s2 > 0.0):
            raise ValueError(f"tolerance_m_s2 must be > 0, got {self.tolerance_m_s2!r}")


@dataclass(frozen=True)
class _Segment:
    t_s: np.ndarray
    q: np.ndarray  # (N + 1, NQ)
    u: np.ndarray  # (N, NU)
    passes: int
    cost_history: list[float]
    converged: bool


def plan_dp(
    problem: SwingFreeProblem, model: LoadSwingModel, config: DPConfig | None = None
) -> PlanResult:
    """Plan every segment of ``problem`` by DP and join them into one sampled trajectory."""
    config = config or DPConfig()
    points = problem.points()
    segments = [
        _plan_segment(a, b, problem.segment_duration_s, model, config) for a, b in pairwise(points)
    ]
    t_parts, p_parts, v_parts, a_parts = [], [], [], []
    offset = 0.0
    for i, segment in enumerate(segments):
        acceleration = np.vstack([segment.u, np.zeros((1, NU))])
        keep = slice(0, None) if i == len(segments) - 1 else slice(0, -1)
        t_parts.append(offset + segment.t_s[keep])
        p_parts.append(segment.q[keep, POS])
        v_parts.append(segment.q[keep, VEL])
        a_parts.append(acceleration[keep])
        offset += float(segment.t_s[-1])
    velocity = np.vstack(v_parts)
    acceleration = np.vstack(a_parts)
    velocity[[0, -1]] = 0.0
    acceleration[-1] = 0.0
    trajectory = SampledTrajectory(
        "dp", np.concatenate(t_parts), np.vstack(p_parts), velocity, acceleration
    )
    return PlanResult(
        method="dp",
        trajectory=trajectory,
        iterations=sum(s.passes for s in segments),
        details={
            "vehicle_model": "kinematic",
            "passes_per_segment": [s.passes for s in segments],
            "converged": all(s.converged for s in segments),
            "cost_history": [s.cost_history for s in segments],
            "frequency_rad_s": model.frequency_rad_s,
            "final_load_state": [s.q[-1, LOAD].tolist() for s in segments],
        },
    )


def _plan_segment(
    start: np.ndarray, goal: np.ndarray, duration_s: float, model: LoadSwingModel, config: DPConfig
) -> _Segment:
    steps = max(2, round(duration_s / config.dt_s))
    dt = duration_s / steps  # the grid must end exactly at the segment's end
    w = config.weights
    q0 = np.zeros(NQ)
    q0[POS] = start
    goal_state = np.zeros(NQ)
    goal_state[POS] = goal

    # Quadratic cost in full coordinates (constant over the horizon).
    jerk = w.jerk / dt
    Q_run = np.zeros((NQ, NQ))
    Q_run[PREV_ACC, PREV_ACC] = jerk * np.eye(NU)
    Q_run[0:2, 0:2] = w.load_angle * dt * np.eye(2)
    R_run = np.zeros((NQ, NU))
    R_run[PREV_ACC, :] = -jerk * np.eye(NU)
    S_run = (w.acceleration * dt + jerk) * np.eye(NU)
    P_end = np.diag(w.terminal())

    def cost(q: np.ndarray, u: np.ndarray) -> float:
        running = (
            0.5 * np.einsum("ki,ij,kj->", q[:-1], Q_run, q[:-1])
            + np.einsum("ki,ij,kj->", q[:-1], R_run, u)
            + 0.5 * np.einsum("ki,ij,kj->", u, S_run, u)
        )
        error = q[-1] - goal_state
        return float(running + 0.5 * error @ P_end @ error)

    # First pass: Palunko's cubic, sampled at the middle of each hold interval.
    s = (np.arange(steps) + 0.5) / steps
    u_nom = np.outer(6.0 * (1.0 - 2.0 * s) / duration_s**2, goal - start)
    q_nom = _rollout(q0, u_nom, dt, model)
    history = [cost(q_nom, u_nom)]
    Q = np.broadcast_to(Q_run, (steps + 1, NQ, NQ)).copy()
    Q[-1] = P_end
    R = np.broadcast_to(R_run, (steps, NQ, NU))
    S = np.broadcast_to(S_run, (steps, NU, NU))
    passes = 0
    converged = False
    while passes < config.max_passes:
        passes += 1
        A, B = _linearize(q_nom, u_nom, dt, model)
        # Linear terms of the cost in deviations from the previous pass (5.3, 5.13).
        y = np.empty((steps + 1, NQ))
        y[:steps] = q_nom[:-1] @ Q_run.T + u_nom @ R_run.T
        y[steps] = P_end @ (q_nom[-1] - goal_state)
        z = u_nom @ S_run.T + q_nom[:-1] @ R_run
        step = solve_lq(A, B, Q, R, S, y, z, np.zeros(NQ))
        # Line search on the feed-forward part (a full step almost always succeeds).
        accepted = False
        for alpha in (1.0, 0.5, 0.25, 0.125):
            q_new, u_new = _rollout_with_feedback(
                q0, q_nom, u_nom, step.gain, alpha * step.offset, dt, model
            )
            value = cost(q_new, u_new)
            if value <= history[-1] * (1.0 + 1e-9) or alpha == 0.125:
                accepted = True
                break
        change = float(np.max(np.abs(u_new - u_nom)))
        q_nom, u_nom = q_new, u_new
        history.append(value)
        if accepted and change < config.tolerance_m_s2:
            converged = True
            break
    return _Segment(np.arange(steps + 1) * dt, q_nom, u_nom, passes, history, converged)


def _rollout(q0: np.ndarray, u: np.ndarray, dt: float, model: LoadSwingModel) -> np.ndarray:
    return _rollout_with_feedback(q0, None, u, None, None, dt, model)[0]


def _rollout_with_feedback(
    q0: np.ndarray,
    q_ref: np.ndarray | None,
    u_ref: np.ndarray,
    gain: np.ndarray | None,
    offset: np.ndarray | None,
    dt: float,
    model: LoadSwingModel,
) -> tuple[np.ndarray, np.ndarray]:
    """The nonlinear model under ``u_k = u_ref_k + offset_k + K_k (q_k - q_ref_k)``.

    Plain floats and lists: a sequential loop of 13-vectors is several times faster without
    NumPy's per-call overhead.
    """
    steps = u_ref.shape[0]
    base = (u_ref if offset is None else u_ref + offset).tolist()
    feedback = gain is not None and q_ref is not None
    gains = gain.tolist() if gain is not None else []
    refs = q_ref.tolist() if q_ref is not None else []
    q = [float(v) for v in q0]
    q_out = [q]
    u_out = []
    half_dt2 = 0.5 * dt * dt
    for k in range(steps):
        uk = base[k]
        if feedback:
            dq = [a - b for a, b in zip(q, refs[k], strict=True)]
            uk = [
                uj + sum(g * d for g, d in zip(row, dq, strict=True))
                for uj, row in zip(uk, gains[k], strict=True)
            ]
        ax, ay, az = uk
        load = model.load_step_scalar((q[0], q[1], q[2], q[3]), (ax, ay, az), dt)
        q = [
            *load,
            q[4] + dt * q[7] + half_dt2 * ax,
            q[5] + dt * q[8] + half_dt2 * ay,
            q[6] + dt * q[9] + half_dt2 * az,
            q[7] + dt * ax,
            q[8] + dt * ay,
            q[9] + dt * az,
            ax,
            ay,
            az,
        ]
        q_out.append(q)
        u_out.append(uk)
    return np.array(q_out), np.array(u_out).reshape(steps, NU)


def _linearize(
    q: np.ndarray, u: np.ndarray, dt: float, model: LoadSwingModel, h: float = 1e-6
) -> tuple[np.ndarray, np.ndarray]:
    """A_k, B_k of the discrete step along (q_k, u_k): exact for the double integrator, central
    differences of the discrete pendulum step (all k at once)."""
    steps = u.shape[0]
    A = np.zeros((steps, NQ, NQ))
    B = np.zeros((steps, NQ, NU))
    eye = np.eye(NU)
    A[:, POS, POS] = eye
    A[:, POS, VEL] = dt * eye
    A[:, VEL, VEL] = eye
    B[:, POS, :] = 0.5 * dt * dt * eye
    B[:, VEL, :] = dt * eye
    B[:, PREV_ACC, :] = eye
    # All 2 x (4 + 3) perturbations of (load state, input) in one vectorized step.
    load = q[:-1, LOAD]
    d = h * np.eye(4 + NU)
    perturbed = np.concatenate([d, -d])[:, None, :]  # (14, 1, 7)
    states = load[None] + perturbed[..., :4]
    inputs = u[None] + perturbed[..., 4:]
    stepped = model.load_step(states, inputs, dt)  # (14, N, 4)
    jacobian = (stepped[: 4 + NU] - stepped[4 + NU :]) / (2.0 * h)  # (7, N, 4)
    A[:, LOAD, 0:4] = np.transpose(jacobian[:4], (1, 2, 0))
    B[:, LOAD, :] = np.transpose(jacobian[4:], (1, 2, 0))
    return A, B


# --- DP on the closed-loop tracking model ---------------------------------------------------


@dataclass(frozen=True)
class ClosedLoopDPConfig:
    """Weights of the closed-loop DP. The stage cost is the kinematic DP's (acceleration and
    jerk); the terminal penalty is the energy of the plant's load angle and angle rate over
    ``window_s`` after the move (``swing``, in rad^2 s) and of the position error
    (``position_in_window``, relative weight), plus ``reference_end`` on the reference's
    final position, velocity and acceleration, which must end at the goal at rest."""

    dt_s: float = 0.02
    acceleration: float = 1.0
    jerk: float = 1.0
    swing: float = 1e5
    position_in_window: float = 0.3
    reference_end: float = 1e8
    window_s: float = 5.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.dt_s) and 0.0 < self.dt_s <= 0.1):
            raise ValueError(f"dt_s must be in (0, 0.1], got {self.dt_s!r}")
        for name in ("acceleration", "jerk", "swing", "position_in_window", "reference_end"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value!r}")
        if self.acceleration + self.jerk <= 0.0:
            raise ValueError("acceleration and jerk must not both be 0")
        if not (math.isfinite(self.window_s) and self.window_s > 0.0):
            raise ValueError(f"window_s must be > 0, got {self.window_s!r}")


def plan_dp_closed_loop(
    problem: SwingFreeProblem, tracking: TrackingModel, config: ClosedLoopDPConfig | None = None
) -> PlanResult:
    """DP on the closed-loop model: the reference is planned so that the *tracking* vehicle
    and its load end at rest. An extension of Palunko's method (its kinematic vehicle cannot
    see the cascade's lag; see ``TrackingModel``). The model is linear, so one LQ pass per
    axis is the optimum; north and east use ``tracking``, down stays kinematic (no swing)."""
    config = config or ClosedLoopDPConfig()
    points = problem.points()
    T = problem.segment_duration_s
    steps = max(2, round(T / config.dt_s))
    dt = T / steps
    plant_step = tracking.discrete(dt)
    terminal = _window_energy(plant_step[0], dt, config, tracking)
    t_parts, p_parts, v_parts, a_parts = [], [], [], []
    for i, (a, b) in enumerate(pairwise(points)):
        position = np.empty((steps + 1, 3))
        velocity = np.empty((steps + 1, 3))
        acceleration = np.zeros((steps + 1, 3))
        for axis in range(3):
            if abs(b[axis] - a[axis]) < 1e-12:  # the linear model stays at rest
                position[:, axis], velocity[:, axis] = a[axis], 0.0
                continue
            step = plant_step if axis < 2 else None
            ref = _closed_loop_axis(a[axis], b[axis], steps, dt, step, terminal, config)
            position[:, axis], velocity[:, axis], acceleration[:-1, axis] = ref
        keep = slice(0, None) if i == len(points) - 2 else slice(0, -1)
        t_parts.append(i * T + np.arange(steps + 1)[keep] * dt)
        p_parts.append(position[keep])
        v_parts.append(velocity[keep])
        a_parts.append(acceleration[keep])
    velocity_all = np.vstack(v_parts)
    acceleration_all = np.vstack(a_parts)
    velocity_all[[0, -1]] = 0.0
    acceleration_all[-1] = 0.0
    trajectory = SampledTrajectory(
        "dp-closed-loop",
        np.concatenate(t_parts),
        np.vstack(p_parts),
        velocity_all,
        acceleration_all,
    )
    return PlanResult(
        method="dp",
        trajectory=trajectory,
        iterations=1,
        details={"vehicle_model": "closed-loop", "poles": [str(p) for p in tracking.poles()]},
    )


def _window_energy(
    phi: np.ndarray, dt: float, config: ClosedLoopDPConfig, tracking: TrackingModel
) -> np.ndarray:
    """Terminal weight on the plant's deviation from rest at the goal: the finite-horizon
    observability Gramian of the measured load angle (load angle + tilt: the plant measures
    from the thrust axis), its rate over omega, and the position error."""
    omega = math.sqrt(tracking.gravity_m_s2 / tracking.cable_length_m)
    C = np.zeros((3, TRACK_NX))
    C[0, [TRACK_ANGLE, TRACK_TILT]] = 1.0
    C[1, [TRACK_ANGLE_RATE, TRACK_TILT_RATE]] = 1.0 / omega
    C[2, TRACK_POS] = config.position_in_window
    gramian = np.zeros((TRACK_NX, TRACK_NX))
    power = np.eye(TRACK_NX)
    for _ in range(round(config.window_s / dt)):
        power = phi @ power
        gramian += power.T @ C.T @ C @ power * dt
    return config.swing * gramian


def _closed_loop_axis(
    start: float,
    goal: float,
    steps: int,
    dt: float,
    plant_step: tuple[np.ndarray, np.ndarray] | None,
    terminal: np.ndarray,
    config: ClosedLoopDPConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reference position, velocity (steps + 1) and acceleration (steps) along one axis.

    State: [plant (TRACK_NX) if any, ref position, ref velocity, previous acceleration], all
    as deviations from rest at ``goal``; the input is the reference acceleration.
    """
    n_plant = 0 if plant_step is None else TRACK_NX
    n = n_plant + 3
    rp, rv, prev = n_plant, n_plant + 1, n_plant + 2
    A = np.zeros((n, n))
    B = np.zeros((n, 1))
    if plant_step is not None:
        phi, gamma = plant_step
        A[:n_plant, :n_plant] = phi
        A[:n_plant, rp] = gamma[:, 0]
        A[:n_plant, rv] = gamma[:, 1]
        B[:n_plant, 0] = gamma[:, 2]
    A[rp, rp] = 1.0
    A[rp, rv] = dt
    A[rv, rv] = 1.0
    B[rp, 0] = 0.5 * dt * dt
    B[rv, 0] = dt
    B[prev, 0] = 1.0
    jerk = config.jerk / dt
    Q_run = np.zeros((n, n))
    Q_run[prev, prev] = jerk
    R_run = np.zeros((n, 1))
    R_run[prev, 0] = -jerk
    S_run = np.array([[config.acceleration * dt + jerk]])
    Q = np.zeros((steps + 1, n, n))
    Q[:] = Q_run
    Q[-1] = 0.0
    if plant_step is not None:
        Q[-1, :n_plant, :n_plant] = terminal
    Q[-1, rp, rp] = Q[-1, rv, rv] = Q[-1, prev, prev] = config.reference_end
    q0 = np.zeros(n)
    if plant_step is not None:
        q0[TRACK_POS] = start - goal
    q0[rp] = start - goal
    solution = solve_lq(
        np.broadcast_to(A, (steps, n, n)),
        np.broadcast_to(B, (steps, n, 1)),
        Q,
        np.broadcast_to(R_run, (steps, n, 1)),
        np.broadcast_to(S_run, (steps, 1, 1)),
        np.zeros((steps + 1, n)),
        np.zeros((steps, 1)),
        q0,
    )
    return goal + solution.q[:, rp], solution.q[:, rv], solution.u[:, 0]

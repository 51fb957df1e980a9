"""Swing-free planners without the plant: shapers, the LQ recursion, DP and the Taylor
polynomials, cross-checked against independent computations."""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from groundstation.planning.cubic import cubic_chain
from groundstation.planning.dp import DPConfig, plan_dp, plan_dp_closed_loop, solve_lq
from groundstation.planning.evaluate import sample_trajectory
from groundstation.planning.nelder_mead import (
    ConstraintHandling,
    backward_speed_integral,
    boundary_violation,
    initial_parameters,
    normalized_coefficients,
    taylor_coefficients,
)
from groundstation.planning.shaping import ShaperKind, plan_shaped, shape, zv_shaper, zvd_shaper
from groundstation.planning.swing import LoadSwingModel, SwingFreeProblem, TrackingModel
from sim_link.physics.params import REFERENCE_SLUNG_LOAD, hummingbird
from tests.helpers import fully_sampled
from vehicle.interface import PolynomialTrajectory, SampledTrajectory

pytestmark = pytest.mark.untimed

G = 9.80665


# --- input shaping -------------------------------------------------------------------------


@pytest.mark.parametrize("zeta", [0.0, 0.05, 0.2])
def test_zv_impulses(zeta: float) -> None:
    omega = 4.0
    k = math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    period = 2 * math.pi / (omega * math.sqrt(1 - zeta**2))
    shaper = zv_shaper(omega, zeta)
    assert_allclose(shaper.amplitudes, [1 / (1 + k), k / (1 + k)])
    assert_allclose(shaper.times_s, [0.0, period / 2])


@pytest.mark.parametrize("zeta", [0.0, 0.05, 0.2])
def test_zvd_impulses(zeta: float) -> None:
    omega = 4.0
    k = math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    period = 2 * math.pi / (omega * math.sqrt(1 - zeta**2))
    shaper = zvd_shaper(omega, zeta)
    assert_allclose(shaper.amplitudes, np.array([1, 2 * k, k**2]) / (1 + k) ** 2)
    assert_allclose(shaper.times_s, [0.0, period / 2, period])
    assert shaper.amplitudes.sum() == pytest.approx(1.0)


def test_shapers_cancel_their_mode_and_zvd_is_more_robust() -> None:
    omega, zeta = 4.4, 0.05
    zv, zvd = zv_shaper(omega, zeta), zvd_shaper(omega, zeta)
    assert zv.residual_vibration(omega, zeta) < 1e-12
    assert zvd.residual_vibration(omega, zeta) < 1e-12
    for ratio in (0.9, 1.1):  # a 20% cable length error is about a 10% frequency error
        assert zvd.residual_vibration(ratio * omega, zeta) < zv.residual_vibration(
            ratio * omega, zeta
        )


def test_shaping_the_cubic_keeps_the_end_points_and_its_derivatives_consistent() -> None:
    base = cubic_chain([0, 0, -1.5], [[2, 0, -1.5]], 4.0)
    shaper = zvd_shaper(4.4)
    shaped = fully_sampled(shape(base, shaper, sample_period_s=0.005))
    assert shaped.duration_s == pytest.approx(4.0 + shaper.duration_s)
    assert_allclose(shaped.position_ned_m[0], [0, 0, -1.5])
    assert_allclose(shaped.position_ned_m[-1], [2, 0, -1.5], atol=1e-12)
    assert_allclose(shaped.velocity_ned_m_s[[0, -1]], 0.0)
    assert_allclose(shaped.acceleration_ned_m_s2[[0, -1]], 0.0)
    # Velocity and acceleration are the convolved derivatives, not independent guesses.
    t = shaped.t_s
    velocity = np.gradient(shaped.position_ned_m[:, 0], t)
    acceleration = np.gradient(shaped.velocity_ned_m_s[:, 0], t)
    assert_allclose(velocity[2:-2], shaped.velocity_ned_m_s[2:-2, 0], atol=2e-3)
    inner = np.abs(acceleration - shaped.acceleration_ned_m_s2[:, 0])[2:-2]
    assert np.median(inner) < 1e-3  # the cubic's acceleration steps blur single samples


def test_plan_shaped_uses_the_model_frequency() -> None:
    model = LoadSwingModel(cable_length_m=0.6)
    result = plan_shaped(SwingFreeProblem.reference_maneuver(), model, ShaperKind.ZV)
    assert result.details["frequency_rad_s"] == pytest.approx(math.sqrt(G / 0.6))
    assert result.trajectory.duration_s == pytest.approx(4.0 + math.pi / math.sqrt(G / 0.6))


# --- the load model -------------------------------------------------------------------------


def test_north_acceleration_swings_theta_back_and_east_swings_phi_positive() -> None:
    model = LoadSwingModel(cable_length_m=0.6)
    accelerations = model.load_accelerations(np.zeros(4), np.array([1.0, 0.0, 0.0]))
    assert accelerations == pytest.approx([0.0, -1.0 / 0.6])  # theta'' = -a / l
    accelerations = model.load_accelerations(np.zeros(4), np.array([0.0, 1.0, 0.0]))
    assert accelerations == pytest.approx([1.0 / 0.6, 0.0])  # phi'' = +a / l
    theta = 0.3
    state = np.array([0.0, theta, 0.0, 0.0])
    planar = model.load_accelerations(state, np.array([0.7, 0.0, 0.0]))[1]
    assert planar == pytest.approx(-(0.7 * math.cos(theta) + G * math.sin(theta)) / 0.6)


def test_vectorized_and_scalar_load_steps_agree() -> None:
    model = LoadSwingModel(cable_length_m=0.6, mass_ratio=0.2, damping_ratio=0.05)
    rng = np.random.default_rng(1)
    for _ in range(20):
        state = rng.normal(0, 0.3, 4)
        u = rng.normal(0, 2.0, 3)
        vector = model.load_step(state, u, 0.02)
        scalar = model.load_step_scalar(tuple(state), tuple(u), 0.02)
        assert_allclose(vector, scalar, rtol=1e-13, atol=1e-15)


def test_small_swing_period_matches_the_effective_length() -> None:
    model = LoadSwingModel(cable_length_m=0.6, mass_ratio=0.2)
    assert model.frequency_rad_s == pytest.approx(math.sqrt(1.2 * G / 0.6))
    state = (0.0, 0.01, 0.0, 0.0)
    dt = 0.001
    crossings = []
    for k in range(3000):
        previous = state[1]
        state = model.load_step_scalar(state, (0.0, 0.0, 0.0), dt)
        if previous > 0.0 >= state[1] or previous < 0.0 <= state[1]:
            crossings.append(k * dt)
    period = 2 * np.mean(np.diff(crossings))
    assert 2 * math.pi / period == pytest.approx(model.frequency_rad_s, rel=1e-3)


def test_tracking_model_has_the_plant_swing_mode() -> None:
    tracking = TrackingModel.from_plant(hummingbird, REFERENCE_SLUNG_LOAD)
    poles = tracking.poles()
    assert np.all(poles.real < 0.0)
    swing = poles[np.argmin(np.abs(np.abs(poles.imag) - 4.4))]
    # Free swing of the reference plant in hover, fitted: -0.198 +- 4.426j.
    assert swing.real == pytest.approx(-0.198, abs=0.01)
    assert abs(swing.imag) == pytest.approx(4.426, abs=0.01)


# --- the LQ recursion (Palunko 5.1-5.13) against independent solutions ---------------------------


def _random_lq(seed: int, N: int = 6, n: int = 3, m: int = 2) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    A = rng.normal(0, 0.6, (N, n, n)) + np.eye(n)
    B = rng.normal(0, 1.0, (N, n, m))
    Q = np.empty((N + 1, n, n))
    R = np.empty((N, n, m))
    S = np.empty((N, m, m))
    for k in range(N + 1):
        if k == N:
            L = rng.normal(0, 1, (n, n))
            Q[k] = L @ L.T + 0.1 * np.eye(n)
            continue
        L = rng.normal(0, 1, (n + m, n + m))
        block = L @ L.T + 0.1 * np.eye(n + m)  # the joint stage matrix must be PSD
        Q[k], R[k], S[k] = block[:n, :n], block[:n, n:], block[n:, n:]
    return {
        "A": A,
        "B": B,
        "Q": Q,
        "R": R,
        "S": S,
        "y": rng.normal(0, 1, (N + 1, n)),
        "z": rng.normal(0, 1, (N, m)),
        "q0": rng.normal(0, 1, n),
    }


def _stacked_qp(p: dict[str, np.ndarray]) -> np.ndarray:
    """Brute force: write every q_k as an affine function of all inputs, sum the stage costs
    into one quadratic in the stacked input vector and solve its normal equations."""
    A, B, Q, R, S, y, z, q0 = (p[k] for k in ("A", "B", "Q", "R", "S", "y", "z", "q0"))
    N, n, m = B.shape
    # q_k = F_k q0 + G_k u, u = [u_0, ..., u_{N-1}]
    F = [np.eye(n)]
    Gm = [np.zeros((n, N * m))]
    for k in range(N):
        F.append(A[k] @ F[k])
        g_next = A[k] @ Gm[k]
        g_next[:, k * m : (k + 1) * m] += B[k]
        Gm.append(g_next)
    hessian = np.zeros((N * m, N * m))
    gradient = np.zeros(N * m)
    for k in range(N + 1):
        c = F[k] @ q0
        # 1/2 q^T Q q + q^T y with q = c + G u
        hessian += Gm[k].T @ Q[k] @ Gm[k]
        gradient += Gm[k].T @ (Q[k] @ c + y[k])
        if k < N:
            E = np.zeros((m, N * m))
            E[:, k * m : (k + 1) * m] = np.eye(m)
            # q^T R u + 1/2 u^T S u + u^T z
            hessian += Gm[k].T @ R[k] @ E + E.T @ R[k].T @ Gm[k] + E.T @ S[k] @ E
            gradient += E.T @ (R[k].T @ c + z[k])
    return np.linalg.solve(hessian, -gradient).reshape(N, m)


@pytest.mark.parametrize("seed", range(5))
def test_solve_lq_matches_the_stacked_least_squares_solution(seed: int) -> None:
    p = _random_lq(seed)
    solution = solve_lq(p["A"], p["B"], p["Q"], p["R"], p["S"], p["y"], p["z"], p["q0"])
    assert_allclose(solution.u, _stacked_qp(p), rtol=1e-8, atol=1e-10)


def test_solve_lq_gains_match_the_textbook_riccati_recursion() -> None:
    p = _random_lq(7, N=8)
    A, B, Q, S = p["A"], p["B"], p["Q"], p["S"]
    N, n, m = B.shape
    zero = np.zeros
    solution = solve_lq(A, B, Q, zero((N, n, m)), S, zero((N + 1, n)), zero((N, m)), p["q0"])
    # P_N = Q_N; K_k = -(S + B^T P B)^-1 B^T P A; P_k = Q + A^T P A + A^T P B K_k
    P = Q[N]
    for k in range(N - 1, -1, -1):
        K = -np.linalg.inv(S[k] + B[k].T @ P @ B[k]) @ B[k].T @ P @ A[k]
        assert_allclose(solution.gain[k], K, rtol=1e-9, atol=1e-12)
        P = Q[k] + A[k].T @ P @ A[k] + A[k].T @ P @ B[k] @ K
        assert_allclose(solution.W[k], P, rtol=1e-9, atol=1e-10)
    assert_allclose(solution.offset, 0.0, atol=1e-12)


# --- DP --------------------------------------------------------------------------------------


def _model() -> LoadSwingModel:
    return LoadSwingModel.from_plant(hummingbird, REFERENCE_SLUNG_LOAD)


def test_dp_meets_the_boundary_conditions_and_ends_swing_free_in_its_model() -> None:
    result = plan_dp(SwingFreeProblem.reference_maneuver(), _model())
    trajectory = fully_sampled(result.trajectory)
    assert trajectory.duration_s == pytest.approx(4.0)
    assert np.allclose(np.diff(trajectory.t_s), 0.02)
    assert_allclose(trajectory.position_ned_m[0], [0, 0, -1.5])
    assert_allclose(trajectory.position_ned_m[-1], [2, 0, -1.5], atol=2e-5)
    assert_allclose(trajectory.velocity_ned_m_s[[0, -1]], 0.0)
    assert_allclose(trajectory.acceleration_ned_m_s2[-1], 0.0)
    assert np.max(np.abs(trajectory.acceleration_ned_m_s2[-2])) < 1e-3  # ramps down to rest
    final = np.array(result.details["final_load_state"][0])
    assert np.max(np.abs(final)) < 1e-5  # load at rest, in the model
    assert result.details["converged"]
    assert 2 <= result.iterations <= 6  # Palunko needs three passes


def test_dp_is_consistent_position_velocity_acceleration() -> None:
    trajectory = fully_sampled(plan_dp(SwingFreeProblem.reference_maneuver(), _model()).trajectory)
    t = trajectory.t_s
    p, v, a = (
        trajectory.position_ned_m,
        trajectory.velocity_ned_m_s,
        trajectory.acceleration_ned_m_s2,
    )
    dt = np.diff(t)[:, None]
    # Piecewise-constant acceleration over each sample period: exact double integrator (the
    # last velocity is set to exactly zero; the terminal penalty left it within 1e-5).
    assert_allclose(v[1:-1], v[:-2] + a[:-2] * dt[:-1], atol=1e-12)
    assert_allclose(v[-2] + a[-2] * dt[-1], 0.0, atol=1e-5)
    assert_allclose(p[1:], p[:-1] + v[:-1] * dt + 0.5 * a[:-1] * dt**2, atol=1e-12)


def test_dp_plans_multiple_waypoints_segment_by_segment() -> None:
    problem = SwingFreeProblem((0, 0, -1.5), ((2, 0, -1.5), (2, 1.5, -2.0), (0, 0, -1.5)), 3.0)
    result = plan_dp(problem, _model())
    trajectory = result.trajectory
    assert trajectory.duration_s == pytest.approx(9.0)
    for i, waypoint in enumerate(problem.waypoints_ned_m, start=1):
        sample = trajectory.sample(3.0 * i - 1e-9)
        assert_allclose(sample.position_ned_m, waypoint, atol=1e-4)
        assert np.max(np.abs(sample.velocity_ned_m_s)) < 1e-3
    for final in result.details["final_load_state"]:
        assert np.max(np.abs(final)) < 1e-4
    assert len(result.details["passes_per_segment"]) == 3


def test_dp_rejects_bad_configuration() -> None:
    with pytest.raises(ValueError, match="dt_s"):
        DPConfig(dt_s=0.0)
    with pytest.raises(ValueError, match="max_passes"):
        DPConfig(max_passes=0)


def test_closed_loop_dp_meets_the_boundary_conditions() -> None:
    tracking = TrackingModel.from_plant(hummingbird, REFERENCE_SLUNG_LOAD)
    problem = SwingFreeProblem((0, 0, -1.5), ((2, 1, -2.0),), 4.0)
    trajectory = fully_sampled(plan_dp_closed_loop(problem, tracking).trajectory)
    assert_allclose(trajectory.position_ned_m[0], [0, 0, -1.5])
    assert_allclose(trajectory.position_ned_m[-1], [2, 1, -2.0], atol=1e-3)
    assert_allclose(trajectory.velocity_ned_m_s[[0, -1]], 0.0)
    assert np.max(np.abs(trajectory.velocity_ned_m_s[-2])) < 5e-3


# --- Taylor polynomials for Nelder-Mead ---------------------------------------------------------


def test_eliminated_parameters_meet_every_boundary_condition() -> None:
    rng = np.random.default_rng(3)
    for _ in range(10):
        sigma = normalized_coefficients(rng.normal(0, 5, 5), ConstraintHandling.ELIMINATE)
        assert len(sigma) == 11  # 10th order
        assert_allclose(boundary_violation(sigma, -1.0, 3.0, 4.0), 0.0, atol=1e-9)


def test_the_start_is_the_quintic_in_both_modes() -> None:
    for handling in ConstraintHandling:
        sigma = normalized_coefficients(initial_parameters(handling), handling)
        assert_allclose(sigma[:6], [0, 0, 0, 10, -15, 6])
        assert_allclose(boundary_violation(sigma, 0.0, 2.0, 4.0), 0.0, atol=1e-12)
        assert backward_speed_integral(sigma, 2.0, 4.0) == 0.0


def test_penalty_sees_broken_boundary_conditions_and_overshoot() -> None:
    sigma = normalized_coefficients(
        initial_parameters(ConstraintHandling.PENALTY), ConstraintHandling.PENALTY
    )
    broken = sigma.copy()
    broken[1] = 0.5  # a start velocity of 0.5 D / T
    violation = boundary_violation(broken, 0.0, 2.0, 4.0)
    assert violation[2] == pytest.approx(2.0 * 0.5 / 4.0)
    overshoot = normalized_coefficients(np.array([60.0, 0, 0, 0, 0]), ConstraintHandling.ELIMINATE)
    assert backward_speed_integral(overshoot, 2.0, 4.0) > 0.0


def test_taylor_coefficients_describe_the_same_polynomial() -> None:
    sigma = normalized_coefficients(
        np.array([1.0, -2.0, 0.5, 0.0, 3.0]), ConstraintHandling.ELIMINATE
    )
    start, distance, T = 0.5, 2.0, 4.0
    f = taylor_coefficients(sigma, start, distance, T)
    t = np.linspace(0, T, 7)
    taylor = sum(f[k] * t**k / math.factorial(k) for k in range(len(f)))
    direct = start + distance * np.polynomial.polynomial.polyval(t / T, sigma)
    assert_allclose(taylor, direct, rtol=1e-12)


def test_bulk_polynomial_sampling_matches_sample() -> None:
    trajectory = cubic_chain([0, 0, -1.5], [[2, 0, -1.5], [2, 1, -1.0]], 3.0, hold_s=1.0)
    t = np.array([-1.0, 0.0, 0.3, 2.999, 3.0, 4.5, 6.0, 6.5, 7.0, 8.0])
    p, v, a = sample_trajectory(trajectory, t)
    for i, ti in enumerate(t):
        s = trajectory.sample(float(ti))
        assert_allclose(p[i], s.position_ned_m, atol=1e-12)
        assert_allclose(v[i], s.velocity_ned_m_s, atol=1e-12)
        assert_allclose(a[i], s.acceleration_ned_m_s2, atol=1e-12)
    assert isinstance(trajectory, PolynomialTrajectory)


@pytest.mark.parametrize("derivatives", ["velocity+acceleration", "velocity", "none"])
def test_bulk_sampled_sampling_matches_sample(derivatives: str) -> None:
    rng = np.random.default_rng(3)
    knots = np.concatenate([[0.0], np.cumsum(rng.uniform(0.05, 0.5, 12))])
    n = len(knots)
    trajectory = SampledTrajectory(
        "s",
        knots,
        rng.normal(size=(n, 3)),
        rng.normal(size=(n, 3)) if derivatives != "none" else None,
        rng.normal(size=(n, 3)) if derivatives == "velocity+acceleration" else None,
    )
    # Before, at and after the ends, on the knots and between them.
    t = np.concatenate([[-1.0, 0.0], knots[1:-1], rng.uniform(0.0, knots[-1], 40), knots[-1:]])
    t = np.concatenate([t, [knots[-1] + 0.7]])
    p, v, a = sample_trajectory(trajectory, t)
    for i, ti in enumerate(t):
        s = trajectory.sample(float(ti))
        assert_allclose(p[i], s.position_ned_m, rtol=0, atol=1e-12)
        assert_allclose(v[i], s.velocity_ned_m_s, rtol=0, atol=1e-12)
        assert_allclose(a[i], s.acceleration_ned_m_s2, rtol=0, atol=1e-12)


def test_problem_validation() -> None:
    with pytest.raises(ValueError, match="segment_duration_s"):
        SwingFreeProblem((0, 0, 0), ((1, 0, 0),), 0.0)
    with pytest.raises(ValueError, match="waypoints"):
        SwingFreeProblem((0, 0, 0), (), 1.0)
    with pytest.raises(ValueError, match="start_ned_m"):
        SwingFreeProblem((0, 0, math.nan), ((1, 0, 0),), 1.0)

"""The generic online LSPI learner on problems whose answer is known in closed form."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.polynomial import chebyshev

from groundstation.learning.lspi import LSPI, EpsilonDecay, QuadraticBasis

pytestmark = pytest.mark.untimed

# Scalar discounted LQ problem: x' = a x + b u, r = -(q x^2 + rho u^2).
A, B, Q, RHO, GAMMA = 0.6, 0.5, 1.0, 0.1, 0.9


def discounted_lq_gain() -> tuple[float, float]:
    """(P, K) of the discounted Riccati equation; the optimal policy is u = -K x and
    Q*(x, u) = -(q x^2 + rho u^2) - gamma P (a x + b u)^2."""
    p = Q
    for _ in range(10_000):
        p_next = Q + GAMMA * A * A * p - (GAMMA * A * B * p) ** 2 / (RHO + GAMMA * B * B * p)
        if abs(p_next - p) < 1e-14:
            break
        p = p_next
    return p, GAMMA * A * B * p / (RHO + GAMMA * B * B * p)


def train_lq(seed: int, steps: int = 1500, forgetting: float = 1.0) -> LSPI:
    learner = LSPI(
        QuadraticBasis([1.0]),
        (-2.0, 2.0),
        degree=2,
        gamma=GAMMA,
        k_theta=7,
        epsilon=EpsilonDecay(1.0, 0.995, 0.05),
        beta=1e-3,
        forgetting=forgetting,
        seed=seed,
    )
    rng = np.random.default_rng(seed + 100)
    x = np.array([1.0])
    for k in range(steps):
        if k % 25 == 0:  # restart the plant now and then, so the states keep covering [-1, 1]
            x = rng.uniform(-1.0, 1.0, 1)
        u = learner.act(x)
        x_next = A * x + B * u
        learner.observe(x, u, -(Q * x[0] ** 2 + RHO * u * u), x_next)
        x = x_next
    return learner


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lspi_learns_the_optimal_lq_policy(seed: int) -> None:
    """With forgetting, the samples of the early (poor) policies fade and policy iteration
    reaches Q* itself: the basis represents it exactly, and |u*| < 2 on the reachable states
    (|x| <= 2), so the bounds never make it non-quadratic."""
    p, gain = discounted_lq_gain()
    learner = train_lq(seed, steps=3000, forgetting=0.99)
    assert learner.improvements == 3000 // 7
    for x in np.linspace(-1.0, 1.0, 9):
        assert learner.greedy(np.array([x])) == pytest.approx(-gain * x, abs=2e-3)
    for x in (-0.8, 0.3):
        for u in (-1.5, 0.0, 0.7):
            q_star = -(Q * x * x + RHO * u * u) - GAMMA * p * (A * x + B * u) ** 2
            assert learner.q_value(np.array([x]), u) == pytest.approx(q_star, rel=1e-3, abs=1e-3)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_seed_algorithm_without_forgetting_gets_close(seed: int) -> None:
    """Algorithm 1 as printed keeps every sample, each scored with the policy of its time, so
    it stays biased by the first policies; it still finds the policy's sign and size."""
    _, gain = discounted_lq_gain()
    learner = train_lq(seed, steps=1500)
    for x in np.linspace(-1.0, 1.0, 9):
        assert learner.greedy(np.array([x])) == pytest.approx(-gain * x, abs=0.2 * abs(x) + 0.02)


def test_greedy_is_the_exact_maximum_over_the_interval() -> None:
    rng = np.random.default_rng(3)
    grid = np.linspace(-1.0, 1.0, 200_001)
    for degree in (1, 2, 3, 4, 6):
        learner = LSPI(lambda x: np.ones(1), (-3.0, 5.0), degree=degree, n_state_features=1)
        for _ in range(40):
            learner.theta = rng.normal(size=degree + 1)
            u = learner.greedy(np.zeros(1))
            best = float(np.max(chebyshev.chebval(grid, learner.theta)))
            assert -3.0 <= u <= 5.0
            assert learner.q_value(np.zeros(1), u) >= best - 1e-9


def test_untrained_policy_holds_the_middle_action() -> None:
    learner = LSPI(QuadraticBasis([1.0, 2.0]), (-1.0, 3.0))
    assert learner.greedy(np.array([0.3, -0.2])) == pytest.approx(1.0)


def test_exploration_decays_exponentially() -> None:
    learner = LSPI(QuadraticBasis([1.0]), (-1.0, 1.0), epsilon=EpsilonDecay(0.8, 0.99, 0.1))
    assert learner.exploration_probability() == pytest.approx(0.8)
    for _ in range(50):
        learner.observe(np.zeros(1), 0.0, 0.0, np.zeros(1))
    assert learner.exploration_probability() == pytest.approx(0.8 * 0.99**50)
    for _ in range(500):
        learner.observe(np.zeros(1), 0.0, 0.0, np.zeros(1))
    assert learner.exploration_probability() == pytest.approx(0.1)


def test_save_load_round_trip(tmp_path: Path) -> None:
    learner = train_lq(5, steps=300)
    path = tmp_path / "lq.npz"
    learner.save(path, metadata={"problem": "scalar lq"})
    restored = LSPI.load(path, QuadraticBasis([1.0]))
    assert restored.metadata == {"problem": "scalar lq"}
    assert restored.hyperparameters() == learner.hyperparameters()
    assert (restored.steps, restored.improvements) == (learner.steps, learner.improvements)
    for name in ("theta", "gamma_matrix", "lambda_matrix", "z"):
        np.testing.assert_array_equal(getattr(restored, name), getattr(learner, name))
    # The restored learner continues exactly as the original would, exploration included.
    x = np.array([0.4])
    for _ in range(30):
        u1, u2 = learner.act(x), restored.act(x)
        assert u1 == u2
        x_next = A * x + B * u1
        learner.observe(x, u1, -(x[0] ** 2), x_next)
        restored.observe(x, u2, -(x[0] ** 2), x_next)
        x = x_next
    np.testing.assert_array_equal(restored.theta, learner.theta)


def test_load_rejects_bad_files(tmp_path: Path) -> None:
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not an npz")
    with pytest.raises(ValueError, match="not a saved LSPI learner"):
        LSPI.load(bad, QuadraticBasis([1.0]))
    learner = train_lq(1, steps=20)
    good = tmp_path / "lq.npz"
    learner.save(good)
    with pytest.raises(ValueError, match="state_basis has 6 functions"):
        LSPI.load(good, QuadraticBasis([1.0, 1.0]))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"action_bounds": (1.0, 1.0)}, "action_bounds"),
        ({"gamma": 1.0}, "gamma"),
        ({"k_theta": 0}, "k_theta"),
        ({"beta": 0.0}, "beta"),
        ({"degree": 0}, "degree"),
        ({"epsilon": 1.5}, "epsilon.initial"),
    ],
)
def test_bad_hyperparameters_are_named(kwargs: dict[str, object], message: str) -> None:
    arguments: dict[str, Any] = {"action_bounds": (-1.0, 1.0), **kwargs}  # bad types too
    with pytest.raises(ValueError, match=message):
        LSPI(QuadraticBasis([1.0]), **arguments)


def test_observe_rejects_bad_samples() -> None:
    learner = LSPI(QuadraticBasis([1.0]), (-1.0, 1.0))
    with pytest.raises(ValueError, match="outside action_bounds"):
        learner.observe(np.zeros(1), 2.0, 0.0, np.zeros(1))
    with pytest.raises(ValueError, match="finite"):
        learner.observe(np.zeros(1), 0.0, math.nan, np.zeros(1))
    with pytest.raises(ValueError, match="not finite"):
        learner.observe(np.array([math.inf]), 0.0, 0.0, np.zeros(1))
    assert learner.steps == 0

"""Coupling by index lists (``QuadraticBasis.symmetric_coupling``): the features are the LQ
ones without those odd in (state, action), the greedy action follows, and save/load keeps it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from groundstation.learning.lspi import LSPI, QuadraticBasis

pytestmark = pytest.mark.untimed

SCALES = (0.5, 2.0, 1.0)


def _pair(seed: int = 3) -> tuple[LSPI, LSPI]:
    basis = QuadraticBasis(SCALES)
    rng = np.random.default_rng(seed)
    lq = LSPI(basis, (-2.0, 2.0), coupling=basis.lq_coupling(2), seed=1)
    symmetric = LSPI(basis, (-2.0, 2.0), coupling=basis.symmetric_coupling(2), seed=1)
    symmetric.theta = rng.normal(size=symmetric.n_features)
    # The same Q-function in the LQ layout: zeros on the odd terms.
    lq.theta = np.zeros(lq.n_features)
    d = basis.dimension
    products = basis.size - 1 - d
    lq.theta[0] = symmetric.theta[0]
    lq.theta[1 + d : basis.size] = symmetric.theta[1 : 1 + products]
    lq.theta[basis.size + 1 : basis.size + 1 + d] = symmetric.theta[1 + products : 1 + products + d]
    lq.theta[-1] = symmetric.theta[-1]
    return lq, symmetric


def test_symmetric_coupling_keeps_the_even_terms() -> None:
    basis = QuadraticBasis(SCALES)
    assert basis.symmetric_coupling(2) == ((0, 4, 5, 6, 7, 8, 9), (1, 2, 3), (0,))
    lq, symmetric = _pair()
    assert symmetric.n_features == lq.n_features - 1 - basis.dimension
    rng = np.random.default_rng(0)
    for _ in range(20):
        x = rng.normal(size=3) * SCALES
        u = float(rng.uniform(-2.0, 2.0))
        assert symmetric.q_value(x, u) == pytest.approx(lq.q_value(x, u), abs=1e-12)
        assert symmetric.greedy(x) == pytest.approx(lq.greedy(x), abs=1e-12)
        # Even: Q(-x, -u) = Q(x, u), so the greedy action is odd.
        assert symmetric.q_value(-x, -u) == pytest.approx(symmetric.q_value(x, u), abs=1e-12)
        assert symmetric.greedy(-x) == pytest.approx(-symmetric.greedy(x), abs=1e-9)


def test_index_coupling_survives_save_and_load(tmp_path: Path) -> None:
    _, learner = _pair()
    learner.observe(np.array([0.1, -0.2, 0.3]), 0.5, -1.0, np.array([0.0, 0.1, 0.2]))
    learner.save(tmp_path / "s.npz")
    loaded = LSPI.load(tmp_path / "s.npz", QuadraticBasis(SCALES))
    assert loaded.coupling == learner.coupling
    np.testing.assert_array_equal(loaded.theta, learner.theta)
    x = np.array([0.3, 0.4, -0.5])
    assert loaded.greedy(x) == learner.greedy(x)


@pytest.mark.parametrize(
    "coupling",
    [((0, 1), (1, 1), (0,)), ((0, 10), (1,), (0,)), ((), (1,), (0,)), ((0,), (1,))],
)
def test_bad_index_coupling_is_refused(coupling: tuple[tuple[int, ...], ...]) -> None:
    with pytest.raises(ValueError, match="coupling"):
        LSPI(QuadraticBasis(SCALES), (-1.0, 1.0), coupling=coupling)

"""The consensus term of eq. 7.4 and the follower's stop rules, on their own (no I/O)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest
from numpy.testing import assert_allclose

from vehicle.consensus import (
    ConsensusFollower,
    ConsensusGains,
    NeighbourState,
    consensus_term,
    shift_trajectory,
)
from vehicle.interface import (
    ConsensusNeighbour,
    ConsensusPlan,
    PolynomialTrajectory,
    SampledTrajectory,
    Telemetry,
    VehicleMode,
)

pytestmark = pytest.mark.untimed

GAINS = ConsensusGains(2.4, 1.2, 1.0)


def neighbour(
    p: Sequence[float] | np.ndarray,
    v: Sequence[float] | np.ndarray,
    d: Sequence[float] | np.ndarray = (0.0, 0.0, 0.0),
    w: float = 1.0,
) -> NeighbourState:
    return NeighbourState(np.array(p, float), np.array(v, float), np.array(d, float), w)


def test_term_is_eq_7_4_with_sgn_per_axis() -> None:
    # Neighbour ahead in north, behind in east, level in down; faster in north only.
    term = consensus_term(
        np.zeros(3), np.zeros(3), np.zeros(3), [neighbour((0.3, -0.2, 0.0), (0.5, 0, 0))], GAINS
    )
    assert_allclose(term, [2.4 + 1.2, -2.4, 0.0])


def test_formation_offsets_cancel_in_the_error() -> None:
    # Follower at its slot (offset east 2 m) relative to a neighbour at its own slot (east 4 m).
    term = consensus_term(
        np.array([1.0, 2.0, -1.5]),
        np.zeros(3),
        np.array([0.0, 2.0, 0.0]),
        [neighbour((1.0, 4.0, -1.5), (0, 0, 0), d=(0.0, 4.0, 0.0))],
        GAINS,
    )
    assert_allclose(term, np.zeros(3))


def test_weights_normalize_the_leader_and_neighbour_terms() -> None:
    # a_ij = 1 pulls +north, b_i = 3 (leader) pulls -north: (1 * 2.4 - 3 * 2.4) / 4.
    term = consensus_term(
        np.zeros(3),
        np.zeros(3),
        np.zeros(3),
        [neighbour((1, 0, 0), (0, 0, 0), w=1.0), neighbour((-1, 0, 0), (0, 0, 0), w=3.0)],
        GAINS,
    )
    assert_allclose(term, [(2.4 - 3 * 2.4) / 4, 0.0, 0.0])


def test_boundary_layer_is_linear_inside_and_binary_outside() -> None:
    gains = ConsensusGains(2.4, 1.2, 1.0, boundary_position_m=0.1, boundary_velocity_m_s=0.2)
    inside = consensus_term(
        np.zeros(3), np.zeros(3), np.zeros(3), [neighbour((0.05, 0, 0), (0.1, 0, 0))], gains
    )
    assert_allclose(inside, [2.4 * 0.5 + 1.2 * 0.5, 0.0, 0.0])
    outside = consensus_term(
        np.zeros(3), np.zeros(3), np.zeros(3), [neighbour((0.5, 0, 0), (-1.0, 0, 0))], gains
    )
    assert_allclose(outside, [2.4 - 1.2, 0.0, 0.0])


def test_binary_law_synchronizes_a_double_integrator_chain_in_finite_time() -> None:
    """Leader accelerates within a_max; follower 1 listens to it, follower 2 to follower 1. With
    Palunko's conditions the chain synchronizes; with the boundary layer it stays within it."""
    for gains, tolerance in (
        (GAINS, 0.02),
        (ConsensusGains(2.4, 1.2, 1.0, boundary_position_m=0.05, boundary_velocity_m_s=0.1), 0.06),
    ):
        dt = 0.002
        leader_p, leader_v = np.zeros(3), np.zeros(3)
        p = [np.array([0.5, -0.4, 0.2]), np.array([-0.3, 0.6, -0.2])]
        v = [np.zeros(3), np.zeros(3)]
        errors = []
        for k in range(3500):
            t = k * dt
            leader_a = np.array([math.sin(t), 0.8 * math.cos(0.5 * t), 0.0])  # |a| <= 1
            kappa1 = consensus_term(p[0], v[0], np.zeros(3), [neighbour(leader_p, leader_v)], gains)
            kappa2 = consensus_term(p[1], v[1], np.zeros(3), [neighbour(p[0], v[0])], gains)
            for i, kappa in enumerate((kappa1, kappa2)):
                v[i] = v[i] + kappa * dt
                p[i] = p[i] + v[i] * dt
            leader_v = leader_v + leader_a * dt
            leader_p = leader_p + leader_v * dt
            errors.append(max(np.linalg.norm(p[0] - leader_p), np.linalg.norm(p[1] - leader_p)))
        assert errors[0] > 0.5
        assert max(errors[2500:]) < tolerance, (gains, max(errors[2500:]))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        (dict(s1_m_s2=2.0, s2_m_s2=1.2, leader_max_acceleration_m_s2=1.0), "s1_m_s2"),
        (dict(s1_m_s2=5.0, s2_m_s2=0.9, leader_max_acceleration_m_s2=1.0), "s2_m_s2"),
        (dict(s1_m_s2=math.nan, s2_m_s2=1.2, leader_max_acceleration_m_s2=1.0), "s1_m_s2"),
        (
            dict(s1_m_s2=3, s2_m_s2=1.2, leader_max_acceleration_m_s2=1, boundary_position_m=-1),
            "boundary_position_m",
        ),
    ],
)
def test_gains_enforce_palunkos_conditions(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        ConsensusGains(**kwargs)


def test_term_refuses_bad_input() -> None:
    with pytest.raises(ValueError, match="weights"):
        consensus_term(
            np.zeros(3), np.zeros(3), np.zeros(3), [neighbour((1, 0, 0), (0, 0, 0), w=0)], GAINS
        )
    with pytest.raises(ValueError, match="not finite"):
        consensus_term(
            np.zeros(3), np.zeros(3), np.zeros(3), [neighbour((math.nan, 0, 0), (0, 0, 0))], GAINS
        )


def _line(start: float = 0.0) -> SampledTrajectory:
    t = np.linspace(0.0, 4.0, 41)
    position = np.zeros((41, 3))
    position[:, 0] = start + 0.5 * t
    velocity = np.zeros((41, 3))
    velocity[:, 0] = 0.5
    return SampledTrajectory("line", t, position, velocity)


def test_shift_trajectory_moves_sampled_and_polynomial_alike() -> None:
    shifted = shift_trajectory(_line(), (0.0, 2.0, -1.0), "slot")
    assert_allclose(shifted.sample(1.3).position_ned_m, [0.65, 2.0, -1.0])
    polynomial = PolynomialTrajectory(
        "p", np.array([0.0, 2.0]), np.array([[[1, 1], [0, 0], [0, 0]]])
    )
    moved = shift_trajectory(polynomial, (0.0, 2.0, -1.0), "slot")
    assert_allclose(moved.sample(1.0).position_ned_m, [2.0, 2.0, -1.0])
    assert moved.trajectory_id == "slot"


def _plan(**overrides: Any) -> ConsensusPlan:
    values: dict[str, Any] = dict(
        consensus_id="c",
        vehicle_id=3,
        offset_ned_m=(0.0, 4.0, 0.0),
        leader_id=1,
        leader_weight=0.0,
        neighbours=(ConsensusNeighbour(2, 1.0, (0.0, 2.0, 0.0)),),
        s1_m_s2=2.4,
        s2_m_s2=1.2,
        leader_max_acceleration_m_s2=1.0,
        boundary_position_m=0.1,
        boundary_velocity_m_s=0.2,
        leader_trajectory=_line(),
        start_unix_s=1000.0,
        stale_after_s=0.5,
    )
    values.update(overrides)
    return ConsensusPlan(**values)


def _telemetry(
    vehicle_id: int,
    position: Sequence[float],
    mode: VehicleMode = VehicleMode.TRACKING,
    sample_unix_s: float = 1000.0,
) -> Telemetry:
    nan2 = (math.nan, math.nan)
    north, east, down = position
    return Telemetry(
        vehicle_id, 1, 0.0, sample_unix_s, (north, east, down), (0.5, 0.0, 0.0), (1.0, 0, 0, 0),
        (0, 0, 0), nan2, nan2, (math.nan,) * 3, (math.nan,) * 3, True, mode, 0, False, True,
        math.nan, math.nan,
    )  # fmt: skip


def test_follower_extrapolates_the_neighbour_to_its_own_sample_time() -> None:
    follower = ConsensusFollower(_plan(), accepted_unix_s=999.0)
    # Neighbour sampled 40 ms before the follower's own sample, moving 0.5 m/s north: without
    # carrying it forward this reads as 2 cm of error (inside the boundary layer: 0.48 m/s^2).
    follower.table.record(_telemetry(2, (0.0, 2.0, -1.5), sample_unix_s=999.96), 5.0)
    term = follower.term(np.array([0.02, 4.0, -1.5]), np.array([0.5, 0.0, 0.0]), 1000.0)
    assert_allclose(term, np.zeros(3), atol=1e-9)


def test_stale_neighbour_stops_the_follower_where_it_is() -> None:
    follower = ConsensusFollower(_plan(), accepted_unix_s=999.0)
    here = np.array([0.1, 4.0, -1.5])
    assert follower.stop_decision(10.0, 1001.0, here) is not None  # nothing received yet
    follower.table.record(_telemetry(2, (0.1, 2.0, -1.5)), 10.0)
    assert follower.stop_decision(10.4, 1001.0, here) is None
    decision = follower.stop_decision(10.6, 1001.0, here)
    assert decision is not None and decision.stale
    assert "2 (0.60 s old)" in decision.reason
    assert_allclose(decision.hold_point_ned_m, here)


def test_neighbour_that_stops_tracking_is_followed_into_its_hold() -> None:
    follower = ConsensusFollower(_plan(), accepted_unix_s=999.0)
    here = np.array([0.5, 4.1, -1.5])
    follower.table.record(_telemetry(2, (0.7, 2.0, -1.4), mode=VehicleMode.HOVER), 10.0)
    # Within the grace after the start a parent still hovering is not a stop.
    assert follower.stop_decision(10.1, 1000.2, here) is None
    decision = follower.stop_decision(10.1, 1001.0, here)
    assert decision is not None and not decision.stale
    assert_allclose(decision.hold_point_ned_m, [0.7, 4.0, -1.4])  # its slot next to the parent
    # At the end of the trajectory every vehicle hovers: not a stop.
    assert follower.stop_decision(10.1, 1000.0 + 3.9, here) is None


def test_neighbour_table_rejects_malformed_and_misattributed_samples() -> None:
    follower = ConsensusFollower(_plan(), accepted_unix_s=999.0)
    table = follower.table
    good = _telemetry(2, (0.0, 2.0, -1.5)).encode()
    assert table.record_payload(2, good, 1.0)
    assert not table.record_payload(3, good, 1.1)  # vehicle 2's sample on vehicle 3's key
    assert not table.record_payload(2, b"LL\x01\x01garbage", 1.2)
    assert not table.record_payload(2, good[:-3], 1.3)
    assert table.rejected == 3
    latest = table.latest(2)
    assert latest is not None and latest.received_monotonic_s == 1.0

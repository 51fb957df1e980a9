"""The shared payload's swing-free move (``planning.payload_shaping``) and the in-process fleet
with the followers' consensus term (``planning.payload_plant.RingConsensus``)."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest

from groundstation.mission import load_mission
from groundstation.planning.cubic import cubic_chain
from groundstation.planning.evaluate import evaluate_log, limits_violation
from groundstation.planning.payload_plant import LEADER, VIRTUAL, RingConsensus
from groundstation.planning.payload_shaping import (
    SHAPES,
    PayloadShapingConfig,
    plan_shared_payload_move,
    shape,
)
from groundstation.planning.swing import SwingFreeProblem
from groundstation.runner import ring_consensus, shared_payload_plant

pytestmark = pytest.mark.untimed


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_shape_is_rest_to_rest(seed: int) -> None:
    parameters = np.random.default_rng(seed).normal(0.0, 50.0, SHAPES)
    sigma = shape(parameters)
    # Exact in exact arithmetic; the monomial form of a degree-15 polynomial loses ~1e-8.
    for s, position in ((0.0, 0.0), (1.0, 1.0)):
        assert sigma(s) == pytest.approx(position, abs=1e-6)
        assert sigma.deriv(1)(s) == pytest.approx(0.0, abs=1e-5)
        assert sigma.deriv(2)(s) == pytest.approx(0.0, abs=1e-4)


def test_ring_consensus_is_the_boundary_layer_law_of_the_tree() -> None:
    consensus = RingConsensus(
        parents=(-1, 0, 1),
        s1_m_s2=2.4,
        s2_m_s2=1.2,
        boundary_position_m=3.0,
        boundary_velocity_m_s=4.0,
        max_acceleration_m_s2=5.0,
    )
    offsets = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0]])
    positions = offsets.copy()
    positions[0, 0] += 0.3  # the leader 0.3 m ahead of its slot
    positions[2, 1] += 9.0  # vehicle 2 far off: saturated
    velocities = np.zeros((3, 3))
    velocities[1, 2] = 0.4  # vehicle 1 sinking at 0.4 m/s
    kappa = consensus.terms(positions, velocities, positions, velocities, offsets)
    np.testing.assert_allclose(kappa[0], 0.0)
    np.testing.assert_allclose(kappa[1], [2.4 * 0.3 / 3.0, 0.0, 1.2 * -0.4 / 4.0])
    np.testing.assert_allclose(kappa[2], [0.0, -2.4, 1.2 * 0.4 / 4.0])
    with pytest.raises(ValueError, match="exactly one leader"):
        dataclasses.replace(consensus, parents=(-1, -1, 1))
    with pytest.raises(ValueError, match="other slots"):
        dataclasses.replace(consensus, parents=(-1, 1, 1))


def test_ring_consensus_after_a_virtual_leader_follows_the_leader_state() -> None:
    consensus = RingConsensus(
        parents=(VIRTUAL, VIRTUAL, 1),
        s1_m_s2=2.4,
        s2_m_s2=1.2,
        boundary_position_m=3.0,
        boundary_velocity_m_s=4.0,
        max_acceleration_m_s2=5.0,
    )
    offsets = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [-1.0, 0.0, 0.0]])
    positions = offsets.copy()
    positions[0, 0] -= 0.3  # slot 0 0.3 m behind its slot around the leader
    velocities = np.zeros((3, 3))
    leader = (np.array([0.0, 0.0, 0.0]), np.array([0.8, 0.0, 0.0]))
    kappa = consensus.terms(positions, velocities, positions, velocities, offsets, leader)
    np.testing.assert_allclose(kappa[0], [2.4 * 0.3 / 3.0 + 1.2 * 0.8 / 4.0, 0.0, 0.0])
    np.testing.assert_allclose(kappa[1], [1.2 * 0.8 / 4.0, 0.0, 0.0])
    np.testing.assert_allclose(kappa[2], 0.0)  # its parent, slot 1, is where it should be
    with pytest.raises(ValueError, match="leader_state"):
        consensus.terms(positions, velocities, positions, velocities, offsets)
    with pytest.raises(ValueError, match="no slot as leader"):
        dataclasses.replace(consensus, parents=(VIRTUAL, LEADER, 1))
    with pytest.raises(ValueError, match="cycle"):
        dataclasses.replace(consensus, parents=(VIRTUAL, 2, 1))


def test_the_mission_plant_flies_the_missions_consensus() -> None:
    mission = load_mission("consensus-payload")
    consensus = ring_consensus(mission)
    assert consensus is not None
    assert consensus.parents == (VIRTUAL,) * 4  # every vehicle follows the virtual leader
    spec = mission.consensus
    assert spec is not None
    assert consensus.boundary_position_m == spec.boundary_position_m
    assert spec is not None and spec.virtual
    # The gain conditions hold for the plan's peak (0.8 x the acceleration limit).
    peak = 0.8 * mission.limits.max_acceleration_m_s2
    assert spec.leader_max_acceleration_m_s2 >= peak
    assert spec.s2_m_s2 > peak and spec.s1_m_s2 > spec.s2_m_s2 + peak


def test_the_planned_move_stays_in_the_limits_and_stills_the_payload() -> None:
    mission = load_mission("consensus-payload")
    plant = shared_payload_plant(mission)
    start = np.array([0.0, 0.0, -mission.trajectory.altitude_m])
    goal = start + np.array(mission.trajectory.waypoints_ned_m[0])
    problem = SwingFreeProblem(tuple(start), (tuple(goal),), mission.trajectory.segment_duration_s)
    config = PayloadShapingConfig(max_rollouts=40)  # four linearizations, a short polish
    result = plan_shared_payload_move(problem, plant, mission.limits, "test", config)
    assert result.rollouts <= 40
    # Held under 0.8 x the limits on the planner's grid (201 points), a hair over between them.
    bounded = dataclasses.replace(
        mission.limits,
        max_speed_m_s=0.81 * mission.limits.max_speed_m_s,
        max_acceleration_m_s2=0.81 * mission.limits.max_acceleration_m_s2,
    )
    assert limits_violation(result.trajectory, bounded) is None
    end = result.trajectory.sample(result.trajectory.duration_s)
    np.testing.assert_allclose(end.position_ned_m, goal, atol=1e-5)
    np.testing.assert_allclose(end.velocity_ned_m_s, 0.0, atol=1e-5)
    cubic = cubic_chain(start, goal[None], mission.trajectory.segment_duration_s)
    cubic_log, planned_log = plant.evaluate([cubic, result.trajectory], hold_s=5.0)
    cubic_swing = evaluate_log(cubic_log).residual_swing_deg
    planned_swing = evaluate_log(planned_log).residual_swing_deg
    assert cubic_swing > 1.0
    # The full budget (150 flights) reaches ~0.028 of the cubic; 40 must already be near it.
    assert planned_swing < 0.08 * cubic_swing


def test_a_move_the_limits_cannot_allow_is_refused() -> None:
    mission = load_mission("consensus-payload")
    problem = SwingFreeProblem((0.0, 0.0, -2.8), ((20.0, 0.0, -2.8),), 4.0)
    with pytest.raises(ValueError, match=r"lengthen trajectory\.segment_duration_s"):
        plan_shared_payload_move(problem, shared_payload_plant(mission), mission.limits, "x")


def test_the_cubic_baseline_mission_differs_only_in_the_method() -> None:
    import tomllib
    from importlib import resources

    def read(name: str) -> dict[str, Any]:
        path = resources.files("groundstation") / f"config/missions/{name}.toml"
        return tomllib.loads(path.read_text())

    planned, baseline = read("consensus-payload"), read("consensus-payload-cubic")
    assert planned["trajectory"]["method"] == "nelder-mead"
    assert baseline["trajectory"]["method"] == "cubic"
    for data in (planned, baseline):
        for key in ("name", "description"):
            data.pop(key)
        data["trajectory"].pop("method")
    assert planned == baseline
    assert load_mission("consensus-payload-cubic").plant.payload_ring_radius_m == 1.2

"""Swing-free planners flown on the full in-process plant (quadrotor + slung load + PX4-like
cascade), and the model-free planner against the ``Plant`` protocol."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest

from groundstation.planning.cubic import cubic_chain
from groundstation.planning.dp import plan_dp, plan_dp_closed_loop
from groundstation.planning.evaluate import (
    FlightLog,
    InProcessPlant,
    evaluate_log,
    fly_and_evaluate,
    residual_swing_deg,
    sample_trajectory,
)
from groundstation.planning.nelder_mead import NelderMeadConfig, plan_nelder_mead
from groundstation.planning.shaping import ShaperKind, plan_shaped
from groundstation.planning.swing import (
    TRACK_ANGLE,
    TRACK_NX,
    TRACK_TILT,
    LoadSwingModel,
    PlanResult,
    SwingFreeProblem,
    TrackingModel,
)
from sim_link.autopilot import controller as ctl
from sim_link.autopilot.vehicle_sim import trajectory_setpoints
from sim_link.physics.params import REFERENCE_SLUNG_LOAD, hummingbird
from vehicle.interface import Trajectory

pytestmark = pytest.mark.untimed

PROBLEM = SwingFreeProblem.reference_maneuver()


@pytest.fixture(scope="module")
def plant() -> InProcessPlant:
    return InProcessPlant(hummingbird, REFERENCE_SLUNG_LOAD)


@pytest.fixture(scope="module")
def cubic() -> Trajectory:
    points = PROBLEM.points()
    return cubic_chain(points[0], points[1:], PROBLEM.segment_duration_s)


def test_theta_swings_back_under_north_acceleration_as_the_model_says(
    plant: InProcessPlant, cubic: Trajectory
) -> None:
    t = np.arange(0.0, 1.0, plant.sample_period_s)
    position, velocity, acceleration = sample_trajectory(cubic, t)
    references = trajectory_setpoints(position, velocity, acceleration)[None].copy()
    log = plant.rollout.fly(references, plant.rollout.initial_states(1, position[0]))[0]
    cable = log[:, ctl.LOG_LOAD_POS : ctl.LOG_LOAD_POS + 3] - log[:, ctl.LOG_POS : ctl.LOG_POS + 3]
    theta_world = np.arctan2(cable[:, 0], cable[:, 2])  # e = [sin theta, 0, cos theta]
    assert theta_world[int(0.5 / plant.sample_period_s)] < -math.radians(2.0)
    model = LoadSwingModel(cable_length_m=0.6)
    assert model.load_accelerations(np.zeros(4), acceleration[5])[1] < 0.0


def test_tracking_model_predicts_the_plant_load_angle(
    plant: InProcessPlant, cubic: Trajectory
) -> None:
    """The linear closed-loop model (load angle + thrust tilt, as the plant measures) against
    the plant flying the cubic: within 0.25 degree over move and hold."""
    (log,) = plant.evaluate([cubic], hold_s=5.0)
    tracking = TrackingModel.from_plant(hummingbird, REFERENCE_SLUNG_LOAD)
    phi, gamma = tracking.discrete(plant.sample_period_s)
    t_ref = log.t_s[:-1]
    position, velocity, acceleration = sample_trajectory(cubic, t_ref)
    x = np.zeros(TRACK_NX)
    predicted = [0.0]
    for k in range(len(t_ref)):
        x = phi @ (x) + gamma @ np.array([position[k, 0], velocity[k, 0], acceleration[k, 0]])
        predicted.append(x[TRACK_ANGLE] + x[TRACK_TILT])
    error = np.degrees(np.abs(np.array(predicted) - log.load_angles_rad[:, 1]))
    assert np.max(error) < 0.25
    assert np.degrees(np.max(np.abs(log.load_angles_rad[:, 1]))) > 4.0  # a real swing


@pytest.fixture(scope="module")
def flown(plant: InProcessPlant, cubic: Trajectory) -> dict[str, tuple[float, PlanResult | None]]:
    model = LoadSwingModel.from_plant(hummingbird, REFERENCE_SLUNG_LOAD)
    tracking = TrackingModel.from_plant(hummingbird, REFERENCE_SLUNG_LOAD)
    results = {
        "zv": plan_shaped(PROBLEM, model, ShaperKind.ZV),
        "zvd": plan_shaped(PROBLEM, model, ShaperKind.ZVD),
        "dp": plan_dp(PROBLEM, model),
        "dp-closed-loop": plan_dp_closed_loop(PROBLEM, tracking),
        "nelder-mead": plan_nelder_mead(PROBLEM, plant, NelderMeadConfig(max_rollouts=300)),
    }
    names = ["cubic", *results]
    trajectories = [cubic, *(r.trajectory for r in results.values())]
    evaluations, _ = fly_and_evaluate(trajectories, plant)
    return {
        name: (e.residual_swing_deg, results.get(name))
        for name, e in zip(names, evaluations, strict=True)
    }


@pytest.mark.parametrize("method", ["zv", "zvd", "dp", "dp-closed-loop", "nelder-mead"])
def test_each_method_beats_the_cubic_on_the_plant(
    flown: dict[str, tuple[float, PlanResult | None]], method: str
) -> None:
    cubic_residual = flown["cubic"][0]
    assert cubic_residual > 4.0  # the cubic really leaves the load swinging (Palunko: ~6 deg)
    assert flown[method][0] < 0.5 * cubic_residual


def test_targets_of_the_closed_loop_dp_and_nelder_mead(
    flown: dict[str, tuple[float, PlanResult | None]],
) -> None:
    cubic_residual = flown["cubic"][0]
    assert flown["dp-closed-loop"][0] <= 0.05 * cubic_residual
    residual, result = flown["nelder-mead"]
    assert residual <= 0.05 * cubic_residual
    assert result is not None and result.rollouts <= 300


def test_planned_trajectories_end_where_they_should(
    flown: dict[str, tuple[float, PlanResult | None]],
) -> None:
    for name, (_, result) in flown.items():
        if result is None:
            continue
        trajectory = result.trajectory
        start, end = trajectory.sample(0.0), trajectory.sample(trajectory.duration_s - 1e-9)
        np.testing.assert_allclose(start.position_ned_m, [0, 0, -1.5], atol=1e-9, err_msg=name)
        np.testing.assert_allclose(end.position_ned_m, [2, 0, -1.5], atol=1e-3, err_msg=name)
        assert np.max(np.abs(end.velocity_ned_m_s)) < 0.01, name


class PendulumPlant:
    """A stand-in plant for the protocol: the kinematic load model driven by the reference's
    acceleration. Records the batch sizes it is asked to fly."""

    def __init__(self, sample_period_s: float = 0.02) -> None:
        self.model = LoadSwingModel(cable_length_m=0.6, mass_ratio=0.2)
        self.dt = sample_period_s
        self.batches: list[int] = []

    def evaluate(self, trajectories: Sequence[Trajectory], hold_s: float) -> list[FlightLog]:
        self.batches.append(len(trajectories))
        logs = []
        for trajectory in trajectories:
            t = np.arange(0.0, trajectory.duration_s + hold_s + 1e-9, self.dt)
            position, _, acceleration = sample_trajectory(trajectory, t)
            state = (0.0, 0.0, 0.0, 0.0)
            states = [state]
            for a in acceleration[:-1]:
                state = self.model.load_step_scalar(state, tuple(a), self.dt)
                states.append(state)
            load = np.array(states)
            logs.append(
                FlightLog(
                    trajectory.trajectory_id,
                    t,
                    trajectory.duration_s,
                    position,
                    position,
                    np.zeros_like(position),
                    load[:, :2],
                    load[:, 2:],
                )
            )
        return logs


def test_nelder_mead_learns_on_any_plant_within_its_budget() -> None:
    plant = PendulumPlant()
    result = plan_nelder_mead(PROBLEM, plant, NelderMeadConfig(max_rollouts=60))
    assert plant.batches[0] == 6  # the initial simplex (5 parameters + 1) in one batch
    assert sum(plant.batches) == result.rollouts <= 60
    assert result.details["best_value_deg2"][0] < 0.1 * result.details["initial_value_deg2"][0]
    end = result.trajectory.sample(4.0 - 1e-9)
    np.testing.assert_allclose(end.position_ned_m, [2, 0, -1.5], atol=1e-9)
    assert np.max(np.abs(end.velocity_ned_m_s)) < 1e-6


def test_residual_window_and_evaluation() -> None:
    t = np.arange(0.0, 10.0 + 1e-9, 0.02)
    angles = np.zeros((len(t), 2))
    angles[t <= 4.0, 1] = 0.5  # big swing during the move does not count
    angles[(t > 6.0) & (t < 6.1), 0] = -math.radians(1.5)
    angles[t > 9.5, 1] = math.radians(3.0)  # after the 5 s window: does not count
    position = np.zeros((len(t), 3))
    log = FlightLog("x", t, 4.0, position, position, position, angles, np.zeros_like(angles))
    assert residual_swing_deg(log) == pytest.approx(1.5)
    evaluation = evaluate_log(log)
    assert evaluation.max_swing_deg == pytest.approx(math.degrees(0.5))
    assert evaluation.tracking_rms_m == 0.0
    short = FlightLog("x", t[:300], 4.0, *(position[:300],) * 3, angles[:300], angles[:300])
    with pytest.raises(ValueError, match="window"):
        residual_swing_deg(short)


def test_in_process_plant_flies_trajectories_of_different_lengths(
    plant: InProcessPlant, cubic: Trajectory
) -> None:
    longer = cubic_chain([1, 1, -2], [[1, 2, -2]], 6.0)
    before = plant.rollouts
    logs = plant.evaluate([cubic, longer], hold_s=1.0)
    assert plant.rollouts == before + 2
    assert logs[0].move_end_s == 4.0 and logs[1].move_end_s == 6.0
    assert logs[0].t_s[-1] >= 7.0
    np.testing.assert_allclose(logs[1].position_ned_m[0], [1, 1, -2])
    np.testing.assert_allclose(logs[1].position_ned_m[-1], [1, 2, -2], atol=0.02)

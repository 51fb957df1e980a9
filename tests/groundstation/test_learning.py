"""The load-tracking learners on the in-process plant, their CLI, and learned trajectories in
missions."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from groundstation.learning.agent import (
    AgentConfig,
    LoadTrackingAgent,
    PlantEnvironment,
    axis_states,
    run_agent,
)
from groundstation.learning.cli_learn import add_learn_parser
from groundstation.learning.flown import load_trajectory_file
from groundstation.learning.lspi import LSPI, EpsilonDecay, QuadraticBasis
from groundstation.learning.references import ReferenceKind, make_reference
from groundstation.mission import MissionError, load_mission
from groundstation.runner import plan
from tests.helpers import fully_sampled

pytestmark = pytest.mark.untimed

CENTER = (0.0, 0.0, -0.9)  # the load under the vehicle hovering at 1.5 m on 0.6 m


def run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="loadlift")
    add_learn_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return int(args.handler(args))


def last_json(capsys: pytest.CaptureFixture[str]) -> dict[str, Any]:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_references_are_consistent() -> None:
    for kind in ReferenceKind:
        reference = make_reference(kind, CENTER)
        t = np.linspace(0.0, reference.period_s, 101)
        samples = [reference.sample(ti) for ti in t]
        position = np.array([s[0] for s in samples])
        velocity = np.array([s[1] for s in samples])
        np.testing.assert_allclose(position[0], CENTER)
        np.testing.assert_allclose(position[-1], CENTER, atol=1e-12)  # periodic
        numeric = np.gradient(position, t, axis=0)
        np.testing.assert_allclose(numeric[1:-1], velocity[1:-1], atol=2e-3)
        assert np.all(position[:, 2] == CENTER[2])


def test_agent_state_and_reward_on_the_plant() -> None:
    """At hover the load hangs still under the vehicle: the swing and its rate are zero and
    the error is the reference's offset."""
    environment = PlantEnvironment(step_s=0.02)
    observation = environment.reset()
    reference = make_reference("line", CENTER)
    states, _, _ = axis_states(observation, reference, 0.0, np.zeros(2))
    np.testing.assert_allclose(states[:, 0], 0.0, atol=1e-9)  # starts on the reference
    np.testing.assert_allclose(states[:, 2:4], 0.0, atol=1e-9)
    assert states[0, 4] == pytest.approx(0.5 / np.sqrt(2) * 2 * np.pi / 8.0)
    after = environment.step(np.array([0.5, 0.0]), np.array([2.0, 0.0]))
    assert after.t_s == pytest.approx(0.02)
    assert after.velocity_ned_m_s[0] > 0.0  # it answers the north command
    assert abs(after.velocity_ned_m_s[1]) < 1e-3


def test_agent_improves_the_load_tracking_on_the_plant() -> None:
    """Online learning on the full plant: after 800 steps (40 s at 20 Hz) the greedy policy
    tracks the line better than the policy it started from (h_0 of ``initial_theta``). Not
    every seed does this well within 800 steps (see docs/learning.md); this one is the CLI's
    ``--seed 1``. The naive first policy (steer towards the error only), all the LQ terms and
    exploration from 1, without the previous action in the state: the agent's first defaults.
    (With the previous action in the state, as the defaults have, this naive start ends
    worse within 800 steps: 1.3-1.5 of h_0's error on seeds 0-2.)"""
    config = AgentConfig(
        initial_feedforward=0.0,
        initial_acceleration_feedforward=0.0,
        symmetric_basis=False,
        epsilon=EpsilonDecay(1.0, 0.995, 0.05),
        action_in_state=False,
    )
    environment = PlantEnvironment(step_s=config.step_s)
    reference = make_reference("line", CENTER)
    agent = LoadTrackingAgent(config, seed=1)
    before = run_agent(environment, reference, agent, 400, learn=False).load_rms_error_m(1.0)
    run_agent(environment, reference, agent, 800)
    after = run_agent(environment, reference, agent, 400, learn=False).load_rms_error_m(1.0)
    assert after < 0.5 * before, (before, after)


def test_agent_improves_on_the_feedforward_first_policy() -> None:
    """The defaults: h_0 already flies the reference's velocity and acceleration; 800 steps of
    learning (symmetric basis, the previous action in the state, exploration from 0.15)
    improve on it for every seed (measured 0.54, 0.48, 0.54 of h_0's error), and the issue's target
    holds while learning: RMS load error over the last 20 % <= 0.05 m (measured 0.041,
    0.027, 0.039 m; without the previous action in the state 0.064, 0.028, 0.077)."""
    config = AgentConfig()
    environment = PlantEnvironment(step_s=config.step_s)
    reference = make_reference("line", CENTER)
    ratios, tails = [], []
    for seed in (0, 1, 2):
        agent = LoadTrackingAgent(config, seed=seed)
        before = run_agent(environment, reference, agent, 400, learn=False).load_rms_error_m(1.0)
        tails.append(run_agent(environment, reference, agent, 800).load_rms_error_m())
        after = run_agent(environment, reference, agent, 400, learn=False).load_rms_error_m(1.0)
        ratios.append(after / before)
    assert max(ratios) < 1.0, ratios
    assert float(np.mean(ratios)) < 0.75, ratios
    assert max(tails) <= 0.05, tails


def test_learn_lspi_cli_writes_policy_trajectory_and_plot(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    argv = ["learn", "lspi", "--steps", "60", "--json", "--trajectory-s", "2"]
    argv += ["--plot", str(tmp_path / "curve.png"), "--save-policy", str(tmp_path / "p.npz")]
    argv += ["--save-trajectory", str(tmp_path / "t.json")]
    assert run(argv) == 0
    summary = last_json(capsys)
    for key in ("load_rms_error_m", "load_peak_error_m", "learner_step_ms", "learning_curve_rms_m"):
        assert key in summary
    assert summary["steps"] == 60 and summary["improvements"] == 60 // 7
    assert (tmp_path / "curve.png").stat().st_size > 10_000
    learner = LSPI.load(tmp_path / "p.north.npz", QuadraticBasis(AgentConfig().state_scales))
    assert learner.steps == 60 and learner.metadata["axis"] == "north"
    trajectory = fully_sampled(load_trajectory_file(tmp_path / "t.json"))
    assert 2.0 <= trajectory.duration_s <= 4.0  # the learnt 2 s and the braking to rest
    np.testing.assert_allclose(trajectory.position_ned_m[0], 0.0)
    np.testing.assert_allclose(trajectory.velocity_ned_m_s[-1], 0.0)
    assert summary["trajectory_limits_error"] is None
    # Flown again in-process as the vehicle process flies it, it repeats the predicted path.
    assert summary["trajectory_resimulated_max_deviation_m"] < 0.15  # the bound


def test_learn_lspi_cli_rejects_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["learn", "lspi", "--steps", "3"]) == 2
    assert "--steps must be in [10, 1000000], got 3" in capsys.readouterr().err
    assert run(["learn", "lspi", "--steps", "20", "--gamma", "1.5"]) == 2
    assert "gamma must be in [0, 1)" in capsys.readouterr().err


def test_learn_nelder_mead_lowers_the_time_weighted_load_error(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert run(["learn", "nelder-mead", "--max-rollouts", "40", "--json"]) == 0
    summary = last_json(capsys)
    assert summary["rollouts"] >= 40 and summary["iterations"] > 0
    assert summary["cost_m2"] < 0.7 * summary["initial_cost_m2"]
    assert summary["load_rms_error_m"] < summary["initial_load_rms_error_m"]
    assert len(summary["taylor_coefficients"]) == 11


def test_missions_fly_saved_trajectories(tmp_path: Path) -> None:
    environment = PlantEnvironment()
    agent = LoadTrackingAgent(AgentConfig(), seed=0)
    log = run_agent(environment, make_reference("line", CENTER), agent, 50, learn=False)
    from groundstation.learning.flown import greedy_trajectory, save_trajectory

    path = tmp_path / "learned.json"
    save_trajectory(path, greedy_trajectory(log, "learned"), log, "line")
    mission = load_mission("default", trajectory_file=str(path))
    assert mission.trajectory.method == "file"
    start = np.array([1.0, 2.0, -1.5])
    trajectory = plan(mission, start, 1)
    np.testing.assert_allclose(trajectory.sample(0.0).position_ned_m, start)
    assert trajectory.duration_s >= 50 * environment.step_s
    assert trajectory.trajectory_id == "default-v1"

    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "something else"}))
    # A file given on the command line is named as the option that gave it.
    with pytest.raises(MissionError, match=r"^--trajectory: .*bad\.json: format"):
        load_mission("default", trajectory_file=str(bad))
    with pytest.raises(MissionError, match=r"^--trajectory: .*cannot read"):
        load_mission("default", trajectory_file=str(tmp_path / "missing.json"))

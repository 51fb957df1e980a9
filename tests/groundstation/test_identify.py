"""Identification of the tracking model: the fit recovers known gains, model files are checked
field by field, missions and the CLI take them."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from groundstation.mission import MissionError, load_mission
from groundstation.planning.dispatch import shifted
from groundstation.planning.evaluate import InProcessPlant, sample_trajectory
from groundstation.planning.identify import (
    Identification,
    IdentificationError,
    IdentificationFlight,
    excitation_trajectory,
    flight_from_log,
    identify,
    load_model,
    model_document,
    save_model,
    simulate,
    with_known_reference,
)
from groundstation.planning.swing import TrackingModel
from sim_link.physics.params import REFERENCE_SLUNG_LOAD, hummingbird

pytestmark = pytest.mark.untimed

STAND_IN = TrackingModel.from_plant(hummingbird, REFERENCE_SLUNG_LOAD)
HOVER = (0.0, 0.0, -1.5)


def _model_flight(
    model: TrackingModel, delay_s: float, noise: float, seed: int = 1
) -> tuple[IdentificationFlight, tuple[np.ndarray, np.ndarray]]:
    """The excitation flown by the linear model itself, with measurement noise."""
    trajectory = shifted(excitation_trajectory(), HOVER)
    t = np.arange(0.0, trajectory.duration_s + 3.0, 0.02)
    p, v, a = sample_trajectory(trajectory, t)
    empty = np.zeros((len(t), 2))
    blank = IdentificationFlight(t, p, p.copy(), empty, "model")
    position, angle = simulate(model, blank, delay_s, (v, a))
    rng = np.random.default_rng(seed)
    measured = p.copy()
    measured[:, :2] = position + rng.normal(0.0, noise, position.shape)
    angles = np.column_stack([-angle[:, 1], angle[:, 0]])  # (phi_L, theta_L)
    angles += rng.normal(0.0, math.radians(0.05), angles.shape)
    return IdentificationFlight(t, p, measured, angles, "model"), (v, a)


def test_fit_recovers_known_parameters_of_the_model() -> None:
    truth = replace(
        STAND_IN, position_p=0.7, velocity_p=2.6, velocity_i=0.6, velocity_d=0.35, attitude_p=4.0
    )
    flight, derivatives = _model_flight(truth, delay_s=0.06, noise=0.002)
    result = identify(flight, STAND_IN, derivatives=derivatives)
    for name in ("position_p", "velocity_p", "velocity_i", "velocity_d", "attitude_p"):
        assert getattr(result.model, name) == pytest.approx(getattr(truth, name), rel=0.05), name
    assert result.delay_s == pytest.approx(0.06, abs=0.01)
    assert result.position_rms_m < 0.0025 and result.angle_rms_deg < 0.07
    assert result.position_rms_m < result.initial_position_rms_m


def test_fit_recovers_the_stand_in_gains_from_its_flight() -> None:
    """The full in-process plant (quadrotor, slung load, the PX4-like stand-in) flying the
    excitation: the fit comes back to the stand-in's own gains, from gains far off."""
    trajectory = shifted(excitation_trajectory(), HOVER)
    (log,) = InProcessPlant(hummingbird, REFERENCE_SLUNG_LOAD).evaluate([trajectory], hold_s=3.0)
    flight = flight_from_log(log)
    _, v, a = sample_trajectory(trajectory, flight.t_s)
    far = replace(
        STAND_IN, position_p=1.5, velocity_p=1.0, velocity_i=1.0, velocity_d=0.5, attitude_p=12.0
    )
    result = identify(flight, far, derivatives=(v, a))
    tolerances = {
        "position_p": 0.15,
        "velocity_p": 0.1,
        "velocity_i": 0.3,
        "velocity_d": 0.15,
        "attitude_p": 0.1,
    }
    for name, tolerance in tolerances.items():
        assert getattr(result.model, name) == pytest.approx(
            getattr(STAND_IN, name), rel=tolerance
        ), name
    assert result.delay_s < 0.02
    assert result.angle_rms_deg < 0.15 and result.position_rms_m < 0.002


def test_known_reference_is_aligned_in_time_and_place() -> None:
    trajectory = excitation_trajectory()
    t = np.arange(0.0, trajectory.duration_s + 4.0, 0.02)
    p, _, _ = sample_trajectory(trajectory, t - 1.234)
    offset = np.array([0.3, -0.2, -1.5])
    zeros = np.zeros((len(t), 2))
    flight = IdentificationFlight(t, p + offset, p + offset, zeros, "f")
    known, (v, _), start = with_known_reference(flight, trajectory)
    assert start == pytest.approx(1.234, abs=0.002)
    assert np.max(np.abs(known.reference_ned_m - flight.reference_ned_m)) < 0.002
    assert np.max(np.abs(v)) > 0.5
    other = IdentificationFlight(t, np.tile(offset, (len(t), 1)), p, zeros, "g")
    with pytest.raises(IdentificationError, match="not this trajectory"):
        with_known_reference(other, trajectory)


def test_a_flight_without_a_move_is_refused() -> None:
    t = np.arange(0.0, 5.0, 0.02)
    still = np.tile(HOVER, (len(t), 1))
    flight = IdentificationFlight(t, still, still, np.zeros((len(t), 2)), "still")
    with pytest.raises(IdentificationError, match="needs a move"):
        identify(flight, STAND_IN)


def _identification(model: TrackingModel) -> Identification:
    return Identification(model, 0.05, (0.0, 0.0), 0.01, 0.2, 0.02, 0.4, ("velocity_p",), 3, "x", 9)


def test_model_file_round_trip(tmp_path: Path) -> None:
    model = replace(STAND_IN, velocity_p=2.5, attitude_p=4.2)
    path = tmp_path / "model.json"
    document = save_model(_identification(model), path)
    assert document["identification"]["parameters"] == {"velocity_p": 2.5}
    assert load_model(path) == model


@pytest.mark.parametrize(
    ("change", "field", "rule"),
    [
        (lambda d: d.update(format="other"), "format", "must be 'loadlift-tracking-model'"),
        (lambda d: d.update(version=7), "version", "must be 1"),
        (lambda d: d.update(extra=1), "extra", "unknown key"),
        (lambda d: d.update(model=[1, 2]), "model", "must be an object"),
        (lambda d: d["model"].pop("velocity_p"), "model.velocity_p", "missing"),
        (lambda d: d["model"].update(velocity_p="fast"), "model.velocity_p", "must be a number"),
        (lambda d: d["model"].update(velocity_p=-1.0), "model.velocity_p", "in [0.01, 50.0]"),
        (lambda d: d["model"].update(attitude_p=1e9), "model.attitude_p", "in [0.1, 100.0]"),
        (lambda d: d["model"].update(lag_s=0.1), "model.lag_s", "unknown field"),
        (lambda d: d["model"].update(velocity_p=0.01, velocity_d=5.0), "model", "unstable"),
    ],
)
def test_bad_model_files_are_refused_naming_the_field(
    tmp_path: Path, change: Callable[[dict[str, Any]], object], field: str, rule: str
) -> None:
    document = model_document(STAND_IN)
    change(document)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(document))
    with pytest.raises(IdentificationError) as caught:
        load_model(path)
    assert f"{path}: {field}" in str(caught.value) and rule in str(caught.value)


def test_model_files_that_are_not_json_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "m.json"
    path.write_text("{not json")
    with pytest.raises(IdentificationError, match="not valid JSON"):
        load_model(path)
    with pytest.raises(IdentificationError, match="cannot read"):
        load_model(tmp_path / "missing.json")


MISSION = """name = "m"
[trajectory]
method = "{method}"
dp_model = "{dp_model}"
waypoints_ned_m = [[2.0, 0.0, 0.0]]
tracking_model = {value}
"""


def _mission(tmp_path: Path, value: str, method: str = "dp", dp_model: str = "closed-loop") -> Path:
    path = tmp_path / "mission.toml"
    path.write_text(MISSION.format(method=method, dp_model=dp_model, value=value))
    return path


def test_missions_take_a_tracking_model_relative_to_their_folder(tmp_path: Path) -> None:
    model = replace(STAND_IN, velocity_p=2.5)
    save_model(_identification(model), tmp_path / "px4.json")
    mission = load_mission(str(_mission(tmp_path, '"px4.json"')))
    assert mission.trajectory.tracking_model == str(tmp_path / "px4.json")
    from groundstation.runner import plan

    identified = plan(mission, np.array(HOVER), 1)
    default = plan(
        replace(mission, trajectory=replace(mission.trajectory, tracking_model=None)),
        np.array(HOVER),
        1,
    )
    assert identified.duration_s == default.duration_s
    t = np.linspace(0.0, default.duration_s, 50)
    difference = [
        np.linalg.norm(identified.sample(x).position_ned_m - default.sample(x).position_ned_m)
        for x in t
    ]
    assert 0.001 < max(difference) < 0.3  # the plan fits the identified model


@pytest.mark.parametrize(
    ("value", "method", "dp_model", "rule"),
    [
        ('"missing.json"', "dp", "closed-loop", "cannot read"),
        ("3", "dp", "closed-loop", "must be the path of a model file"),
        ('"px4.json"', "cubic", "closed-loop", "only the closed-loop DP"),
        ('"px4.json"', "dp", "kinematic", "dp_model 'kinematic'"),
        ('"bad.json"', "dp", "closed-loop", "model.velocity_p: missing"),
    ],
)
def test_bad_tracking_model_keys_are_refused(
    tmp_path: Path, value: str, method: str, dp_model: str, rule: str
) -> None:
    save_model(_identification(STAND_IN), tmp_path / "px4.json")
    document = model_document(STAND_IN)
    document["model"].pop("velocity_p")
    (tmp_path / "bad.json").write_text(json.dumps(document))
    path = _mission(tmp_path, value, method, dp_model)
    with pytest.raises(MissionError) as caught:
        load_mission(str(path))
    message = str(caught.value)
    assert message.startswith(f"{path}: trajectory.tracking_model: ") and rule in message

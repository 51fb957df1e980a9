"""Learned trajectories as files that a mission can fly (the seed's experiment, figure 6.8:
learn in simulation, fly the vehicle trajectory the learner produced on the real vehicle, and
compare the flown path with the one the simulation predicted).

``greedy_trajectory`` turns a replay of the learnt policy into the vehicle's
``SampledTrajectory`` (positions relative to where it started, velocities, accelerations):
the predicted path. ``save_trajectory`` writes it as JSON, with the predicted load path, and
``load_trajectory_file`` reads and checks it (``trajectory.method = "file"`` in a mission,
``loadlift sitl --trajectory FILE``). The vehicle then flies the predicted path as its
setpoints, so the flown path against its own setpoint is the flown path against the prediction.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from groundstation.learning.agent import TrackingLog
from vehicle.interface import MessageError, SampledTrajectory, trajectory_from_json

FORMAT = "loadlift-learned-trajectory"


def greedy_trajectory(log: TrackingLog, trajectory_id: str) -> SampledTrajectory:
    """The vehicle's path in ``log`` from its start (t = 0), relative to it, with the
    velocity setpoints and accelerations the agent commanded as the feed-forward.

    Flown as position + velocity + acceleration setpoints, a vehicle that is where the
    simulation had it gets exactly the commands the agent gave there (the position term is
    zero), so it repeats the path; the position term only pulls it back when it strays.
    """
    start = log.initial_position_ned_m
    t = np.concatenate([[0.0], log.t_s])
    position = np.vstack([start, log.position_ned_m]) - start
    steps = len(log.t_s)
    velocity = np.zeros((steps + 1, 3))
    acceleration = np.zeros((steps + 1, 3))
    # Sample k holds over [t_k, t_k+1): the command of step k; the last sample ends at rest.
    velocity[:steps, :2] = log.velocity_setpoint_m_s
    velocity[steps, :2] = log.velocity_setpoint_m_s[-1]
    acceleration[:steps, :2] = log.actions_m_s2
    return SampledTrajectory(trajectory_id[:64], t, position, velocity, acceleration)


def save_trajectory(
    path: Path, trajectory: SampledTrajectory, log: TrackingLog, reference: str
) -> None:
    start = log.initial_position_ned_m
    body: dict[str, Any] = {
        "format": FORMAT,
        "reference": reference,
        "trajectory": trajectory.to_json(),
        "predicted_load_offset_ned_m": (log.load_position_ned_m - start).round(5).tolist(),
        "load_reference_offset_ned_m": (log.reference_ned_m - start).round(5).tolist(),
        "predicted_load_rms_error_m": log.load_rms_error_m(1.0),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(body))


def load_trajectory_file(path: Path | str) -> SampledTrajectory:
    """The trajectory in a file ``save_trajectory`` wrote; ValueError naming the file and the
    field otherwise."""
    try:
        body = json.loads(Path(path).read_text())
    except OSError as error:
        raise ValueError(f"{path}: cannot read ({error.strerror})") from None
    except json.JSONDecodeError as error:
        raise ValueError(f"{path}: not JSON ({error})") from None
    if not isinstance(body, dict) or body.get("format") != FORMAT:
        raise ValueError(f"{path}: format: must be {FORMAT!r} (written by `loadlift learn`)")
    try:
        trajectory = trajectory_from_json(body.get("trajectory"))
    except MessageError as error:
        raise ValueError(f"{path}: {error}") from None
    if not isinstance(trajectory, SampledTrajectory):
        raise ValueError(f"{path}: trajectory.kind: must be 'sampled'")
    return trajectory

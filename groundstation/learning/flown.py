"""Learned trajectories as files that a mission can fly (Palunko's experiment, figure 6.8:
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
BRAKE_M_S2 = 1.0


def greedy_trajectory(log: TrackingLog, trajectory_id: str) -> SampledTrajectory:
    """The vehicle's path in ``log`` from its start (t = 0), relative to it, with its own
    velocity and acceleration as the feed-forward.

    A vehicle flying it (position + velocity + acceleration setpoints) is asked for the
    acceleration the simulated one had, so it repeats the path up to its attitude lag; the
    position and velocity terms only pull it back when it strays. (The velocity setpoints
    the agent commanded would reproduce the path more exactly, but they do not match the
    positions, and the cubic interpolation between samples then implies accelerations
    above the vehicle's limits, which it rightly refuses.)
    """
    start = log.initial_position_ned_m
    t = np.concatenate([[0.0], log.t_s])
    position = np.vstack([start, log.position_ned_m]) - start
    velocity = np.vstack([np.zeros(3), log.velocity_ned_m_s])
    acceleration = np.gradient(velocity, t, axis=0)
    # The learnt path ends moving, and a trajectory holds its last point: brake to rest at
    # BRAKE_M_S2 along the last velocity, so the vehicle is not asked to stop at once.
    step = float(t[-1] - t[-2])
    v_end = velocity[-1].copy()
    speed = float(np.linalg.norm(v_end))
    if speed > 1e-6:
        direction = v_end / speed
        braking_s = speed / BRAKE_M_S2
        n = max(2, int(np.ceil(braking_s / step)))
        tau = np.linspace(0.0, braking_s, n + 1)[1:]
        along = speed * tau - 0.5 * BRAKE_M_S2 * tau**2
        t = np.concatenate([t, t[-1] + tau])
        position = np.vstack([position, position[-1] + along[:, None] * direction])
        velocity = np.vstack([velocity, (speed - BRAKE_M_S2 * tau)[:, None] * direction])
        velocity[-1] = 0.0
        acceleration[-1] = -BRAKE_M_S2 * direction
        acceleration = np.vstack([acceleration, np.tile(-BRAKE_M_S2 * direction, (n, 1))])
        acceleration[-1] = 0.0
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

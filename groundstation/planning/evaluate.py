"""Fly trajectories on a plant and measure them: residual swing, swing during the move, tracking.

``Plant`` is the one protocol the model-free planner needs: ``evaluate(trajectories, hold_s)``
flies each trajectory from rest at its first point, holds its last point for ``hold_s``, and
returns one ``FlightLog`` each. ``InProcessPlant`` implements it on the full ``sim_link`` plant
(quadrotor + slung load + PX4-like cascade) with ``BatchRollout``, every trajectory of a call
in parallel; a live vehicle flown through the stack can implement the same protocol.

The reference is sampled every ``sample_period_s`` (position, velocity and acceleration
feed-forward) and each sample is held until the next, as the vehicle's offboard loop does.
Residual swing (docs/conventions.md) is the largest |phi_L| or |theta_L| in the 5 s after the move
ends; the move ends at the trajectory's ``duration_s``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from sim_link.autopilot import controller as ctl
from sim_link.autopilot.vehicle_sim import BatchRollout, trajectory_setpoints
from sim_link.physics import dynamics as dyn
from sim_link.physics.params import REFERENCE_SLUNG_LOAD, Load, QuadrotorParams, hummingbird
from vehicle.interface import Limits, PolynomialTrajectory, SampledTrajectory, Trajectory

RESIDUAL_WINDOW_S = 5.0


@dataclass(frozen=True)
class FlightLog:
    """One flight, sampled every sample period from t = 0 (the start of the trajectory).

    ``load_angles_rad`` are (phi_L, theta_L) as the plant reports them: in the suspension frame,
    parallel to the body, so they include the vehicle's tilt while it accelerates.
    """

    trajectory_id: str
    t_s: np.ndarray  # (K,)
    move_end_s: float
    reference_position_ned_m: np.ndarray  # (K, 3)
    position_ned_m: np.ndarray  # (K, 3)
    velocity_ned_m_s: np.ndarray  # (K, 3)
    load_angles_rad: np.ndarray  # (K, 2)
    load_rates_rad_s: np.ndarray  # (K, 2)
    # A fleet's flight (shared payload): each follower's position less the leader's and its
    # formation offset, (K, N - 1, 3), or less the virtual leader's (the reference), (K, N, 3);
    # None for one vehicle.
    formation_error_ned_m: np.ndarray | None = None


class Plant(Protocol):
    def evaluate(self, trajectories: Sequence[Trajectory], hold_s: float) -> list[FlightLog]:
        """Fly each trajectory from rest at its start and hold its end for ``hold_s``."""
        ...


@dataclass(frozen=True)
class Evaluation:
    """What a flight shows. Angles in degrees, distances in metres."""

    trajectory_id: str
    move_end_s: float
    residual_swing_deg: float  # max |phi_L|, |theta_L| in the window after the move
    max_swing_deg: float  # max |phi_L|, |theta_L| over the whole flight
    tracking_rms_m: float  # |position - reference| over the move
    tracking_max_m: float
    final_position_error_m: float  # |position - end point| at the end of the window

    def as_dict(self) -> dict[str, float | str]:
        return {
            "trajectory_id": self.trajectory_id,
            "move_end_s": round(self.move_end_s, 4),
            "residual_swing_deg": self.residual_swing_deg,
            "max_swing_deg": self.max_swing_deg,
            "tracking_rms_m": self.tracking_rms_m,
            "tracking_max_m": self.tracking_max_m,
            "final_position_error_m": self.final_position_error_m,
        }


def sample_trajectory(
    trajectory: Trajectory, t_s: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(len(t), 3) position, velocity and acceleration of ``trajectory.sample`` at each time.

    Both kinds are evaluated in bulk, as ``sample`` evaluates them one time at a time (the
    Nelder-Mead planner flies hundreds; identification aligns a flight by sampling a trajectory
    at every recorded time for each of a thousand time shifts).
    """
    t = np.asarray(t_s, float)
    if isinstance(trajectory, PolynomialTrajectory):
        return _sample_polynomial(trajectory, t)
    if isinstance(trajectory, SampledTrajectory):
        return _sample_sampled(trajectory, t)
    samples = [trajectory.sample(float(ti)) for ti in t]
    return (
        np.array([s.position_ned_m for s in samples]).reshape(-1, 3),
        np.array([s.velocity_ned_m_s for s in samples]).reshape(-1, 3),
        np.array([s.acceleration_ned_m_s2 for s in samples]).reshape(-1, 3),
    )


def _sample_polynomial(
    trajectory: PolynomialTrajectory, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    breaks = trajectory.breaks_s
    c = trajectory.coefficients[:, :3, :]  # (M, 3, D)
    clamped = np.clip(t, 0.0, trajectory.duration_s)
    index = np.minimum(np.searchsorted(breaks, clamped, side="right") - 1, len(breaks) - 2)
    tau = clamped - breaks[index]
    powers = np.arange(c.shape[2])
    coefficients = c[index]  # (K, 3, D)
    basis = tau[:, None] ** powers
    position = np.einsum("kad,kd->ka", coefficients, basis)
    d1 = powers[1:] * tau[:, None] ** np.maximum(powers[1:] - 1, 0)
    velocity = np.einsum("kad,kd->ka", coefficients[:, :, 1:], d1)
    d2 = powers[2:] * (powers[2:] - 1) * tau[:, None] ** np.maximum(powers[2:] - 2, 0)
    acceleration = np.einsum("kad,kd->ka", coefficients[:, :, 2:], d2)
    moving = ((t > 0.0) & (t < trajectory.duration_s))[:, None]
    return position, np.where(moving, velocity, 0.0), np.where(moving, acceleration, 0.0)


def _sample_sampled(
    trajectory: SampledTrajectory, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``SampledTrajectory.sample`` at every time of ``t``: cubic Hermite position (linear
    without velocities), linear acceleration; at rest at the first and last point outside."""
    knots = trajectory.t_s
    points = trajectory.position_ned_m
    inside = (t > 0.0) & (t < knots[-1])
    k = np.clip(np.searchsorted(knots, t, side="right") - 1, 0, len(knots) - 2)
    h = (knots[k + 1] - knots[k])[:, None]
    s = np.where(inside, (t - knots[k]), 0.0)[:, None] / h
    position, velocity, acceleration = trajectory.interpolate(k, s, h)
    ends = np.where(t <= 0.0, 0, len(knots) - 1)
    moving = inside[:, None]
    return (
        np.where(moving, position, points[ends]),
        np.where(moving, velocity, 0.0),
        np.where(moving, acceleration, 0.0),
    )


def limits_violation(trajectory: Trajectory, limits: Limits) -> str | None:
    """Why a vehicle with ``limits`` would refuse ``trajectory`` for its speed or acceleration
    (None: it would not), checked on a 100 Hz grid; the acceleration also counts what the
    velocity samples imply between grid points. The vehicle's own check (``vehicle.safety``,
    with the geofence) stays the authority; this one lets the ground station refuse early."""
    t = np.linspace(0.0, trajectory.duration_s, max(2, math.ceil(trajectory.duration_s * 100) + 1))
    _, velocity, acceleration = sample_trajectory(trajectory, t)
    speed = np.linalg.norm(velocity, axis=1)
    implied = np.linalg.norm(np.diff(velocity, axis=0), axis=1) / np.diff(t)
    accel = np.maximum(np.linalg.norm(acceleration, axis=1), np.append(implied, 0.0))
    for name, values, limit, unit in (
        ("max_speed_m_s", speed, limits.max_speed_m_s, "m/s"),
        ("max_acceleration_m_s2", accel, limits.max_acceleration_m_s2, "m/s^2"),
    ):
        k = int(np.argmax(values))
        if values[k] > limit * (1.0 + 1e-6):
            return f"{values[k]:.2f} {unit} at t={t[k]:.2f} s exceeds {name} {limit:g}"
    return None


class InProcessPlant:
    """``Plant`` on the full in-process ``sim_link`` plant; counts its rollouts."""

    def __init__(
        self,
        params: QuadrotorParams = hummingbird,
        load: Load | None = REFERENCE_SLUNG_LOAD,
        sample_period_s: float = 0.02,
    ) -> None:
        self.rollout = BatchRollout(params, load, sample_period_s=sample_period_s)
        self.sample_period_s = sample_period_s
        self.rollouts = 0

    def evaluate(self, trajectories: Sequence[Trajectory], hold_s: float) -> list[FlightLog]:
        if len(trajectories) == 0:
            return []
        if not (math.isfinite(hold_s) and hold_s >= 0.0):
            raise ValueError(f"hold_s must be finite and >= 0, got {hold_s!r}")
        dt = self.sample_period_s
        longest = max(t.duration_s for t in trajectories)
        samples = math.ceil((longest + hold_s) / dt - 1e-9) + 1
        t_ref = np.arange(samples) * dt  # sample k is held over [t_k, t_k+1)
        references = []
        starts = []
        for trajectory in trajectories:
            position, velocity, acceleration = sample_trajectory(trajectory, t_ref)
            references.append(trajectory_setpoints(position, velocity, acceleration))
            starts.append(position[0])
        x0 = np.vstack([self.rollout.initial_states(1, start) for start in starts])
        log = self.rollout.fly(np.stack(references), x0)
        self.rollouts += len(trajectories)
        t_log = np.arange(samples + 1) * dt  # the initial state, then the state after each sample
        flights = []
        for b, trajectory in enumerate(trajectories):
            state = np.vstack([_initial_log_row(x0[b]), log[b]])
            reference, _, _ = sample_trajectory(trajectory, t_log)
            flights.append(
                FlightLog(
                    trajectory_id=trajectory.trajectory_id,
                    t_s=t_log,
                    move_end_s=trajectory.duration_s,
                    reference_position_ned_m=reference,
                    position_ned_m=state[:, ctl.LOG_POS : ctl.LOG_POS + 3],
                    velocity_ned_m_s=state[:, ctl.LOG_VEL : ctl.LOG_VEL + 3],
                    load_angles_rad=state[:, ctl.LOG_LOAD_ANGLES : ctl.LOG_LOAD_ANGLES + 2],
                    load_rates_rad_s=state[:, ctl.LOG_LOAD_RATES : ctl.LOG_LOAD_RATES + 2],
                )
            )
        return flights


def _initial_log_row(x0: np.ndarray) -> np.ndarray:
    row = np.zeros(ctl.NLOG)
    row[ctl.LOG_POS : ctl.LOG_POS + 3] = x0[dyn.PX : dyn.PX + 3]
    row[ctl.LOG_VEL : ctl.LOG_VEL + 3] = x0[dyn.VX : dyn.VX + 3]
    row[ctl.LOG_LOAD_ANGLES] = x0[dyn.LOAD_PHI]
    row[ctl.LOG_LOAD_ANGLES + 1] = x0[dyn.LOAD_THETA]
    row[ctl.LOG_LOAD_RATES] = x0[dyn.LOAD_DPHI]
    row[ctl.LOG_LOAD_RATES + 1] = x0[dyn.LOAD_DTHETA]
    return row


def after_move(log: FlightLog, window_s: float = RESIDUAL_WINDOW_S) -> np.ndarray:
    """Boolean mask of the samples in (move end, move end + window]."""
    if log.t_s[-1] < log.move_end_s + window_s - 1e-9:
        raise ValueError(
            f"the log ends at {log.t_s[-1]:.2f} s, before the {window_s} s window after the move"
            f" (ends {log.move_end_s:.2f} s)"
        )
    return (log.t_s > log.move_end_s + 1e-9) & (log.t_s <= log.move_end_s + window_s + 1e-9)


def residual_swing_deg(log: FlightLog, window_s: float = RESIDUAL_WINDOW_S) -> float:
    """Largest |phi_L| or |theta_L| in the ``window_s`` after the move ends."""
    return float(np.degrees(np.max(np.abs(log.load_angles_rad[after_move(log, window_s)]))))


def evaluate_log(log: FlightLog, window_s: float = RESIDUAL_WINDOW_S) -> Evaluation:
    moving = log.t_s <= log.move_end_s + 1e-9
    error = np.linalg.norm(log.position_ned_m - log.reference_position_ned_m, axis=1)
    window = after_move(log, window_s)
    last = int(np.flatnonzero(window)[-1])
    return Evaluation(
        trajectory_id=log.trajectory_id,
        move_end_s=log.move_end_s,
        residual_swing_deg=residual_swing_deg(log, window_s),
        max_swing_deg=float(np.degrees(np.max(np.abs(log.load_angles_rad)))),
        tracking_rms_m=float(np.sqrt(np.mean(error[moving] ** 2))),
        tracking_max_m=float(np.max(error[moving])),
        final_position_error_m=float(
            np.linalg.norm(log.position_ned_m[last] - log.reference_position_ned_m[last])
        ),
    )


def fly_and_evaluate(
    trajectories: Sequence[Trajectory],
    plant: Plant | None = None,
    window_s: float = RESIDUAL_WINDOW_S,
) -> tuple[list[Evaluation], list[FlightLog]]:
    """Fly ``trajectories`` (default: on the reference plant) and evaluate each flight."""
    logs = (plant or InProcessPlant()).evaluate(trajectories, hold_s=window_s)
    return [evaluate_log(log, window_s) for log in logs], logs

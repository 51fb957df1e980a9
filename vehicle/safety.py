"""Limits, trajectory validation, setpoint clamping and the attitude-mode outer loop. Pure:
no I/O, no clocks (times are arguments)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vehicle.interface import Limits, MessageError, Trajectory

GRAVITY_M_S2 = 9.80665


SPEED_TOLERANCE = 1.02  # sampling and interpolation overshoot a bound by a hair


def validate_trajectory(
    trajectory: Trajectory, limits: Limits, check_rate_hz: float = 100.0
) -> None:
    """Raise ``MessageError`` naming the first limit the trajectory breaks (speed, acceleration,
    geofence), checked on samples at ``check_rate_hz`` and at every sample point."""
    name = f"trajectory '{trajectory.trajectory_id}'"
    times = np.arange(0.0, trajectory.duration_s, 1.0 / check_rate_hz)
    times = np.append(times, trajectory.duration_s)
    if hasattr(trajectory, "t_s"):
        times = np.union1d(times, trajectory.t_s)
    previous_velocity: np.ndarray | None = None
    previous_t = 0.0
    for t in times:
        sample = trajectory.sample(float(t))
        broken = limits.outside_geofence(sample.position_ned_m)
        if broken:
            raise MessageError(f"{name} position at t={t:.2f} s", f"outside the geofence: {broken}")
        speed = float(np.linalg.norm(sample.velocity_ned_m_s))
        if not speed <= limits.max_speed_m_s * SPEED_TOLERANCE:  # NaN breaks it too
            raise MessageError(
                f"{name} velocity at t={t:.2f} s",
                f"speed {speed:.2f} m/s exceeds max_speed_m_s {limits.max_speed_m_s}",
            )
        acceleration = float(np.linalg.norm(sample.acceleration_ned_m_s2))
        if previous_velocity is not None and t > previous_t:
            # Also the acceleration implied by the velocities (trajectories may omit it), as the
            # mean over one check step: a velocity step at a sample point must not be divided
            # by the tiny gap between that point and the grid point just before it.
            step = 1.0 / check_rate_hz
            before_t, before_v = previous_t, previous_velocity
            if t - previous_t < step * (1 - 1e-6):
                before_t = max(float(t) - step, 0.0)
                before_v = trajectory.sample(before_t).velocity_ned_m_s
            implied = float(np.linalg.norm(sample.velocity_ned_m_s - before_v)) / (t - before_t)
            acceleration = max(acceleration, implied)
        if not acceleration <= limits.max_acceleration_m_s2 * SPEED_TOLERANCE:
            raise MessageError(
                f"{name} acceleration at t={t:.2f} s",
                f"{acceleration:.2f} m/s^2 exceeds max_acceleration_m_s2 "
                f"{limits.max_acceleration_m_s2}",
            )
        previous_velocity = sample.velocity_ned_m_s
        previous_t = float(t)


@dataclass(frozen=True)
class Setpoint:
    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray
    acceleration_ned_m_s2: np.ndarray
    yaw_rad: float


def clamp_setpoint(setpoint: Setpoint, limits: Limits) -> tuple[Setpoint, bool]:
    """Bring a setpoint inside the limits; True when anything had to change."""
    position = np.array(setpoint.position_ned_m, dtype=float)
    velocity = np.array(setpoint.velocity_ned_m_s, dtype=float)
    acceleration = np.array(setpoint.acceleration_ned_m_s2, dtype=float)
    yaw = float(setpoint.yaw_rad)
    finite = (
        np.all(np.isfinite(position))
        and np.all(np.isfinite(velocity))
        and np.all(np.isfinite(acceleration))
        and math.isfinite(yaw)
    )
    if not finite:
        raise ValueError("setpoint has non-finite values")
    changed = False
    bounded = np.array(
        [
            min(max(position[0], limits.north_min_m), limits.north_max_m),
            min(max(position[1], limits.east_min_m), limits.east_max_m),
            -min(max(-position[2], limits.min_altitude_m), limits.max_altitude_m),
        ]
    )
    if not np.array_equal(bounded, position):
        changed = True
        position = bounded
    speed = float(np.linalg.norm(velocity))
    if speed > limits.max_speed_m_s:
        velocity *= limits.max_speed_m_s / speed
        changed = True
    norm = float(np.linalg.norm(acceleration))
    if norm > limits.max_acceleration_m_s2:
        acceleration *= limits.max_acceleration_m_s2 / norm
        changed = True
    return Setpoint(position, velocity, acceleration, yaw), changed


@dataclass(frozen=True)
class AttitudeGains:
    """The vehicle-side outer loop for attitude mode (position PD with acceleration
    feed-forward). ``hover_thrust`` is PX4's MPC_THR_HOVER for the loaded vehicle."""

    position_p: float = 2.0  # 1/s^2
    velocity_p: float = 2.5  # 1/s
    hover_thrust: float = 0.1174  # hummingbird with the 0.1 kg reference load

    def __post_init__(self) -> None:
        if not (math.isfinite(self.hover_thrust) and 0.0 < self.hover_thrust < 1.0):
            raise ValueError(f"hover_thrust must be in (0, 1), got {self.hover_thrust}")
        for name in ("position_p", "velocity_p"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be > 0, got {value}")


def attitude_setpoint(
    setpoint: Setpoint,
    position_ned_m: np.ndarray,
    velocity_ned_m_s: np.ndarray,
    gains: AttitudeGains,
    limits: Limits,
) -> tuple[float, float, float, float]:
    """(roll, pitch, yaw [rad], thrust 0..1) that track ``setpoint``, tilt-limited."""
    error_p = setpoint.position_ned_m - position_ned_m
    error_v = setpoint.velocity_ned_m_s - velocity_ned_m_s
    acceleration = (
        setpoint.acceleration_ned_m_s2 + gains.position_p * error_p + gains.velocity_p * error_v
    )
    f = acceleration - np.array([0.0, 0.0, GRAVITY_M_S2])
    f[2] = min(f[2], -0.2 * GRAVITY_M_S2)
    horizontal = math.hypot(f[0], f[1])
    max_horizontal = -f[2] * math.tan(limits.max_tilt_rad)
    if horizontal > max_horizontal:
        f[0] *= max_horizontal / horizontal
        f[1] *= max_horizontal / horizontal
    yaw = setpoint.yaw_rad
    # Rotate the demanded force into the heading frame, then tilt angles (ZYX).
    c, s = math.cos(yaw), math.sin(yaw)
    fx = c * f[0] + s * f[1]
    fy = -s * f[0] + c * f[1]
    fz = f[2]
    pitch = math.atan2(-fx, -fz)
    roll = math.atan2(fy, math.hypot(fx, fz))
    thrust = gains.hover_thrust * float(np.linalg.norm(f)) / GRAVITY_M_S2
    return roll, pitch, yaw, min(max(thrust, 0.0), 1.0)

"""What the swing-free planners share: the problem, the result, and the load model.

The load model is Palunko's (chapter 5): the reference point is kinematic (a double integrator
driven by the reference acceleration) and the load is a pendulum hung from it. Angles follow the
plant's convention (docs/conventions.md, Palunko section 2.3) with the suspension frame level, i.e.
world-aligned: the cable direction is ``e = [cos(phi) sin(theta), -sin(phi), cos(theta) cos(phi)]``
(NED), so a north acceleration ``a`` swings the load back with
``theta'' = -(a cos(theta) + g sin(theta)) / l`` and an east acceleration gives
``phi'' = (a cos(phi) - g sin(phi)) / l`` (checked against the plant in the tests). When the
vehicle is level after a move these are the angles the plant reports.

The load pulls on the vehicle. The flight controller commands the force ``(M + m) a_ref`` (its
mass model includes the load), so, with the slow position loop out of the way, ``a_ref`` is the
acceleration of the centre of mass and the linearized swing obeys
``theta'' = -(1 + m/M) (a_ref + g theta) / l``: a pendulum of length ``l / (1 + m/M)`` driven by
the reference. The reference plant swings freely at 4.43 rad/s = sqrt((1 + m/M) g / l), not at
sqrt(g / l) = 4.04 rad/s. ``mass_ratio=0`` gives Palunko's model (the vehicle tracks perfectly).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.linalg import expm

from sim_link.autopilot.controller import ControllerGains
from sim_link.physics.params import GRAVITY_M_S2, Load, QuadrotorParams, SlungLoad
from vehicle.interface import Trajectory


@dataclass(frozen=True)
class SwingFreeProblem:
    """Move rest-to-rest from ``start_ned_m`` through each of ``waypoints_ned_m``, each segment in
    ``segment_duration_s``; the load starts at rest and should end at rest at every waypoint."""

    start_ned_m: tuple[float, float, float]
    waypoints_ned_m: tuple[tuple[float, float, float], ...]
    segment_duration_s: float

    def __post_init__(self) -> None:
        start = _point("start_ned_m", self.start_ned_m)
        if len(self.waypoints_ned_m) == 0:
            raise ValueError("waypoints_ned_m must hold at least one waypoint")
        waypoints = tuple(
            _point(f"waypoints_ned_m[{i}]", w) for i, w in enumerate(self.waypoints_ned_m)
        )
        duration = float(self.segment_duration_s)
        if not (math.isfinite(duration) and duration > 0.0):
            raise ValueError(f"segment_duration_s must be finite and > 0, got {duration!r}")
        object.__setattr__(self, "start_ned_m", start)
        object.__setattr__(self, "waypoints_ned_m", waypoints)
        object.__setattr__(self, "segment_duration_s", duration)

    @classmethod
    def reference_maneuver(
        cls, distance_m: float = 2.0, duration_s: float = 4.0, altitude_m: float = 1.5
    ) -> SwingFreeProblem:
        """docs/conventions.md's reference maneuver: hover 1.5 m up, move 2 m north in 4 s."""
        start = (0.0, 0.0, -altitude_m)
        return cls(start, ((distance_m, 0.0, -altitude_m),), duration_s)

    def points(self) -> np.ndarray:
        """(segments + 1, 3): the start, then every waypoint."""
        return np.array([self.start_ned_m, *self.waypoints_ned_m], dtype=float)


def _point(name: str, value: object) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in value)  # type: ignore[attr-defined]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be [north, east, down] numbers") from None
    if len(values) != 3 or not all(math.isfinite(v) for v in values):
        raise ValueError(f"{name} must be 3 finite numbers [north, east, down], got {value!r}")
    return (values[0], values[1], values[2])


@dataclass(frozen=True)
class PlanResult:
    """A planner's answer. ``iterations``: DP passes or Nelder-Mead iterations (0 for
    closed-form planners); ``rollouts``: flights on a plant that planning needed."""

    method: str
    trajectory: Trajectory
    iterations: int = 0
    rollouts: int = 0
    details: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class LoadSwingModel:
    """The slung load as the model-based planners see it (see the module docstring).

    ``damping_ratio`` adds viscous swing damping ``-2 zeta omega`` on the angle rates (the
    reference plant's closed loop damps the swing with zeta of about 0.045).
    """

    cable_length_m: float
    mass_ratio: float = 0.0
    damping_ratio: float = 0.0
    gravity_m_s2: float = GRAVITY_M_S2

    def __post_init__(self) -> None:
        for name in ("cable_length_m", "gravity_m_s2"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {value!r}")
        if not (math.isfinite(self.mass_ratio) and self.mass_ratio >= 0.0):
            raise ValueError(f"mass_ratio must be finite and >= 0, got {self.mass_ratio!r}")
        if not (math.isfinite(self.damping_ratio) and 0.0 <= self.damping_ratio < 1.0):
            raise ValueError(f"damping_ratio must be in [0, 1), got {self.damping_ratio!r}")

    @classmethod
    def from_plant(
        cls,
        params: QuadrotorParams,
        load: Load,
        *,
        cable_length_error: float = 0.0,
        load_reaction: bool = True,
        damping_ratio: float = 0.0,
    ) -> LoadSwingModel:
        """The model of a vehicle and its slung load; ``cable_length_error`` 0.2 believes the
        cable 20% longer than it is (the plant keeps the true length)."""
        if not isinstance(load, SlungLoad):
            raise ValueError("the swing-free planners need a SlungLoad")
        if not (math.isfinite(cable_length_error) and cable_length_error > -1.0):
            raise ValueError(f"cable_length_error must be > -1, got {cable_length_error!r}")
        return cls(
            cable_length_m=load.cable_length_m * (1.0 + cable_length_error),
            mass_ratio=load.mass_kg / params.mass_kg if load_reaction else 0.0,
            damping_ratio=damping_ratio,
        )

    @property
    def effective_length_m(self) -> float:
        return self.cable_length_m / (1.0 + self.mass_ratio)

    @property
    def frequency_rad_s(self) -> float:
        """Undamped natural frequency of the swing."""
        return math.sqrt(self.gravity_m_s2 / self.effective_length_m)

    def load_accelerations(
        self, load_state: np.ndarray, acceleration_ned_m_s2: np.ndarray
    ) -> np.ndarray:
        """(..., 2) [phi'', theta''] from (..., 4) [phi, theta, phi', theta'] and (..., 3)
        reference accelerations (vectorized twin of ``_load_step_scalar``)."""
        phi, theta, dphi, dtheta = np.moveaxis(np.asarray(load_state, float), -1, 0)
        ax, ay, az = np.moveaxis(np.asarray(acceleration_ned_m_s2, float), -1, 0)
        return np.stack(
            _angle_accelerations(
                np.sin(phi),
                np.cos(phi),
                np.sin(theta),
                np.cos(theta),
                dphi,
                dtheta,
                ax,
                ay,
                az,
                self._constants(),
            ),
            axis=-1,
        )

    def _constants(self) -> tuple[float, float, float]:
        return (
            self.effective_length_m,
            self.gravity_m_s2,
            2.0 * self.damping_ratio * self.frequency_rad_s,
        )

    def load_step(
        self, load_state: np.ndarray, acceleration_ned_m_s2: np.ndarray, dt_s: float
    ) -> np.ndarray:
        """One RK4 step of the load state under a reference acceleration held for ``dt_s``;
        vectorized over leading dimensions."""
        q = np.asarray(load_state, float)
        u = np.asarray(acceleration_ned_m_s2, float)

        def f(state: np.ndarray) -> np.ndarray:
            return np.concatenate([state[..., 2:], self.load_accelerations(state, u)], axis=-1)

        k1 = f(q)
        k2 = f(q + 0.5 * dt_s * k1)
        k3 = f(q + 0.5 * dt_s * k2)
        k4 = f(q + dt_s * k3)
        return q + dt_s / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def load_step_scalar(
        self, state: tuple[float, float, float, float], u: tuple[float, float, float], dt: float
    ) -> tuple[float, float, float, float]:
        """``load_step`` for one state with plain floats: sequential rollouts call it per
        sample, where NumPy's per-call overhead would dominate."""
        c = self._constants()
        ax, ay, az = u

        def f(p: float, t: float, dp: float, dt_: float) -> tuple[float, float]:
            return _angle_accelerations(
                math.sin(p), math.cos(p), math.sin(t), math.cos(t), dp, dt_, ax, ay, az, c
            )

        p0, t0, dp0, dt0 = state
        a1 = f(p0, t0, dp0, dt0)
        h = 0.5 * dt
        p1, t1, dp1, dt1 = p0 + h * dp0, t0 + h * dt0, dp0 + h * a1[0], dt0 + h * a1[1]
        a2 = f(p1, t1, dp1, dt1)
        p2, t2, dp2, dt2 = p0 + h * dp1, t0 + h * dt1, dp0 + h * a2[0], dt0 + h * a2[1]
        a3 = f(p2, t2, dp2, dt2)
        p3, t3, dp3, dt3 = p0 + dt * dp2, t0 + dt * dt2, dp0 + dt * a3[0], dt0 + dt * a3[1]
        a4 = f(p3, t3, dp3, dt3)
        w = dt / 6.0
        return (
            p0 + w * (dp0 + 2.0 * dp1 + 2.0 * dp2 + dp3),
            t0 + w * (dt0 + 2.0 * dt1 + 2.0 * dt2 + dt3),
            dp0 + w * (a1[0] + 2.0 * a2[0] + 2.0 * a3[0] + a4[0]),
            dt0 + w * (a1[1] + 2.0 * a2[1] + 2.0 * a3[1] + a4[1]),
        )


def _angle_accelerations(
    sp: Any,
    cp: Any,
    st: Any,
    ct: Any,
    dphi: Any,
    dtheta: Any,
    ax: Any,
    ay: Any,
    az: Any,
    constants: tuple[float, float, float],
) -> tuple[Any, Any]:
    """Spherical pendulum on an accelerating support, in the plant's angles.

    The tangents t_phi = de/dphi and t_theta = (de/dtheta) / cos(phi) are orthogonal unit
    vectors normal to the cable, and the cable carries no tangential force, so
    ``t . (a_support + l e'' - g e_z) = 0`` for both. Works on floats and on arrays alike.
    """
    length, g, damping = constants
    f0, f1, f2 = ax, ay, az - g  # support acceleration minus gravity (NED, g along +z)
    along_phi = -sp * st * f0 - cp * f1 - sp * ct * f2  # t_phi . f
    along_theta = ct * f0 - st * f2  # t_theta . f
    ddphi = -cp * sp * dtheta * dtheta - along_phi / length - damping * dphi
    ddtheta = (2.0 * sp * dphi * dtheta - along_theta / length) / cp - damping * dtheta
    return ddphi, ddtheta


# Tracking model state and input layout (one horizontal axis).
TRACK_ANGLE = 0  # load angle from the vertical, towards +axis [rad] (theta_L north, -phi_L east)
TRACK_ANGLE_RATE = 1
TRACK_POS = 2  # vehicle position [m]
TRACK_VEL = 3
TRACK_TILT = 4  # thrust tilt towards +axis [rad] (-pitch north, roll east)
TRACK_TILT_RATE = 5
TRACK_VEL_INT = 6  # the velocity loop's integrator [m/s^2]
TRACK_NX = 7
# Inputs: the reference's position, velocity and acceleration along the axis, each held over a
# sample period as the offboard loop holds its setpoints.


@dataclass(frozen=True)
class TrackingModel:
    """Linear model of one horizontal axis of a vehicle whose PX4-like cascade tracks a
    reference (position P, velocity PID with acceleration feed-forward, thrust tilt, attitude P,
    rate P), with the slung load's pull, linearized about hover.

    Palunko's DP assumes perfect tracking. On the reference plant the vehicle lags the
    reference by up to 9 cm and settles after the move through a slow mode at 1.2 rad/s, which
    the plant's load angles (measured from the thrust axis) show as swing; this model predicts
    the plant's load angle within 0.1 degree on the reference maneuver (see the tests). The gains
    are the controller's (``sim_link`` ControllerGains, in SI; PX4's MPC_XY_* and MC_* mean the
    same).
    """

    vehicle_mass_kg: float
    load_mass_kg: float
    cable_length_m: float
    drag_n_s_m: float
    position_p: float
    velocity_p: float
    velocity_i: float
    velocity_d: float
    attitude_p: float
    rate_p: float
    rate_d: float
    gravity_m_s2: float = GRAVITY_M_S2

    @classmethod
    def from_plant(
        cls,
        params: QuadrotorParams,
        load: Load,
        gains: ControllerGains | None = None,
        *,
        cable_length_error: float = 0.0,
    ) -> TrackingModel:
        """The model of a plant flown with ``gains`` (default: the controller's defaults)."""
        if not isinstance(load, SlungLoad):
            raise ValueError("the swing-free planners need a SlungLoad")
        if not (math.isfinite(cable_length_error) and cable_length_error > -1.0):
            raise ValueError(f"cable_length_error must be > -1, got {cable_length_error!r}")
        g = gains or ControllerGains()
        return cls(
            vehicle_mass_kg=params.mass_kg,
            load_mass_kg=load.mass_kg,
            cable_length_m=load.cable_length_m * (1.0 + cable_length_error),
            drag_n_s_m=params.linear_damping_n_s_m[0],
            position_p=g.position_p_xy,
            velocity_p=g.velocity_p_xy,
            velocity_i=g.velocity_i_xy,
            velocity_d=g.velocity_d_xy,
            attitude_p=g.attitude_p_pitch,
            rate_p=g.rate_p_roll_pitch,
            rate_d=g.rate_d_roll_pitch,
        )

    def continuous(self) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) of ``x' = A x + B [ref position, ref velocity, ref acceleration]``."""
        g = self.gravity_m_s2
        M, m, l = self.vehicle_mass_kg, self.load_mass_kg, self.cable_length_m
        e = np.eye(TRACK_NX)
        # Vehicle acceleration: thrust (M + m) g tilt (the controller's mass model includes the
        # load), the cable's pull m g angle, drag.
        accel = (
            (M + m) * g * e[TRACK_TILT] + m * g * e[TRACK_ANGLE] - self.drag_n_s_m * e[TRACK_VEL]
        ) / M
        velocity_sp = -self.position_p * e[TRACK_POS]
        velocity_sp_u = np.array([self.position_p, 1.0, 0.0])
        accel_sp = (
            self.velocity_p * (velocity_sp - e[TRACK_VEL])
            + e[TRACK_VEL_INT]
            - self.velocity_d * accel  # derivative on the measured velocity
        )
        accel_sp_u = self.velocity_p * velocity_sp_u + np.array([0.0, 0.0, 1.0])
        # Tilt setpoint accel_sp / g, attitude P to a rate setpoint, rate P with D on the rate.
        rate_gain = self.rate_p / (1.0 + self.rate_d)
        A = np.zeros((TRACK_NX, TRACK_NX))
        B = np.zeros((TRACK_NX, 3))
        A[TRACK_ANGLE, TRACK_ANGLE_RATE] = 1.0
        A[TRACK_ANGLE_RATE] = -(accel + g * e[TRACK_ANGLE]) / l
        A[TRACK_POS, TRACK_VEL] = 1.0
        A[TRACK_VEL] = accel
        A[TRACK_TILT, TRACK_TILT_RATE] = 1.0
        A[TRACK_TILT_RATE] = rate_gain * (
            self.attitude_p * (accel_sp / g - e[TRACK_TILT]) - e[TRACK_TILT_RATE]
        )
        B[TRACK_TILT_RATE] = rate_gain * self.attitude_p * accel_sp_u / g
        A[TRACK_VEL_INT] = self.velocity_i * (velocity_sp - e[TRACK_VEL])
        B[TRACK_VEL_INT] = self.velocity_i * velocity_sp_u
        return A, B

    def discrete(self, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Exact zero-order-hold discretization (inputs held over ``dt_s``)."""
        A, B = self.continuous()
        n = TRACK_NX
        block = np.zeros((n + 3, n + 3))
        block[:n, :n] = A
        block[:n, n:] = B
        phi = expm(block * dt_s)
        return phi[:n, :n], phi[:n, n:]

    def poles(self) -> np.ndarray:
        return np.linalg.eigvals(self.continuous()[0])

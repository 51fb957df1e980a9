"""The public plant API: typed state in, typed state out, around the compiled dynamics."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sim_link.physics import dynamics as dyn
from sim_link.physics.params import (
    GRAVITY_M_S2,
    FixedLoad,
    Load,
    QuadrotorParams,
    SlungLoad,
    _vector3,
    combine_rigid_body,
)

Vector3 = tuple[float, float, float]


@dataclass(frozen=True)
class VehicleState:
    """One sample of the plant. NED world, FRD body; quaternion rotates body to NED.

    ``load_angles_rad`` are Palunko's (phi_L, theta_L), measured in the suspension frame,
    which stays parallel to the body frame. Without a slung load, load fields are zero and
    ``load_position_ned_m`` is the body origin. ``load_taut`` is False while the load rests on
    the ground (cable slack).
    """

    t_s: float
    position_ned_m: Vector3
    velocity_ned_m_s: Vector3
    quaternion_wxyz: tuple[float, float, float, float]
    rates_frd_rad_s: Vector3
    rotor_speeds_rad_s: tuple[float, float, float, float]
    load_angles_rad: tuple[float, float]
    load_rates_rad_s: tuple[float, float]
    load_position_ned_m: Vector3
    load_velocity_ned_m_s: Vector3
    load_taut: bool

    @property
    def euler_rad(self) -> Vector3:
        """(roll, pitch, yaw) as PX4 reports them (ZYX)."""
        return quaternion_to_euler(self.quaternion_wxyz)


def quaternion_to_euler(q: Sequence[float]) -> Vector3:
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return (roll, pitch, yaw)


def euler_to_quaternion(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def pack_params(
    params: QuadrotorParams,
    load: Load | None = None,
    cog_offset_m: Sequence[float] = (0.0, 0.0, 0.0),
    *,
    hold_vehicle: bool = False,
    ground_z_ned_m: float | None = 0.0,
    gravity_m_s2: float = GRAVITY_M_S2,
) -> np.ndarray:
    """The flat parameter vector the compiled dynamics read (layout in ``dynamics``)."""
    if load is not None and not isinstance(load, FixedLoad | SlungLoad):
        raise ValueError(
            f"load must be a FixedLoad, a SlungLoad or None, got {type(load).__name__}"
        )
    body = combine_rigid_body(params, cog_offset_m, load)
    p = np.zeros(dyn.NP)
    p[dyn.P_MASS] = body.mass_kg
    p[dyn.P_COG : dyn.P_COG + 3] = body.cog_frd_m
    p[dyn.P_INERTIA : dyn.P_INERTIA + 9] = body.inertia_origin_kg_m2.reshape(9)
    p[dyn.P_ROTOR_XY] = params.arm_length_m / math.sqrt(2.0)
    p[dyn.P_KT] = params.thrust_coefficient_n_s2
    p[dyn.P_KM] = params.yaw_moment_coefficient_n_m_s2
    p[dyn.P_TAU_MOTOR] = params.motor_time_constant_s
    p[dyn.P_W_MIN] = params.rotor_speed_min_rad_s
    p[dyn.P_W_MAX] = params.rotor_speed_max_rad_s
    p[dyn.P_DAMP_LIN : dyn.P_DAMP_LIN + 3] = params.linear_damping_n_s_m
    p[dyn.P_DAMP_ANG : dyn.P_DAMP_ANG + 3] = params.angular_damping_n_m_s
    p[dyn.P_GRAVITY] = gravity_m_s2
    if isinstance(load, SlungLoad):
        p[dyn.P_LOAD_MASS] = load.mass_kg
        p[dyn.P_CABLE] = load.cable_length_m
        p[dyn.P_SUSPENSION : dyn.P_SUSPENSION + 3] = load.suspension_point_frd_m
    p[dyn.P_HOLD_VEHICLE] = 1.0 if hold_vehicle else 0.0
    if ground_z_ned_m is not None:
        p[dyn.P_GROUND_ON] = 1.0
        p[dyn.P_GROUND_Z] = float(ground_z_ned_m)
    return p


def initial_state_vector(
    p: np.ndarray,
    position_ned_m: Sequence[float] = (0.0, 0.0, 0.0),
    velocity_ned_m_s: Sequence[float] = (0.0, 0.0, 0.0),
    quaternion_wxyz: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
    rates_frd_rad_s: Sequence[float] = (0.0, 0.0, 0.0),
    load_angles_rad: Sequence[float] = (0.0, 0.0),
    load_rates_rad_s: Sequence[float] = (0.0, 0.0),
    rotor_speeds_rad_s: Sequence[float] | None = None,
) -> np.ndarray:
    """A state vector; the load hangs taut unless that would put it below the ground."""
    x = np.zeros(dyn.NX)
    x[dyn.PX : dyn.PX + 3] = _vector3("position_ned_m", position_ned_m)
    x[dyn.VX : dyn.VX + 3] = _vector3("velocity_ned_m_s", velocity_ned_m_s)
    q = np.asarray(quaternion_wxyz, dtype=float)
    if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
        raise ValueError("quaternion_wxyz must be 4 finite numbers, not all zero")
    x[dyn.QW : dyn.QW + 4] = q / np.linalg.norm(q)
    x[dyn.WX : dyn.WX + 3] = _vector3("rates_frd_rad_s", rates_frd_rad_s)
    angles = np.asarray(load_angles_rad, dtype=float)
    rates = np.asarray(load_rates_rad_s, dtype=float)
    if angles.shape != (2,) or not np.all(np.isfinite(angles)):
        raise ValueError("load_angles_rad must be 2 finite numbers (phi_L, theta_L)")
    if rates.shape != (2,) or not np.all(np.isfinite(rates)):
        raise ValueError("load_rates_rad_s must be 2 finite numbers")
    x[dyn.LOAD_PHI : dyn.LOAD_PHI + 2] = angles
    x[dyn.LOAD_DPHI : dyn.LOAD_DPHI + 2] = rates
    if rotor_speeds_rad_s is not None:
        speeds = np.asarray(rotor_speeds_rad_s, dtype=float)
        if speeds.shape != (4,) or not np.all(np.isfinite(speeds)):
            raise ValueError("rotor_speeds_rad_s must be 4 finite numbers")
        x[dyn.ROTOR0 : dyn.ROTOR0 + 4] = speeds
    x[dyn.LOAD_TAUT] = 1.0
    if p[dyn.P_LOAD_MASS] > 0.0 and p[dyn.P_GROUND_ON] > 0.5:
        pos = np.empty(3)
        vel = np.empty(3)
        dyn.load_kinematics(x, p, pos, vel)
        if pos[2] >= p[dyn.P_GROUND_Z]:
            # Below ground if it hung: it rests on the ground under the hook instead.
            hook = np.empty(3)
            dyn.suspension_point_ned(x, p, hook)
            x[dyn.LOAD_TAUT] = 0.0
            x[dyn.LOAD_REST0 : dyn.LOAD_REST0 + 3] = (hook[0], hook[1], p[dyn.P_GROUND_Z])
            x[dyn.LOAD_DPHI : dyn.LOAD_DPHI + 2] = 0.0
    dyn.apply_contacts(x, p)
    return x


def state_from_vector(x: np.ndarray, p: np.ndarray, t_s: float) -> VehicleState:
    load_pos = np.empty(3)
    load_vel = np.empty(3)
    if p[dyn.P_LOAD_MASS] > 0.0:
        dyn.load_kinematics(x, p, load_pos, load_vel)
        angles = (float(x[dyn.LOAD_PHI]), float(x[dyn.LOAD_THETA]))
        rates = (float(x[dyn.LOAD_DPHI]), float(x[dyn.LOAD_DTHETA]))
        taut = bool(x[dyn.LOAD_TAUT] > 0.5)
    else:
        load_pos[:] = x[dyn.PX : dyn.PX + 3]
        load_vel[:] = x[dyn.VX : dyn.VX + 3]
        angles, rates, taut = (0.0, 0.0), (0.0, 0.0), False
    return VehicleState(
        t_s=float(t_s),
        position_ned_m=_tuple3(x[dyn.PX : dyn.PX + 3]),
        velocity_ned_m_s=_tuple3(x[dyn.VX : dyn.VX + 3]),
        quaternion_wxyz=(float(x[dyn.QW]), float(x[dyn.QX]), float(x[dyn.QY]), float(x[dyn.QZ])),
        rates_frd_rad_s=_tuple3(x[dyn.WX : dyn.WX + 3]),
        rotor_speeds_rad_s=(
            float(x[dyn.ROTOR0]),
            float(x[dyn.ROTOR0 + 1]),
            float(x[dyn.ROTOR0 + 2]),
            float(x[dyn.ROTOR0 + 3]),
        ),
        load_angles_rad=angles,
        load_rates_rad_s=rates,
        load_position_ned_m=_tuple3(load_pos),
        load_velocity_ned_m_s=_tuple3(load_vel),
        load_taut=taut,
    )


def _tuple3(v: np.ndarray) -> Vector3:
    return (float(v[0]), float(v[1]), float(v[2]))


class Plant:
    """One quadrotor, with an optional fixed or slung load, stepped at a fixed ``dt_s``.

    ``hold_vehicle=True`` clamps the vehicle in place (a test stand) so only the load moves.
    ``ground_z_ned_m=None`` removes the ground (free flight, e.g. for energy checks).
    """

    def __init__(
        self,
        params: QuadrotorParams,
        load: Load | None = None,
        cog_offset_m: Sequence[float] = (0.0, 0.0, 0.0),
        dt_s: float = 0.001,
        *,
        hold_vehicle: bool = False,
        ground_z_ned_m: float | None = 0.0,
        gravity_m_s2: float = GRAVITY_M_S2,
    ) -> None:
        if not isinstance(params, QuadrotorParams):
            raise ValueError(f"params must be QuadrotorParams, got {type(params).__name__}")
        if not (math.isfinite(dt_s) and 0.0 < dt_s <= 0.01):
            raise ValueError(f"dt_s must be in (0, 0.01] s, got {dt_s!r}")
        self.params = params
        self.load = load
        self.dt_s = float(dt_s)
        self._hold_vehicle = hold_vehicle
        self._ground_z = ground_z_ned_m
        self._gravity = gravity_m_s2
        self.param_vector = pack_params(
            params,
            load,
            cog_offset_m,
            hold_vehicle=hold_vehicle,
            ground_z_ned_m=ground_z_ned_m,
            gravity_m_s2=gravity_m_s2,
        )
        self.state_vector = initial_state_vector(self.param_vector)
        self.t_s = 0.0
        self._input = np.zeros(4)

    def reset(
        self,
        position_ned_m: Sequence[float] = (0.0, 0.0, 0.0),
        velocity_ned_m_s: Sequence[float] = (0.0, 0.0, 0.0),
        quaternion_wxyz: Sequence[float] = (1.0, 0.0, 0.0, 0.0),
        rates_frd_rad_s: Sequence[float] = (0.0, 0.0, 0.0),
        load_angles_rad: Sequence[float] = (0.0, 0.0),
        load_rates_rad_s: Sequence[float] = (0.0, 0.0),
        rotor_speeds_rad_s: Sequence[float] | None = None,
        t_s: float = 0.0,
    ) -> VehicleState:
        self.state_vector = initial_state_vector(
            self.param_vector,
            position_ned_m,
            velocity_ned_m_s,
            quaternion_wxyz,
            rates_frd_rad_s,
            load_angles_rad,
            load_rates_rad_s,
            rotor_speeds_rad_s,
        )
        self.t_s = float(t_s)
        return self.state

    def set_cog_offset(self, cog_offset_m: Sequence[float]) -> None:
        """Move the vehicle's CoG in flight (a slipping battery); the state is kept, and so
        are injected faults (failed motors, external force)."""
        faults = self.param_vector[dyn.P_MOTOR_FAILED : dyn.P_EXT_FORCE + 3].copy()
        self.param_vector = pack_params(
            self.params,
            self.load,
            cog_offset_m,
            hold_vehicle=self._hold_vehicle,
            ground_z_ned_m=self._ground_z,
            gravity_m_s2=self._gravity,
        )
        self.param_vector[dyn.P_MOTOR_FAILED : dyn.P_EXT_FORCE + 3] = faults

    @property
    def state(self) -> VehicleState:
        return state_from_vector(self.state_vector, self.param_vector, self.t_s)

    def hover_rotor_speed_rad_s(self) -> float:
        """Rotor speed at which four rotors carry vehicle and load."""
        total_mass = self.param_vector[dyn.P_MASS] + self.param_vector[dyn.P_LOAD_MASS]
        thrust = total_mass * self.param_vector[dyn.P_GRAVITY]
        return math.sqrt(thrust / (4.0 * self.params.thrust_coefficient_n_s2))

    def step_wrench(self, thrust_n: float, torque_frd_nm: Sequence[float]) -> VehicleState:
        """Advance one dt with a collective thrust (along body -z) and body torque."""
        self._input[0] = thrust_n
        self._input[1:4] = torque_frd_nm
        if not np.all(np.isfinite(self._input)):
            raise ValueError("thrust_n and torque_frd_nm must be finite")
        dyn.rk4_step(self.state_vector, self.param_vector, dyn.INPUT_WRENCH, self._input, self.dt_s)
        self.t_s += self.dt_s
        return self.state

    def step_motors(self, rotor_speed_cmd_rad_s: Sequence[float] | np.ndarray) -> VehicleState:
        """Advance one dt with four rotor speed commands (first-order lag, clamped to limits)."""
        self._input[:] = rotor_speed_cmd_rad_s
        if not np.all(np.isfinite(self._input)):
            raise ValueError("rotor_speed_cmd_rad_s must be 4 finite numbers")
        dyn.rk4_step(self.state_vector, self.param_vector, dyn.INPUT_MOTORS, self._input, self.dt_s)
        self.t_s += self.dt_s
        return self.state

    def derivative(
        self, input_mode: int = dyn.INPUT_WRENCH, inputs: Sequence[float] = (0, 0, 0, 0)
    ) -> np.ndarray:
        """The state derivative at the current state (layout in ``dynamics``)."""
        out = np.empty(dyn.NX)
        dyn.derivative(
            self.state_vector, self.param_vector, input_mode, np.asarray(inputs, float), out
        )
        return out

    def mechanical_energy_j(self) -> float:
        return float(dyn.mechanical_energy(self.state_vector, self.param_vector))

"""A PX4-like multicopter cascade: position P, velocity PID, thrust vector, attitude P, rate PID,
mixer (PX4's mc_pos_control and mc_att_control structure, and its control allocator's sequential
desaturation; Palunko section 3.1 for the cascade idea).

The gains are SI (accelerations per unit error), not PX4's normalized units; the defaults follow
PX4's default values where the two agree in meaning (MPC_XY_P, MPC_XY_VEL_*_ACC, MPC_Z_*,
MC_*_P, MPC_TILTMAX_AIR). Setpoints use PX4's NaN convention: a NaN field is not controlled.

``sim_link.autopilot.laws`` fuses this law (or another) with the plant in compiled loops, so a
simulated second costs microseconds, and runs many independent closed loops in parallel for
planners and learners.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from enum import IntEnum

import numpy as np
from numba import njit

from sim_link.physics import dynamics as dyn
from sim_link.physics.params import QuadrotorParams


class SetpointMode(IntEnum):
    """What the controller tracks; the numbers are part of the compiled setpoint layout."""

    MOTORS_OFF = 0  # disarmed: rotors stopped, integrators reset
    IDLE = 1  # armed on the ground: rotors at idle speed
    TRAJECTORY = 2  # position / velocity / acceleration, NaN = not controlled (PX4 semantics)
    ATTITUDE = 3  # attitude quaternion + normalized collective thrust
    RATES = 4  # body rates + normalized collective thrust


# Setpoint vector layout.
SP_POS = 0
SP_VEL = 3
SP_ACC = 6
SP_YAW = 9
SP_YAW_RATE = 10
SP_QUAT = 11
SP_RATES = 15
SP_THRUST = 18  # normalized collective thrust 0..1 (of the maximum total thrust)
SP_MODE = 19
NSP = 20

# Controller state layout.
CS_VEL_INT = 0
CS_RATE_INT = 3
CS_PREV_VEL = 6
CS_PREV_RATE = 9
CS_PRIMED = 12
CS_YAW_HOLD = 13
CS_YAW_HOLD_VALID = 14
CS_THRUST_N = 15  # last collective thrust command [N], for telemetry
CS_WCMD = 16  # 4 rotor speed commands
NCS = 20


@dataclass(frozen=True)
class ControllerGains:
    """Gains and limits of the cascade. Accelerations in m/s^2 per unit error."""

    position_p_xy: float = 0.95  # MPC_XY_P [1/s]
    position_p_z: float = 1.0  # MPC_Z_P [1/s]
    velocity_p_xy: float = 1.8  # MPC_XY_VEL_P_ACC [1/s]
    velocity_i_xy: float = 0.4  # MPC_XY_VEL_I_ACC [1/s^2]
    velocity_d_xy: float = 0.2  # MPC_XY_VEL_D_ACC [-]
    velocity_p_z: float = 4.0  # MPC_Z_VEL_P_ACC
    velocity_i_z: float = 2.0  # MPC_Z_VEL_I_ACC
    velocity_d_z: float = 0.0  # MPC_Z_VEL_D_ACC
    velocity_max_xy_m_s: float = 12.0  # MPC_XY_VEL_MAX
    velocity_max_up_m_s: float = 3.0  # MPC_Z_VEL_MAX_UP
    velocity_max_down_m_s: float = 1.5  # MPC_Z_VEL_MAX_DN
    velocity_integral_limit_m_s2: float = 5.0
    tilt_max_rad: float = math.radians(45.0)  # MPC_TILTMAX_AIR
    attitude_p_roll: float = 6.5  # MC_ROLL_P [1/s]
    attitude_p_pitch: float = 6.5  # MC_PITCH_P
    attitude_p_yaw: float = 2.8  # MC_YAW_P
    rate_max_roll_pitch_rad_s: float = math.radians(220.0)  # MC_ROLLRATE_MAX
    rate_max_yaw_rad_s: float = math.radians(200.0)  # MC_YAWRATE_MAX
    rate_p_roll_pitch: float = 25.0  # angular acceleration per rate error [1/s]
    rate_i_roll_pitch: float = 10.0  # [1/s^2]
    rate_d_roll_pitch: float = 0.3  # [-]
    rate_p_yaw: float = 12.0
    rate_i_yaw: float = 2.0
    rate_d_yaw: float = 0.0
    rate_integral_limit_rad_s2: float = 30.0
    idle_rotor_speed_fraction: float = 0.1  # armed on ground, of the maximum rotor speed
    minimum_thrust_fraction: float = 0.02  # of the maximum total thrust, in flight
    rate_hz: float = 250.0  # controller rate (>= 250 Hz like PX4's attitude loop)
    airmode: float = 0.0  # MC_AIRMODE: 0 disabled (PX4's default), 1 roll/pitch, 2 roll/pitch/yaw

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not math.isfinite(value):
                raise ValueError(f"controller gain {f.name} must be finite, got {value!r}")
            if value < 0.0:
                raise ValueError(f"controller gain {f.name} must be >= 0, got {value!r}")
        if not 0.0 < self.tilt_max_rad < math.pi / 2:
            raise ValueError(f"tilt_max_rad must be in (0, pi/2), got {self.tilt_max_rad}")
        if self.rate_hz < 50.0:
            raise ValueError(f"rate_hz must be >= 50, got {self.rate_hz}")
        if self.airmode not in (0.0, 1.0, 2.0):
            raise ValueError(f"airmode must be 0, 1 or 2 (MC_AIRMODE), got {self.airmode}")


# Controller parameter vector layout.
C_POS_P = 0  # 3
C_VEL_P = 3  # 3
C_VEL_I = 6  # 3
C_VEL_D = 9  # 3
C_VEL_MAX_XY = 12
C_VEL_MAX_UP = 13
C_VEL_MAX_DN = 14
C_VEL_INT_LIM = 15
C_TILT_MAX = 16
C_ATT_P = 17  # 3
C_RATE_MAX = 20  # 3
C_RATE_P = 23  # 3
C_RATE_I = 26  # 3
C_RATE_D = 29  # 3
C_RATE_INT_LIM = 32
C_IDLE_W = 33
C_THRUST_MIN = 34
C_THRUST_MAX = 35
C_MASS = 36  # the controller's mass model [kg] (the vehicle alone: integrators take up loads)
C_GRAVITY = 37
C_INERTIA = 38  # 3, diagonal [kg m^2]
C_MIX_INV = 41  # 16, inverse allocation, row major: rotor thrusts from [T, tx, ty, tz]
C_KT = 57
C_W_MIN = 58
C_W_MAX = 59
C_AIRMODE = 60  # MC_AIRMODE: 0 off, 1 roll/pitch, 2 roll/pitch/yaw
NC = 61


def pack_controller(params: QuadrotorParams, gains: ControllerGains) -> np.ndarray:
    """The flat controller parameter vector for a vehicle."""
    c = np.zeros(NC)
    c[C_POS_P : C_POS_P + 3] = (gains.position_p_xy, gains.position_p_xy, gains.position_p_z)
    c[C_VEL_P : C_VEL_P + 3] = (gains.velocity_p_xy, gains.velocity_p_xy, gains.velocity_p_z)
    c[C_VEL_I : C_VEL_I + 3] = (gains.velocity_i_xy, gains.velocity_i_xy, gains.velocity_i_z)
    c[C_VEL_D : C_VEL_D + 3] = (gains.velocity_d_xy, gains.velocity_d_xy, gains.velocity_d_z)
    c[C_VEL_MAX_XY] = gains.velocity_max_xy_m_s
    c[C_VEL_MAX_UP] = gains.velocity_max_up_m_s
    c[C_VEL_MAX_DN] = gains.velocity_max_down_m_s
    c[C_VEL_INT_LIM] = gains.velocity_integral_limit_m_s2
    c[C_TILT_MAX] = gains.tilt_max_rad
    c[C_ATT_P : C_ATT_P + 3] = (gains.attitude_p_roll, gains.attitude_p_pitch, gains.attitude_p_yaw)
    c[C_RATE_MAX : C_RATE_MAX + 3] = (
        gains.rate_max_roll_pitch_rad_s,
        gains.rate_max_roll_pitch_rad_s,
        gains.rate_max_yaw_rad_s,
    )
    c[C_RATE_P : C_RATE_P + 3] = (
        gains.rate_p_roll_pitch,
        gains.rate_p_roll_pitch,
        gains.rate_p_yaw,
    )
    c[C_RATE_I : C_RATE_I + 3] = (
        gains.rate_i_roll_pitch,
        gains.rate_i_roll_pitch,
        gains.rate_i_yaw,
    )
    c[C_RATE_D : C_RATE_D + 3] = (
        gains.rate_d_roll_pitch,
        gains.rate_d_roll_pitch,
        gains.rate_d_yaw,
    )
    c[C_RATE_INT_LIM] = gains.rate_integral_limit_rad_s2
    c[C_IDLE_W] = gains.idle_rotor_speed_fraction * params.rotor_speed_max_rad_s
    c[C_THRUST_MAX] = params.max_total_thrust_n
    c[C_THRUST_MIN] = gains.minimum_thrust_fraction * params.max_total_thrust_n
    c[C_MASS] = params.mass_kg
    c[C_GRAVITY] = 9.80665
    c[C_INERTIA : C_INERTIA + 3] = params.inertia_kg_m2
    positions = params.rotor_positions_frd_m()
    directions = params.rotor_spin_directions()
    ratio = params.yaw_moment_coefficient_n_m_s2 / params.thrust_coefficient_n_s2
    allocation = np.vstack(
        [np.ones(4), -positions[:, 1], positions[:, 0], directions * ratio]
    )  # [T, tx, ty, tz] = allocation @ rotor thrusts
    c[C_MIX_INV : C_MIX_INV + 16] = np.linalg.inv(allocation).reshape(16)
    c[C_KT] = params.thrust_coefficient_n_s2
    c[C_W_MIN] = params.rotor_speed_min_rad_s
    c[C_W_MAX] = params.rotor_speed_max_rad_s
    c[C_AIRMODE] = gains.airmode
    return c


def new_setpoint(mode: SetpointMode = SetpointMode.MOTORS_OFF) -> np.ndarray:
    sp = np.full(NSP, np.nan)
    sp[SP_MODE] = float(mode)
    sp[SP_THRUST] = 0.0
    return sp


def new_controller_state() -> np.ndarray:
    return np.zeros(NCS)


# Allocation axes: columns of the inverse allocation (rotor thrusts from [T, tx, ty, tz]).
_AXIS_THRUST = 0
_AXIS_ROLL = 1
_AXIS_PITCH = 2
_AXIS_YAW = 3
# PX4 (ControlAllocationSequentialDesaturation): while yaw is fitted in, the rotors' upper limit
# is raised by this share of their range, and the collective then comes down to make room, so
# yaw keeps some authority at full thrust.
_YAW_MARGIN = 0.15
# Rotors whose share of an axis is below this fraction of the largest share are not used to
# desaturate along it (as PX4: weakly effective rotors would ask for huge moves).
_WEAK_SHARE = 0.2


@njit(cache=True)
def _desaturation_gain(
    c: np.ndarray, axis: int, rotor_n: np.ndarray, min_n: float, max_n: float
) -> float:
    """How far to move along ``axis`` [N or N m] to bring the rotor thrusts ``rotor_n`` [N]
    back into [min_n, max_n]: the largest move needed down plus the largest needed up, so with
    rotors past both limits the move splits the difference."""
    largest = 0.0
    for i in range(4):
        largest = max(largest, abs(c[C_MIX_INV + 4 * i + axis]))
    move_down = 0.0
    move_up = 0.0
    for i in range(4):
        share = c[C_MIX_INV + 4 * i + axis]
        if abs(share) < _WEAK_SHARE * largest:
            continue
        move = 0.0
        if rotor_n[i] < min_n:
            move = (min_n - rotor_n[i]) / share
        elif rotor_n[i] > max_n:
            move = (max_n - rotor_n[i]) / share
        move_down = min(move_down, move)
        move_up = max(move_up, move)
    return move_down + move_up


@njit(cache=True)
def _desaturate(
    c: np.ndarray, axis: int, rotor_n: np.ndarray, min_n: float, max_n: float, down_only: bool
) -> None:
    """Move the rotor thrusts along one axis to reduce their saturation: the full move, then
    half of what is still needed (balances rotors left past opposite limits). ``down_only``
    never moves up (the collective without airmode)."""
    for weight in (1.0, 0.5):
        move = weight * _desaturation_gain(c, axis, rotor_n, min_n, max_n)
        if down_only and move > 0.0:
            return
        for i in range(4):
            rotor_n[i] += move * c[C_MIX_INV + 4 * i + axis]


@njit(cache=True)
def allocate(c: np.ndarray, thrust_n: float, torque_n_m: np.ndarray, rotor_n: np.ndarray) -> None:
    """Rotor thrusts ``rotor_n`` [N] for a collective thrust [N] and body torque [N m], within
    the rotor limits, in PX4's multicopter order (sequential desaturation): roll, pitch and
    collective first, desaturated, then as much yaw as still fits, so yaw is reduced, never
    dropped whole. ``c[C_AIRMODE]`` is MC_AIRMODE: 0 (PX4's default) the collective only comes
    down to make room, 1 it also rises for roll and pitch, 2 for yaw as well."""
    min_n = c[C_KT] * c[C_W_MIN] ** 2
    max_n = c[C_KT] * c[C_W_MAX] ** 2
    airmode = int(c[C_AIRMODE])
    for i in range(4):
        base = C_MIX_INV + 4 * i
        rotor_n[i] = c[base] * thrust_n + c[base + 1] * torque_n_m[0] + c[base + 2] * torque_n_m[1]
        if airmode == 2:
            rotor_n[i] += c[base + 3] * torque_n_m[2]
    if airmode == 0:
        _desaturate(c, _AXIS_THRUST, rotor_n, min_n, max_n, True)
        # What less collective cannot fix comes out of roll, then pitch.
        _desaturate(c, _AXIS_ROLL, rotor_n, min_n, max_n, False)
        _desaturate(c, _AXIS_PITCH, rotor_n, min_n, max_n, False)
    else:
        _desaturate(c, _AXIS_THRUST, rotor_n, min_n, max_n, False)
    if airmode == 2:
        # What the collective could not fix comes out of yaw.
        _desaturate(c, _AXIS_YAW, rotor_n, min_n, max_n, False)
    else:
        for i in range(4):
            rotor_n[i] += c[C_MIX_INV + 4 * i + _AXIS_YAW] * torque_n_m[2]
        yaw_max_n = max_n + _YAW_MARGIN * (max_n - min_n)
        _desaturate(c, _AXIS_YAW, rotor_n, min_n, yaw_max_n, False)
        _desaturate(c, _AXIS_THRUST, rotor_n, min_n, max_n, True)
    for i in range(4):
        rotor_n[i] = min(max(rotor_n[i], min_n), max_n)


@njit(cache=True)
def _mix(c: np.ndarray, thrust: float, torque: np.ndarray, wcmd: np.ndarray) -> None:
    """Rotor speed commands [rad/s] for a collective thrust [N] and body torque [N m]
    (``allocate``)."""
    rotor_n = np.empty(4)
    allocate(c, thrust, torque, rotor_n)
    for i in range(4):
        wcmd[i] = math.sqrt(rotor_n[i] / c[C_KT])


@njit(cache=True)
def _quat_mul(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    out[0] = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3]
    out[1] = a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2]
    out[2] = a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1]
    out[3] = a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0]


@njit(cache=True)
def _yaw_of(q: np.ndarray) -> float:
    return math.atan2(2.0 * (q[0] * q[3] + q[1] * q[2]), 1.0 - 2.0 * (q[2] ** 2 + q[3] ** 2))


@njit(cache=True)
def _attitude_from_thrust_dir(bz: np.ndarray, yaw: float, out: np.ndarray) -> None:
    """Quaternion whose body z is ``bz`` (unit, NED) with the heading ``yaw`` (PX4's
    bodyzToAttitude)."""
    yc0 = -math.sin(yaw)
    yc1 = math.cos(yaw)
    # bx = yc x bz, normalized
    bx0 = yc1 * bz[2]
    bx1 = -yc0 * bz[2]
    bx2 = yc0 * bz[1] - yc1 * bz[0]
    n = math.sqrt(bx0 * bx0 + bx1 * bx1 + bx2 * bx2)
    if n < 1e-9:
        bx0, bx1, bx2 = 0.0, 0.0, 1.0
        n = 1.0
    bx0 /= n
    bx1 /= n
    bx2 /= n
    # by = bz x bx
    by0 = bz[1] * bx2 - bz[2] * bx1
    by1 = bz[2] * bx0 - bz[0] * bx2
    by2 = bz[0] * bx1 - bz[1] * bx0
    m00, m01, m02 = bx0, by0, bz[0]
    m10, m11, m12 = bx1, by1, bz[1]
    m20, m21, m22 = bx2, by2, bz[2]
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = math.sqrt(tr + 1.0) * 2.0
        out[0] = 0.25 * s
        out[1] = (m21 - m12) / s
        out[2] = (m02 - m20) / s
        out[3] = (m10 - m01) / s
    elif m00 > m11 and m00 > m22:
        s = math.sqrt(1.0 + m00 - m11 - m22) * 2.0
        out[0] = (m21 - m12) / s
        out[1] = 0.25 * s
        out[2] = (m01 + m10) / s
        out[3] = (m02 + m20) / s
    elif m11 > m22:
        s = math.sqrt(1.0 + m11 - m00 - m22) * 2.0
        out[0] = (m02 - m20) / s
        out[1] = (m01 + m10) / s
        out[2] = 0.25 * s
        out[3] = (m12 + m21) / s
    else:
        s = math.sqrt(1.0 + m22 - m00 - m11) * 2.0
        out[0] = (m10 - m01) / s
        out[1] = (m02 + m20) / s
        out[2] = (m12 + m21) / s
        out[3] = 0.25 * s


@njit(cache=True)
def controller_update(
    x: np.ndarray, cs: np.ndarray, c: np.ndarray, sp: np.ndarray, dt: float
) -> None:
    """One controller tick: reads state ``x`` and setpoint ``sp``, writes rotor speed commands
    into ``cs[CS_WCMD:CS_WCMD+4]``."""
    mode = int(sp[SP_MODE])
    wcmd = cs[CS_WCMD : CS_WCMD + 4]
    q = x[dyn.QW : dyn.QW + 4]
    if mode == 0 or mode == 1:
        for i in range(CS_PRIMED + 1):
            cs[i] = 0.0
        cs[CS_YAW_HOLD_VALID] = 0.0
        cs[CS_THRUST_N] = 0.0
        idle = c[C_IDLE_W] if mode == 1 else 0.0
        for i in range(4):
            wcmd[i] = idle
        return

    g = c[C_GRAVITY]
    q_sp = np.empty(4)
    rate_sp = np.zeros(3)
    thrust = 0.0
    yaw_rate_ff = 0.0
    if mode == 2:
        vel_sp = np.empty(3)
        acc_sp = np.empty(3)
        for i in range(3):
            pos_i = sp[SP_POS + i]
            vel_i = sp[SP_VEL + i]
            if math.isfinite(pos_i):
                vel_sp[i] = c[C_POS_P + i] * (pos_i - x[dyn.PX + i])
                if math.isfinite(vel_i):
                    vel_sp[i] += vel_i
            elif math.isfinite(vel_i):
                vel_sp[i] = vel_i
            else:
                vel_sp[i] = math.nan
        # PX4's speed limits on the velocity setpoint.
        if math.isfinite(vel_sp[0]) and math.isfinite(vel_sp[1]):
            vxy = math.sqrt(vel_sp[0] ** 2 + vel_sp[1] ** 2)
            if vxy > c[C_VEL_MAX_XY]:
                vel_sp[0] *= c[C_VEL_MAX_XY] / vxy
                vel_sp[1] *= c[C_VEL_MAX_XY] / vxy
        if math.isfinite(vel_sp[2]):
            vel_sp[2] = min(max(vel_sp[2], -c[C_VEL_MAX_UP]), c[C_VEL_MAX_DN])
        primed = cs[CS_PRIMED] > 0.5
        vel_err = np.zeros(3)
        for i in range(3):
            acc_ff = sp[SP_ACC + i]
            if not math.isfinite(acc_ff):
                acc_ff = 0.0
            if math.isfinite(vel_sp[i]):
                vel_err[i] = vel_sp[i] - x[dyn.VX + i]
                dvel = 0.0
                if primed:
                    dvel = (x[dyn.VX + i] - cs[CS_PREV_VEL + i]) / dt
                acc_sp[i] = (
                    c[C_VEL_P + i] * vel_err[i]
                    + cs[CS_VEL_INT + i]
                    - c[C_VEL_D + i] * dvel
                    + acc_ff
                )
            else:
                cs[CS_VEL_INT + i] = 0.0
                acc_sp[i] = acc_ff
            cs[CS_PREV_VEL + i] = x[dyn.VX + i]
        # Specific thrust needed, NED: f = a - g e_z; the body z axis points along -f.
        f0 = acc_sp[0]
        f1 = acc_sp[1]
        f2 = acc_sp[2] - g
        vertical_saturated = False
        if f2 > -0.1 * g:
            f2 = -0.1 * g  # never ask to push down: keep some upward thrust
            vertical_saturated = True
        # Tilt limit: shrink the horizontal part.
        horizontal = math.sqrt(f0 * f0 + f1 * f1)
        max_horizontal = -f2 * math.tan(c[C_TILT_MAX])
        tilt_saturated = horizontal > max_horizontal
        if tilt_saturated:
            f0 *= max_horizontal / horizontal
            f1 *= max_horizontal / horizontal
        # Anti-windup: integrate only the axes that are not saturated (PX4 does likewise).
        lim = c[C_VEL_INT_LIM]
        for i in range(3):
            if not math.isfinite(vel_sp[i]):
                continue
            if (i < 2 and tilt_saturated) or (i == 2 and vertical_saturated):
                continue
            integral = cs[CS_VEL_INT + i] + c[C_VEL_I + i] * vel_err[i] * dt
            cs[CS_VEL_INT + i] = min(max(integral, -lim), lim)
        norm = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
        bz = np.array([-f0 / norm, -f1 / norm, -f2 / norm])
        thrust = c[C_MASS] * norm
        # A yaw setpoint is taken as it comes, as PX4 takes offboard trajectory setpoints:
        # MPC_YAWRAUTO_MAX (60 deg/s) and MPC_YAWRAUTO_ACC slew only its auto missions, goto
        # and orbit; here MC_YAW_P and MC_YAWRATE_MAX (below) bound the turn.
        yaw_sp = sp[SP_YAW]
        if math.isfinite(yaw_sp):
            cs[CS_YAW_HOLD] = yaw_sp
            cs[CS_YAW_HOLD_VALID] = 1.0
        else:
            if cs[CS_YAW_HOLD_VALID] < 0.5:
                cs[CS_YAW_HOLD] = _yaw_of(q)
                cs[CS_YAW_HOLD_VALID] = 1.0
            if math.isfinite(sp[SP_YAW_RATE]):
                yaw_rate_ff = sp[SP_YAW_RATE]
                cs[CS_YAW_HOLD] += yaw_rate_ff * dt
        _attitude_from_thrust_dir(bz, cs[CS_YAW_HOLD], q_sp)
        cs[CS_PRIMED] = 1.0
    else:
        thrust = min(max(sp[SP_THRUST], 0.0), 1.0) * c[C_THRUST_MAX]
        cs[CS_YAW_HOLD_VALID] = 0.0
        if mode == 3:
            for i in range(4):
                q_sp[i] = sp[SP_QUAT + i]
            nq = math.sqrt(q_sp[0] ** 2 + q_sp[1] ** 2 + q_sp[2] ** 2 + q_sp[3] ** 2)
            for i in range(4):
                q_sp[i] /= nq
            if math.isfinite(sp[SP_YAW_RATE]):
                yaw_rate_ff = sp[SP_YAW_RATE]

    if mode == 4:
        for i in range(3):
            rate_sp[i] = sp[SP_RATES + i]
    else:
        # Attitude P on the quaternion error (PX4's mc_att_control, without yaw weighting).
        q_inv = np.array([q[0], -q[1], -q[2], -q[3]])
        q_err = np.empty(4)
        _quat_mul(q_inv, q_sp, q_err)
        sign = 1.0 if q_err[0] >= 0.0 else -1.0
        for i in range(3):
            rate_sp[i] = 2.0 * sign * q_err[1 + i] * c[C_ATT_P + i]
        rate_sp[2] += yaw_rate_ff
    for i in range(3):
        lim = c[C_RATE_MAX + i]
        rate_sp[i] = min(max(rate_sp[i], -lim), lim)

    thrust = min(max(thrust, c[C_THRUST_MIN]), c[C_THRUST_MAX])
    cs[CS_THRUST_N] = thrust

    # Rate PID with derivative on the measurement, then torque from I alpha + w x I w.
    alpha = np.empty(3)
    w = x[dyn.WX : dyn.WX + 3]
    primed_rate = cs[CS_PRIMED] > 0.5 or mode != 2
    for i in range(3):
        err = rate_sp[i] - w[i]
        integral = cs[CS_RATE_INT + i] + c[C_RATE_I + i] * err * dt
        lim = c[C_RATE_INT_LIM]
        integral = min(max(integral, -lim), lim)
        cs[CS_RATE_INT + i] = integral
        dw = (w[i] - cs[CS_PREV_RATE + i]) / dt if primed_rate else 0.0
        cs[CS_PREV_RATE + i] = w[i]
        alpha[i] = c[C_RATE_P + i] * err + integral - c[C_RATE_D + i] * dw
    ix = c[C_INERTIA]
    iy = c[C_INERTIA + 1]
    iz = c[C_INERTIA + 2]
    torque = np.empty(3)
    torque[0] = ix * alpha[0] + (iz - iy) * w[1] * w[2]
    torque[1] = iy * alpha[1] + (ix - iz) * w[2] * w[0]
    torque[2] = iz * alpha[2] + (iy - ix) * w[0] * w[1]
    _mix(c, thrust, torque, wcmd)


# Columns of a tracking log row.
LOG_POS = 0
LOG_VEL = 3
LOG_LOAD_ANGLES = 6
LOG_LOAD_RATES = 8
LOG_LOAD_POS = 10
LOG_QUAT = 13
NLOG = 17


@njit(cache=True)
def write_log_row(
    x: np.ndarray, p: np.ndarray, row: np.ndarray, pos: np.ndarray, vel: np.ndarray
) -> None:
    """One tracking-log row (LOG_* columns) from the state; ``pos``, ``vel`` are scratch."""
    for i in range(3):
        row[LOG_POS + i] = x[dyn.PX + i]
        row[LOG_VEL + i] = x[dyn.VX + i]
    row[LOG_LOAD_ANGLES] = x[dyn.LOAD_PHI]
    row[LOG_LOAD_ANGLES + 1] = x[dyn.LOAD_THETA]
    row[LOG_LOAD_RATES] = x[dyn.LOAD_DPHI]
    row[LOG_LOAD_RATES + 1] = x[dyn.LOAD_DTHETA]
    if p[dyn.P_LOAD_MASS] > 0.0:
        dyn.load_kinematics(x, p, pos, vel)
    else:
        for i in range(3):
            pos[i] = x[dyn.PX + i]
    for i in range(3):
        row[LOG_LOAD_POS + i] = pos[i]
    for i in range(4):
        row[LOG_QUAT + i] = x[dyn.QW + i]

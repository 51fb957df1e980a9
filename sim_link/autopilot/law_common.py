"""What the selectable control laws share: the extended parameter and state layouts, and small
compiled helpers (Euler angles, yaw hold, attitude from a desired acceleration).

Every law reads the cascade's parameter vector (``controller.pack_controller``: mixer, mass
model, nominal inertia, limits) and appends its own block after ``controller.NC``; likewise its
state follows the cascade's ``controller.NCS`` entries. So one flat parameter vector and one
state vector serve every law, and the cascade kernel runs unchanged on them (it reads only its
own prefix). The laws fall back on the cascade's attitude and rate loops for the setpoint modes
they do not fly themselves (see ``laws``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from sim_link.autopilot import controller as ctl

# Law codes in the parameter vector (``ControllerKind.code``).
KIND_CASCADE = 0
KIND_LEAD_LAG = 1
KIND_FL = 2
KIND_ADAPTIVE_FL = 3

# Extended parameter layout (after the cascade's ctl.NC entries).
L_KIND = ctl.NC  # law code
L_BODY_MASS = L_KIND + 1  # rigid-body mass that carries r_G [kg] (vehicle + any fixed load)
L_DAMP_LIN = L_BODY_MASS + 1  # 3, nominal linear damping, body axes [N s/m]
L_DAMP_ANG = L_DAMP_LIN + 3  # 3, nominal angular damping [N m s]
L_ERR_MAX_XY = L_DAMP_ANG + 3  # position error clamp, horizontal [m]
L_ERR_MAX_Z = L_ERR_MAX_XY + 1  # position error clamp, vertical [m]
# Lead-lag: six loops (x, y, z, roll, pitch, yaw), each (gain, zero rad/s, pole rad/s).
L_LL = L_ERR_MAX_Z + 1  # 18
L_LL_VEL_P = L_LL + 18  # 3, P on velocity for axes flown by velocity alone [1/s]
# Feedback linearization: PD gains on the linearized outputs (z, roll, pitch, yaw) and the outer
# x/y cascade.
L_FL_KP = L_LL_VEL_P + 3  # 4 [1/s^2]
L_FL_KD = L_FL_KP + 4  # 4 [1/s]
L_FL_XY_KP = L_FL_KD + 4  # [1/s^2]
L_FL_XY_KD = L_FL_XY_KP + 1  # [1/s]
# Adaptive feedback linearization.
L_AD_GAMMA = L_FL_XY_KD + 1  # 3, adaptation gains (diagonal Gamma)
L_AD_P12 = L_AD_GAMMA + 3  # 4, Lyapunov P off-diagonal per output (z, roll, pitch, yaw)
L_AD_P22 = L_AD_P12 + 4  # 4, Lyapunov P velocity entry per output
L_AD_BOUND = L_AD_P22 + 4  # 3, |r_G hat| box [m]
L_AD_MIN_THRUST = L_AD_BOUND + 3  # adapt only above this thrust [N] (frozen on the ground)
NC_LAW = L_AD_MIN_THRUST + 1

# Extended controller state layout (after the cascade's ctl.NCS entries).
LS_LL_XI = ctl.NCS  # 6, lead-lag filter states
LS_LL_ON = LS_LL_XI + 6  # 6, 1.0 once a loop's filter is initialized
LS_COG_EST = LS_LL_ON + 6  # 3, CoG estimate r_G hat, body FRD [m]
LS_ATT_REF = LS_COG_EST + 3  # 3, last attitude reference (roll, pitch, yaw) [rad]
LS_PREV_W = LS_ATT_REF + 3  # 3, body rates at the previous tick (measured omega')
LS_PREV_W_VALID = LS_PREV_W + 3  # 1.0 once LS_PREV_W holds a sample
NCS_LAW = LS_PREV_W_VALID + 1

LOOP_X, LOOP_Y, LOOP_Z, LOOP_ROLL, LOOP_PITCH, LOOP_YAW = 0, 1, 2, 3, 4, 5


@njit(cache=True)
def euler_zyx(q: np.ndarray, out: np.ndarray) -> None:
    """(roll, pitch, yaw) of a unit quaternion (w, x, y, z), ZYX as PX4 reports them."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    out[0] = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    out[1] = math.asin(min(1.0, max(-1.0, 2.0 * (w * y - z * x))))
    out[2] = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


@njit(cache=True)
def wrap_pi(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def yaw_reference(
    cs: np.ndarray, sp: np.ndarray, q: np.ndarray, dt: float, out: np.ndarray
) -> None:
    """Yaw setpoint and yaw-rate feed-forward with the cascade's hold logic: a NaN yaw holds the
    heading (integrating a given yaw rate)."""
    yaw_sp = sp[ctl.SP_YAW]
    rate_ff = 0.0
    if math.isfinite(yaw_sp):
        cs[ctl.CS_YAW_HOLD] = yaw_sp
        cs[ctl.CS_YAW_HOLD_VALID] = 1.0
    else:
        if cs[ctl.CS_YAW_HOLD_VALID] < 0.5:
            cs[ctl.CS_YAW_HOLD] = math.atan2(
                2.0 * (q[0] * q[3] + q[1] * q[2]), 1.0 - 2.0 * (q[2] ** 2 + q[3] ** 2)
            )
            cs[ctl.CS_YAW_HOLD_VALID] = 1.0
        if math.isfinite(sp[ctl.SP_YAW_RATE]):
            rate_ff = sp[ctl.SP_YAW_RATE]
            cs[ctl.CS_YAW_HOLD] += rate_ff * dt
    out[0] = cs[ctl.CS_YAW_HOLD]
    out[1] = rate_ff


@njit(cache=True)
def clamp(value: float, limit: float) -> float:
    return min(max(value, -limit), limit)


@njit(cache=True)
def attitude_from_acceleration(
    acc_ned: np.ndarray, yaw: float, g: float, tilt_max: float, out: np.ndarray
) -> None:
    """Roll and pitch that point the thrust along the specific force ``acc - g e_z`` at heading
    ``yaw`` (exact inversion, with the cascade's tilt limit and "never push down" floor).
    ``out`` = (roll, pitch)."""
    f0 = acc_ned[0]
    f1 = acc_ned[1]
    f2 = acc_ned[2] - g
    if f2 > -0.1 * g:
        f2 = -0.1 * g
    horizontal = math.sqrt(f0 * f0 + f1 * f1)
    max_horizontal = -f2 * math.tan(tilt_max)
    if horizontal > max_horizontal:
        f0 *= max_horizontal / horizontal
        f1 *= max_horizontal / horizontal
    cy = math.cos(yaw)
    sy = math.sin(yaw)
    fc0 = cy * f0 + sy * f1  # in the heading frame
    fc1 = -sy * f0 + cy * f1
    norm = math.sqrt(f0 * f0 + f1 * f1 + f2 * f2)
    # Body z = -f/|f| = Rz(yaw) [sin(pitch) cos(roll), -sin(roll), cos(pitch) cos(roll)].
    out[0] = math.asin(min(1.0, max(-1.0, fc1 / norm)))
    out[1] = math.atan2(-fc0, -f2)


@njit(cache=True)
def attitude_setpoint_reference(sp: np.ndarray, c: np.ndarray, ref: np.ndarray) -> float:
    """ATTITUDE/RATES-style setpoint for the Euler-angle laws: ``ref[:3]`` = (roll, pitch, yaw)
    of the setpoint quaternion (normalized here); returns the collective thrust [N]."""
    qs = np.empty(4)
    for i in range(4):
        qs[i] = sp[ctl.SP_QUAT + i]
    nq = math.sqrt(qs[0] ** 2 + qs[1] ** 2 + qs[2] ** 2 + qs[3] ** 2)
    for i in range(4):
        qs[i] /= nq
    euler_zyx(qs, ref)
    return min(max(sp[ctl.SP_THRUST], 0.0), 1.0) * c[ctl.C_THRUST_MAX]

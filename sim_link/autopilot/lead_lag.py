"""Palunko's baseline controller (section 3.1): a cascade of lead-lag controllers, no integrators.

Designed on the model linearized about hover (Palunko eq. 3.1), one loop per axis:

    x error  --C_x-->  a_x   \\                       pitch error --C_pitch--> pitch accel
                              > heading frame -> refs                                     \\
    y error  --C_y-->  a_y   /  pitch = -a_fwd / g,    roll error  --C_roll-->  roll accel   > mixer
                                roll  =  a_right / g   yaw error   --C_yaw-->   yaw accel   /
    z error  --C_z-->  a_z  ->  thrust = m (g - a_z)

The cascade sits over (pitch <-> x) and (roll <-> y) as in Palunko's Figure 3.1. Each C is a
lead network ``C(s) = K (1 + s/z) / (1 + s/p)`` with p > z: DC gain K, zero z, pole p [rad/s]. A
lead network is a PD controller with a filtered derivative, which is what Palunko's "lead-lag
(PD)" cascade amounts to; with no integrator, a constant disturbance such as the gravity torque
of a shifted CoG leaves a steady error (seed Figure 4.4). Angular accelerations become torques
through the nominal inertia only (a linear design: no gyroscopic cancellation).

Each filter is discretized exactly for a zero-order-held error at the controller rate, and
initialized at its DC state on the first tick of a loop, so switching a loop on does not kick.
Axes flown by velocity alone (a NaN position, as PX4 takes off and lands) use a P loop on the
velocity error. Modes: TRAJECTORY and ATTITUDE are flown here; RATES, IDLE and MOTORS_OFF go to
the cascade's rate loop and mixer.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from numba import njit

from sim_link.autopilot import controller as ctl
from sim_link.autopilot import law_common as lc
from sim_link.physics import dynamics as dyn


@dataclass(frozen=True)
class LeadLag:
    """``C(s) = gain (1 + s/zero) / (1 + s/pole)``, pole > zero > 0 [rad/s]: a lead network."""

    gain: float
    zero_rad_s: float
    pole_rad_s: float

    def __post_init__(self) -> None:
        for f in fields(self):
            value = float(getattr(self, f.name))
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"lead-lag {f.name} must be finite and > 0, got {value!r}")
            object.__setattr__(self, f.name, value)
        if self.pole_rad_s <= self.zero_rad_s:
            raise ValueError(
                f"lead-lag pole_rad_s ({self.pole_rad_s}) must be > zero_rad_s ({self.zero_rad_s})"
            )


LOOP_NAMES = ("x", "y", "z", "roll", "pitch", "yaw")


@dataclass(frozen=True)
class LeadLagGains:
    """The six loops of the lead-lag cascade (pole placement on the hover linearization).

    Position loops output acceleration [m/s^2 per m]; attitude loops angular acceleration
    [rad/s^2 per rad]. Crossovers about 2.5 rad/s (x, y), 3 rad/s (z), 20 rad/s (roll, pitch)
    and 6 rad/s (yaw), each with a zero and pole a factor 3 either side (about 53 degrees of
    phase lead at crossover).
    """

    x: LeadLag = LeadLag(2.1, 0.83, 7.5)
    y: LeadLag = LeadLag(2.1, 0.83, 7.5)
    z: LeadLag = LeadLag(3.0, 1.0, 9.0)
    roll: LeadLag = LeadLag(133.0, 6.7, 60.0)
    pitch: LeadLag = LeadLag(133.0, 6.7, 60.0)
    yaw: LeadLag = LeadLag(12.0, 2.0, 18.0)
    velocity_p_xy: float = 1.8  # axes flown by velocity alone [1/s]
    velocity_p_z: float = 4.0
    position_error_max_m: float = 2.0  # the position error fed to the loops is clamped to this

    def __post_init__(self) -> None:
        for name in LOOP_NAMES:
            if not isinstance(getattr(self, name), LeadLag):
                raise ValueError(f"lead-lag loop {name} must be a LeadLag")
        for name in ("velocity_p_xy", "velocity_p_z", "position_error_max_m"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"lead-lag gain {name} must be finite and > 0, got {value!r}")

    def loops(self) -> tuple[LeadLag, ...]:
        return tuple(getattr(self, name) for name in LOOP_NAMES)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LeadLagGains:
        """Inverse of ``as_dict`` (e.g. a gains file written by ``tune``); unknown keys raise."""
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"unknown lead-lag gain(s): {', '.join(sorted(unknown))}")
        values: dict[str, Any] = {}
        for key, value in data.items():
            values[key] = LeadLag(**value) if key in LOOP_NAMES else float(value)
        return cls(**values)


def pack(c: np.ndarray, gains: LeadLagGains) -> None:
    """Write the lead-lag block of the extended parameter vector ``c``."""
    for i, loop in enumerate(gains.loops()):
        c[lc.L_LL + 3 * i : lc.L_LL + 3 * i + 3] = (loop.gain, loop.zero_rad_s, loop.pole_rad_s)
    c[lc.L_LL_VEL_P : lc.L_LL_VEL_P + 3] = (
        gains.velocity_p_xy,
        gains.velocity_p_xy,
        gains.velocity_p_z,
    )
    c[lc.L_ERR_MAX_XY] = gains.position_error_max_m
    c[lc.L_ERR_MAX_Z] = gains.position_error_max_m


@njit(cache=True)
def _lead(cs: np.ndarray, c: np.ndarray, loop: int, error: float, dt: float) -> float:
    """One tick of loop ``loop``: C(s) = K (1 + s/z)/(1 + s/p) = K p/z (1 + (z - p)/(s + p))."""
    k = c[lc.L_LL + 3 * loop]
    zero = c[lc.L_LL + 3 * loop + 1]
    pole = c[lc.L_LL + 3 * loop + 2]
    i = lc.LS_LL_XI + loop
    if cs[lc.LS_LL_ON + loop] < 0.5:
        cs[i] = error / pole  # DC state: no kick when a loop starts
        cs[lc.LS_LL_ON + loop] = 1.0
    xi = cs[i]
    u = k * pole / zero * (error + (zero - pole) * xi)
    decay = math.exp(-pole * dt)
    cs[i] = decay * xi + (1.0 - decay) / pole * error
    return u


@njit(cache=True)
def update(x: np.ndarray, cs: np.ndarray, c: np.ndarray, sp: np.ndarray, dt: float) -> None:
    """One controller tick (same contract as ``controller.controller_update``)."""
    mode = int(sp[ctl.SP_MODE])
    if mode != 2 and mode != 3:
        for i in range(6):
            cs[lc.LS_LL_ON + i] = 0.0
        ctl.controller_update(x, cs, c, sp, dt)
        return
    g = c[ctl.C_GRAVITY]
    q = x[dyn.QW : dyn.QW + 4]
    euler = np.empty(3)
    lc.euler_zyx(q, euler)
    ref = np.empty(3)  # roll, pitch, yaw references
    if mode == 2:
        acc = np.empty(3)
        for i in range(3):
            acc_ff = sp[ctl.SP_ACC + i]
            if not math.isfinite(acc_ff):
                acc_ff = 0.0
            pos_i = sp[ctl.SP_POS + i]
            vel_i = sp[ctl.SP_VEL + i]
            limit = c[lc.L_ERR_MAX_XY] if i < 2 else c[lc.L_ERR_MAX_Z]
            if math.isfinite(pos_i):
                acc[i] = _lead(cs, c, i, lc.clamp(pos_i - x[dyn.PX + i], limit), dt) + acc_ff
            else:
                cs[lc.LS_LL_ON + i] = 0.0
                acc[i] = acc_ff
                if math.isfinite(vel_i):
                    acc[i] += c[lc.L_LL_VEL_P + i] * (vel_i - x[dyn.VX + i])
        yaw = np.empty(2)
        lc.yaw_reference(cs, sp, q, dt, yaw)
        ref[2] = yaw[0]
        # Hover linearization (Palunko 3.1): x'' = -g pitch, y'' = g roll in the heading frame.
        cy = math.cos(euler[2])
        sy = math.sin(euler[2])
        forward = cy * acc[0] + sy * acc[1]
        right = -sy * acc[0] + cy * acc[1]
        ref[0] = right / g
        ref[1] = -forward / g
        tilt = math.sqrt(ref[0] ** 2 + ref[1] ** 2)
        if tilt > c[ctl.C_TILT_MAX]:  # limit the combined tilt, keeping its direction
            ref[0] *= c[ctl.C_TILT_MAX] / tilt
            ref[1] *= c[ctl.C_TILT_MAX] / tilt
        thrust = c[ctl.C_MASS] * (g - acc[2])
        cs[ctl.CS_PRIMED] = 1.0
    else:
        thrust = lc.attitude_setpoint_reference(sp, c, ref)
        cs[ctl.CS_YAW_HOLD_VALID] = 0.0
        for i in range(3):
            cs[lc.LS_LL_ON + i] = 0.0
    for i in range(3):
        cs[lc.LS_ATT_REF + i] = ref[i]
    thrust = min(max(thrust, c[ctl.C_THRUST_MIN]), c[ctl.C_THRUST_MAX])
    cs[ctl.CS_THRUST_N] = thrust
    torque = np.empty(3)
    torque[0] = c[ctl.C_INERTIA] * _lead(cs, c, lc.LOOP_ROLL, ref[0] - euler[0], dt)
    torque[1] = c[ctl.C_INERTIA + 1] * _lead(cs, c, lc.LOOP_PITCH, ref[1] - euler[1], dt)
    torque[2] = c[ctl.C_INERTIA + 2] * _lead(cs, c, lc.LOOP_YAW, lc.wrap_pi(ref[2] - euler[2]), dt)
    ctl._mix(c, thrust, torque, cs[ctl.CS_WCMD : ctl.CS_WCMD + 4])

"""Input-output feedback linearization (Palunko section 3.2) and its model-reference adaptive
version for an unknown centre of gravity (section 4.2).

Model and outputs
-----------------
The nominal model is Palunko's rigid body (2.5, 2.8, 2.11) with the CoG at the body origin:
world NED position p, velocity v, ZYX Euler angles eta = (phi, theta, psi), body rates omega,

    m v'      = m g e_z - T R e_z + R F_d(v)               (thrust T along body -z)
    I omega'  = tau - omega x I omega - D_w omega
    eta'      = W(eta) omega

with the four inputs u = (T, tau). The outputs are y = (z, phi, theta, psi). Each has relative
degree 2:

    z''   = g - (T/m) cos(phi) cos(theta) + F_dz/m
    eta'' = W' omega + W I^-1 (tau - omega x I omega - D_w omega)

and the decoupling matrix alpha(q) = diag(-cos(phi) cos(theta)/m, W I^-1) is nonsingular away
from |phi|, |theta| = 90 deg, so u = alpha^-1 (-b(q) + vartheta) makes y'' = vartheta, and
vartheta = y_ref'' + K_d (y_ref' - y') + K_p (y_ref - y) places the poles (Palunko 3.2: tau =
C(nu) nu + D nu + G(eta) + M vartheta on these outputs).

Zero dynamics (Palunko 3.2, Theorem 3.2.1)
---------------------------------------
The total relative degree is 2 + 2 + 2 + 2 = 8 < n = 12, so the system is only partially
linearizable and four states are left over: x, y and their rates. Holding the outputs at zero
(z, phi, theta, psi = 0 for all t, hence level and T = m g) leaves, on the set Z* where the
outputs and their first derivatives vanish,

    x'' = -(c_x/m) x',   y'' = -(c_y/m) y'      (Palunko 3.4; c = linear damping)

Each is a second-order linear system with eigenvalues 0 and -c/m: every trajectory converges to
the equilibrium subspace (x, y constant, zero velocity), so the zero dynamics are stable (not
asymptotically: position is neutral). With the hummingbird's damping 0.05 N s/m, c/m = 0.1 1/s.
This is what licenses the design: the linearized outputs can be driven by pole placement while
the zero dynamics stay bounded, and an outer cascade (x, y) -> desired acceleration ->
(phi_ref, theta_ref) then stabilizes the neutral part, as in Palunko's Figure 3.4.

Outer loop: a_xy = a_ref + k_d (v_ref - v) + k_p (p_ref - p); with the z loop's vartheta_z this
gives the specific force a - g e_z, whose direction sets (phi_ref, theta_ref) at the commanded
heading (exact inversion, tilt limited). The references' own derivatives are taken as zero
(time-scale separation: the attitude poles sit a factor 10 above the position poles).

Unmodelled CoG (section 4.1)
----------------------------
The plain law (``fl``) uses the nominal model, CoG at the origin. A CoG offset r_G adds the
gravity torque r_G x m g R^T e_z and couples translation and rotation; it is a perturbation
Delta f that violates the robust-linearization conditions (Palunko 4.2, 4.3), and with no
integrator the PD loops leave a steady attitude and position error.

Adaptive law (section 4.2)
--------------------------
About the body origin the CoG enters linearly (Palunko 4.6):

    force:  m (v_b' + omega x v_b) + m (S(omega') + S(omega)^2) r_G = F
    torque: I_O omega' + omega x I_O omega - m S(a_b) r_G = T,   a_b = R^T (v' - g e_z)

so the certainty-equivalence law adds Phi(nu, eta) r_hat with the regressor (eq. 4.5)

    Phi_tau = -m S(a_b)                         (torque rows)
    Phi_z   = m [R (S(omega') + S(omega)^2)]_z  (world-z force row)

Deviation from Palunko: Phi is evaluated on measured signals, not on the commanded
accelerations vartheta. a_b is the specific force the thrust and damping produce, (0, 0, -T/m)
+ D v_b / m in the body frame, and omega' the body rates differenced over one tick. With
vartheta in their place, a wrong estimate makes the outer loop command an acceleration the
vehicle cannot reach, and those phantom accelerations bias the update: in this plant a 5 cm
offset then stalls at 1.5 cm with r_hat_z run to its bound. With measured signals the fixed
points of the update are the true CoG (in x, y), and r_G,z drops out of the torque rows, as it
does physically (the thrust acts along body z through the origin).

and the output errors e_i = y_ref,i - y_i obey e'' = -K_p e - K_d e' - Psi gamma_tilde, with
gamma_tilde = r_hat - r_G and Psi = [Phi_z / m_total; W I^-1 Phi_tau]. With V = e^T P e +
gamma_tilde^T Gamma^-1 gamma_tilde, P from A^T P + P A = -Q per output, the update law

    r_hat' = -Gamma Phi^T B^T P e = Gamma Psi^T s,   s_i = P12_i e_i + P22_i e_i'

gives V' = -e^T Q e <= 0 (Theorem 4.2.1: e -> 0 by Barbalat, gamma_tilde bounded). Here it is
projected onto the box |r_hat_i| <= bound_i (the update is zeroed when it would leave the box,
which keeps V' <= 0), and frozen while the thrust is below a fraction of hover (on the ground).
r_G,z is observable only through the small omega' x r_G and omega x (omega x r_G) terms of the
z row, so in hover its estimate stays where it is: a CoG below or above the rotor plane is not
learnt (it does not disturb the attitude either).

Modes: TRAJECTORY and ATTITUDE (given thrust; the attitude outputs only) are flown here; RATES,
IDLE and MOTORS_OFF go to the cascade's rate loop and mixer. The estimate is kept across
disarming (a learned parameter) and reset with the controller state.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
from numba import njit
from scipy.linalg import solve_continuous_lyapunov

from sim_link.autopilot import controller as ctl
from sim_link.autopilot import law_common as lc
from sim_link.physics import dynamics as dyn


def _check_positive(owner: str, name: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{owner} {name} must be finite and > 0, got {value!r}")
    return value


@dataclass(frozen=True)
class FeedbackLinearizationGains:
    """Pole placement on the linearized outputs: y'' = vartheta = K_p e + K_d e'.

    Defaults: double poles at 3 rad/s (z), 20 rad/s (roll, pitch), 6 rad/s (yaw) and 2 rad/s
    for the outer x/y cascade.
    """

    kp_z: float = 9.0  # [1/s^2]
    kd_z: float = 6.0  # [1/s]
    kp_roll_pitch: float = 400.0
    kd_roll_pitch: float = 40.0
    kp_yaw: float = 36.0
    kd_yaw: float = 12.0
    kp_xy: float = 4.0
    kd_xy: float = 4.0
    position_error_max_m: float = 2.0  # the position error fed to the loops is clamped to this

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(
                self,
                f.name,
                _check_positive("feedback-linearization gain", f.name, getattr(self, f.name)),
            )

    def output_gains(self) -> tuple[tuple[float, float], ...]:
        """(kp, kd) per linearized output: z, roll, pitch, yaw."""
        return (
            (self.kp_z, self.kd_z),
            (self.kp_roll_pitch, self.kd_roll_pitch),
            (self.kp_roll_pitch, self.kd_roll_pitch),
            (self.kp_yaw, self.kd_yaw),
        )


@dataclass(frozen=True)
class AdaptiveFlGains:
    """Feedback linearization plus the CoG update law r_hat' = Gamma Psi^T s (section 4.2)."""

    feedback: FeedbackLinearizationGains = FeedbackLinearizationGains()
    adaptation_rate: tuple[float, float, float] = (0.5, 0.5, 0.5)  # diagonal Gamma
    lyapunov_q: tuple[float, float] = (1.0, 0.01)  # Q = diag(q_e, q_e') per output
    cog_bound_m: tuple[float, float, float] = (0.05, 0.05, 0.05)  # projection box |r_hat_i|
    min_thrust_fraction: float = 0.5  # adapt only above this fraction of the hover thrust

    def __post_init__(self) -> None:
        if not isinstance(self.feedback, FeedbackLinearizationGains):
            raise ValueError("adaptive gains: feedback must be FeedbackLinearizationGains")
        for name, size in (("adaptation_rate", 3), ("lyapunov_q", 2), ("cog_bound_m", 3)):
            values = tuple(float(v) for v in getattr(self, name))
            if len(values) != size:
                raise ValueError(f"adaptive gain {name} must have {size} values, got {len(values)}")
            for v in values:
                _check_positive("adaptive gain", name, v)
            object.__setattr__(self, name, values)
        fraction = float(self.min_thrust_fraction)
        if not (math.isfinite(fraction) and 0.0 <= fraction < 1.0):
            raise ValueError(f"adaptive gain min_thrust_fraction must be in [0, 1), got {fraction}")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def lyapunov_weights(kp: float, kd: float, q: tuple[float, float]) -> tuple[float, float]:
    """(P12, P22) of the solution of A^T P + P A = -diag(q) for A = [[0, 1], [-kp, -kd]]."""
    a = np.array([[0.0, 1.0], [-kp, -kd]])
    p = solve_continuous_lyapunov(a.T, -np.diag(q))
    return float(p[0, 1]), float(p[1, 1])


def pack(c: np.ndarray, gains: FeedbackLinearizationGains | AdaptiveFlGains) -> None:
    """Write the feedback-linearization (and adaptive) blocks of the parameter vector ``c``."""
    feedback = gains.feedback if isinstance(gains, AdaptiveFlGains) else gains
    for i, (kp, kd) in enumerate(feedback.output_gains()):
        c[lc.L_FL_KP + i] = kp
        c[lc.L_FL_KD + i] = kd
    c[lc.L_FL_XY_KP] = feedback.kp_xy
    c[lc.L_FL_XY_KD] = feedback.kd_xy
    c[lc.L_ERR_MAX_XY] = feedback.position_error_max_m
    c[lc.L_ERR_MAX_Z] = feedback.position_error_max_m
    if isinstance(gains, AdaptiveFlGains):
        c[lc.L_AD_GAMMA : lc.L_AD_GAMMA + 3] = gains.adaptation_rate
        for i, (kp, kd) in enumerate(feedback.output_gains()):
            c[lc.L_AD_P12 + i], c[lc.L_AD_P22 + i] = lyapunov_weights(kp, kd, gains.lyapunov_q)
        c[lc.L_AD_BOUND : lc.L_AD_BOUND + 3] = gains.cog_bound_m
        c[lc.L_AD_MIN_THRUST] = gains.min_thrust_fraction * c[ctl.C_MASS] * c[ctl.C_GRAVITY]


@njit(cache=True)
def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty(3)
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]
    return out


@njit(cache=True)
def _skew(a: np.ndarray) -> np.ndarray:
    out = np.zeros((3, 3))
    out[0, 1] = -a[2]
    out[0, 2] = a[1]
    out[1, 0] = a[2]
    out[1, 2] = -a[0]
    out[2, 0] = -a[1]
    out[2, 1] = a[0]
    return out


@njit(cache=True)
def update(
    x: np.ndarray, cs: np.ndarray, c: np.ndarray, sp: np.ndarray, dt: float, adaptive: bool
) -> None:
    """One controller tick (same contract as ``controller.controller_update``)."""
    mode = int(sp[ctl.SP_MODE])
    if mode != 2 and mode != 3:
        cs[lc.LS_PREV_W_VALID] = 0.0
        ctl.controller_update(x, cs, c, sp, dt)
        return
    g = c[ctl.C_GRAVITY]
    m_total = c[ctl.C_MASS]
    m_body = c[lc.L_BODY_MASS]
    inertia = np.empty(3)
    for i in range(3):
        inertia[i] = c[ctl.C_INERTIA + i]
    q = np.empty(4)
    qn = 1.0 / math.sqrt(x[dyn.QW] ** 2 + x[dyn.QX] ** 2 + x[dyn.QY] ** 2 + x[dyn.QZ] ** 2)
    for i in range(4):
        q[i] = x[dyn.QW + i] * qn
    rot = np.empty((3, 3))
    dyn.rotation_matrix(q, rot)
    euler = np.empty(3)
    lc.euler_zyx(q, euler)
    w = np.empty(3)
    v = np.empty(3)
    for i in range(3):
        w[i] = x[dyn.WX + i]
        v[i] = x[dyn.VX + i]

    # Euler kinematics eta' = W omega, and W' omega for eta'' = W' omega + W omega'.
    sphi = math.sin(euler[0])
    cphi = math.cos(euler[0])
    sth = math.sin(euler[1])
    cth = max(math.cos(euler[1]), 1e-3)
    tth = sth / cth
    phi_dot = w[0] + sphi * tth * w[1] + cphi * tth * w[2]
    th_dot = cphi * w[1] - sphi * w[2]
    psi_dot = (sphi * w[1] + cphi * w[2]) / cth
    sec2 = 1.0 / (cth * cth)
    wdw = np.empty(3)
    wdw[0] = (cphi * phi_dot * tth + sphi * th_dot * sec2) * w[1] + (
        -sphi * phi_dot * tth + cphi * th_dot * sec2
    ) * w[2]
    wdw[1] = -sphi * phi_dot * w[1] - cphi * phi_dot * w[2]
    wdw[2] = (cphi * phi_dot / cth + sphi * sth * th_dot * sec2) * w[1] + (
        -sphi * phi_dot / cth + cphi * sth * th_dot * sec2
    ) * w[2]

    r_hat = np.zeros(3)
    if adaptive:
        for i in range(3):
            r_hat[i] = cs[lc.LS_COG_EST + i]

    ref = np.empty(3)  # roll, pitch, yaw references
    acc = np.zeros(3)  # commanded world acceleration (x, y outer loop; vartheta_z)
    yaw_rate_ff = 0.0
    z_err = 0.0
    z_err_dot = 0.0
    z_row = False
    thrust = 0.0
    if mode == 2:
        for i in range(3):
            acc_ff = sp[ctl.SP_ACC + i]
            if not math.isfinite(acc_ff):
                acc_ff = 0.0
            pos_i = sp[ctl.SP_POS + i]
            vel_i = sp[ctl.SP_VEL + i]
            kp = c[lc.L_FL_XY_KP] if i < 2 else c[lc.L_FL_KP]
            kd = c[lc.L_FL_XY_KD] if i < 2 else c[lc.L_FL_KD]
            limit = c[lc.L_ERR_MAX_XY] if i < 2 else c[lc.L_ERR_MAX_Z]
            vel_ref = vel_i if math.isfinite(vel_i) else 0.0
            acc[i] = acc_ff
            if math.isfinite(pos_i):
                err = lc.clamp(pos_i - x[dyn.PX + i], limit)
                acc[i] += kp * err + kd * (vel_ref - v[i])
                if i == 2:
                    z_err = err
                    z_err_dot = vel_ref - v[i]
                    z_row = True
            elif math.isfinite(vel_i):
                acc[i] += kd * (vel_i - v[i])
        yaw = np.empty(2)
        lc.yaw_reference(cs, sp, q, dt, yaw)
        ref[2] = yaw[0]
        yaw_rate_ff = yaw[1]
        tilt = np.empty(2)
        lc.attitude_from_acceleration(acc, ref[2], g, c[ctl.C_TILT_MAX], tilt)
        ref[0] = tilt[0]
        ref[1] = tilt[1]
        cs[ctl.CS_PRIMED] = 1.0
    else:
        thrust = lc.attitude_setpoint_reference(sp, c, ref)
        if math.isfinite(sp[ctl.SP_YAW_RATE]):
            yaw_rate_ff = sp[ctl.SP_YAW_RATE]
        cs[ctl.CS_YAW_HOLD_VALID] = 0.0
    for i in range(3):
        cs[lc.LS_ATT_REF + i] = ref[i]

    # Attitude outputs: vartheta_eta = K_p e + K_d e', omega_d' = W^-1 (vartheta_eta - W' omega).
    e = np.empty(3)
    e[0] = ref[0] - euler[0]
    e[1] = ref[1] - euler[1]
    e[2] = lc.wrap_pi(ref[2] - euler[2])
    e_dot = np.empty(3)
    e_dot[0] = -phi_dot
    e_dot[1] = -th_dot
    e_dot[2] = yaw_rate_ff - psi_dot
    rhs = np.empty(3)
    for i in range(3):
        rhs[i] = c[lc.L_FL_KP + 1 + i] * e[i] + c[lc.L_FL_KD + 1 + i] * e_dot[i] - wdw[i]
    wd = np.empty(3)
    wd[0] = rhs[0] - sth * rhs[2]
    wd[1] = cphi * rhs[1] + sphi * cth * rhs[2]
    wd[2] = -sphi * rhs[1] + cphi * cth * rhs[2]

    # Measured angular acceleration (rates differenced over one tick) for the regressor.
    w_dot = np.zeros(3)
    if cs[lc.LS_PREV_W_VALID] > 0.5:
        for i in range(3):
            w_dot[i] = (w[i] - cs[lc.LS_PREV_W + i]) / dt
    for i in range(3):
        cs[lc.LS_PREV_W + i] = w[i]
    cs[lc.LS_PREV_W_VALID] = 1.0
    v_body = np.empty(3)
    for i in range(3):
        v_body[i] = rot[0, i] * v[0] + rot[1, i] * v[1] + rot[2, i] * v[2]

    # z output: T = (m (g - vartheta_z) + F_dz - m_b [R (S(omega') + S(omega)^2) r_hat]_z) / R22.
    lin = np.empty(3)  # (S(omega') + S(omega)^2) r_hat = omega' x r + omega x (omega x r)
    wr = _cross(w, r_hat)
    a1 = _cross(w_dot, r_hat)
    a2 = _cross(w, wr)
    for i in range(3):
        lin[i] = a1[i] + a2[i]
    if mode == 2:
        damp_z = 0.0
        coupling_z = 0.0
        for j in range(3):
            damp_z -= rot[2, j] * c[lc.L_DAMP_LIN + j] * v_body[j]
            coupling_z += rot[2, j] * lin[j]
        r22 = max(rot[2, 2], 0.3)
        thrust = (m_total * (g - acc[2]) + damp_z - m_body * coupling_z) / r22
    thrust = min(max(thrust, c[ctl.C_THRUST_MIN]), c[ctl.C_THRUST_MAX])
    cs[ctl.CS_THRUST_N] = thrust

    # a_b = R^T (v' - g e_z), the body-frame specific force, from what produces it: the thrust
    # along -z body and the damping (not from the commanded acceleration, which the vehicle
    # does not reach while the CoG model is wrong and would bias the estimate).
    a_b = np.empty(3)
    for i in range(3):
        a_b[i] = -c[lc.L_DAMP_LIN + i] * v_body[i] / m_total
    a_b[2] -= thrust / m_total
    iw = np.empty(3)
    for i in range(3):
        iw[i] = inertia[i] * w[i]
    gyro = _cross(w, iw)
    comp = _cross(a_b, r_hat)  # S(a_b) r_hat; the law adds Phi_tau r_hat = -m S(a_b) r_hat
    torque = np.empty(3)
    for i in range(3):
        torque[i] = inertia[i] * wd[i] + gyro[i] + c[lc.L_DAMP_ANG + i] * w[i] - m_body * comp[i]
    ctl._mix(c, thrust, torque, cs[ctl.CS_WCMD : ctl.CS_WCMD + 4])

    if adaptive and thrust > c[lc.L_AD_MIN_THRUST]:
        # r_hat' = Gamma Psi^T s; Psi_eta = W I^-1 Phi_tau, Phi_tau = -m_b S(a_b).
        s = np.empty(3)
        for i in range(3):
            s[i] = c[lc.L_AD_P12 + 1 + i] * e[i] + c[lc.L_AD_P22 + 1 + i] * e_dot[i]
        # u = W^T s, then Psi_eta^T s = Phi_tau^T I^-1 u = -m_b S(a_b)^T (u / I) = m_b a_b x (u / I)
        u = np.empty(3)
        u[0] = s[0] / inertia[0]
        u[1] = (sphi * tth * s[0] + cphi * s[1] + sphi / cth * s[2]) / inertia[1]
        u[2] = (cphi * tth * s[0] - sphi * s[1] + cphi / cth * s[2]) / inertia[2]
        grad = _cross(a_b, u)
        for i in range(3):
            grad[i] *= m_body
        if z_row:
            # Psi_z = (m_b / m) [R (S(omega') + S(omega)^2)]_z, s_z from the z output.
            s_z = c[lc.L_AD_P12] * z_err + c[lc.L_AD_P22] * z_err_dot
            m_lin = _skew(w_dot)
            ww = _skew(w)
            m_lin += ww @ ww
            for j in range(3):
                row = rot[2, 0] * m_lin[0, j] + rot[2, 1] * m_lin[1, j] + rot[2, 2] * m_lin[2, j]
                grad[j] += m_body / m_total * row * s_z
        for i in range(3):
            rate = c[lc.L_AD_GAMMA + i] * grad[i]
            bound = c[lc.L_AD_BOUND + i]
            estimate = cs[lc.LS_COG_EST + i]
            if (estimate >= bound and rate > 0.0) or (estimate <= -bound and rate < 0.0):
                rate = 0.0  # projection onto the box
            cs[lc.LS_COG_EST + i] = min(max(estimate + dt * rate, -bound), bound)

"""Compiled dynamics of the quadrotor, optionally with a slung load (seed chapter 2).

The quadrotor (with any fixed load merged in) is one rigid body; the slung load is a point mass
on a rigid cable. The coupled equations are Kane's equations in the generalized speeds

    u = [v_ned (velocity of the body origin, NED), omega_frd (body rates), dphi_L, dtheta_L]

so the load's force and torque on the vehicle (seed 2.15, 2.16) come out of the mass matrix and
need no separate tension solve. With the load position p_L = p + R (rho_H + l e(phi_L, theta_L))
and e = [cos(phi) sin(theta), -sin(phi), cos(theta) cos(phi)] in the suspension frame, which
stays parallel to the body frame (seed section 2.3), each body contributes J^T m J to the mass
matrix and J^T (F - m b) to the right-hand side, where a = J du/dt + b is its acceleration.
The 6x6 rigid-body block is exactly the seed's M (eq. 2.11) rotated into NED velocities; the
velocity-product terms are the seed's C(nu) nu. Details: docs/physics.md.

Everything here works on flat float64 arrays so numba can compile it; ``Plant`` in ``plant.py``
is the typed public face. No sockets, no clocks, no global random state.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# State vector layout.
PX, PY, PZ = 0, 1, 2  # body-origin position, NED [m]
VX, VY, VZ = 3, 4, 5  # body-origin velocity, NED [m/s]
QW, QX, QY, QZ = 6, 7, 8, 9  # attitude, body FRD to NED
WX, WY, WZ = 10, 11, 12  # body rates, FRD [rad/s]
ROTOR0 = 13  # four rotor speeds [rad/s]
LOAD_PHI, LOAD_THETA = 17, 18  # load angles [rad]
LOAD_DPHI, LOAD_DTHETA = 19, 20  # load angle rates [rad/s]
LOAD_TAUT = 21  # 1.0 while the cable carries the load, 0.0 while the load rests on the ground
LOAD_REST0 = 22  # resting load position, NED [m] (valid while LOAD_TAUT == 0)
NX = 25

# Parameter vector layout.
P_MASS = 0
P_COG = 1  # 3 values, body frame [m]
P_INERTIA = 4  # 9 values, 3x3 about the body origin, row major
P_ROTOR_XY = 13  # half-diagonal of the X layout: arm / sqrt(2) [m]
P_KT = 14
P_KM = 15
P_TAU_MOTOR = 16
P_W_MIN = 17
P_W_MAX = 18
P_DAMP_LIN = 19  # 3 values
P_DAMP_ANG = 22  # 3 values
P_GRAVITY = 25
P_LOAD_MASS = 26  # 0 for no slung load
P_CABLE = 27
P_SUSPENSION = 28  # 3 values, body frame [m]
P_HOLD_VEHICLE = 31  # 1.0: the vehicle is held in place (test stand), only the load moves
P_GROUND_Z = 32  # ground height, NED z [m]
P_GROUND_ON = 33  # 1.0: ground contact enabled
NP = 34

INPUT_WRENCH = 0  # u = [thrust N along -z body, torque x, y, z FRD N m]
INPUT_MOTORS = 1  # u = four rotor speed commands [rad/s]

# Rotor layout as PX4 quad_x: sign of x, sign of y, spin direction (+1 CCW).
_ROTOR_SX = (1.0, -1.0, 1.0, -1.0)
_ROTOR_SY = (1.0, -1.0, -1.0, 1.0)
_ROTOR_DIR = (1.0, 1.0, -1.0, -1.0)


@njit(cache=True)
def rotation_matrix(q: np.ndarray, out: np.ndarray) -> None:
    """R (body FRD to NED) from a unit quaternion (w, x, y, z)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    out[0, 0] = 1.0 - 2.0 * (y * y + z * z)
    out[0, 1] = 2.0 * (x * y - w * z)
    out[0, 2] = 2.0 * (x * z + w * y)
    out[1, 0] = 2.0 * (x * y + w * z)
    out[1, 1] = 1.0 - 2.0 * (x * x + z * z)
    out[1, 2] = 2.0 * (y * z - w * x)
    out[2, 0] = 2.0 * (x * z - w * y)
    out[2, 1] = 2.0 * (y * z + w * x)
    out[2, 2] = 1.0 - 2.0 * (x * x + y * y)


@njit(cache=True)
def _cross(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@njit(cache=True)
def _mv(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3x3 matrix times 3-vector, written out: BLAS call overhead dominates at this size."""
    out = np.empty(3)
    for i in range(3):
        out[i] = a[i, 0] * b[0] + a[i, 1] * b[1] + a[i, 2] * b[2]
    return out


@njit(cache=True)
def _mtv(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Transposed 3x3 matrix times 3-vector."""
    out = np.empty(3)
    for i in range(3):
        out[i] = a[0, i] * b[0] + a[1, i] * b[1] + a[2, i] * b[2]
    return out


@njit(cache=True)
def _mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]
    return out


@njit(cache=True)
def _dot3(a: np.ndarray, b: np.ndarray) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


@njit(cache=True)
def _vec3(p: np.ndarray, start: int) -> np.ndarray:
    out = np.empty(3)
    out[0] = p[start]
    out[1] = p[start + 1]
    out[2] = p[start + 2]
    return out


@njit(cache=True)
def _mat3(p: np.ndarray, start: int) -> np.ndarray:
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = p[start + 3 * i + j]
    return out


@njit(cache=True)
def _inertia_about_cog(inertia_o: np.ndarray, m: float, rg: np.ndarray) -> np.ndarray:
    r2 = _dot3(rg, rg)
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = inertia_o[i, j] + m * rg[i] * rg[j]
        out[i, i] -= m * r2
    return out


@njit(cache=True)
def _solve_in_place(a: np.ndarray, b: np.ndarray, n: int) -> None:
    """Solve a[:n, :n] x = b[:n] by Gaussian elimination with partial pivoting; b becomes x.

    Hand-written because LAPACK's call overhead dominates for n <= 8.
    """
    for col in range(n):
        pivot = col
        best = abs(a[col, col])
        for row in range(col + 1, n):
            if abs(a[row, col]) > best:
                best = abs(a[row, col])
                pivot = row
        if pivot != col:
            for k in range(n):
                tmp = a[col, k]
                a[col, k] = a[pivot, k]
                a[pivot, k] = tmp
            tmp = b[col]
            b[col] = b[pivot]
            b[pivot] = tmp
        inv = 1.0 / a[col, col]
        for row in range(col + 1, n):
            factor = a[row, col] * inv
            if factor != 0.0:
                for k in range(col, n):
                    a[row, k] -= factor * a[col, k]
                b[row] -= factor * b[col]
    for row in range(n - 1, -1, -1):
        acc = b[row]
        for k in range(row + 1, n):
            acc -= a[row, k] * b[k]
        b[row] = acc / a[row, row]


@njit(cache=True)
def load_direction_frd(phi: float, theta: float, out: np.ndarray) -> None:
    """Unit cable direction e(phi_L, theta_L) in the suspension (= body) frame."""
    out[0] = math.cos(phi) * math.sin(theta)
    out[1] = -math.sin(phi)
    out[2] = math.cos(theta) * math.cos(phi)


@njit(cache=True)
def rotor_wrench(x: np.ndarray, p: np.ndarray, out: np.ndarray) -> None:
    """[thrust N, torque x, y, z FRD] produced by the current rotor speeds."""
    a = p[P_ROTOR_XY]
    kt = p[P_KT]
    km = p[P_KM]
    out[:] = 0.0
    for i in range(4):
        w = min(max(x[ROTOR0 + i], p[P_W_MIN]), p[P_W_MAX])
        f = kt * w * w
        out[0] += f
        out[1] += -_ROTOR_SY[i] * a * f
        out[2] += _ROTOR_SX[i] * a * f
        out[3] += _ROTOR_DIR[i] * km * w * w


@njit(cache=True)
def derivative(
    x: np.ndarray, p: np.ndarray, input_mode: int, u: np.ndarray, dx: np.ndarray
) -> None:
    """Time derivative of the state vector ``x`` under input ``u`` (see INPUT_*)."""
    R = np.empty((3, 3))
    norm = math.sqrt(x[QW] * x[QW] + x[QX] * x[QX] + x[QY] * x[QY] + x[QZ] * x[QZ])
    q = np.empty(4)
    for i in range(4):
        q[i] = x[QW + i] / norm
    rotation_matrix(q, R)
    w = _vec3(x, WX)
    v = _vec3(x, VX)

    # Propulsion.
    wrench = np.empty(4)
    dx[ROTOR0 : ROTOR0 + 4] = 0.0
    if input_mode == INPUT_MOTORS:
        rotor_wrench(x, p, wrench)
        for i in range(4):
            cmd = min(max(u[i], p[P_W_MIN]), p[P_W_MAX])
            dx[ROTOR0 + i] = (cmd - x[ROTOR0 + i]) / p[P_TAU_MOTOR]
    else:
        wrench[:] = u[:4]

    m = p[P_MASS]
    g = p[P_GRAVITY]
    rg = _vec3(p, P_COG)
    inertia_o = _mat3(p, P_INERTIA)

    # Body-frame force and torque at the origin: thrust along -z, the seed's damping D nu.
    v_body = _mtv(R, v)
    force_body = np.empty(3)
    force_body[0] = -p[P_DAMP_LIN] * v_body[0]
    force_body[1] = -p[P_DAMP_LIN + 1] * v_body[1]
    force_body[2] = -wrench[0] - p[P_DAMP_LIN + 2] * v_body[2]
    torque_body = np.empty(3)
    for i in range(3):
        torque_body[i] = wrench[1 + i] - p[P_DAMP_ANG + i] * w[i]

    has_load = p[P_LOAD_MASS] > 0.0 and x[LOAD_TAUT] > 0.5
    n = 8 if has_load else 6
    M = np.zeros((8, 8))
    Q = np.zeros(8)

    # Rigid body, written about the origin (seed 2.5, 2.8, 2.11).
    srg = np.zeros((3, 3))  # S(r_G): S(a) b = a x b
    srg[0, 1] = -rg[2]
    srg[0, 2] = rg[1]
    srg[1, 0] = rg[2]
    srg[1, 2] = -rg[0]
    srg[2, 0] = -rg[1]
    srg[2, 1] = rg[0]
    coupling = -m * _mm(R, srg)  # d(v_G)/d(omega) scaled by m
    for i in range(3):
        M[i, i] = m
        for j in range(3):
            M[i, 3 + j] = coupling[i, j]
            M[3 + j, i] = coupling[i, j]
            M[3 + i, 3 + j] = inertia_o[i, j]
    inertia_g = _inertia_about_cog(inertia_o, m, rg)
    tmp = np.empty(3)
    tmp2 = np.empty(3)
    _cross(w, rg, tmp)
    _cross(w, tmp, tmp2)  # omega x (omega x r_G)
    centripetal_ned = _mv(R, tmp2)
    gravity_body = R[2, :] * (m * g)  # R^T (0, 0, m g)
    force_ned = _mv(R, force_body)
    for i in range(3):
        Q[i] = force_ned[i] - m * centripetal_ned[i]
    Q[2] += m * g
    gyro = np.empty(3)
    _cross(w, _mv(inertia_g, w), gyro)
    rot_terms = np.empty(3)
    for i in range(3):
        rot_terms[i] = gravity_body[i] - m * tmp2[i]
    _cross(rg, rot_terms, tmp)
    for i in range(3):
        Q[3 + i] = torque_body[i] - gyro[i] + tmp[i]

    if has_load:
        m_load = p[P_LOAD_MASS]
        cable = p[P_CABLE]
        phi = x[LOAD_PHI]
        theta = x[LOAD_THETA]
        dphi = x[LOAD_DPHI]
        dtheta = x[LOAD_DTHETA]
        cphi, sphi = math.cos(phi), math.sin(phi)
        cth, sth = math.cos(theta), math.sin(theta)
        e = np.array([cphi * sth, -sphi, cth * cphi])
        e_phi = np.array([-sphi * sth, -cphi, -cth * sphi])
        e_theta = np.array([cphi * cth, 0.0, -sth * cphi])
        e_phiphi = np.array([-cphi * sth, sphi, -cth * cphi])
        e_phitheta = np.array([-sphi * cth, 0.0, sth * sphi])
        e_thetatheta = np.array([-cphi * sth, 0.0, -cth * cphi])
        s = _vec3(p, P_SUSPENSION) + cable * e
        s_dot = cable * (e_phi * dphi + e_theta * dtheta)
        s_ddot_v = cable * (
            e_phiphi * dphi * dphi
            + 2.0 * e_phitheta * dphi * dtheta
            + e_thetatheta * dtheta * dtheta
        )
        # Jacobian of the load velocity (NED) with respect to u.
        J = np.zeros((3, 8))
        ss = np.zeros((3, 3))
        ss[0, 1] = -s[2]
        ss[0, 2] = s[1]
        ss[1, 0] = s[2]
        ss[1, 2] = -s[0]
        ss[2, 0] = -s[1]
        ss[2, 1] = s[0]
        rs = _mm(R, ss)
        re_phi = _mv(R, e_phi)
        re_theta = _mv(R, e_theta)
        for i in range(3):
            J[i, i] = 1.0
            for j in range(3):
                J[i, 3 + j] = -rs[i, j]
            J[i, 6] = cable * re_phi[i]
            J[i, 7] = cable * re_theta[i]
        # Velocity-product part of the load acceleration.
        _cross(w, s, tmp)
        _cross(w, tmp, tmp2)
        _cross(w, s_dot, tmp)
        b_body = tmp2 + 2.0 * tmp + s_ddot_v
        b_load = _mv(R, b_body)
        f_load = -m_load * b_load
        f_load[2] += m_load * g
        for i in range(8):
            acc = 0.0
            for k in range(3):
                acc += J[k, i] * f_load[k]
            Q[i] += acc
            for j in range(8):
                mij = 0.0
                for k in range(3):
                    mij += J[k, i] * J[k, j]
                M[i, j] += m_load * mij

    if p[P_HOLD_VEHICLE] > 0.5:
        dx[PX : WZ + 1] = 0.0
        dx[QW : QZ + 1] = 0.0
        dx[ROTOR0 : ROTOR0 + 4] = 0.0
        if has_load:
            a2 = np.empty((2, 2))
            b2 = np.empty(2)
            for i in range(2):
                b2[i] = Q[6 + i]
                for j in range(2):
                    a2[i, j] = M[6 + i, 6 + j]
            _solve_in_place(a2, b2, 2)
            dx[LOAD_PHI] = dphi
            dx[LOAD_THETA] = dtheta
            dx[LOAD_DPHI] = b2[0]
            dx[LOAD_DTHETA] = b2[1]
        else:
            dx[LOAD_PHI : LOAD_DTHETA + 1] = 0.0
        dx[LOAD_TAUT:] = 0.0
        return

    _solve_in_place(M, Q, n)
    dx[PX] = v[0]
    dx[PY] = v[1]
    dx[PZ] = v[2]
    dx[VX] = Q[0]
    dx[VY] = Q[1]
    dx[VZ] = Q[2]
    # Quaternion kinematics: dq/dt = 0.5 q (x) (0, omega).
    dx[QW] = 0.5 * (-q[1] * w[0] - q[2] * w[1] - q[3] * w[2])
    dx[QX] = 0.5 * (q[0] * w[0] + q[2] * w[2] - q[3] * w[1])
    dx[QY] = 0.5 * (q[0] * w[1] + q[3] * w[0] - q[1] * w[2])
    dx[QZ] = 0.5 * (q[0] * w[2] + q[1] * w[1] - q[2] * w[0])
    dx[WX] = Q[3]
    dx[WY] = Q[4]
    dx[WZ] = Q[5]
    if has_load:
        dx[LOAD_PHI] = x[LOAD_DPHI]
        dx[LOAD_THETA] = x[LOAD_DTHETA]
        dx[LOAD_DPHI] = Q[6]
        dx[LOAD_DTHETA] = Q[7]
    else:
        dx[LOAD_PHI : LOAD_DTHETA + 1] = 0.0
    dx[LOAD_TAUT:] = 0.0


@njit(cache=True)
def suspension_point_ned(x: np.ndarray, p: np.ndarray, out: np.ndarray) -> None:
    R = np.empty((3, 3))
    rotation_matrix(x[QW : QW + 4], R)
    rh = _mv(R, _vec3(p, P_SUSPENSION))
    for i in range(3):
        out[i] = x[PX + i] + rh[i]


@njit(cache=True)
def load_kinematics(x: np.ndarray, p: np.ndarray, pos_out: np.ndarray, vel_out: np.ndarray) -> None:
    """Load position and velocity, NED. While the load rests on the ground they are its rest point
    and zero."""
    if x[LOAD_TAUT] < 0.5:
        for i in range(3):
            pos_out[i] = x[LOAD_REST0 + i]
            vel_out[i] = 0.0
        return
    R = np.empty((3, 3))
    rotation_matrix(x[QW : QW + 4], R)
    e = np.empty(3)
    load_direction_frd(x[LOAD_PHI], x[LOAD_THETA], e)
    cable = p[P_CABLE]
    phi, theta = x[LOAD_PHI], x[LOAD_THETA]
    e_phi = np.array(
        [-math.sin(phi) * math.sin(theta), -math.cos(phi), -math.cos(theta) * math.sin(phi)]
    )
    e_theta = np.array([math.cos(phi) * math.cos(theta), 0.0, -math.sin(theta) * math.cos(phi)])
    s = _vec3(p, P_SUSPENSION) + cable * e
    s_dot = cable * (e_phi * x[LOAD_DPHI] + e_theta * x[LOAD_DTHETA])
    w = _vec3(x, WX)
    ws = np.empty(3)
    _cross(w, s, ws)
    rs = _mv(R, s)
    rv = _mv(R, ws + s_dot)
    for i in range(3):
        pos_out[i] = x[PX + i] + rs[i]
        vel_out[i] = x[VX + i] + rv[i]


@njit(cache=True)
def _angles_towards(x: np.ndarray, d_ned: np.ndarray, out: np.ndarray) -> None:
    """Load angles that point the cable along the NED direction ``d_ned`` (unit)."""
    R = np.empty((3, 3))
    rotation_matrix(x[QW : QW + 4], R)
    d_body = _mtv(R, d_ned)
    out[0] = math.asin(min(1.0, max(-1.0, -d_body[1])))
    out[1] = math.atan2(d_body[0], d_body[2])


@njit(cache=True)
def _set_load_rates_for_velocity(x: np.ndarray, p: np.ndarray, v_load_ned: np.ndarray) -> None:
    """Least-squares load angle rates that give the load the NED velocity ``v_load_ned``."""
    R = np.empty((3, 3))
    rotation_matrix(x[QW : QW + 4], R)
    phi, theta = x[LOAD_PHI], x[LOAD_THETA]
    cable = p[P_CABLE]
    e = np.empty(3)
    load_direction_frd(phi, theta, e)
    s = _vec3(p, P_SUSPENSION) + cable * e
    ws = np.empty(3)
    _cross(_vec3(x, WX), s, ws)
    rel = _mtv(R, v_load_ned - _vec3(x, VX)) - ws
    e_phi = np.array(
        [-math.sin(phi) * math.sin(theta), -math.cos(phi), -math.cos(theta) * math.sin(phi)]
    )
    e_theta = np.array([math.cos(phi) * math.cos(theta), 0.0, -math.sin(theta) * math.cos(phi)])
    a11 = cable * cable * _dot3(e_phi, e_phi)
    a12 = cable * cable * _dot3(e_phi, e_theta)
    a22 = cable * cable * _dot3(e_theta, e_theta)
    b1 = cable * _dot3(e_phi, rel)
    b2 = cable * _dot3(e_theta, rel)
    det = a11 * a22 - a12 * a12
    if abs(det) < 1e-12:
        x[LOAD_DPHI] = 0.0
        x[LOAD_DTHETA] = 0.0
        return
    x[LOAD_DPHI] = (a22 * b1 - a12 * b2) / det
    x[LOAD_DTHETA] = (a11 * b2 - a12 * b1) / det


@njit(cache=True)
def apply_contacts(x: np.ndarray, p: np.ndarray) -> None:
    """Hybrid events after a step: quaternion renormalization, the vehicle resting on the
    ground, and the slung load lifting off or touching down."""
    norm = math.sqrt(x[QW] ** 2 + x[QX] ** 2 + x[QY] ** 2 + x[QZ] ** 2)
    for i in range(4):
        x[QW + i] /= norm
    if p[P_HOLD_VEHICLE] > 0.5:
        return
    ground = p[P_GROUND_Z]
    ground_on = p[P_GROUND_ON] > 0.5
    if ground_on and x[PZ] >= ground:
        # Resting on flat ground: no penetration, no sliding, level with heading kept.
        x[PZ] = ground
        x[VX] = 0.0
        x[VY] = 0.0
        if x[VZ] > 0.0:
            x[VZ] = 0.0
        yaw = math.atan2(
            2.0 * (x[QW] * x[QZ] + x[QX] * x[QY]), 1.0 - 2.0 * (x[QY] ** 2 + x[QZ] ** 2)
        )
        x[QW] = math.cos(0.5 * yaw)
        x[QX] = 0.0
        x[QY] = 0.0
        x[QZ] = math.sin(0.5 * yaw)
        x[WX] = 0.0
        x[WY] = 0.0
        x[WZ] = 0.0
    if p[P_LOAD_MASS] <= 0.0:
        return
    hook = np.empty(3)
    suspension_point_ned(x, p, hook)
    cable = p[P_CABLE]
    m_vehicle = p[P_MASS]
    m_load = p[P_LOAD_MASS]
    if x[LOAD_TAUT] > 0.5:
        if not ground_on:
            return
        pos = np.empty(3)
        vel = np.empty(3)
        load_kinematics(x, p, pos, vel)
        if pos[2] >= ground:
            # Touch-down: the load stops on the ground (inelastic) and the cable goes slack.
            x[LOAD_TAUT] = 0.0
            x[LOAD_REST0] = pos[0]
            x[LOAD_REST0 + 1] = pos[1]
            x[LOAD_REST0 + 2] = ground
            x[LOAD_DPHI] = 0.0
            x[LOAD_DTHETA] = 0.0
        return
    d = _vec3(x, LOAD_REST0) - hook
    dist = math.sqrt(_dot3(d, d))
    angles = np.empty(2)
    if dist > 1e-9:
        _angles_towards(x, d / dist, angles)
        x[LOAD_PHI] = angles[0]
        x[LOAD_THETA] = angles[1]
    if dist >= cable:
        # Lift-off: the cable snaps taut; an inelastic impulse along it conserves momentum.
        n_dir = d / dist
        rel = _dot3(
            _vec3(x, VX), n_dir
        )  # load at rest, so this is the closing speed along the cable
        impulse = -rel * m_vehicle * m_load / (m_vehicle + m_load)
        if rel > 0.0:
            impulse = 0.0
        v_load = -impulse / m_load * n_dir
        for i in range(3):
            x[VX + i] += impulse / m_vehicle * n_dir[i]
        x[LOAD_TAUT] = 1.0
        _set_load_rates_for_velocity(x, p, v_load)
    else:
        x[LOAD_DPHI] = 0.0
        x[LOAD_DTHETA] = 0.0


@njit(cache=True)
def rk4_step(x: np.ndarray, p: np.ndarray, input_mode: int, u: np.ndarray, dt: float) -> None:
    """Advance ``x`` in place by one classical Runge-Kutta step, then apply contact events."""
    k1 = np.empty(NX)
    k2 = np.empty(NX)
    k3 = np.empty(NX)
    k4 = np.empty(NX)
    xt = np.empty(NX)
    derivative(x, p, input_mode, u, k1)
    for i in range(NX):
        xt[i] = x[i] + 0.5 * dt * k1[i]
    derivative(xt, p, input_mode, u, k2)
    for i in range(NX):
        xt[i] = x[i] + 0.5 * dt * k2[i]
    derivative(xt, p, input_mode, u, k3)
    for i in range(NX):
        xt[i] = x[i] + dt * k3[i]
    derivative(xt, p, input_mode, u, k4)
    for i in range(NX):
        x[i] += dt / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    apply_contacts(x, p)


@njit(cache=True)
def mechanical_energy(x: np.ndarray, p: np.ndarray) -> float:
    """Kinetic plus gravitational energy of vehicle and load [J] (NED: height is -z)."""
    R = np.empty((3, 3))
    rotation_matrix(x[QW : QW + 4], R)
    m = p[P_MASS]
    g = p[P_GRAVITY]
    rg = _vec3(p, P_COG)
    inertia_o = _mat3(p, P_INERTIA)
    inertia_g = _inertia_about_cog(inertia_o, m, rg)
    w = _vec3(x, WX)
    wr = np.empty(3)
    _cross(w, rg, wr)
    v_g = _vec3(x, VX) + _mv(R, wr)
    z_g = x[PZ] + _mv(R, rg)[2]
    energy = 0.5 * m * _dot3(v_g, v_g) + 0.5 * _dot3(w, _mv(inertia_g, w)) - m * g * z_g
    if p[P_LOAD_MASS] > 0.0:
        pos = np.empty(3)
        vel = np.empty(3)
        load_kinematics(x, p, pos, vel)
        energy += 0.5 * p[P_LOAD_MASS] * _dot3(vel, vel) - p[P_LOAD_MASS] * g * pos[2]
    return energy

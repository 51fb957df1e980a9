"""Compiled dynamics of the quadrotor, optionally with a slung load (Palunko chapter 2).

The quadrotor (with any fixed load merged in) is one rigid body; the slung load is a point mass
on a rigid cable. The coupled equations are Kane's equations in the generalized speeds

    u = [v_ned (velocity of the body origin, NED), omega_frd (body rates), dphi_L, dtheta_L]

so the load's force and torque on the vehicle (seed 2.15, 2.16) come out of the mass matrix and
need no separate tension solve. With the load position p_L = p + R (rho_H + l e(phi_L, theta_L))
and e = [cos(phi) sin(theta), -sin(phi), cos(theta) cos(phi)] in the suspension frame, which
stays parallel to the body frame (Palunko section 2.3), each body contributes J^T m J to the mass
matrix and J^T (F - m b) to the right-hand side, where a = J du/dt + b is its acceleration.
The 6x6 rigid-body block is exactly Palunko's M (eq. 2.11) rotated into NED velocities; the
velocity-product terms are Palunko's C(nu) nu. Details: docs/physics.md.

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
P_MOTOR_FAILED = 34  # 4 values: 1.0 = motor i off (it spins down and gives no thrust)
P_EXT_FORCE = 38  # 3 values: external force at the body origin, NED [N] (wind gusts)
NP = 41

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
        w_lo = 0.0 if p[P_MOTOR_FAILED + i] > 0.5 else p[P_W_MIN]
        w = min(max(x[ROTOR0 + i], w_lo), p[P_W_MAX])
        f = kt * w * w
        out[0] += f
        out[1] += -_ROTOR_SY[i] * a * f
        out[2] += _ROTOR_SX[i] * a * f
        out[3] += _ROTOR_DIR[i] * km * w * w


@njit(cache=True, fastmath=False, error_model="numpy")
def derivative(
    x: np.ndarray, p: np.ndarray, input_mode: int, u: np.ndarray, dx: np.ndarray
) -> None:
    """Time derivative of the state vector ``x`` under input ``u`` (see INPUT_*).

    Written with scalars and one 8x9 work array: small-array allocations and BLAS calls would
    otherwise cost more than the arithmetic.
    """
    qn = 1.0 / math.sqrt(x[QW] * x[QW] + x[QX] * x[QX] + x[QY] * x[QY] + x[QZ] * x[QZ])
    qw, qx, qy, qz = x[QW] * qn, x[QX] * qn, x[QY] * qn, x[QZ] * qn
    r00 = 1.0 - 2.0 * (qy * qy + qz * qz)
    r01 = 2.0 * (qx * qy - qw * qz)
    r02 = 2.0 * (qx * qz + qw * qy)
    r10 = 2.0 * (qx * qy + qw * qz)
    r11 = 1.0 - 2.0 * (qx * qx + qz * qz)
    r12 = 2.0 * (qy * qz - qw * qx)
    r20 = 2.0 * (qx * qz - qw * qy)
    r21 = 2.0 * (qy * qz + qw * qx)
    r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
    wx, wy, wz = x[WX], x[WY], x[WZ]
    vx, vy, vz = x[VX], x[VY], x[VZ]

    # Propulsion: thrust along -z body and torque, from rotor speeds or given directly.
    if input_mode == INPUT_MOTORS:
        a = p[P_ROTOR_XY]
        kt = p[P_KT]
        km = p[P_KM]
        w_lo = p[P_W_MIN]
        w_hi = p[P_W_MAX]
        thrust = 0.0
        tau_x = 0.0
        tau_y = 0.0
        tau_z = 0.0
        for i in range(4):
            failed = p[P_MOTOR_FAILED + i] > 0.5
            lo = 0.0 if failed else w_lo
            w = min(max(x[ROTOR0 + i], lo), w_hi)
            f = kt * w * w
            thrust += f
            tau_x -= _ROTOR_SY[i] * a * f
            tau_y += _ROTOR_SX[i] * a * f
            tau_z += _ROTOR_DIR[i] * km * w * w
            # A failed motor ignores its command and spins down (PX4's "failure motor off").
            cmd = 0.0 if failed else min(max(u[i], w_lo), w_hi)
            dx[ROTOR0 + i] = (cmd - x[ROTOR0 + i]) / p[P_TAU_MOTOR]
    else:
        thrust, tau_x, tau_y, tau_z = u[0], u[1], u[2], u[3]
        for i in range(4):
            dx[ROTOR0 + i] = 0.0

    m = p[P_MASS]
    g = p[P_GRAVITY]
    gx, gy, gz = p[P_COG], p[P_COG + 1], p[P_COG + 2]

    # Body-frame force at the origin (thrust and Palunko's damping D nu) and torque.
    vbx = r00 * vx + r10 * vy + r20 * vz
    vby = r01 * vx + r11 * vy + r21 * vz
    vbz = r02 * vx + r12 * vy + r22 * vz
    fbx = -p[P_DAMP_LIN] * vbx
    fby = -p[P_DAMP_LIN + 1] * vby
    fbz = -thrust - p[P_DAMP_LIN + 2] * vbz
    tbx = tau_x - p[P_DAMP_ANG] * wx
    tby = tau_y - p[P_DAMP_ANG + 1] * wy
    tbz = tau_z - p[P_DAMP_ANG + 2] * wz

    has_load = p[P_LOAD_MASS] > 0.0 and x[LOAD_TAUT] > 0.5
    n = 8 if has_load else 6
    ws = np.zeros((8, 9))  # mass matrix | right-hand side

    # Rigid body (Palunko 2.5, 2.8, 2.11): M = [[m I, -m R S(r_G)], [sym, I_o]].
    rs00 = r01 * gz - r02 * gy  # (R S(r_G)), column by column
    rs10 = r11 * gz - r12 * gy
    rs20 = r21 * gz - r22 * gy
    rs01 = -r00 * gz + r02 * gx
    rs11 = -r10 * gz + r12 * gx
    rs21 = -r20 * gz + r22 * gx
    rs02 = r00 * gy - r01 * gx
    rs12 = r10 * gy - r11 * gx
    rs22 = r20 * gy - r21 * gx
    ws[0, 0] = m
    ws[1, 1] = m
    ws[2, 2] = m
    ws[0, 3] = ws[3, 0] = -m * rs00
    ws[1, 3] = ws[3, 1] = -m * rs10
    ws[2, 3] = ws[3, 2] = -m * rs20
    ws[0, 4] = ws[4, 0] = -m * rs01
    ws[1, 4] = ws[4, 1] = -m * rs11
    ws[2, 4] = ws[4, 2] = -m * rs21
    ws[0, 5] = ws[5, 0] = -m * rs02
    ws[1, 5] = ws[5, 1] = -m * rs12
    ws[2, 5] = ws[5, 2] = -m * rs22
    for i in range(3):
        for j in range(3):
            ws[3 + i, 3 + j] = p[P_INERTIA + 3 * i + j]
    # Inertia about the CoG, for the gyroscopic term.
    g2 = gx * gx + gy * gy + gz * gz
    i00 = p[P_INERTIA] + m * (gx * gx - g2)
    i01 = p[P_INERTIA + 1] + m * gx * gy
    i02 = p[P_INERTIA + 2] + m * gx * gz
    i11 = p[P_INERTIA + 4] + m * (gy * gy - g2)
    i12 = p[P_INERTIA + 5] + m * gy * gz
    i22 = p[P_INERTIA + 8] + m * (gz * gz - g2)
    hx = i00 * wx + i01 * wy + i02 * wz
    hy = i01 * wx + i11 * wy + i12 * wz
    hz = i02 * wx + i12 * wy + i22 * wz
    # c = omega x (omega x r_G), body frame
    ax_ = wy * gz - wz * gy
    ay_ = wz * gx - wx * gz
    az_ = wx * gy - wy * gx
    cx = wy * az_ - wz * ay_
    cy = wz * ax_ - wx * az_
    cz = wx * ay_ - wy * ax_
    # Gravity in the body frame, m g R^T e_z.
    gbx = m * g * r20
    gby = m * g * r21
    gbz = m * g * r22
    ex = fbx - m * cx
    ey = fby - m * cy
    ez = fbz - m * cz
    ws[0, 8] = r00 * ex + r01 * ey + r02 * ez + p[P_EXT_FORCE]
    ws[1, 8] = r10 * ex + r11 * ey + r12 * ez + p[P_EXT_FORCE + 1]
    # An external force at the body origin enters the velocity rows only (its J is [I, 0]).
    ws[2, 8] = r20 * ex + r21 * ey + r22 * ez + m * g + p[P_EXT_FORCE + 2]
    ux = gbx - m * cx
    uy = gby - m * cy
    uz = gbz - m * cz
    ws[3, 8] = tbx - (wy * hz - wz * hy) + (gy * uz - gz * uy)
    ws[4, 8] = tby - (wz * hx - wx * hz) + (gz * ux - gx * uz)
    ws[5, 8] = tbz - (wx * hy - wy * hx) + (gx * uy - gy * ux)

    dphi = x[LOAD_DPHI]
    dtheta = x[LOAD_DTHETA]
    if has_load:
        ml = p[P_LOAD_MASS]
        cable = p[P_CABLE]
        cphi, sphi = math.cos(x[LOAD_PHI]), math.sin(x[LOAD_PHI])
        cth, sth = math.cos(x[LOAD_THETA]), math.sin(x[LOAD_THETA])
        # e and its derivatives with respect to (phi, theta), suspension (= body) frame.
        e0, e1, e2 = cphi * sth, -sphi, cth * cphi
        ep0, ep1, ep2 = -sphi * sth, -cphi, -cth * sphi
        et0, et1, et2 = cphi * cth, 0.0, -sth * cphi
        sx = p[P_SUSPENSION] + cable * e0
        sy = p[P_SUSPENSION + 1] + cable * e1
        sz = p[P_SUSPENSION + 2] + cable * e2
        sdx = cable * (ep0 * dphi + et0 * dtheta)
        sdy = cable * (ep1 * dphi + et1 * dtheta)
        sdz = cable * (ep2 * dphi + et2 * dtheta)
        # Second-order part of s'': l (e_pp dphi^2 + 2 e_pt dphi dtheta + e_tt dtheta^2).
        pp = dphi * dphi
        pt = 2.0 * dphi * dtheta
        tt = dtheta * dtheta
        sddx = cable * (-cphi * sth * pp - sphi * cth * pt - cphi * sth * tt)
        sddy = cable * (sphi * pp)
        sddz = cable * (-cth * cphi * pp + sth * sphi * pt - cth * cphi * tt)
        # b = omega x (omega x s) + 2 omega x s' + (second-order s''), body frame.
        kx = wy * sz - wz * sy
        ky = wz * sx - wx * sz
        kz = wx * sy - wy * sx
        bx = (wy * kz - wz * ky) + 2.0 * (wy * sdz - wz * sdy) + sddx
        by = (wz * kx - wx * kz) + 2.0 * (wz * sdx - wx * sdz) + sddy
        bz = (wx * ky - wy * kx) + 2.0 * (wx * sdy - wy * sdx) + sddz
        # Force on the load minus its inertia, body frame: m_L (g R^T e_z - b).
        flx = ml * (g * r20 - bx)
        fly = ml * (g * r21 - by)
        flz = ml * (g * r22 - bz)
        # J = [I, -R S(s), l R e_phi, l R e_theta]; J^T J and J^T f in closed form.
        rss00 = r01 * sz - r02 * sy
        rss10 = r11 * sz - r12 * sy
        rss20 = r21 * sz - r22 * sy
        rss01 = -r00 * sz + r02 * sx
        rss11 = -r10 * sz + r12 * sx
        rss21 = -r20 * sz + r22 * sx
        rss02 = r00 * sy - r01 * sx
        rss12 = r10 * sy - r11 * sx
        rss22 = r20 * sy - r21 * sx
        rep0 = cable * (r00 * ep0 + r01 * ep1 + r02 * ep2)
        rep1 = cable * (r10 * ep0 + r11 * ep1 + r12 * ep2)
        rep2 = cable * (r20 * ep0 + r21 * ep1 + r22 * ep2)
        ret0 = cable * (r00 * et0 + r01 * et1 + r02 * et2)
        ret1 = cable * (r10 * et0 + r11 * et1 + r12 * et2)
        ret2 = cable * (r20 * et0 + r21 * et1 + r22 * et2)
        ws[0, 0] += ml
        ws[1, 1] += ml
        ws[2, 2] += ml
        ws[0, 3] -= ml * rss00
        ws[1, 3] -= ml * rss10
        ws[2, 3] -= ml * rss20
        ws[0, 4] -= ml * rss01
        ws[1, 4] -= ml * rss11
        ws[2, 4] -= ml * rss21
        ws[0, 5] -= ml * rss02
        ws[1, 5] -= ml * rss12
        ws[2, 5] -= ml * rss22
        ws[3, 0] = ws[0, 3]
        ws[3, 1] = ws[1, 3]
        ws[3, 2] = ws[2, 3]
        ws[4, 0] = ws[0, 4]
        ws[4, 1] = ws[1, 4]
        ws[4, 2] = ws[2, 4]
        ws[5, 0] = ws[0, 5]
        ws[5, 1] = ws[1, 5]
        ws[5, 2] = ws[2, 5]
        ws[0, 6] = ws[6, 0] = ml * rep0
        ws[1, 6] = ws[6, 1] = ml * rep1
        ws[2, 6] = ws[6, 2] = ml * rep2
        ws[0, 7] = ws[7, 0] = ml * ret0
        ws[1, 7] = ws[7, 1] = ml * ret1
        ws[2, 7] = ws[7, 2] = ml * ret2
        s2 = sx * sx + sy * sy + sz * sz
        ws[3, 3] += ml * (s2 - sx * sx)
        ws[4, 4] += ml * (s2 - sy * sy)
        ws[5, 5] += ml * (s2 - sz * sz)
        ws[3, 4] -= ml * sx * sy
        ws[4, 3] -= ml * sx * sy
        ws[3, 5] -= ml * sx * sz
        ws[5, 3] -= ml * sx * sz
        ws[4, 5] -= ml * sy * sz
        ws[5, 4] -= ml * sy * sz
        lep0, lep1, lep2 = cable * ep0, cable * ep1, cable * ep2
        let0, let1, let2 = cable * et0, cable * et1, cable * et2
        ws[3, 6] = ws[6, 3] = ml * (sy * lep2 - sz * lep1)
        ws[4, 6] = ws[6, 4] = ml * (sz * lep0 - sx * lep2)
        ws[5, 6] = ws[6, 5] = ml * (sx * lep1 - sy * lep0)
        ws[3, 7] = ws[7, 3] = ml * (sy * let2 - sz * let1)
        ws[4, 7] = ws[7, 4] = ml * (sz * let0 - sx * let2)
        ws[5, 7] = ws[7, 5] = ml * (sx * let1 - sy * let0)
        ws[6, 6] = ml * (lep0 * lep0 + lep1 * lep1 + lep2 * lep2)
        ws[6, 7] = ws[7, 6] = ml * (lep0 * let0 + lep1 * let1 + lep2 * let2)
        ws[7, 7] = ml * (let0 * let0 + let1 * let1 + let2 * let2)
        ws[0, 8] += r00 * flx + r01 * fly + r02 * flz
        ws[1, 8] += r10 * flx + r11 * fly + r12 * flz
        ws[2, 8] += r20 * flx + r21 * fly + r22 * flz
        ws[3, 8] += sy * flz - sz * fly
        ws[4, 8] += sz * flx - sx * flz
        ws[5, 8] += sx * fly - sy * flx
        ws[6, 8] = lep0 * flx + lep1 * fly + lep2 * flz
        ws[7, 8] = let0 * flx + let1 * fly + let2 * flz

    if p[P_HOLD_VEHICLE] > 0.5:
        for i in range(LOAD_PHI):
            dx[i] = 0.0
        if has_load:
            det = ws[6, 6] * ws[7, 7] - ws[6, 7] * ws[7, 6]
            dx[LOAD_PHI] = dphi
            dx[LOAD_THETA] = dtheta
            dx[LOAD_DPHI] = (ws[7, 7] * ws[6, 8] - ws[6, 7] * ws[7, 8]) / det
            dx[LOAD_DTHETA] = (ws[6, 6] * ws[7, 8] - ws[7, 6] * ws[6, 8]) / det
        else:
            for i in range(LOAD_PHI, LOAD_DTHETA + 1):
                dx[i] = 0.0
        for i in range(LOAD_TAUT, NX):
            dx[i] = 0.0
        return

    _solve_augmented(ws, n)
    dx[PX] = vx
    dx[PY] = vy
    dx[PZ] = vz
    dx[VX] = ws[0, 8]
    dx[VY] = ws[1, 8]
    dx[VZ] = ws[2, 8]
    # Quaternion kinematics: dq/dt = 0.5 q (x) (0, omega).
    dx[QW] = 0.5 * (-qx * wx - qy * wy - qz * wz)
    dx[QX] = 0.5 * (qw * wx + qy * wz - qz * wy)
    dx[QY] = 0.5 * (qw * wy + qz * wx - qx * wz)
    dx[QZ] = 0.5 * (qw * wz + qx * wy - qy * wx)
    dx[WX] = ws[3, 8]
    dx[WY] = ws[4, 8]
    dx[WZ] = ws[5, 8]
    if has_load:
        dx[LOAD_PHI] = dphi
        dx[LOAD_THETA] = dtheta
        dx[LOAD_DPHI] = ws[6, 8]
        dx[LOAD_DTHETA] = ws[7, 8]
    else:
        for i in range(LOAD_PHI, LOAD_DTHETA + 1):
            dx[i] = 0.0
    for i in range(LOAD_TAUT, NX):
        dx[i] = 0.0


@njit(cache=True, error_model="numpy")
def _solve_augmented(a: np.ndarray, n: int) -> None:
    """Solve a[:n, :n] y = a[:n, 8] by Gaussian elimination with partial pivoting; the
    solution replaces column 8."""
    for col in range(n):
        pivot = col
        best = abs(a[col, col])
        for row in range(col + 1, n):
            if abs(a[row, col]) > best:
                best = abs(a[row, col])
                pivot = row
        if pivot != col:
            for k in range(col, n):
                tmp = a[col, k]
                a[col, k] = a[pivot, k]
                a[pivot, k] = tmp
            tmp = a[col, 8]
            a[col, 8] = a[pivot, 8]
            a[pivot, 8] = tmp
        inv = 1.0 / a[col, col]
        for row in range(col + 1, n):
            factor = a[row, col] * inv
            if factor != 0.0:
                for k in range(col + 1, n):
                    a[row, k] -= factor * a[col, k]
                a[row, 8] -= factor * a[col, 8]
    for row in range(n - 1, -1, -1):
        acc = a[row, 8]
        for k in range(row + 1, n):
            acc -= a[row, k] * a[k, 8]
        a[row, 8] = acc / a[row, row]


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
    work = np.empty((5, NX))
    k1 = work[0]
    k2 = work[1]
    k3 = work[2]
    k4 = work[3]
    xt = work[4]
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

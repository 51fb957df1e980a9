"""An independent multibody reference simulation of the quadrotor and its slung load.

It exists to cross-check ``sim_link.physics`` and deliberately shares no dynamics code with it
(only the parameter dataclasses and the gravity constant). The formulation differs from the
plant's Kane's equations in load angles:

* The vehicle is a rigid body in Palunko's / Fossen's body-frame form (Palunko eqs. 2.5, 2.8):
  state = origin position (NED), origin velocity nu_1 (body FRD), attitude quaternion
  (w, x, y, z, body to NED), body rates nu_2. Its mass matrix is Palunko's M (eq. 2.11) with the
  CoG offset r_G and the inertia I_o about the body origin; damping is Palunko's D nu.
* The load is a free point mass in Cartesian NED coordinates (position, velocity). The cable is
  the holonomic constraint C = (|p_L - p_H|^2 - l^2) / 2 = 0, enforced by a Lagrange multiplier
  (the cable tension over its length) solved together with the accelerations, with Baumgarte
  stabilization C'' + 2 alpha C' + beta^2 C = 0 against drift.
* Propulsion is a direct wrench (thrust along body -z at the origin, torque FRD), or four rotor
  speeds with a first-order lag, thrust k_eta w^2 at each hub and yaw moment k_m w^2.
* A fixed load can be given as rigid point masses; the reference sums their mass, first moment
  and inertia itself.

Integration is scipy's DOP853 with tight tolerances. There is no ground.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp

from sim_link.physics.params import GRAVITY_M_S2, QuadrotorParams, SlungLoad

WrenchFn = Callable[[float], Sequence[float]]
"""t [s] -> (thrust [N] along body -z, torque x, y, z [N m] FRD)."""

RotorCommandFn = Callable[[float], Sequence[float]]
"""t [s] -> four rotor speed commands [rad/s] (PX4 quad_x order)."""

PointMass = tuple[float, tuple[float, float, float]]
"""(mass [kg], position in the body frame [m]) of a point rigidly attached to the vehicle."""

_E_Z = np.array([0.0, 0.0, 1.0])

# Reference state layout (``derivative`` works on this vector).
P = slice(0, 3)  # body-origin position, NED [m]
NU1 = slice(3, 6)  # body-origin velocity, body FRD [m/s]
Q = slice(6, 10)  # quaternion (w, x, y, z), body FRD to NED
NU2 = slice(10, 13)  # body rates, FRD [rad/s]
PL = slice(13, 16)  # load position, NED [m]
VL = slice(16, 19)  # load velocity, NED [m/s]
ROTORS = slice(19, 23)  # rotor speeds [rad/s] (only when driven by rotor commands)


@dataclass(frozen=True)
class InitialConditions:
    """Initial state in the plant's terms (load angles in Palunko's convention)."""

    position_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quaternion_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    rates_frd_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    load_angles_rad: tuple[float, float] = (0.0, 0.0)
    load_rates_rad_s: tuple[float, float] = (0.0, 0.0)
    rotor_speeds_rad_s: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class ReferenceTrajectory:
    """Time histories, one row per sample time."""

    t_s: np.ndarray  # (N,)
    position_ned_m: np.ndarray  # (N, 3) body origin
    velocity_ned_m_s: np.ndarray  # (N, 3) body origin
    quaternion_wxyz: np.ndarray  # (N, 4) unit, body FRD to NED
    rates_frd_rad_s: np.ndarray  # (N, 3)
    load_position_ned_m: np.ndarray | None  # (N, 3)
    load_velocity_ned_m_s: np.ndarray | None  # (N, 3)
    load_angles_rad: np.ndarray | None  # (N, 2) (phi_L, theta_L)
    cable_length_error_m: np.ndarray | None  # (N,) |p_L - p_H| - l
    rotor_speeds_rad_s: np.ndarray | None  # (N, 4)
    energy_j: np.ndarray  # (N,) kinetic + gravitational
    n_function_evaluations: int


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors (np.cross is slow at this size)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def skew(a: np.ndarray) -> np.ndarray:
    """S(a) with S(a) b = a x b."""
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


def rotation_from_quaternion(q: np.ndarray) -> np.ndarray:
    """Body-to-NED rotation matrix, R = (w^2 - v.v) I + 2 v v^T + 2 w S(v), for unit q.

    ``q`` may be (4,) or (N, 4); it is normalized first. Returns (3, 3) or (N, 3, 3).
    """
    q = np.asarray(q, dtype=float)
    if q.ndim == 1:
        n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
        w, x, y, z = q[0] / n, q[1] / n, q[2] / n, q[3] / n
        d = w * w - x * x - y * y - z * z
        return np.array(
            [
                [d + 2.0 * x * x, 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
                [2.0 * (x * y + w * z), d + 2.0 * y * y, 2.0 * (y * z - w * x)],
                [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), d + 2.0 * z * z],
            ]
        )
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    d = w * w - x * x - y * y - z * z
    out = np.empty((*q.shape[:-1], 3, 3))
    out[..., 0, 0] = d + 2.0 * x * x
    out[..., 1, 1] = d + 2.0 * y * y
    out[..., 2, 2] = d + 2.0 * z * z
    out[..., 0, 1] = 2.0 * (x * y - w * z)
    out[..., 1, 0] = 2.0 * (x * y + w * z)
    out[..., 0, 2] = 2.0 * (x * z + w * y)
    out[..., 2, 0] = 2.0 * (x * z - w * y)
    out[..., 1, 2] = 2.0 * (y * z - w * x)
    out[..., 2, 1] = 2.0 * (y * z + w * x)
    return out


def quaternion_rate(q: np.ndarray, omega_body: np.ndarray) -> np.ndarray:
    """dq/dt for a body-frame angular velocity: 0.5 * q (x) (0, omega), as a 4x4 matrix."""
    wx, wy, wz = omega_body
    big_omega = np.array(
        [
            [0.0, -wx, -wy, -wz],
            [wx, 0.0, wz, -wy],
            [wy, -wz, 0.0, wx],
            [wz, wy, -wx, 0.0],
        ]
    )
    return 0.5 * big_omega @ q


def cable_direction_frd(phi: complex | float, theta: complex | float) -> np.ndarray:
    """Palunko's rho_L / l = R_y(theta) R_x(phi) e_z, as the matrix product (section 2.3).

    Written with the rotation matrices rather than the expanded vector so that the two forms are
    checked against each other when the plant is compared with this reference. Works on complex
    arguments (used for exact complex-step derivatives).
    """
    c, s = np.cos(phi), np.sin(phi)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
    c, s = np.cos(theta), np.sin(theta)
    ry = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    return ry @ rx @ np.array([0.0, 0.0, 1.0])


def load_angles_from_body_vector(rho_body: np.ndarray) -> tuple[float, float]:
    """Invert rho = l [cos(phi) sin(theta), -sin(phi), cos(theta) cos(phi)] for (phi, theta)."""
    length = float(np.linalg.norm(rho_body))
    phi = math.asin(max(-1.0, min(1.0, -rho_body[1] / length)))
    theta = math.atan2(rho_body[0], rho_body[2])
    return phi, theta


@dataclass(frozen=True)
class ReferenceModel:
    """Everything ``derivative`` needs, in the reference's own terms."""

    mass: float
    first_moment: np.ndarray  # m * r_G, body
    cog: np.ndarray
    inertia_o: np.ndarray  # about the body origin, body axes
    damping_lin: np.ndarray
    damping_ang: np.ndarray
    gravity: float
    load_mass: float
    cable: float
    hook: np.ndarray  # suspension point, body frame, from the origin
    rotor_positions: np.ndarray  # (4, 3)
    rotor_dirs: np.ndarray  # (4,)
    kt: float
    km: float
    tau_motor: float
    w_min: float
    w_max: float
    alpha: float
    beta: float
    mass_matrix: np.ndarray  # Palunko's M (eq. 2.11) about the origin, 6x6
    skew_hook: np.ndarray  # S(h)


def build_model(
    params: QuadrotorParams,
    load: SlungLoad | None,
    cog_offset_m: Sequence[float] = (0.0, 0.0, 0.0),
    *,
    fixed_point_masses: Sequence[PointMass] = (),
    gravity_m_s2: float = GRAVITY_M_S2,
    baumgarte_alpha: float = 5.0,
    baumgarte_beta: float = 5.0,
) -> ReferenceModel:
    """The vehicle (inertia about its origin, CoG at ``cog_offset_m``), rigid point masses, and an
    optional slung load."""
    if load is not None and not isinstance(load, SlungLoad):
        raise ValueError("the reference models only slung loads (fixed loads: point masses)")
    mass = params.mass_kg
    first_moment = mass * np.asarray(cog_offset_m, dtype=float)
    inertia_o = np.diag(np.asarray(params.inertia_kg_m2, dtype=float))
    for point_mass, position in fixed_point_masses:
        r = np.asarray(position, dtype=float)
        mass += point_mass
        first_moment = first_moment + point_mass * r
        # Point mass inertia about the origin: m * (|r|^2 I - r r^T) = -m S(r) S(r).
        inertia_o = inertia_o - point_mass * skew(r) @ skew(r)
    # Seed eq. 2.11: M = [[m I, -m S(r_G)], [m S(r_G), I_o]].
    mass_matrix = np.zeros((6, 6))
    mass_matrix[:3, :3] = mass * np.eye(3)
    mass_matrix[:3, 3:] = -skew(first_moment)
    mass_matrix[3:, :3] = skew(first_moment)
    mass_matrix[3:, 3:] = inertia_o
    hook = np.zeros(3) if load is None else np.asarray(load.suspension_point_frd_m, float)
    return ReferenceModel(
        mass=mass,
        first_moment=first_moment,
        cog=first_moment / mass,
        inertia_o=inertia_o,
        damping_lin=np.asarray(params.linear_damping_n_s_m, dtype=float),
        damping_ang=np.asarray(params.angular_damping_n_m_s, dtype=float),
        gravity=gravity_m_s2,
        load_mass=0.0 if load is None else load.mass_kg,
        cable=0.0 if load is None else load.cable_length_m,
        hook=hook,
        rotor_positions=params.rotor_positions_frd_m(),
        rotor_dirs=params.rotor_spin_directions(),
        kt=params.thrust_coefficient_n_s2,
        km=params.yaw_moment_coefficient_n_m_s2,
        tau_motor=params.motor_time_constant_s,
        w_min=params.rotor_speed_min_rad_s,
        w_max=params.rotor_speed_max_rad_s,
        alpha=baumgarte_alpha,
        beta=baumgarte_beta,
        mass_matrix=mass_matrix,
        skew_hook=skew(hook),
    )


def _rotor_wrench(model: ReferenceModel, speeds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Total force and torque about the origin (body frame) of the four rotors."""
    w2 = np.clip(speeds, model.w_min, model.w_max) ** 2
    thrusts = model.kt * w2  # each along body -z at its hub
    r = model.rotor_positions
    # sum_i r_i x (0, 0, -f_i) = (-sum r_y f, sum r_x f, 0), plus the reaction yaw moments.
    torque = np.array([-(r[:, 1] @ thrusts), r[:, 0] @ thrusts, model.km * (model.rotor_dirs @ w2)])
    return np.array([0.0, 0.0, -thrusts.sum()]), torque


def derivative(
    t: float,
    y: np.ndarray,
    model: ReferenceModel,
    wrench: WrenchFn | None,
    rotor_commands: RotorCommandFn | None,
) -> np.ndarray:
    """dy/dt of the reference state (layout above); exactly one of the two inputs is given."""
    dy = np.zeros_like(y)
    q = y[Q]
    R = rotation_from_quaternion(q)
    nu1 = y[NU1]
    nu2 = y[NU2]
    m = model.mass
    mrg = model.first_moment
    inertia_o = model.inertia_o

    if rotor_commands is not None:
        speeds = y[ROTORS]
        cmd = np.clip(np.asarray(rotor_commands(t), dtype=float), model.w_min, model.w_max)
        dy[ROTORS] = (cmd - speeds) / model.tau_motor
        force, torque = _rotor_wrench(model, speeds)
    else:
        assert wrench is not None
        u = np.asarray(wrench(t), dtype=float)
        force = -u[0] * _E_Z
        torque = u[1:4].copy()

    # External forces and torques about the origin, body frame, without the cable.
    gravity_body = R.T @ (m * model.gravity * _E_Z)  # acts at the CoG
    force = force - model.damping_lin * nu1 + gravity_body
    torque = torque - model.damping_ang * nu2 + cross(model.cog, gravity_body)

    # Velocity-product terms of Palunko 2.5 and 2.8 (Fossen's C_RB(nu) nu), moved to the right.
    rhs_f = force - m * cross(nu2, nu1) - cross(nu2, cross(nu2, mrg))
    rhs_t = torque - cross(nu2, inertia_o @ nu2) - cross(mrg, cross(nu2, nu1))

    m_rb = model.mass_matrix

    dy[P] = R @ nu1
    dy[Q] = quaternion_rate(q, nu2)

    if model.load_mass <= 0.0:
        acc = np.linalg.solve(m_rb, np.concatenate([rhs_f, rhs_t]))
        dy[NU1] = acc[:3]
        dy[NU2] = acc[3:]
        return dy

    # Cable constraint. d = p_L - p_H; force lambda*d on the vehicle at H, -lambda*d on the load.
    hook = model.hook
    p_h = y[P] + R @ hook
    v_h = R @ (nu1 + cross(nu2, hook))
    d = y[PL] - p_h
    d_dot = y[VL] - v_h
    d_b = R.T @ d
    c_pos = 0.5 * (d @ d - model.cable**2)
    c_vel = d @ d_dot
    # a_H = R (nu1_dot + nu2 x nu1 + nu2_dot x h + nu2 x (nu2 x h)).
    a_h_bias_body = cross(nu2, nu1) + cross(nu2, cross(nu2, hook))

    # Unknowns: [nu1_dot (3), nu2_dot (3), a_L (3, NED), lambda].
    a = np.zeros((10, 10))
    b = np.zeros(10)
    a[:6, :6] = m_rb
    a[:3, 9] = -d_b
    a[3:6, 9] = -cross(hook, d_b)
    b[:3] = rhs_f
    b[3:6] = rhs_t
    a[6:9, 6:9] = model.load_mass * np.eye(3)
    a[6:9, 9] = d
    b[6:9] = model.load_mass * model.gravity * _E_Z
    # d . (a_L - a_H) + |d_dot|^2 + 2 alpha C' + beta^2 C = 0, with
    # d . a_H = d_b . (nu1_dot - S(h) nu2_dot) + d_b . a_h_bias_body.
    a[9, :3] = -d_b
    a[9, 3:6] = d_b @ model.skew_hook
    a[9, 6:9] = d
    b[9] = (
        -(d_dot @ d_dot) + d_b @ a_h_bias_body - 2.0 * model.alpha * c_vel - model.beta**2 * c_pos
    )
    z = np.linalg.solve(a, b)
    dy[NU1] = z[:3]
    dy[NU2] = z[3:6]
    dy[PL] = y[VL]
    dy[VL] = z[6:9]
    return dy


def initial_vector(
    model: ReferenceModel, initial: InitialConditions, with_rotors: bool
) -> np.ndarray:
    """The reference state for initial conditions given in the plant's terms."""
    y = np.zeros(23 if with_rotors else 19)
    q = np.asarray(initial.quaternion_wxyz, dtype=float)
    q = q / np.linalg.norm(q)
    R = rotation_from_quaternion(q)
    p = np.asarray(initial.position_ned_m, dtype=float)
    v = np.asarray(initial.velocity_ned_m_s, dtype=float)
    omega = np.asarray(initial.rates_frd_rad_s, dtype=float)
    y[P] = p
    y[NU1] = R.T @ v
    y[Q] = q
    y[NU2] = omega
    if model.load_mass > 0.0:
        phi, theta = initial.load_angles_rad
        dphi, dtheta = initial.load_rates_rad_s
        rho = model.hook + model.cable * cable_direction_frd(phi, theta)
        # Exact derivative of the cable direction by the complex step.
        h = 1e-30
        rho_dot = (
            model.cable
            * np.imag(cable_direction_frd(phi + 1j * h * dphi, theta + 1j * h * dtheta))
            / h
        )
        y[PL] = p + R @ rho
        y[VL] = v + R @ (cross(omega, rho) + rho_dot)
    if with_rotors:
        y[ROTORS] = np.asarray(initial.rotor_speeds_rad_s, dtype=float)
    return y


def energy(model: ReferenceModel, ys: np.ndarray) -> np.ndarray:
    """Kinetic plus gravitational energy [J] for each row of ``ys`` (NED: height is -z)."""
    ys = np.atleast_2d(ys)
    rotations = rotation_from_quaternion(ys[:, Q])
    nu1, nu2 = ys[:, NU1], ys[:, NU2]
    m = model.mass
    # 1/2 nu^T M nu with Palunko's M about the origin.
    nu2_x_mrg = np.cross(nu2, model.first_moment)
    kinetic = 0.5 * (
        m * np.einsum("ni,ni->n", nu1, nu1)
        + 2.0 * np.einsum("ni,ni->n", nu1, nu2_x_mrg)
        + np.einsum("ni,ij,nj->n", nu2, model.inertia_o, nu2)
    )
    z_g = ys[:, 2] + rotations[:, 2, :] @ model.cog
    total = kinetic - m * model.gravity * z_g
    if model.load_mass > 0.0:
        v_l = ys[:, VL]
        total = total + model.load_mass * (
            0.5 * np.einsum("ni,ni->n", v_l, v_l) - model.gravity * ys[:, PL][:, 2]
        )
    return total


def simulate(
    params: QuadrotorParams,
    load: SlungLoad | None,
    t_eval_s: Sequence[float] | np.ndarray,
    *,
    cog_offset_m: Sequence[float] = (0.0, 0.0, 0.0),
    wrench: WrenchFn | None = None,
    rotor_commands: RotorCommandFn | None = None,
    initial: InitialConditions | None = None,
    fixed_point_masses: Sequence[PointMass] = (),
    gravity_m_s2: float = GRAVITY_M_S2,
    rtol: float = 1e-10,
    atol: float = 1e-12,
    baumgarte_alpha: float = 5.0,
    baumgarte_beta: float = 5.0,
) -> ReferenceTrajectory:
    """Integrate the reference model from t_eval_s[0] and sample it at ``t_eval_s``.

    Exactly one of ``wrench`` (direct thrust and torque) and ``rotor_commands`` (rotor speed
    commands through the first-order motor lag) drives the vehicle.
    """
    if (wrench is None) == (rotor_commands is None):
        raise ValueError("give exactly one of wrench and rotor_commands")
    initial = initial or InitialConditions()
    model = build_model(
        params,
        load,
        cog_offset_m,
        fixed_point_masses=fixed_point_masses,
        gravity_m_s2=gravity_m_s2,
        baumgarte_alpha=baumgarte_alpha,
        baumgarte_beta=baumgarte_beta,
    )
    with_rotors = rotor_commands is not None
    y0 = initial_vector(model, initial, with_rotors)
    t_eval = np.asarray(t_eval_s, dtype=float)
    solution = solve_ivp(
        derivative,
        (float(t_eval[0]), float(t_eval[-1])),
        y0,
        method="DOP853",
        t_eval=t_eval,
        rtol=rtol,
        atol=atol,
        args=(model, wrench, rotor_commands),
    )
    if not solution.success:
        raise RuntimeError(f"reference integration failed: {solution.message}")
    ys = solution.y.T
    quats = ys[:, Q] / np.linalg.norm(ys[:, Q], axis=1, keepdims=True)
    rotations = rotation_from_quaternion(quats)
    velocities = np.einsum("nij,nj->ni", rotations, ys[:, NU1])
    load_pos = load_vel = angles = length_error = None
    if model.load_mass > 0.0:
        load_pos = ys[:, PL].copy()
        load_vel = ys[:, VL].copy()
        # Load relative to the suspension point, body frame: R^T (p_L - p) - h.
        rho_body = np.einsum("nji,nj->ni", rotations, load_pos - ys[:, P]) - model.hook
        length = np.linalg.norm(rho_body, axis=1)
        angles = np.column_stack(
            [
                np.arcsin(np.clip(-rho_body[:, 1] / length, -1.0, 1.0)),
                np.arctan2(rho_body[:, 0], rho_body[:, 2]),
            ]
        )
        length_error = length - model.cable
    return ReferenceTrajectory(
        t_s=solution.t,
        position_ned_m=ys[:, P].copy(),
        velocity_ned_m_s=velocities,
        quaternion_wxyz=quats,
        rates_frd_rad_s=ys[:, NU2].copy(),
        load_position_ned_m=load_pos,
        load_velocity_ned_m_s=load_vel,
        load_angles_rad=angles,
        cable_length_error_m=length_error,
        rotor_speeds_rad_s=ys[:, ROTORS].copy() if with_rotors else None,
        energy_j=energy(model, ys),
        n_function_evaluations=int(solution.nfev),
    )

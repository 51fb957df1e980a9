"""PX4 parameters that make real PX4 firmware fly sim_link's plant (``sim_link --hil``).

PX4 starts from its generic SITL quadrotor (airframe 10016 ``none_iris``, the HIL model) and
these parameters override it for the plant's vehicle preset and load. The launcher hands them
to PX4 as ``PX4_PARAM_<NAME>=<value>`` environment variables, which PX4's SITL start-up script
applies after the airframe file (``etc/init.d-posix/rcS``), so each instance boots with them.

Every value is derived from the preset (``sim_link.physics.params``) and explained in
``Px4Parameter.why``; ``docs/px4-hil.md`` lists them for the reference vehicle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from sim_link.autopilot.controller import ControllerGains
from sim_link.hil import MAG_DECLINATION_DEG
from sim_link.physics.params import GRAVITY_M_S2, Load, QuadrotorParams

AIRFRAME_MODEL = "none_iris"
"""PX4_SIM_MODEL of the base airframe: generic quadrotor, simulator over TCP 4560+i."""

# PX4 quad-x rotor order (front right, rear left, front left, rear right), as the plant's.
_ROTOR_SIGNS = ((1.0, 1.0), (-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0))  # (x, y) signs
_ROTOR_SPIN = (1.0, 1.0, -1.0, -1.0)  # +1: counter-clockwise seen from above


@dataclass(frozen=True)
class Px4Parameter:
    name: str
    value: float | int
    why: str

    def env_value(self) -> str:
        if isinstance(self.value, int):
            return str(self.value)
        return f"{self.value:.6g}"


def _torque_units(params: QuadrotorParams) -> tuple[float, float]:
    """Body torque (N m) that one unit of PX4's normalized roll and yaw torque setpoint gives
    on a quad-x: PX4 normalizes its allocation so a unit roll command moves each rotor's
    thrust by 1/sqrt(2) of its maximum, and a unit yaw command by all of it."""
    thrust_max_n = params.thrust_coefficient_n_s2 * params.rotor_speed_max_rad_s**2
    half_diagonal_m = params.arm_length_m / math.sqrt(2.0)
    yaw_arm_m = params.yaw_moment_coefficient_n_m_s2 / params.thrust_coefficient_n_s2
    roll_unit = 4.0 * thrust_max_n * half_diagonal_m / math.sqrt(2.0)
    yaw_unit = 4.0 * thrust_max_n * yaw_arm_m
    return roll_unit, yaw_unit


def hover_thrust(params: QuadrotorParams, load: Load | None, carried_mass_kg: float = 0.0) -> float:
    """Collective thrust, as a fraction of the maximum, that carries vehicle and load (and
    ``carried_mass_kg``, a share of a payload carried by several vehicles)."""
    mass_kg = params.mass_kg + (load.mass_kg if load is not None else 0.0) + carried_mass_kg
    thrust_max_n = 4.0 * params.thrust_coefficient_n_s2 * params.rotor_speed_max_rad_s**2
    return mass_kg * GRAVITY_M_S2 / thrust_max_n


def airframe_parameters(
    params: QuadrotorParams,
    load: Load | None,
    gains: ControllerGains | None = None,
    carried_mass_kg: float = 0.0,
) -> list[Px4Parameter]:
    """The parameters, in the order PX4 applies them."""
    gains = gains or ControllerGains()
    thrust_max_n = params.thrust_coefficient_n_s2 * params.rotor_speed_max_rad_s**2
    half_diagonal_m = params.arm_length_m / math.sqrt(2.0)
    moment_ratio_m = params.yaw_moment_coefficient_n_m_s2 / params.thrust_coefficient_n_s2
    roll_unit, yaw_unit = _torque_units(params)
    ixx, iyy, izz = params.inertia_kg_m2
    inertia_rp = max(ixx, iyy)
    hover = hover_thrust(params, load, carried_mass_kg)
    out: list[Px4Parameter] = [
        Px4Parameter("CA_ROTOR_COUNT", 4, "four rotors, quad-x"),
    ]
    for i, ((sx, sy), spin) in enumerate(zip(_ROTOR_SIGNS, _ROTOR_SPIN, strict=True)):
        out += [
            Px4Parameter(
                f"CA_ROTOR{i}_PX", sx * half_diagonal_m, "rotor x: arm / sqrt(2), m (FRD)"
            ),
            Px4Parameter(
                f"CA_ROTOR{i}_PY", sy * half_diagonal_m, "rotor y: arm / sqrt(2), m (FRD)"
            ),
            Px4Parameter(
                f"CA_ROTOR{i}_CT",
                thrust_max_n,
                "thrust at full output, N: k_T w_max^2 (PX4 uses it only relatively)",
            ),
            Px4Parameter(
                f"CA_ROTOR{i}_KM",
                spin * moment_ratio_m,
                "yaw moment per thrust k_M / k_T, m; positive spins counter-clockwise",
            ),
        ]
    out += [
        Px4Parameter(
            "THR_MDL_FAC",
            1.0,
            "output u commands rotor speed u w_max, so thrust grows with u^2 "
            "(sim_link.hil.rotor_speed_command): fully quadratic",
        ),
        Px4Parameter(
            "MPC_THR_HOVER",
            round(min(0.8, max(0.1, hover)), 3),
            "collective thrust fraction that carries vehicle and load (or its share of a "
            "shared payload): (m + m_L) g / (4 k_T w_max^2)",
        ),
        Px4Parameter(
            "MPC_THR_MIN",
            0.05,
            "PX4's lowest value; its default (0.12) is above this vehicle's hover thrust",
        ),
        Px4Parameter("MPC_MANTHR_MIN", 0.05, "as MPC_THR_MIN, for the modes with manual thrust"),
        Px4Parameter(
            "MC_ROLL_P",
            gains.attitude_p_roll,
            "the attitude gain the built-in controller and the planners' tracking model use "
            "(PX4's default is 4.0)",
        ),
        Px4Parameter("MC_PITCH_P", gains.attitude_p_pitch, "as MC_ROLL_P"),
        Px4Parameter(
            "MC_ROLLRATE_P",
            round(gains.rate_p_roll_pitch * inertia_rp / roll_unit, 4),
            "the built-in controller's angular acceleration per rate error "
            f"({gains.rate_p_roll_pitch:g} 1/s) times I_xx over the torque of a unit command "
            f"({roll_unit:.2f} N m)",
        ),
        Px4Parameter(
            "MC_ROLLRATE_I",
            round(gains.rate_i_roll_pitch * inertia_rp / roll_unit, 4),
            "as MC_ROLLRATE_P, for the integral",
        ),
        Px4Parameter(
            "MC_ROLLRATE_D",
            round(gains.rate_d_roll_pitch * inertia_rp / roll_unit, 5),
            "as MC_ROLLRATE_P, for the derivative",
        ),
        Px4Parameter("MC_PITCHRATE_P", 0.0, "as MC_ROLLRATE_P (symmetric vehicle)"),
        Px4Parameter("MC_PITCHRATE_I", 0.0, "as MC_ROLLRATE_I"),
        Px4Parameter("MC_PITCHRATE_D", 0.0, "as MC_ROLLRATE_D"),
        Px4Parameter(
            "MC_YAWRATE_P",
            round(gains.rate_p_yaw * izz / yaw_unit, 4),
            f"yaw: {gains.rate_p_yaw:g} 1/s times I_zz over the torque of a unit yaw command "
            f"({yaw_unit:.3f} N m)",
        ),
        Px4Parameter(
            "MC_YAWRATE_I", round(gains.rate_i_yaw * izz / yaw_unit, 4), "as MC_YAWRATE_P"
        ),
        Px4Parameter(
            "EKF2_DECL_TYPE",
            0,
            "take the declination from EKF2_MAG_DECL, the simulated field's, at any home",
        ),
        Px4Parameter(
            "EKF2_MAG_DECL", MAG_DECLINATION_DEG, "declination of the simulated field, deg"
        ),
    ]
    for name in ("MC_PITCHRATE_P", "MC_PITCHRATE_I", "MC_PITCHRATE_D"):
        index = next(i for i, p in enumerate(out) if p.name == name)
        roll = next(p for p in out if p.name == name.replace("PITCH", "ROLL"))
        out[index] = Px4Parameter(name, roll.value, out[index].why)
    return out


def parameter_environment(
    params: QuadrotorParams,
    load: Load | None,
    gains: ControllerGains | None = None,
    carried_mass_kg: float = 0.0,
) -> dict[str, str]:
    """``PX4_PARAM_*`` variables for PX4's start-up script."""
    return {
        f"PX4_PARAM_{p.name}": p.env_value()
        for p in airframe_parameters(params, load, gains, carried_mass_kg)
    }

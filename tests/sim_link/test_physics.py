"""Physics cross-checks of the plant (Palunko chapter 2): conservation laws, pendulum periods,
equilibria, an independent multibody reference, the integrator, contact and parameter checks.

Every tolerance below was set from a measured error with a margin; the measured values are in
the comments next to them (RK4 at dt = 1 ms unless said otherwise).
"""

from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.special import ellipk

from sim_link.physics import (
    GRAVITY_M_S2,
    REFERENCE_SLUNG_LOAD,
    FixedLoad,
    Plant,
    QuadrotorParams,
    SlungLoad,
    euler_to_quaternion,
    hummingbird,
)
from sim_link.physics import dynamics as dyn
from sim_link.physics.params import combine_rigid_body
from tests.sim_link import reference_multibody as ref

pytestmark = pytest.mark.untimed

G = GRAVITY_M_S2
DT = 1e-3
E_Z = np.array([0.0, 0.0, 1.0])

UNDAMPED = dataclasses.replace(
    hummingbird, linear_damping_n_s_m=(0.0, 0.0, 0.0), angular_damping_n_m_s=(0.0, 0.0, 0.0)
)
# Offsets used by the coupled cases: the cable force then has a lever arm about the origin and
# the CoG is off the thrust line. Large enough to matter, small enough that the open-loop
# vehicle stays within about 0.3 rad of level for 10 s.
OFFSET_COG_M = (0.002, -0.001, 0.0)
OFFSET_HOOK_LOAD = SlungLoad(
    mass_kg=0.1, cable_length_m=0.6, suspension_point_frd_m=(0.003, 0.002, 0.005)
)
# Bigger offsets for checks that do not need a bounded flight.
BIG_COG_M = (0.02, -0.01, 0.03)
BIG_HOOK_LOAD = SlungLoad(
    mass_kg=0.1, cable_length_m=0.6, suspension_point_frd_m=(0.01, -0.02, 0.05)
)

Wrench = Callable[[float], tuple[float, float, float, float]]


# ---------------------------------------------------------------------------------------------
# Helpers


@dataclasses.dataclass
class Flight:
    t_s: np.ndarray
    position: np.ndarray
    quaternion: np.ndarray
    load_position: np.ndarray
    load_angles: np.ndarray


def _record(plant: Plant, n_steps: int, step: Callable[[float], object]) -> Flight:
    """Step the plant ``n_steps`` times; ``step(t_mid)`` advances it by one dt."""
    t, pos, quat, load_pos, angles = [], [], [], [], []

    def sample() -> None:
        s = plant.state
        t.append(s.t_s)
        pos.append(s.position_ned_m)
        quat.append(s.quaternion_wxyz)
        load_pos.append(s.load_position_ned_m)
        angles.append(s.load_angles_rad)

    sample()
    for k in range(n_steps):
        step((k + 0.5) * plant.dt_s)
        sample()
    return Flight(*(np.array(v) for v in (t, pos, quat, load_pos, angles)))


def fly_wrench(plant: Plant, wrench: Wrench, duration_s: float) -> Flight:
    """Fly a continuous-time wrench, sampled at each step's midpoint (plant holds it per step).

    Midpoint sampling makes the zero-order hold second-order accurate, so the comparison with a
    continuous-input reference is not dominated by a half-step input delay.
    """

    def step(t_mid: float) -> None:
        u = wrench(t_mid)
        plant.step_wrench(u[0], u[1:])

    return _record(plant, round(duration_s / plant.dt_s), step)


def fly_motors(
    plant: Plant, commands: Callable[[float], Sequence[float]], duration_s: float
) -> Flight:
    return _record(
        plant,
        round(duration_s / plant.dt_s),
        lambda t_mid: plant.step_motors(commands(t_mid)),
    )


def kinetic_energy(
    params: QuadrotorParams, load: SlungLoad | None, cog: Sequence[float], x: np.ndarray
) -> float:
    """Kinetic energy of a plant state: the plant's energy with gravity switched off."""
    p = Plant(params, load, cog, ground_z_ned_m=None, gravity_m_s2=0.0).param_vector
    return float(dyn.mechanical_energy(x, p))


def swing_period(values: np.ndarray, dt: float) -> float:
    """Mean period from upward zero crossings, linearly interpolated."""
    idx = np.where((values[:-1] < 0.0) & (values[1:] >= 0.0))[0]
    assert len(idx) >= 3, "not enough swings to measure a period"
    crossings = (idx - values[idx] / (values[idx + 1] - values[idx])) * dt
    return float(np.mean(np.diff(crossings)))


def mixer_matrix(params: QuadrotorParams) -> np.ndarray:
    """[thrust, torque x, y, z] = A @ rotor thrusts, written from the rotor geometry."""
    a = np.zeros((4, 4))
    for i, (r, spin) in enumerate(
        zip(params.rotor_positions_frd_m(), params.rotor_spin_directions(), strict=True)
    ):
        a[0, i] = 1.0
        a[1:4, i] = np.cross(r, -E_Z)  # thrust along body -z at the hub
        a[3, i] += spin * params.yaw_moment_coefficient_n_m_s2 / params.thrust_coefficient_n_s2
    return a


def rel_err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(b))


# ---------------------------------------------------------------------------------------------
# Energy


@pytest.mark.parametrize(
    ("load", "cog"),
    [(REFERENCE_SLUNG_LOAD, (0.0, 0.0, 0.0)), (BIG_HOOK_LOAD, BIG_COG_M)],
    ids=["centred", "cog-and-hook-offset"],
)
def test_energy_is_conserved_without_damping(load: SlungLoad, cog: tuple[float, ...]) -> None:
    """Free fall, zero thrust, vehicle spinning, load swinging: only gravity does work."""
    plant = Plant(UNDAMPED, load, cog, ground_z_ned_m=None)
    plant.reset(
        position_ned_m=(0.0, 0.0, -10.0),
        quaternion_wxyz=euler_to_quaternion(0.2, -0.1, 0.5),
        rates_frd_rad_s=(0.3, -0.2, 2.0),
        load_angles_rad=(0.5, -0.3),
        load_rates_rad_s=(1.0, -0.8),
    )
    e0 = plant.mechanical_energy_j()
    ke0 = kinetic_energy(UNDAMPED, load, cog, plant.state_vector)
    q0 = np.array(plant.state.quaternion_wxyz)
    energies = np.empty(10_000)
    for k in range(len(energies)):
        plant.step_wrench(0.0, (0.0, 0.0, 0.0))
        energies[k] = plant.mechanical_energy_j()
    drift = np.abs(energies - e0).max() / ke0
    # Measured: 5.3e-10 (centred), 3.4e-10 (offsets); at dt = 0.5 ms 1.4e-10 (round-off floor).
    assert drift < 1e-8, f"relative energy drift {drift:.3e}"
    # Not trivially constant: the fall turned over 1 kJ of potential into kinetic energy.
    assert kinetic_energy(UNDAMPED, load, cog, plant.state_vector) - ke0 > 1000.0
    # The load really swung and the vehicle really turned.
    assert abs(plant.state.load_angles_rad[0] - 0.5) > 0.1
    assert abs(np.dot(q0, plant.state.quaternion_wxyz)) < 0.99


def test_damping_dissipates_energy() -> None:
    """Palunko's D nu takes energy out, monotonically: the energy function sees dissipation."""
    plant = Plant(hummingbird, REFERENCE_SLUNG_LOAD, ground_z_ned_m=None)
    plant.reset(
        position_ned_m=(0.0, 0.0, -10.0),
        velocity_ned_m_s=(2.0, -1.0, 0.0),
        rates_frd_rad_s=(0.3, -0.2, 2.0),
        load_angles_rad=(0.5, -0.3),
    )
    energies = [plant.mechanical_energy_j()]
    for _ in range(2000):
        plant.step_wrench(0.0, (0.0, 0.0, 0.0))
        energies.append(plant.mechanical_energy_j())
    steps = np.diff(energies)
    assert np.all(steps < 0.0)
    assert energies[0] - energies[-1] > 1.0  # J; measured 11.7 (falling through the damping)


# ---------------------------------------------------------------------------------------------
# Pendulum periods (vehicle held on a test stand)


def _held_swing(angles: tuple[float, float], duration_s: float) -> np.ndarray:
    plant = Plant(hummingbird, REFERENCE_SLUNG_LOAD, hold_vehicle=True, ground_z_ned_m=None)
    plant.reset(position_ned_m=(0.0, 0.0, -2.0), load_angles_rad=angles)
    flight = fly_wrench(plant, lambda t: (0.0, 0.0, 0.0, 0.0), duration_s)
    np.testing.assert_array_equal(flight.position, flight.position[:1].repeat(len(flight.t_s), 0))
    return flight.load_angles


@pytest.mark.parametrize("axis", [0, 1], ids=["phi", "theta"])
def test_small_swing_period_matches_linear_pendulum(axis: int) -> None:
    l = REFERENCE_SLUNG_LOAD.cable_length_m
    start = [0.0, 0.0]
    start[axis] = 0.01
    angles = _held_swing((start[0], start[1]), 12.0)
    period = swing_period(angles[:, axis], DT)
    expected = 2.0 * math.pi * math.sqrt(l / G)
    # Measured: +6.25e-6 relative, which is the amplitude correction theta0^2 / 16 itself.
    assert abs(period - expected) / expected < 2e-3
    # A planar swing stays planar.
    assert np.abs(angles[:, 1 - axis]).max() < 1e-12


@pytest.mark.parametrize("axis", [0, 1], ids=["phi", "theta"])
def test_large_swing_period_matches_elliptic_integral(axis: int) -> None:
    l = REFERENCE_SLUNG_LOAD.cable_length_m
    amplitude = 1.0  # rad
    start = [0.0, 0.0]
    start[axis] = amplitude
    angles = _held_swing((start[0], start[1]), 12.0)
    period = swing_period(angles[:, axis], DT)
    exact = 4.0 * math.sqrt(l / G) * ellipk(math.sin(amplitude / 2.0) ** 2)
    linear = 2.0 * math.pi * math.sqrt(l / G)
    assert abs(period - exact) / exact < 5e-3  # measured 2e-11
    assert period > 1.05 * linear  # nonlinear pendulum: 6.6 % longer at 1 rad
    assert np.abs(angles[:, axis]).max() == pytest.approx(amplitude, abs=1e-6)


# ---------------------------------------------------------------------------------------------
# Hover equilibrium


@pytest.mark.parametrize(
    "load",
    [REFERENCE_SLUNG_LOAD, FixedLoad(mass_kg=0.1, position_frd_m=(0.0, 0.0, 0.05))],
    ids=["slung", "fixed"],
)
def test_hover_is_an_equilibrium(load: SlungLoad | FixedLoad) -> None:
    plant = Plant(hummingbird, load, ground_z_ned_m=None)
    w = plant.hover_rotor_speed_rad_s()
    total_mass = hummingbird.mass_kg + load.mass_kg
    assert 4.0 * hummingbird.thrust_coefficient_n_s2 * w**2 == pytest.approx(total_mass * G)
    start = plant.reset(
        position_ned_m=(1.0, -2.0, -1.5),
        quaternion_wxyz=euler_to_quaternion(0.0, 0.0, 0.7),
        rotor_speeds_rad_s=(w, w, w, w),
    )
    flight = fly_motors(plant, lambda t: (w, w, w, w), 5.0)
    drift = np.linalg.norm(flight.position - np.array(start.position_ned_m), axis=1).max()
    assert drift < 1e-3  # measured: exactly 0
    assert np.abs(flight.load_angles).max() < 1e-6
    assert np.abs(flight.quaternion - np.array(start.quaternion_wxyz)).max() < 1e-9


# ---------------------------------------------------------------------------------------------
# Independent multibody reference


def _trim_torque(params: QuadrotorParams, load: SlungLoad, cog: Sequence[float]) -> np.ndarray:
    """Torque about the origin that cancels the offsets' gravity torque in level hover."""
    first_moment = params.mass_kg * np.asarray(cog) + load.mass_kg * np.asarray(
        load.suspension_point_frd_m
    )
    return -G * np.cross(first_moment, E_Z)


_TORQUE_AMPLITUDE = np.array([1.5e-3, 1.5e-3, 1.0e-3])  # N m
_TORQUE_OMEGA = 2.0 * math.pi * np.array([0.5, 0.35, 0.25])  # rad/s


def agreement_scenario(
    params: QuadrotorParams, load: SlungLoad, cog: Sequence[float]
) -> tuple[Wrench, dict[str, Any]]:
    """Thrust around hover +-10 %, sinusoidal torques on all axes, load swinging from the start.

    The initial body rates make the torque-driven attitude oscillation zero-mean (rate
    -A / (I w) cos(w t)), so the vehicle tilts back and forth by up to ~0.3 rad and moves metres
    instead of tumbling.
    """
    weight = (params.mass_kg + load.mass_kg) * G
    trim = _trim_torque(params, load, cog)

    def wrench(t: float) -> tuple[float, float, float, float]:
        tau = trim + _TORQUE_AMPLITUDE * np.sin(_TORQUE_OMEGA * t)
        thrust = weight * (1.0 + 0.1 * math.cos(2.0 * math.pi * 0.4 * t))
        return (thrust, float(tau[0]), float(tau[1]), float(tau[2]))

    inertia = np.array(params.inertia_kg_m2)
    rates = -_TORQUE_AMPLITUDE / (inertia * _TORQUE_OMEGA)
    # Keyword arguments of both Plant.reset and ref.InitialConditions.
    initial: dict[str, Any] = {
        "position_ned_m": (0.0, 0.0, -2.0),
        "velocity_ned_m_s": (0.5, -0.3, 0.1),
        "quaternion_wxyz": euler_to_quaternion(0.02, -0.03, 0.3),
        "rates_frd_rad_s": tuple(float(r) for r in rates),
        "load_angles_rad": (0.2, -0.15),
        "load_rates_rad_s": (0.3, 0.2),
    }
    return wrench, initial


def _subsample(flight: Flight, stride: int) -> Flight:
    return Flight(*(getattr(flight, f.name)[::stride] for f in dataclasses.fields(Flight)))


def _richardson(coarse: Flight, fine: Flight) -> Flight:
    """Second-order Richardson extrapolation of two flights sampled at the same times."""
    return Flight(
        *(
            (4.0 * getattr(fine, f.name) - getattr(coarse, f.name)) / 3.0
            for f in dataclasses.fields(Flight)
        )
    )


def _max_errors(flight: Flight, reference: ref.ReferenceTrajectory) -> tuple[float, float, float]:
    assert reference.load_position_ned_m is not None and reference.load_angles_rad is not None
    pos = np.linalg.norm(flight.position - reference.position_ned_m, axis=1).max()
    load = np.linalg.norm(flight.load_position - reference.load_position_ned_m, axis=1).max()
    angles = np.abs(flight.load_angles - reference.load_angles_rad).max()
    return float(pos), float(load), float(angles)


AGREEMENT_CASES = {
    # name: (params, load, cog)
    "undamped-centred": (UNDAMPED, REFERENCE_SLUNG_LOAD, (0.0, 0.0, 0.0)),
    "damped-centred": (hummingbird, REFERENCE_SLUNG_LOAD, (0.0, 0.0, 0.0)),
    "undamped-offsets": (UNDAMPED, OFFSET_HOOK_LOAD, OFFSET_COG_M),
    "damped-offsets": (hummingbird, OFFSET_HOOK_LOAD, OFFSET_COG_M),
}


@pytest.mark.parametrize("case", list(AGREEMENT_CASES))
def test_plant_agrees_with_independent_multibody_reference(case: str) -> None:
    params, load, cog = AGREEMENT_CASES[case]
    wrench, initial = agreement_scenario(params, load, cog)
    duration = 10.0
    t_eval = np.arange(round(duration / DT) + 1) * DT
    reference = ref.simulate(
        params,
        load,
        t_eval,
        cog_offset_m=cog,
        wrench=wrench,
        initial=ref.InitialConditions(**initial),
    )
    assert reference.cable_length_error_m is not None
    assert np.abs(reference.cable_length_error_m).max() < 1e-8  # measured 1e-9

    flights = {}
    for dt in (DT, DT / 2):
        plant = Plant(params, load, cog, dt_s=dt, ground_z_ned_m=None)
        plant.reset(**initial)
        if dt == DT:
            # Same state, same energy: the plant's energy function matches the reference's.
            assert plant.mechanical_energy_j() == pytest.approx(reference.energy_j[0], rel=1e-12)
        flight = fly_wrench(plant, wrench, duration)
        flights[dt] = _subsample(flight, round(DT / dt))
    flight = flights[DT]
    # The scenario exercises the coupling: the vehicle moves metres, the load swings.
    assert np.linalg.norm(flight.position - flight.position[0], axis=1).max() > 3.0
    assert np.abs(flight.load_angles).max() > 0.2

    pos, load_err, angle = _max_errors(flight, reference)
    # Measured at dt = 1 ms, max over 10 s: vehicle and load 2.4e-5 .. 1.1e-4 m, angles
    # 0.6e-7 .. 2.7e-7 rad. The residual is the O(dt^2) error of holding the input per step.
    assert pos < 3e-4, f"vehicle position differs by {pos:.3e} m"
    assert load_err < 3e-4, f"load position differs by {load_err:.3e} m"
    assert angle < 1e-6, f"load angles differ by {angle:.3e} rad"
    # It is discretization, not model: halving dt divides it by 4 (measured 0.2500) ...
    half = _max_errors(flights[DT / 2], reference)
    assert half[0] < 0.3 * pos
    assert half[1] < 0.3 * load_err
    # ... and the Richardson extrapolation (4 x(dt/2) - x(dt)) / 3 removes it: plant and
    # reference then agree to the reference's own accuracy (measured 0.4e-10 .. 8e-10 m/rad).
    extrapolated = _richardson(flights[DT], flights[DT / 2])
    for name, err in zip(
        ("vehicle", "load", "angles"), _max_errors(extrapolated, reference), strict=True
    ):
        assert err < 1e-8, f"extrapolated {name} differs by {err:.3e}"


def test_plant_agrees_with_reference_through_rotors() -> None:
    """Same scenario driven through the X mixer and the first-order motor lag."""
    params, load, cog = hummingbird, OFFSET_HOOK_LOAD, OFFSET_COG_M
    wrench, initial = agreement_scenario(params, load, cog)
    inverse_mixer = np.linalg.inv(mixer_matrix(params))
    kt = params.thrust_coefficient_n_s2

    def commands(t: float) -> tuple[float, float, float, float]:
        thrusts = inverse_mixer @ np.asarray(wrench(t))
        w = np.sqrt(thrusts / kt)
        return (float(w[0]), float(w[1]), float(w[2]), float(w[3]))

    initial = {**initial, "rotor_speeds_rad_s": commands(0.0)}
    duration = 10.0
    t_eval = np.arange(round(duration / DT) + 1) * DT
    reference = ref.simulate(
        params,
        load,
        t_eval,
        cog_offset_m=cog,
        rotor_commands=commands,
        initial=ref.InitialConditions(**initial),
    )
    assert reference.rotor_speeds_rad_s is not None
    flights = {}
    for dt in (DT, DT / 2):
        plant = Plant(params, load, cog, dt_s=dt, ground_z_ned_m=None)
        plant.reset(**initial)
        flights[dt] = _subsample(fly_motors(plant, commands, duration), round(DT / dt))
    flight = flights[DT]
    assert np.linalg.norm(flight.position - flight.position[0], axis=1).max() > 3.0
    pos, load_err, angle = _max_errors(flight, reference)
    # Measured: vehicle 2.7e-5 m, load 2.7e-5 m, angles 2.4e-7 rad.
    assert pos < 3e-4, f"vehicle position differs by {pos:.3e} m"
    assert load_err < 3e-4, f"load position differs by {load_err:.3e} m"
    assert angle < 1e-6, f"load angles differ by {angle:.3e} rad"
    # Extrapolated: measured 2.6e-8 m (what is left is RK4's O(dt^4) on the 5 ms motor lag).
    extrapolated = _richardson(flights[DT], flights[DT / 2])
    for name, err in zip(
        ("vehicle", "load", "angles"), _max_errors(extrapolated, reference), strict=True
    ):
        assert err < 3e-7, f"extrapolated {name} differs by {err:.3e}"


def _reference_state_from_plant(
    model: ref.ReferenceModel, plant: Plant, with_rotors: bool
) -> np.ndarray:
    s = plant.state
    return ref.initial_vector(
        model,
        ref.InitialConditions(
            position_ned_m=s.position_ned_m,
            velocity_ned_m_s=s.velocity_ned_m_s,
            quaternion_wxyz=s.quaternion_wxyz,
            rates_frd_rad_s=s.rates_frd_rad_s,
            load_angles_rad=s.load_angles_rad,
            load_rates_rad_s=s.load_rates_rad_s,
            rotor_speeds_rad_s=s.rotor_speeds_rad_s,
        ),
        with_rotors,
    )


def _point_cloud() -> list[tuple[float, tuple[float, float, float]]]:
    """An asymmetric fixed load as point masses (kg, body position m): products of inertia."""
    return [
        (0.03, (0.05, 0.02, 0.06)),
        (0.02, (-0.03, 0.04, 0.08)),
        (0.025, (0.01, -0.05, 0.07)),
        (0.015, (0.04, 0.03, 0.03)),
        (0.01, (-0.02, -0.02, 0.10)),
    ]


def _cloud_as_fixed_load(cloud: list[tuple[float, tuple[float, float, float]]]) -> FixedLoad:
    masses = np.array([m for m, _ in cloud])
    points = np.array([r for _, r in cloud])
    mass = masses.sum()
    centre = (masses[:, None] * points).sum(axis=0) / mass
    inertia = np.zeros((3, 3))
    for m, r in zip(masses, points - centre, strict=True):
        for i in range(3):
            for j in range(3):
                inertia[i, j] += m * ((r @ r) * (i == j) - r[i] * r[j])
    return FixedLoad(
        mass_kg=float(mass),
        position_frd_m=(float(centre[0]), float(centre[1]), float(centre[2])),
        inertia_kg_m2=(
            (float(inertia[0, 0]), float(inertia[0, 1]), float(inertia[0, 2])),
            (float(inertia[1, 0]), float(inertia[1, 1]), float(inertia[1, 2])),
            (float(inertia[2, 0]), float(inertia[2, 1]), float(inertia[2, 2])),
        ),
    )


def _constant(u: np.ndarray) -> Callable[[float], Sequence[float]]:
    """An input signal that is ``u`` at every time (bound now, not at call)."""
    values: list[float] = u.tolist()
    return lambda t: values


DERIVATIVE_CASES = {
    "no-load": (None, (0.0, 0.0, 0.0), ()),
    "slung-centred": (REFERENCE_SLUNG_LOAD, (0.0, 0.0, 0.0), ()),
    "slung-big-offsets": (BIG_HOOK_LOAD, BIG_COG_M, ()),
    "fixed-point-cloud": ("cloud", (0.01, -0.005, 0.002), tuple(_point_cloud())),
}


@pytest.mark.parametrize("mode", ["wrench", "motors"])
@pytest.mark.parametrize("case", list(DERIVATIVE_CASES))
def test_accelerations_match_reference_at_random_states(case: str, mode: str) -> None:
    """Instantaneous accelerations of plant and reference, at arbitrary states and inputs."""
    load_spec, cog, cloud = DERIVATIVE_CASES[case]
    # The one string case is "cloud": a fixed load built from the point masses.
    plant_load = _cloud_as_fixed_load(list(cloud)) if isinstance(load_spec, str) else load_spec
    ref_load = load_spec if isinstance(load_spec, SlungLoad) else None
    plant = Plant(hummingbird, plant_load, cog, ground_z_ned_m=None)
    model = ref.build_model(
        hummingbird,
        ref_load,
        cog,
        fixed_point_masses=cloud,
        baumgarte_alpha=0.0,
        baumgarte_beta=0.0,
    )
    rng = np.random.default_rng(7)
    for _ in range(5):
        q = rng.normal(size=4)
        rotors = rng.uniform(300.0, 700.0, size=4)
        # The plant takes sequences of floats: hand it lists.
        plant.reset(
            position_ned_m=rng.normal(size=3).tolist(),
            velocity_ned_m_s=rng.normal(size=3).tolist(),
            quaternion_wxyz=(q / np.linalg.norm(q)).tolist(),
            rates_frd_rad_s=rng.normal(size=3).tolist(),
            load_angles_rad=rng.uniform(-0.8, 0.8, size=2).tolist(),
            load_rates_rad_s=rng.normal(size=2).tolist(),
            rotor_speeds_rad_s=rotors.tolist(),
        )
        if mode == "wrench":
            u = np.array([rng.uniform(3.0, 8.0), *rng.normal(scale=0.01, size=3)])
            input_mode = dyn.INPUT_WRENCH
            y = _reference_state_from_plant(model, plant, with_rotors=False)
            dy = ref.derivative(0.0, y, model, _constant(u), None)
        else:
            u = rng.uniform(300.0, 700.0, size=4)
            input_mode = dyn.INPUT_MOTORS
            y = _reference_state_from_plant(model, plant, with_rotors=True)
            dy = ref.derivative(0.0, y, model, None, _constant(u))
            assert (
                rel_err(
                    plant.derivative(input_mode, u.tolist())[dyn.ROTOR0 : dyn.ROTOR0 + 4],
                    dy[ref.ROTORS],
                )
                < 1e-12
            )
        dx = plant.derivative(input_mode, u.tolist())
        rot = ref.rotation_from_quaternion(y[ref.Q])
        # The plant integrates the NED velocity of the origin: d/dt (R nu1) = R (nu1' + w x nu1).
        accel_ned = rot @ (dy[ref.NU1] + np.cross(y[ref.NU2], y[ref.NU1]))
        # Measured: agreement to 1e-14 relative.
        assert rel_err(dx[dyn.VX : dyn.VZ + 1], accel_ned) < 1e-10
        assert rel_err(dx[dyn.WX : dyn.WZ + 1], dy[ref.NU2]) < 1e-10
        assert rel_err(dx[dyn.QW : dyn.QZ + 1], dy[ref.Q]) < 1e-12
        if ref_load is not None:
            # The plant's load acceleration, d/dt of its load velocity along the flow.
            x, p, eps = plant.state_vector, plant.param_vector, 1e-6
            vel_plus, vel_minus, pos = np.empty(3), np.empty(3), np.empty(3)
            dyn.load_kinematics(x + eps * dx, p, pos, vel_plus)
            dyn.load_kinematics(x - eps * dx, p, pos, vel_minus)
            dyn.load_kinematics(x, p, pos, np.empty(3))
            np.testing.assert_allclose(pos, y[ref.PL], rtol=0.0, atol=1e-14)
            load_accel = (vel_plus - vel_minus) / (2.0 * eps)
            assert rel_err(load_accel, dy[ref.VL]) < 1e-7  # measured 1e-10 (finite difference)


# ---------------------------------------------------------------------------------------------
# The plant's integrator against a tight-tolerance integrator on the same derivative


def test_rk4_matches_dop853_on_the_plant_derivative() -> None:
    """Piecewise-constant wrench (changes every 0.5 s, on step boundaries), so RK4 with its
    per-step hold and DOP853 integrate exactly the same ODE; only the integrators differ."""
    params, load, cog = UNDAMPED, OFFSET_HOOK_LOAD, OFFSET_COG_M
    wrench, initial = agreement_scenario(params, load, cog)
    segment_s, n_segments = 0.5, 20
    plant = Plant(params, load, cog, ground_z_ned_m=None)
    plant.reset(**initial)
    x_ivp = plant.state_vector.copy()
    p = plant.param_vector
    steps_per_segment = round(segment_s / DT)
    worst_pos = worst_load = worst_angle = 0.0
    for segment in range(n_segments):
        u = np.asarray(wrench(segment * segment_s + 0.25), dtype=float)
        for _ in range(steps_per_segment):
            plant.step_wrench(u[0], u[1:].tolist())

        def rhs(t: float, x: np.ndarray, u: np.ndarray = u) -> np.ndarray:
            out = np.empty(dyn.NX)
            dyn.derivative(x, p, dyn.INPUT_WRENCH, u, out)
            return out

        sol = solve_ivp(rhs, (0.0, segment_s), x_ivp, method="DOP853", rtol=1e-10, atol=1e-12)
        assert sol.success
        x_ivp = sol.y[:, -1]
        x_rk4 = plant.state_vector
        worst_pos = max(worst_pos, float(np.linalg.norm(x_rk4[:3] - x_ivp[:3])))
        pos_a, pos_b, vel = np.empty(3), np.empty(3), np.empty(3)
        dyn.load_kinematics(x_rk4, p, pos_a, vel)
        dyn.load_kinematics(x_ivp, p, pos_b, vel)
        worst_load = max(worst_load, float(np.linalg.norm(pos_a - pos_b)))
        angles = slice(dyn.LOAD_PHI, dyn.LOAD_THETA + 1)
        worst_angle = max(worst_angle, float(np.abs(x_rk4[angles] - x_ivp[angles]).max()))
    # The run is not trivial: it moves the vehicle and swings the load.
    assert np.linalg.norm(plant.state_vector[:3] - np.array(initial["position_ned_m"])) > 1.0
    # Measured: vehicle 6.4e-10 m, load 6.0e-10 m, angles 5.4e-11 rad (the vehicle moves 41 m,
    # so DOP853's own rtol 1e-10 is worth a few 1e-9 m).
    assert worst_pos < 1e-8, f"vehicle {worst_pos:.3e} m"
    assert worst_load < 1e-8, f"load {worst_load:.3e} m"
    assert worst_angle < 1e-8, f"angles {worst_angle:.3e} rad"


# ---------------------------------------------------------------------------------------------
# CoG offset


def test_cog_offset_torque_matches_palunkos_equations() -> None:
    """Level, at rest, thrust m g at the origin, CoG at (0.02, 0.02, 0): gravity acting at r_G
    is the only torque. Solve Palunko's M nu' = tau - G (2.11 at nu = 0) directly, and check
    the closed form nu2' = I_G^-1 (r_G x m g e_z), nu1' = r_G x nu2' (the CoG does not move)."""
    r_g = np.array([0.02, 0.02, 0.0])
    m = hummingbird.mass_kg
    inertia_o = np.diag(hummingbird.inertia_kg_m2)
    plant = Plant(hummingbird, None, tuple(r_g), ground_z_ned_m=None)
    plant.reset(position_ned_m=(0.0, 0.0, -5.0))
    dx = plant.derivative(dyn.INPUT_WRENCH, (m * G, 0.0, 0.0, 0.0))

    # Seed eq. 2.11 mass matrix, entry by entry.
    x_g, y_g, z_g = r_g
    seed_m = np.array(
        [
            [m, 0, 0, 0, m * z_g, -m * y_g],
            [0, m, 0, -m * z_g, 0, m * x_g],
            [0, 0, m, m * y_g, -m * x_g, 0],
            [0, -m * z_g, m * y_g, inertia_o[0, 0], 0, 0],
            [m * z_g, 0, -m * x_g, 0, inertia_o[1, 1], 0],
            [-m * y_g, m * x_g, 0, 0, 0, inertia_o[2, 2]],
        ]
    )
    f_gravity = m * G * E_Z  # body = NED when level
    f_thrust = -m * G * E_Z
    tau = np.concatenate([f_gravity + f_thrust, np.cross(r_g, f_gravity)])
    nu_dot = np.linalg.solve(seed_m, tau)

    inertia_g = inertia_o - m * ((r_g @ r_g) * np.eye(3) - np.outer(r_g, r_g))
    omega_dot = np.linalg.solve(inertia_g, np.cross(r_g, m * G * E_Z))
    np.testing.assert_allclose(nu_dot[3:], omega_dot, rtol=1e-12)
    np.testing.assert_allclose(nu_dot[:3], np.cross(r_g, omega_dot), rtol=1e-12)

    assert rel_err(dx[dyn.WX : dyn.WZ + 1], omega_dot) < 1e-9
    assert rel_err(dx[dyn.VX : dyn.VZ + 1], nu_dot[:3]) < 1e-9


@pytest.mark.parametrize(
    ("cog", "axis", "sign"),
    [
        ((0.02, 0.0, 0.0), dyn.WY, -1.0),  # CoG forward: nose pitches down
        ((-0.02, 0.0, 0.0), dyn.WY, +1.0),  # CoG aft: nose pitches up
        ((0.0, 0.02, 0.0), dyn.WX, +1.0),  # CoG right: rolls right
    ],
)
def test_cog_offset_torque_sign(cog: tuple[float, float, float], axis: int, sign: float) -> None:
    plant = Plant(hummingbird, None, cog, ground_z_ned_m=None)
    plant.reset(position_ned_m=(0.0, 0.0, -5.0))
    dx = plant.derivative(dyn.INPUT_WRENCH, (hummingbird.mass_kg * G, 0.0, 0.0, 0.0))
    assert sign * dx[axis] > 1.0  # rad/s^2; 0.02 m x 4.9 N / 3.7e-3 kg m^2 is about 26
    others = [a for a in (dyn.WX, dyn.WY, dyn.WZ) if a != axis]
    assert np.abs(dx[others]).max() < 1e-12


# ---------------------------------------------------------------------------------------------
# Fixed load


def test_fixed_load_combination_matches_point_cloud() -> None:
    cloud = _point_cloud()
    load = _cloud_as_fixed_load(cloud)
    cog_offset = np.array([0.01, -0.005, 0.002])
    body = combine_rigid_body(hummingbird, tuple(cog_offset), load)

    # Direct sums over the vehicle and the point masses.
    m_v = hummingbird.mass_kg
    total = m_v + sum(m for m, _ in cloud)
    cog = (m_v * cog_offset + sum(m * np.array(r) for m, r in cloud)) / total
    inertia = np.diag(hummingbird.inertia_kg_m2).astype(float)
    for m, r in cloud:
        x, y, z = r
        inertia += m * np.array(
            [
                [y * y + z * z, -x * y, -x * z],
                [-x * y, x * x + z * z, -y * z],
                [-x * z, -y * z, x * x + y * y],
            ]
        )

    assert body.mass_kg == pytest.approx(total, rel=1e-12)
    np.testing.assert_allclose(body.cog_frd_m, cog, rtol=1e-12, atol=0.0)
    np.testing.assert_allclose(body.inertia_origin_kg_m2, inertia, rtol=1e-12, atol=1e-17)
    # The load really brings products of inertia in.
    off_diagonal = inertia[~np.eye(3, dtype=bool)]
    assert np.abs(off_diagonal).min() > 1e-6

    # And the plant carries exactly this body.
    p = Plant(hummingbird, load, tuple(cog_offset)).param_vector
    assert p[dyn.P_MASS] == pytest.approx(total, rel=1e-12)
    np.testing.assert_allclose(p[dyn.P_COG : dyn.P_COG + 3], cog, rtol=1e-12)
    np.testing.assert_allclose(
        p[dyn.P_INERTIA : dyn.P_INERTIA + 9].reshape(3, 3), inertia, rtol=1e-12, atol=1e-17
    )


# ---------------------------------------------------------------------------------------------
# Parameter packing (regression: the suspension point overlapped the hold and ground slots)


@pytest.mark.parametrize("hold_vehicle", [False, True])
@pytest.mark.parametrize("ground_z", [None, 0.0])
def test_suspension_point_survives_parameter_packing(
    hold_vehicle: bool, ground_z: float | None
) -> None:
    hook = (0.01, 0.7, 0.05)  # y > 0.5 would read as "hold" if it overlapped that slot
    load = SlungLoad(mass_kg=0.1, cable_length_m=0.6, suspension_point_frd_m=hook)
    plant = Plant(hummingbird, load, hold_vehicle=hold_vehicle, ground_z_ned_m=ground_z)
    state = plant.reset(position_ned_m=(0.0, 0.0, -3.0))
    expected = np.array([0.0, 0.0, -3.0]) + np.array(hook) + 0.6 * E_Z
    np.testing.assert_allclose(state.load_position_ned_m, expected, rtol=0.0, atol=1e-15)
    dx = plant.derivative(dyn.INPUT_WRENCH, (0.0, 0.0, 0.0, 0.0))
    if hold_vehicle:
        assert dx[dyn.VZ] == 0.0
    else:
        assert dx[dyn.VZ] == pytest.approx(G, rel=1e-12)  # free fall, not held
    if ground_z is not None:
        assert plant.param_vector[dyn.P_GROUND_Z] == ground_z
        assert plant.param_vector[dyn.P_GROUND_ON] == 1.0


# ---------------------------------------------------------------------------------------------
# Ground contact


def test_ground_contact_rest_lift_off_and_landing() -> None:
    plant = Plant(hummingbird, REFERENCE_SLUNG_LOAD)  # ground at z = 0
    state = plant.reset()
    assert state.position_ned_m == (0.0, 0.0, 0.0)
    assert not state.load_taut

    # Rotors off: stays on the ground, never below it, load resting.
    for _ in range(2000):
        state = plant.step_motors((0.0, 0.0, 0.0, 0.0))
        assert state.position_ned_m[2] == 0.0
        assert state.velocity_ned_m_s == (0.0, 0.0, 0.0)
        assert not state.load_taut
        assert state.load_position_ned_m[2] == 0.0

    # Above hover (vehicle plus load): lifts off; the cable goes taut one cable length up.
    w_up = 1.1 * plant.hover_rotor_speed_rad_s()
    cable = REFERENCE_SLUNG_LOAD.cable_length_m
    taut_at = None
    previous = state
    for _ in range(3000):
        state = plant.step_motors((w_up,) * 4)
        assert state.position_ned_m[2] <= 0.0
        if state.load_taut and not previous.load_taut:
            taut_at = -state.position_ned_m[2]
            # Inelastic snap: momentum along the cable is kept, up to one step of net thrust.
            m_v, m_l = hummingbird.mass_kg, REFERENCE_SLUNG_LOAD.mass_kg
            before = m_v * previous.velocity_ned_m_s[2]
            after = m_v * state.velocity_ned_m_s[2] + m_l * state.load_velocity_ned_m_s[2]
            assert abs(after - before) < 3.0 * G * plant.dt_s  # measured 2.1e-3
            assert state.load_velocity_ned_m_s[2] == pytest.approx(
                state.velocity_ned_m_s[2], rel=1e-6
            )
        if not state.load_taut:
            assert -state.position_ned_m[2] < cable
        previous = state
        if -state.position_ned_m[2] > 1.2:
            break
    assert taut_at is not None, "the load never lifted off"
    assert cable <= taut_at < cable + 0.01
    assert state.load_taut and -state.position_ned_m[2] > 1.2

    # Below hover: descends, the load touches down first, then the vehicle lands.
    w_down = 0.9 * plant.hover_rotor_speed_rad_s()
    touched_down_at = None
    for _ in range(10_000):
        state = plant.step_motors((w_down,) * 4)
        assert state.position_ned_m[2] <= 0.0
        assert state.load_position_ned_m[2] <= 0.0
        if not state.load_taut and touched_down_at is None:
            touched_down_at = -state.position_ned_m[2]
    assert touched_down_at is not None
    assert touched_down_at == pytest.approx(cable, abs=0.01)
    assert state.position_ned_m[2] == 0.0
    assert state.velocity_ned_m_s == (0.0, 0.0, 0.0)
    assert not state.load_taut


# ---------------------------------------------------------------------------------------------
# Bad parameters


NAN = float("nan")
BAD_PARAMETERS: list[tuple[str, Callable[[], object], str]] = [
    ("zero mass", lambda: dataclasses.replace(hummingbird, mass_kg=0.0), "mass_kg"),
    ("negative mass", lambda: dataclasses.replace(hummingbird, mass_kg=-0.5), "mass_kg"),
    ("NaN mass", lambda: dataclasses.replace(hummingbird, mass_kg=NAN), "mass_kg"),
    ("inf mass", lambda: dataclasses.replace(hummingbird, mass_kg=math.inf), "mass_kg"),
    (
        "zero inertia",
        lambda: dataclasses.replace(hummingbird, inertia_kg_m2=(3.65e-3, 0.0, 7.03e-3)),
        "inertia_kg_m2.y",
    ),
    (
        "negative inertia",
        lambda: dataclasses.replace(hummingbird, inertia_kg_m2=(-1e-3, 3.68e-3, 7.03e-3)),
        "inertia_kg_m2.x",
    ),
    (
        "NaN inertia",
        lambda: dataclasses.replace(hummingbird, inertia_kg_m2=(3.65e-3, 3.68e-3, NAN)),
        "inertia_kg_m2.z",
    ),
    (
        "NaN thrust coefficient",
        lambda: dataclasses.replace(hummingbird, thrust_coefficient_n_s2=NAN),
        "thrust_coefficient_n_s2",
    ),
    (
        "zero motor time constant",
        lambda: dataclasses.replace(hummingbird, motor_time_constant_s=0.0),
        "motor_time_constant_s",
    ),
    (
        "negative damping",
        lambda: dataclasses.replace(hummingbird, linear_damping_n_s_m=(0.05, 0.05, -0.05)),
        "linear_damping_n_s_m.z",
    ),
    (
        "max rotor speed equal to min",
        lambda: dataclasses.replace(
            hummingbird, rotor_speed_min_rad_s=100.0, rotor_speed_max_rad_s=100.0
        ),
        "rotor_speed_max_rad_s",
    ),
    (
        "max rotor speed below min",
        lambda: dataclasses.replace(
            hummingbird, rotor_speed_min_rad_s=200.0, rotor_speed_max_rad_s=100.0
        ),
        "rotor_speed_max_rad_s",
    ),
    ("zero cable", lambda: SlungLoad(mass_kg=0.1, cable_length_m=0.0), "load.cable_length_m"),
    ("NaN cable", lambda: SlungLoad(mass_kg=0.1, cable_length_m=NAN), "load.cable_length_m"),
    ("zero load mass", lambda: SlungLoad(mass_kg=0.0, cable_length_m=0.6), "load.mass_kg"),
    (
        "NaN suspension point",
        lambda: SlungLoad(0.1, 0.6, suspension_point_frd_m=(0.0, NAN, 0.0)),
        "load.suspension_point_frd_m.y",
    ),
    ("zero fixed-load mass", lambda: FixedLoad(mass_kg=0.0), "load.mass_kg"),
    (
        "NaN fixed-load position",
        lambda: FixedLoad(mass_kg=0.1, position_frd_m=(NAN, 0.0, 0.0)),
        "load.position_frd_m.x",
    ),
    (
        "indefinite fixed-load inertia",
        lambda: FixedLoad(mass_kg=0.1, inertia_kg_m2=(1e-4, -1e-4, 1e-4)),
        "load.inertia_kg_m2",
    ),
    ("NaN CoG offset", lambda: Plant(hummingbird, None, (NAN, 0.0, 0.0)), "cog_offset_m.x"),
    ("zero time step", lambda: Plant(hummingbird, dt_s=0.0), "dt_s"),
]


@pytest.mark.parametrize(
    ("make", "field"),
    [(make, field) for _, make, field in BAD_PARAMETERS],
    ids=[name for name, _, _ in BAD_PARAMETERS],
)
def test_bad_parameters_raise_value_error_naming_the_field(
    make: Callable[[], object], field: str
) -> None:
    with pytest.raises(ValueError, match=re.escape(field)):
        make()


# ---------------------------------------------------------------------------------------------
# Rotor model


def _rotor_plant(params: QuadrotorParams = UNDAMPED) -> Plant:
    return Plant(params, None, ground_z_ned_m=None)


def test_steady_state_thrust_is_sum_of_k_eta_w_squared() -> None:
    plant = _rotor_plant()
    speeds = np.array([420.0, 480.0, 520.0, 610.0])
    plant.reset(position_ned_m=(0.0, 0.0, -20.0))
    for _ in range(300):  # 60 motor time constants
        plant.step_motors(speeds)
    np.testing.assert_allclose(plant.state.rotor_speeds_rad_s, speeds, rtol=1e-12)
    dx = plant.derivative(dyn.INPUT_MOTORS, speeds.tolist())
    q = plant.state_vector[dyn.QW : dyn.QZ + 1]
    body_z_ned = ref.rotation_from_quaternion(q) @ E_Z
    # m (a - g) is the thrust force, along body -z (no damping in UNDAMPED).
    force = UNDAMPED.mass_kg * (dx[dyn.VX : dyn.VZ + 1] - G * E_Z)
    expected = UNDAMPED.thrust_coefficient_n_s2 * np.sum(speeds**2)
    assert rel_err(force, -expected * body_z_ned) < 1e-9
    # The attitude moved during the spin-up, so this is not just the level case.
    assert abs(body_z_ned[2]) < 1.0 - 1e-6


def test_rotor_lag_reaches_63_percent_at_one_time_constant() -> None:
    plant = _rotor_plant()
    tau = UNDAMPED.motor_time_constant_s
    command = 600.0
    plant.reset(position_ned_m=(0.0, 0.0, -20.0))
    n = round(tau / plant.dt_s)
    speeds = [plant.step_motors((command,) * 4).rotor_speeds_rad_s[0] for _ in range(3 * n)]
    fraction = speeds[n - 1] / command
    expected = 1.0 - math.exp(-1.0)
    assert abs(fraction - expected) < 0.02 * expected  # measured -9e-6 relative
    for k in (2 * n, 3 * n):
        assert speeds[k - 1] / command == pytest.approx(1.0 - math.exp(-k * plant.dt_s / tau), 1e-4)
    # Commands are clamped to the rotor speed range.
    plant.reset(position_ned_m=(0.0, 0.0, -20.0))
    for _ in range(300):
        plant.step_motors((5000.0, 5000.0, -50.0, -50.0))
    w = plant.state.rotor_speeds_rad_s
    assert w[0] == pytest.approx(UNDAMPED.rotor_speed_max_rad_s, rel=1e-9)
    assert w[2] == pytest.approx(UNDAMPED.rotor_speed_min_rad_s, abs=1e-9)


@pytest.mark.parametrize(
    ("faster", "axis", "sign"),
    [
        ((0, 3), dyn.WX, -1.0),  # right side (y > 0) pushes up: rolls left, negative
        ((1, 2), dyn.WX, +1.0),  # left side: rolls right
        ((0, 2), dyn.WY, +1.0),  # front: nose up, positive pitch
        ((1, 3), dyn.WY, -1.0),  # rear: nose down
        ((0, 1), dyn.WZ, +1.0),  # CCW rotors faster: body yaws positive (reaction torque)
        ((2, 3), dyn.WZ, -1.0),  # CW rotors faster: negative yaw
    ],
)
def test_x_mixer_sign_conventions(faster: tuple[int, int], axis: int, sign: float) -> None:
    plant = _rotor_plant()
    w_hover = plant.hover_rotor_speed_rad_s()
    speeds = np.full(4, w_hover)
    speeds[list(faster)] += 20.0
    plant.reset(position_ned_m=(0.0, 0.0, -20.0), rotor_speeds_rad_s=speeds.tolist())
    dx = plant.derivative(dyn.INPUT_MOTORS, speeds.tolist())
    assert sign * dx[axis] > 0.0
    # Magnitude from the rotor geometry: level, at rest, CoG at the origin: I w' = tau.
    kt = UNDAMPED.thrust_coefficient_n_s2
    wrench = mixer_matrix(UNDAMPED) @ (kt * speeds**2)
    expected = wrench[1:] / np.array(UNDAMPED.inertia_kg_m2)
    np.testing.assert_allclose(dx[dyn.WX : dyn.WZ + 1], expected, rtol=1e-12, atol=1e-12)
    assert abs(dx[axis]) > 1e-2

"""Vehicle and load parameters: frozen dataclasses with required fields and named presets.

Every parameter set is validated on construction; a bad value raises ``ValueError`` naming the
field and the rule it broke, so a typo in a mission file or a script never reaches the plant.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

GRAVITY_M_S2 = 9.80665


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return value


def _positive(name: str, value: float) -> float:
    value = _finite(name, value)
    if value <= 0.0:
        raise ValueError(f"{name} must be > 0, got {value!r}")
    return value


def _non_negative(name: str, value: float) -> float:
    value = _finite(name, value)
    if value < 0.0:
        raise ValueError(f"{name} must be >= 0, got {value!r}")
    return value


def _vector3(name: str, value: Sequence[float]) -> tuple[float, float, float]:
    values = tuple(float(v) for v in value)
    if len(values) != 3:
        raise ValueError(f"{name} must have 3 components, got {len(values)}")
    for axis, v in zip("xyz", values, strict=True):
        _finite(f"{name}.{axis}", v)
    return (values[0], values[1], values[2])


def _inertia_tensor(name: str, value: Sequence[float] | Sequence[Sequence[float]]) -> np.ndarray:
    """Accept a diagonal (3 values) or a full symmetric 3x3 tensor; return it as 3x3."""
    array = np.asarray(value, dtype=float)
    if array.shape == (3,):
        array = np.diag(array)
    if array.shape != (3, 3):
        raise ValueError(
            f"{name} must be 3 diagonal values or a 3x3 matrix, got shape {array.shape}"
        )
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must contain only finite numbers")
    if not np.allclose(array, array.T, atol=1e-12):
        raise ValueError(f"{name} must be symmetric")
    eigenvalues = np.linalg.eigvalsh(array)
    if np.any(eigenvalues <= 0.0):
        raise ValueError(f"{name} must be positive definite (eigenvalues {eigenvalues})")
    return array


@dataclass(frozen=True)
class QuadrotorParams:
    """A quadrotor in X layout, rotors numbered as PX4's quad_x airframe.

    Rotor i sits at ``arm_length_m`` from the body origin at 45 degrees to the body axes:
    0 front-right (CCW), 1 rear-left (CCW), 2 front-left (CW), 3 rear-right (CW). A rotor
    turning at w rad/s gives thrust ``thrust_coefficient * w**2`` along body -z and a yaw
    moment ``yaw_moment_coefficient * w**2`` (positive about body z for CCW rotors).

    ``inertia_kg_m2`` is about the body origin (Palunko's I_A, section 2.1), diagonal or a full
    symmetric tensor. Damping is Palunko's diagonal D on body velocities and rates.
    """

    name: str
    mass_kg: float
    inertia_kg_m2: tuple[float, float, float]
    arm_length_m: float
    thrust_coefficient_n_s2: float
    yaw_moment_coefficient_n_m_s2: float
    motor_time_constant_s: float
    rotor_speed_min_rad_s: float
    rotor_speed_max_rad_s: float
    linear_damping_n_s_m: tuple[float, float, float]
    angular_damping_n_m_s: tuple[float, float, float]

    def __post_init__(self) -> None:
        _positive("mass_kg", self.mass_kg)
        object.__setattr__(self, "inertia_kg_m2", _vector3("inertia_kg_m2", self.inertia_kg_m2))
        for axis, value in zip("xyz", self.inertia_kg_m2, strict=True):
            _positive(f"inertia_kg_m2.{axis}", value)
        _positive("arm_length_m", self.arm_length_m)
        _positive("thrust_coefficient_n_s2", self.thrust_coefficient_n_s2)
        _positive("yaw_moment_coefficient_n_m_s2", self.yaw_moment_coefficient_n_m_s2)
        _positive("motor_time_constant_s", self.motor_time_constant_s)
        _non_negative("rotor_speed_min_rad_s", self.rotor_speed_min_rad_s)
        _positive("rotor_speed_max_rad_s", self.rotor_speed_max_rad_s)
        if self.rotor_speed_max_rad_s <= self.rotor_speed_min_rad_s:
            raise ValueError(
                "rotor_speed_max_rad_s must be > rotor_speed_min_rad_s, got "
                f"{self.rotor_speed_max_rad_s} <= {self.rotor_speed_min_rad_s}"
            )
        for name in ("linear_damping_n_s_m", "angular_damping_n_m_s"):
            values = _vector3(name, getattr(self, name))
            for axis, value in zip("xyz", values, strict=True):
                _non_negative(f"{name}.{axis}", value)
            object.__setattr__(self, name, values)

    @property
    def max_total_thrust_n(self) -> float:
        return 4.0 * self.thrust_coefficient_n_s2 * self.rotor_speed_max_rad_s**2

    def rotor_positions_frd_m(self) -> np.ndarray:
        """(4, 3) rotor hub positions in the body frame, PX4 quad_x order."""
        a = self.arm_length_m / math.sqrt(2.0)
        return np.array([[a, a, 0.0], [-a, -a, 0.0], [a, -a, 0.0], [-a, a, 0.0]])

    @staticmethod
    def rotor_spin_directions() -> np.ndarray:
        """+1 for CCW rotors (positive yaw moment on the body), -1 for CW."""
        return np.array([1.0, 1.0, -1.0, -1.0])


@dataclass(frozen=True)
class FixedLoad:
    """A load rigidly gripped by the vehicle (Palunko section 2.2).

    ``position_frd_m`` is the load's centre of mass in the body frame; ``inertia_kg_m2`` is
    about that centre, diagonal or full (products of inertia allowed).
    """

    mass_kg: float
    position_frd_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    inertia_kg_m2: tuple[tuple[float, float, float], ...] | tuple[float, float, float] = (
        1e-6,
        1e-6,
        1e-6,
    )

    def __post_init__(self) -> None:
        _positive("load.mass_kg", self.mass_kg)
        object.__setattr__(
            self, "position_frd_m", _vector3("load.position_frd_m", self.position_frd_m)
        )
        tensor = _inertia_tensor("load.inertia_kg_m2", self.inertia_kg_m2)
        object.__setattr__(self, "inertia_kg_m2", tuple(tuple(row) for row in tensor.tolist()))

    def inertia_tensor(self) -> np.ndarray:
        return np.array(self.inertia_kg_m2, dtype=float).reshape(3, 3)


@dataclass(frozen=True)
class SlungLoad:
    """A point mass on a cable from a suspension point fixed to the body (Palunko section 2.3).

    ``suspension_point_frd_m`` is measured from the body origin (Palunko measures rho_H from
    the CoG; with the reference CoG at the origin the two agree).
    """

    mass_kg: float
    cable_length_m: float
    suspension_point_frd_m: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        _positive("load.mass_kg", self.mass_kg)
        _positive("load.cable_length_m", self.cable_length_m)
        object.__setattr__(
            self,
            "suspension_point_frd_m",
            _vector3("load.suspension_point_frd_m", self.suspension_point_frd_m),
        )


Load = FixedLoad | SlungLoad


class LoadKind(enum.Enum):
    """What a vehicle carries (``--load``)."""

    NONE = "none"
    FIXED = "fixed"
    SLUNG = "slung"


hummingbird = QuadrotorParams(
    name="hummingbird",
    mass_kg=0.5,
    inertia_kg_m2=(3.65e-3, 3.68e-3, 7.03e-3),
    arm_length_m=0.17,
    thrust_coefficient_n_s2=5.57e-6,
    yaw_moment_coefficient_n_m_s2=1.36e-7,
    motor_time_constant_s=0.005,
    rotor_speed_min_rad_s=0.0,
    rotor_speed_max_rad_s=1500.0,
    linear_damping_n_s_m=(0.05, 0.05, 0.05),
    angular_damping_n_m_s=(1e-4, 1e-4, 1e-4),
)
"""AscTec Hummingbird, Palunko's experimental platform (the reference vehicle)."""

REFERENCE_SLUNG_LOAD = SlungLoad(mass_kg=0.1, cable_length_m=0.6)
"""The reference scenario's load: 0.1 kg on a 0.6 m cable hung from the body origin."""

PRESETS: dict[str, QuadrotorParams] = {"hummingbird": hummingbird}


def preset(name: str) -> QuadrotorParams:
    """Look a vehicle preset up by name, with an error that lists the known ones."""
    try:
        return PRESETS[name]
    except KeyError:
        known = ", ".join(sorted(PRESETS))
        raise ValueError(f"unknown vehicle preset {name!r}; known presets: {known}") from None


@dataclass(frozen=True)
class RigidBody:
    """The vehicle plus any fixed load, as one rigid body about the body origin."""

    mass_kg: float
    cog_frd_m: np.ndarray = field(repr=False)
    inertia_origin_kg_m2: np.ndarray = field(repr=False)


def combine_rigid_body(
    params: QuadrotorParams, cog_offset_m: Sequence[float], load: Load | None
) -> RigidBody:
    """Merge vehicle, CoG offset and fixed load into one body (Palunko's M_FL, section 2.2).

    The vehicle's inertia is taken about the origin whatever its CoG offset (Palunko keeps I_A
    when r_G moves); a fixed load adds its mass at its position, its own inertia, and the
    parallel-axis term, which brings in the products of inertia.
    """
    cog = np.array(_vector3("cog_offset_m", cog_offset_m))
    mass = params.mass_kg
    inertia = np.diag(params.inertia_kg_m2)
    if isinstance(load, FixedLoad):
        r = np.array(load.position_frd_m)
        total = mass + load.mass_kg
        cog = (mass * cog + load.mass_kg * r) / total
        inertia = (
            inertia + load.inertia_tensor() + load.mass_kg * (r @ r * np.eye(3) - np.outer(r, r))
        )
        mass = total
    return RigidBody(mass_kg=mass, cog_frd_m=cog, inertia_origin_kg_m2=inertia)

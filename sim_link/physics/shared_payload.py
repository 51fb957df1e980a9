"""One payload carried by several vehicles, each on its own cable (Palunko section 7.2).

The payload is a point mass; cable i joins it to vehicle i's suspension point. A cable is
unilateral: taut, it pulls both ends with tension ``k * stretch + c * stretch_rate`` (never
negative); slack, it does nothing. The stiff elastic cable stands in for an inextensible one
(with the default stiffness the payload's weight stretches a cable by about a millimetre); it
keeps the coupling explicit, so each vehicle's plant stays its own compiled kernel and sees its
cable as an external force on the body origin (``dynamics.P_EXT_FORCE``). That is exact for a
suspension point at the body origin, as in the reference configuration; an offset suspension
point would also feel the cable's torque, which this coupling leaves out.

The payload rests on the ground (NED ``z = ground_z``) until the cables lift it; contact is
inelastic with full friction while it rests.

Conventions: NED world frame, SI units. Per-cable "load angles" are reported as Palunko
defines them for a slung load (section 2.3): the cable direction in the frame parallel to the
vehicle's body, e = [cos(phi) sin(theta), -sin(phi), cos(theta) cos(phi)].
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sim_link.physics.params import GRAVITY_M_S2


@dataclass(frozen=True)
class SharedPayload:
    """The payload and its cables (every cable the same length)."""

    mass_kg: float = 0.2
    cable_length_m: float = 1.2
    cable_stiffness_n_m: float = 1000.0
    cable_damping_n_s_m: float = 4.0

    def __post_init__(self) -> None:
        for name, low, high in (
            ("mass_kg", 0.01, 10.0),
            ("cable_length_m", 0.1, 10.0),
            ("cable_stiffness_n_m", 10.0, 1e5),
            ("cable_damping_n_s_m", 0.0, 1e3),
        ):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and low <= value <= high):
                raise ValueError(f"shared payload {name} must be in [{low}, {high}], got {value!r}")


@dataclass(frozen=True)
class CableSample:
    """What vehicle i's load sensor reports for its cable and the payload."""

    angles_rad: tuple[float, float]
    """(phi_L, theta_L) of the cable in the frame parallel to the body (Palunko section 2.3)."""
    rates_rad_s: tuple[float, float]
    payload_position_ned_m: tuple[float, float, float]
    payload_velocity_ned_m_s: tuple[float, float, float]
    taut: bool
    tension_n: float


class PayloadBody:
    """The payload's state, its cables' tensions, and what each vehicle's load sensor sees.
    ``PayloadFleet`` advances it together with the vehicles."""

    def __init__(
        self,
        payload: SharedPayload,
        vehicles: int,
        position_ned_m: Sequence[float],
        *,
        ground_z_ned_m: float | None = 0.0,
        gravity_m_s2: float = GRAVITY_M_S2,
    ) -> None:
        if not 1 <= vehicles <= 16:
            raise ValueError(f"a shared payload needs 1..16 vehicles, got {vehicles}")
        self.payload = payload
        self.vehicles = vehicles
        self.position_ned_m = np.array(position_ned_m, dtype=float)
        if self.position_ned_m.shape != (3,) or not np.all(np.isfinite(self.position_ned_m)):
            raise ValueError(f"position_ned_m must be 3 finite numbers, got {position_ned_m!r}")
        self.velocity_ned_m_s = np.zeros(3)
        self.ground_z_ned_m = ground_z_ned_m
        self.gravity_m_s2 = gravity_m_s2
        self.tensions_n = np.zeros(vehicles)
        self._previous_angles = np.full((vehicles, 2), np.nan)
        self._rates = np.zeros((vehicles, 2))
        self.t_s = 0.0
        if ground_z_ned_m is not None and self.position_ned_m[2] > ground_z_ned_m:
            self.position_ned_m[2] = ground_z_ned_m

    # --- what each vehicle's load sensor sees ---------------------------------------------

    def cable_samples(
        self, attach_ned_m: np.ndarray, rotations_frd_to_ned: Sequence[np.ndarray], dt_s: float
    ) -> list[CableSample]:
        """Per-cable angles in each vehicle's body-parallel frame, with rates by differencing
        over ``dt_s`` (the interval since the previous call)."""
        samples = []
        for i in range(self.vehicles):
            d = self.position_ned_m - attach_ned_m[i]  # attachment -> payload
            distance = math.sqrt(float(d @ d))
            e = (
                rotations_frd_to_ned[i].T @ (d / distance)
                if distance > 1e-9
                else np.array([0, 0, 1.0])
            )
            phi = -math.asin(max(-1.0, min(1.0, float(e[1]))))
            theta = math.atan2(float(e[0]), float(e[2]))
            previous = self._previous_angles[i]
            if np.all(np.isfinite(previous)) and dt_s > 0.0:
                self._rates[i] = (np.array([phi, theta]) - previous) / dt_s
            self._previous_angles[i] = (phi, theta)
            samples.append(
                CableSample(
                    angles_rad=(phi, theta),
                    rates_rad_s=(float(self._rates[i, 0]), float(self._rates[i, 1])),
                    payload_position_ned_m=_tuple3(self.position_ned_m),
                    payload_velocity_ned_m_s=_tuple3(self.velocity_ned_m_s),
                    taut=bool(self.tensions_n[i] > 0.0),
                    tension_n=float(self.tensions_n[i]),
                )
            )
        return samples

    def swing_angle_rad(self, attach_ned_m: np.ndarray) -> float:
        """The payload's swing: the angle between the vertical and the line from the vehicles'
        centroid to the payload (zero when it hangs straight below the formation)."""
        below = self.position_ned_m - attach_ned_m.mean(axis=0)
        return math.atan2(math.hypot(float(below[0]), float(below[1])), float(below[2]))


def ring_positions_ned_m(
    vehicles: int, radius_m: float, center_ned_m: Sequence[float] = (0.0, 0.0, 0.0)
) -> np.ndarray:
    """(N, 3) points on a horizontal circle, the first north of the centre, counter-clockwise
    seen from above (north, then west...). One vehicle sits at the centre."""
    center = np.asarray(center_ned_m, dtype=float)
    if vehicles == 1:
        return center[None, :].copy()
    angles = -2.0 * math.pi * np.arange(vehicles) / vehicles
    offsets = np.stack([np.cos(angles), np.sin(angles), np.zeros(vehicles)], axis=1) * radius_m
    return center + offsets


def _tuple3(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


__all__ = ["CableSample", "PayloadBody", "SharedPayload", "ring_positions_ned_m"]

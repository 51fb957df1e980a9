"""Load references for the tracking learners (Palunko chapter 6): where the suspended load should
be at time t, NED, with its velocity and acceleration.

- ``line``: back and forth along a straight line in the horizontal plane (figure 6.4), smooth
  (a sine along the line), so the load's reference has no velocity jumps at the turns.
- ``lissajous``: the figure-eight Lissajous curve x = A sin(w t), y = B sin(2 w t)
  (figure 6.6).

Both start at ``center_ned_m`` (the load under the hovering vehicle).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np


class ReferenceKind(enum.Enum):
    LINE = "line"
    LISSAJOUS = "lissajous"


@dataclass(frozen=True)
class LoadReference:
    """A periodic load reference about ``center_ned_m``. ``amplitude_m`` = (north, east)
    amplitudes; ``period_s`` the period of the north motion."""

    kind: ReferenceKind
    center_ned_m: tuple[float, float, float]
    amplitude_m: tuple[float, float]
    period_s: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.period_s) and self.period_s > 0.5):
            raise ValueError(f"period_s must be finite and > 0.5, got {self.period_s!r}")
        if not all(math.isfinite(a) and 0.0 <= a <= 10.0 for a in self.amplitude_m):
            raise ValueError(f"amplitude_m must be in [0, 10] m, got {self.amplitude_m}")

    @property
    def omega_rad_s(self) -> float:
        return 2.0 * math.pi / self.period_s

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, velocity, acceleration) of the load's reference at ``t_s``, NED."""
        w = self.omega_rad_s
        a_n, a_e = self.amplitude_m
        # The east motion of the Lissajous figure runs at twice the north frequency; on the
        # line both axes move together.
        k = 2.0 if self.kind is ReferenceKind.LISSAJOUS else 1.0
        position = np.array(self.center_ned_m, float)
        velocity = np.zeros(3)
        acceleration = np.zeros(3)
        for axis, (amplitude, factor) in enumerate(((a_n, 1.0), (a_e, k))):
            phase = factor * w * t_s
            position[axis] += amplitude * math.sin(phase)
            velocity[axis] = amplitude * factor * w * math.cos(phase)
            acceleration[axis] = -amplitude * (factor * w) ** 2 * math.sin(phase)
        return position, velocity, acceleration


def make_reference(
    kind: ReferenceKind | str, center_ned_m: tuple[float, float, float]
) -> LoadReference:
    """The references the CLI flies: the line 1 m long on the north-east diagonal, 8 s per
    back-and-forth; the Lissajous figure 2 m by 1 m, 15 s per loop."""
    kind = ReferenceKind(kind)
    if kind is ReferenceKind.LINE:
        half = 0.5 / math.sqrt(2.0)  # +-0.5 m along the diagonal
        return LoadReference(kind, center_ned_m, (half, half), 8.0)
    return LoadReference(kind, center_ned_m, (1.0, 0.5), 15.0)

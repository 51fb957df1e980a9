"""Input shaping (Palunko section 5.1): a trajectory convolved with a sequence of impulses.

A shaper tuned to the swing's natural frequency ``omega`` and damping ratio ``zeta`` cancels the
swing that the first part of the move starts with the swing of the later parts. With
``K = exp(-zeta pi / sqrt(1 - zeta^2))`` and the damped period ``T_d = 2 pi / (omega
sqrt(1 - zeta^2))``:

- ZV:  amplitudes ``[1, K] / (1 + K)`` at ``[0, T_d / 2]``;
- ZVD: amplitudes ``[1, 2K, K^2] / (1 + K)^2`` at ``[0, T_d / 2, T_d]`` (flat at the design
  frequency, so less sensitive to a wrong cable length, for a move longer by ``T_d / 2``).

Position, velocity and acceleration are all convolved, so the controller's feed-forward stays
consistent with the position reference. The shaped move lasts the base move plus the shaper's
duration.

The cubic ends with an acceleration step (``6 d / T^2``), and so does each shaped copy, by its
amplitude's share. The plant's load angles are measured from the thrust axis (Palunko's), so
when the vehicle levels out after the move they read about ``step / g`` although the load hangs
still: on the reference maneuver that is all of ZV's and ZVD's residual (docs/planning.md).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from groundstation.planning.cubic import cubic_chain
from groundstation.planning.evaluate import sample_trajectory
from groundstation.planning.swing import LoadSwingModel, PlanResult, SwingFreeProblem
from vehicle.interface import SampledTrajectory, Trajectory


class ShaperKind(enum.Enum):
    ZV = "zv"
    ZVD = "zvd"


@dataclass(frozen=True)
class Shaper:
    """Impulses: ``amplitudes`` (summing to 1) at ``times_s`` (the first at 0)."""

    amplitudes: np.ndarray
    times_s: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1])

    def residual_vibration(self, frequency_rad_s: float, damping_ratio: float = 0.0) -> float:
        """Residual swing after the impulses, relative to one unit impulse, for a mode of
        this frequency and damping (the classic shaper sensitivity curve)."""
        wd = frequency_rad_s * math.sqrt(1.0 - damping_ratio**2)
        decay = self.amplitudes * np.exp(damping_ratio * frequency_rad_s * self.times_s)
        c = float(np.sum(decay * np.cos(wd * self.times_s)))
        s = float(np.sum(decay * np.sin(wd * self.times_s)))
        return math.exp(-damping_ratio * frequency_rad_s * self.duration_s) * math.hypot(c, s)


def _k_and_period(frequency_rad_s: float, damping_ratio: float) -> tuple[float, float]:
    if not (math.isfinite(frequency_rad_s) and frequency_rad_s > 0.0):
        raise ValueError(f"frequency_rad_s must be finite and > 0, got {frequency_rad_s!r}")
    if not (math.isfinite(damping_ratio) and 0.0 <= damping_ratio < 1.0):
        raise ValueError(f"damping_ratio must be in [0, 1), got {damping_ratio!r}")
    root = math.sqrt(1.0 - damping_ratio**2)
    return math.exp(-damping_ratio * math.pi / root), 2.0 * math.pi / (frequency_rad_s * root)


def zv_shaper(frequency_rad_s: float, damping_ratio: float = 0.0) -> Shaper:
    k, period = _k_and_period(frequency_rad_s, damping_ratio)
    return Shaper(np.array([1.0, k]) / (1.0 + k), np.array([0.0, period / 2.0]))


def zvd_shaper(frequency_rad_s: float, damping_ratio: float = 0.0) -> Shaper:
    k, period = _k_and_period(frequency_rad_s, damping_ratio)
    return Shaper(
        np.array([1.0, 2.0 * k, k * k]) / (1.0 + k) ** 2, np.array([0.0, period / 2.0, period])
    )


def shaper_for(kind: ShaperKind, frequency_rad_s: float, damping_ratio: float = 0.0) -> Shaper:
    if kind is ShaperKind.ZV:
        return zv_shaper(frequency_rad_s, damping_ratio)
    return zvd_shaper(frequency_rad_s, damping_ratio)


def shape(
    trajectory: Trajectory,
    shaper: Shaper,
    sample_period_s: float = 0.01,
    trajectory_id: str | None = None,
) -> SampledTrajectory:
    """``trajectory`` convolved with ``shaper``, sampled every ``sample_period_s``.

    The base trajectory holds its end points outside its duration, so each shifted copy is
    exact and the convolution needs no discretization: ``p(t) = sum_i A_i p0(t - t_i)``, and
    likewise for velocity and acceleration.
    """
    if not (math.isfinite(sample_period_s) and sample_period_s > 0.0):
        raise ValueError(f"sample_period_s must be finite and > 0, got {sample_period_s!r}")
    duration = trajectory.duration_s + shaper.duration_s
    count = max(2, math.ceil(duration / sample_period_s - 1e-9) + 1)
    t = np.linspace(0.0, duration, count)
    position = np.zeros((count, 3))
    velocity = np.zeros((count, 3))
    acceleration = np.zeros((count, 3))
    for amplitude, delay in zip(shaper.amplitudes, shaper.times_s, strict=True):
        p, v, a = sample_trajectory(trajectory, t - delay)
        position += amplitude * p
        velocity += amplitude * v
        acceleration += amplitude * a
    # The ends are at rest: the base trajectory's sample() returns zero rates there.
    velocity[[0, -1]] = 0.0
    acceleration[[0, -1]] = 0.0
    return SampledTrajectory(
        trajectory_id or f"{trajectory.trajectory_id}-shaped", t, position, velocity, acceleration
    )


def plan_shaped(
    problem: SwingFreeProblem,
    model: LoadSwingModel,
    kind: ShaperKind = ShaperKind.ZVD,
    sample_period_s: float = 0.01,
) -> PlanResult:
    """Palunko's cubic chain through the waypoints, shaped for the model's swing mode.

    Multi-waypoint chains are shaped as a whole: the shaped chain blends through the inner
    waypoints (the delayed copies overlap there) and the swing cancels after its end.
    """
    points = problem.points()
    base = cubic_chain(points[0], points[1:], problem.segment_duration_s)
    shaper = shaper_for(kind, model.frequency_rad_s, model.damping_ratio)
    trajectory = shape(base, shaper, sample_period_s, trajectory_id=kind.value)
    return PlanResult(
        method=kind.value,
        trajectory=trajectory,
        details={
            "frequency_rad_s": model.frequency_rad_s,
            "damping_ratio": model.damping_ratio,
            "amplitudes": shaper.amplitudes.tolist(),
            "times_s": shaper.times_s.tolist(),
        },
    )

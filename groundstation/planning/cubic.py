"""Palunko's initial trajectory: cubic segments with zero velocity at both ends (chapter 5)."""

from __future__ import annotations

from collections.abc import Sequence
from itertools import pairwise

import numpy as np

from vehicle.interface import PolynomialTrajectory


def cubic_chain(
    start_ned_m: Sequence[float] | np.ndarray,
    waypoints_ned_m: Sequence[Sequence[float]] | Sequence[np.ndarray] | np.ndarray,
    segment_duration_s: float,
    hold_s: float = 0.0,
    trajectory_id: str = "cubic",
) -> PolynomialTrajectory:
    """Rest-to-rest cubics from ``start`` through each absolute waypoint, each taking
    ``segment_duration_s``, then ``hold_s`` at the last one."""
    if segment_duration_s <= 0.0:
        raise ValueError(f"segment_duration_s must be > 0, got {segment_duration_s}")
    if hold_s < 0.0:
        raise ValueError(f"hold_s must be >= 0, got {hold_s}")
    points = np.vstack([np.asarray(start_ned_m, float), np.asarray(waypoints_ned_m, float)])
    if points.shape[1] != 3 or len(points) < 2:
        raise ValueError("waypoints_ned_m must be a non-empty list of [north, east, down]")
    T = segment_duration_s
    segments = []
    for a, b in pairwise(points):
        d = b - a
        # p(tau) = a + d (3 (tau/T)^2 - 2 (tau/T)^3), ascending powers of tau
        segments.append(np.stack([a, np.zeros(3), 3 * d / T**2, -2 * d / T**3], axis=1))
    breaks = [i * T for i in range(len(points))]
    if hold_s > 0.0:
        last = points[-1]
        segments.append(np.stack([last, np.zeros(3), np.zeros(3), np.zeros(3)], axis=1))
        breaks.append(breaks[-1] + hold_s)
    return PolynomialTrajectory(trajectory_id, np.array(breaks), np.array(segments))

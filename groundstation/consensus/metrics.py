"""Synchronization metrics from recorded telemetry. Pure: arrays in, numbers out."""

from __future__ import annotations

import itertools

import numpy as np


def sync_errors(
    follower_t_s: np.ndarray,
    follower_ned_m: np.ndarray,
    leader_t_s: np.ndarray,
    leader_ned_m: np.ndarray,
    offset_ned_m: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """|p_i(t) - (p_0(t) + d_i)| at the follower's sample times that the leader's samples
    cover (the leader's position interpolated linearly in time). Returns (times, errors)."""
    times, error = sync_error_vectors(
        follower_t_s, follower_ned_m, leader_t_s, leader_ned_m, offset_ned_m
    )
    return times, np.linalg.norm(error, axis=1)


def sync_error_vectors(
    follower_t_s: np.ndarray,
    follower_ned_m: np.ndarray,
    leader_t_s: np.ndarray,
    leader_ned_m: np.ndarray,
    offset_ned_m: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """``sync_errors`` as NED vectors: (times, (N, 3) errors)."""
    follower_t_s = np.asarray(follower_t_s, dtype=float)
    leader_t_s = np.asarray(leader_t_s, dtype=float)
    if len(leader_t_s) < 2 or len(follower_t_s) == 0:
        return np.zeros(0), np.zeros((0, 3))
    order = np.argsort(leader_t_s)
    leader_t_s = leader_t_s[order]
    leader_ned_m = np.asarray(leader_ned_m, dtype=float)[order]
    covered = (follower_t_s >= leader_t_s[0]) & (follower_t_s <= leader_t_s[-1])
    times = follower_t_s[covered]
    leader_at = np.column_stack(
        [np.interp(times, leader_t_s, leader_ned_m[:, axis]) for axis in range(3)]
    )
    error = np.asarray(follower_ned_m, dtype=float)[covered] - leader_at - np.asarray(offset_ned_m)
    return times, error


def min_separation(
    tracks: dict[int, tuple[np.ndarray, np.ndarray]], t0_s: float, t1_s: float, step_s: float = 0.02
) -> tuple[float, tuple[int, int] | None, float]:
    """The smallest distance between any two vehicles over [t0, t1] on a common time grid
    (tracks: id -> (times, N x 3 positions)); returns (distance, pair, time)."""
    grid = np.arange(t0_s, t1_s, step_s)
    best: tuple[float, tuple[int, int] | None, float] = (float("inf"), None, float("nan"))
    resampled = {}
    for vehicle_id, (t, p) in tracks.items():
        t = np.asarray(t, dtype=float)
        if len(t) < 2:
            continue
        order = np.argsort(t)
        t, p = t[order], np.asarray(p, dtype=float)[order]
        inside = (grid >= t[0]) & (grid <= t[-1])
        resampled[vehicle_id] = (
            inside,
            np.column_stack([np.interp(grid, t, p[:, axis]) for axis in range(3)]),
        )
    for a, b in itertools.combinations(sorted(resampled), 2):
        inside = resampled[a][0] & resampled[b][0]
        if not inside.any():
            continue
        distance = np.linalg.norm(resampled[a][1] - resampled[b][1], axis=1)
        distance[~inside] = np.inf
        k = int(np.argmin(distance))
        if distance[k] < best[0]:
            best = (float(distance[k]), (a, b), float(grid[k]))
    return best


def payload_swing_rad(
    payload_t_s: np.ndarray,
    payload_ned_m: np.ndarray,
    tracks: dict[int, tuple[np.ndarray, np.ndarray]],
) -> tuple[np.ndarray, np.ndarray]:
    """A shared payload's swing: the angle between the vertical and the line from the
    vehicles' centroid (each track interpolated to the payload's sample times) to the payload.
    Returns (times, angles) at the times every track covers."""
    t = np.asarray(payload_t_s, dtype=float)
    covered = np.ones(len(t), dtype=bool)
    positions = []
    for times, p in tracks.values():
        times = np.asarray(times, dtype=float)
        if len(times) < 2:
            return np.zeros(0), np.zeros(0)
        order = np.argsort(times)
        times, p = times[order], np.asarray(p, dtype=float)[order]
        covered &= (t >= times[0]) & (t <= times[-1])
        positions.append(np.column_stack([np.interp(t, times, p[:, a]) for a in range(3)]))
    if not positions:
        return np.zeros(0), np.zeros(0)
    below = np.asarray(payload_ned_m, dtype=float) - np.mean(positions, axis=0)
    angles = np.arctan2(np.hypot(below[:, 0], below[:, 1]), below[:, 2])
    return t[covered], angles[covered]

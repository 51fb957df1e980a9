"""A stream of per-step setpoint offsets from the ground station (an online learner acting at
the vehicle's rate): the vehicle flies its anchor (the hover point when the stream started)
plus the latest valid offset.

Every offset is checked before it can become a setpoint: finite (``SetpointOffset.decode``),
no farther than the plan's ``max_offset_m`` from the anchor, inside the geofence, no faster
than ``max_speed_m_s``, no harder than ``max_acceleration_m_s2``. A bad one is rejected with
the field and the limit it broke, counted, and the last good one stays in force; with no valid
offset for ``stale_after_s`` the stream is stale and the vehicle holds where it is.

``receive`` runs on Zenoh's thread (decode, check, record under a lock, return); the control
loop reads ``setpoint`` and ``stale``. Pure otherwise: times are arguments.
"""

from __future__ import annotations

import threading

import numpy as np

from vehicle.interface import Limits, MessageError, OffsetStreamPlan, SetpointOffset
from vehicle.safety import Setpoint

# Until the first offset arrives the stream may take this long on top of stale_after_s (the
# ground station starts sending once the command's reply is back).
FIRST_OFFSET_GRACE_S = 1.0


class OffsetStream:
    def __init__(
        self,
        plan: OffsetStreamPlan,
        anchor_ned_m: np.ndarray,
        yaw_rad: float,
        limits: Limits,
        now_monotonic_s: float,
    ) -> None:
        self.plan = plan
        self.anchor_ned_m = np.array(anchor_ned_m, dtype=float)
        if self.anchor_ned_m.shape != (3,) or not np.all(np.isfinite(self.anchor_ned_m)):
            raise ValueError(f"anchor_ned_m must be 3 finite values, got {anchor_ned_m}")
        self.yaw_rad = float(yaw_rad)
        self.limits = limits
        self.accepted = 0
        self.rejected = 0
        self.dropped_old = 0  # out of order or repeated seq: not bad, just late
        self.last_rejection = ""
        self._latest: SetpointOffset | None = None
        self._last_valid_monotonic_s = now_monotonic_s + FIRST_OFFSET_GRACE_S
        self._lock = threading.Lock()

    def check(self, offset: SetpointOffset) -> None:
        """Raise ``MessageError`` naming the field and the limit the offset breaks."""
        limits = self.limits
        shift = np.array(offset.offset_ned_m)
        distance = float(np.linalg.norm(shift))
        if distance > self.plan.max_offset_m:
            raise MessageError(
                "offset.offset_ned_m",
                f"{distance:.2f} m from the anchor exceeds max_offset_m {self.plan.max_offset_m}",
            )
        broken = limits.outside_geofence(self.anchor_ned_m + shift)
        if broken:
            raise MessageError("offset.offset_ned_m", f"outside the geofence: {broken}")
        speed = float(np.linalg.norm(offset.velocity_ned_m_s))
        if speed > limits.max_speed_m_s:
            raise MessageError(
                "offset.velocity_ned_m_s",
                f"speed {speed:.2f} m/s exceeds max_speed_m_s {limits.max_speed_m_s}",
            )
        acceleration = float(np.linalg.norm(offset.acceleration_ned_m_s2))
        if acceleration > limits.max_acceleration_m_s2:
            raise MessageError(
                "offset.acceleration_ned_m_s2",
                f"{acceleration:.2f} m/s^2 exceeds max_acceleration_m_s2 "
                f"{limits.max_acceleration_m_s2}",
            )

    def receive(self, payload: bytes, now_monotonic_s: float) -> str:
        """Decode, check and record one offset; returns '' or why it was rejected."""
        try:
            offset = SetpointOffset.decode(payload)
            self.check(offset)
        except MessageError as error:
            with self._lock:
                self.rejected += 1
                self.last_rejection = str(error)
            return str(error)
        with self._lock:
            if self._latest is not None and offset.seq <= self._latest.seq:
                self.dropped_old += 1
                return ""
            self._latest = offset
            self._last_valid_monotonic_s = now_monotonic_s
            self.accepted += 1
        return ""

    def silent_for(self, now_monotonic_s: float) -> float:
        """Seconds since the last valid offset (negative during the first-offset grace)."""
        with self._lock:
            return now_monotonic_s - self._last_valid_monotonic_s

    def stale(self, now_monotonic_s: float) -> bool:
        return self.silent_for(now_monotonic_s) > self.plan.stale_after_s

    def setpoint(self) -> Setpoint:
        """The anchor plus the latest valid offset (the anchor itself before the first)."""
        with self._lock:
            latest = self._latest
        if latest is None:
            zero = np.zeros(3)
            return Setpoint(self.anchor_ned_m.copy(), zero, zero.copy(), self.yaw_rad)
        return Setpoint(
            self.anchor_ned_m + np.array(latest.offset_ned_m),
            np.array(latest.velocity_ned_m_s),
            np.array(latest.acceleration_ned_m_s2),
            self.yaw_rad,
        )

    def describe(self) -> str:
        with self._lock:
            text = (
                f"{self.plan.stream_id}: {self.accepted} accepted, {self.rejected} rejected, "
                f"{self.dropped_old} late"
            )
            if self.last_rejection:
                text += f"; last rejected: {self.last_rejection}"
        return text

"""A virtual leader: the ground station flies the leader's trajectory as a kinematic point and
publishes its state on a vehicle telemetry key at 50 Hz, so followers cannot tell it from a
vehicle (seed section 7.2: "the leader ... can be either a physical or a virtual system")."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

from vehicle.interface import Telemetry, Trajectory, VehicleMode


class VirtualLeader:
    """Publishes ``trajectory`` (started at ``start_unix_s``) as telemetry of ``vehicle_id``
    from a thread until ``stop()``; ``pause()`` silences it (a lost leader link)."""

    def __init__(
        self,
        vehicle_id: int,
        trajectory: Trajectory,
        start_unix_s: float,
        publish: Callable[[bytes], None],
        rate_hz: float = 50.0,
    ) -> None:
        self.vehicle_id = vehicle_id
        self.trajectory = trajectory
        self.start_unix_s = start_unix_s
        self._publish = publish
        self._period_s = 1.0 / rate_hz
        self._stop = threading.Event()
        self._paused = threading.Event()
        self._seq = 0
        self._thread = threading.Thread(target=self._run, name="virtual-leader", daemon=True)
        self._thread.start()

    def telemetry(self, now_unix_s: float) -> Telemetry:
        t = now_unix_s - self.start_unix_s
        sample = self.trajectory.sample(t)
        tracking = t <= self.trajectory.duration_s
        self._seq += 1
        nan2 = (math.nan, math.nan)
        return Telemetry(
            vehicle_id=self.vehicle_id,
            seq=self._seq,
            t_s=t,
            sample_unix_s=now_unix_s,
            position_ned_m=tuple(map(float, sample.position_ned_m)),  # type: ignore[arg-type]
            velocity_ned_m_s=tuple(map(float, sample.velocity_ned_m_s)),  # type: ignore[arg-type]
            quaternion_wxyz=(1.0, 0.0, 0.0, 0.0),
            rates_frd_rad_s=(0.0, 0.0, 0.0),
            load_angles_rad=nan2,
            load_rates_rad_s=nan2,
            load_position_ned_m=(math.nan, math.nan, math.nan),
            reference_position_ned_m=tuple(map(float, sample.position_ned_m)),  # type: ignore[arg-type]
            armed=True,
            mode=VehicleMode.TRACKING if tracking else VehicleMode.HOVER,
            flight_mode=0,
            load_valid=False,
            autopilot_connected=True,
            battery_remaining=math.nan,
            battery_voltage_v=math.nan,
        )

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            if not self._paused.is_set():
                try:
                    self._publish(self.telemetry(time.time()).encode())
                except Exception:  # session closing under us
                    return
            next_t += self._period_s
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def pause(self, paused: bool = True) -> None:
        if paused:
            self._paused.set()
        else:
            self._paused.clear()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

"""A virtual leader: the ground station flies the leader's trajectory as a kinematic point and
publishes its state on a vehicle telemetry key at 50 Hz, so followers cannot tell it from a
vehicle (Palunko section 7.2: "the leader ... can be either a physical or a virtual system")."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

from vehicle.interface import Telemetry, Trajectory, VehicleMode


class VirtualLeader:
    """Publishes ``trajectory`` (started at ``start_unix_s``) as telemetry of ``vehicle_id``
    from a thread until ``stop()``; ``pause()`` silences it (a lost leader link).

    From the start on it flies on the followers' clock, as they do: each wall second advances
    the trajectory by ``clock_rate()`` seconds (their autopilots' clock rate, 1 on hardware;
    in lockstep SITL/HIL the simulator's, which a busy machine slows)."""

    def __init__(
        self,
        vehicle_id: int,
        trajectory: Trajectory,
        start_unix_s: float,
        publish: Callable[[bytes], None],
        rate_hz: float = 50.0,
        clock_rate: Callable[[], float] = lambda: 1.0,
    ) -> None:
        self.vehicle_id = vehicle_id
        self.trajectory = trajectory
        self.start_unix_s = start_unix_s
        self._publish = publish
        self._period_s = 1.0 / rate_hz
        self._stop = threading.Event()
        self._paused = threading.Event()
        self._seq = 0
        self._clock_rate = clock_rate
        self._trajectory_t_s = math.nan  # on the followers' clock, from the start
        self._last_monotonic_s = math.nan
        self._thread = threading.Thread(target=self._run, name="virtual-leader", daemon=True)
        self._thread.start()

    def trajectory_time(self, now_unix_s: float, now_monotonic_s: float) -> float:
        """Seconds into the trajectory: wall seconds before the start, then the followers'
        clock (integrated rate; a rate that is not finite and positive counts as 1)."""
        wall = now_unix_s - self.start_unix_s
        if wall <= 0.0 or not math.isfinite(self._trajectory_t_s):
            self._trajectory_t_s = wall
        else:
            rate = self._clock_rate()
            rate = rate if math.isfinite(rate) and rate > 0.0 else 1.0
            self._trajectory_t_s += max(0.0, now_monotonic_s - self._last_monotonic_s) * rate
        self._last_monotonic_s = now_monotonic_s
        return self._trajectory_t_s

    def telemetry(self, now_unix_s: float, t: float | None = None) -> Telemetry:
        """The leader at ``t`` s into its trajectory (default: wall seconds since the start)."""
        if t is None:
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
                    now = time.time()
                    t = self.trajectory_time(now, time.monotonic())
                    self._publish(self.telemetry(now, t).encode())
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

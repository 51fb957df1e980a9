"""The vehicle process: a fixed-rate offboard loop, command handling and failsafes.

Each tick takes the active reference (the trajectory, or the hold point), clamps it to the
limits and sends one setpoint; telemetry and status stream from their own tasks. Commands
arrive through Zenoh's queryable channel and are answered accepted or rejected with a reason;
nothing malformed or out of limits reaches the autopilot.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import signal
import sys
import threading
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from vehicle.autopilot import LOAD_FRESH_S, AutopilotError, AutopilotLink
from vehicle.autopilot_clock import TrajectoryClock
from vehicle.consensus import ConsensusFollower
from vehicle.frames import FrameMode, FrameTransform, ned_from_geodetic
from vehicle.interface import (
    MIN_GPS_FIX_TYPE,
    OWN_FRAME,
    Command,
    CommandKind,
    CommandReply,
    ConsensusPlan,
    FleetFrame,
    FrameStatus,
    Keys,
    MessageError,
    OffsetStreamPlan,
    Status,
    Telemetry,
    Trajectory,
    VehicleMode,
)
from vehicle.offset_stream import OffsetStream
from vehicle.safety import (
    AttitudeGains,
    Limits,
    Setpoint,
    attitude_setpoint,
    clamp_setpoint,
    validate_trajectory,
)
from vehicle.zenoh_bridge import VehicleBridge, ZenohSettings

MAX_STORED_TRAJECTORIES = 16
OFFBOARD_ATTEMPTS = 3  # entering offboard after take-off
# The arm command's ACK comes before the heartbeat that shows the vehicle armed (later on a busy
# host): ARM waits this long for that heartbeat before it calls the vehicle armed.
ARM_CONFIRM_S = 3.0
EXIT_GRACE_S = 3.0
# SET_FRAME: the autopilot's global position and its local position placed through its GPS
# origin must agree this well, or its origin does not describe its local frame.
MAX_FRAME_MISMATCH_M = 1.0
AIRBORNE = (
    VehicleMode.TAKING_OFF,
    VehicleMode.HOVER,
    VehicleMode.TRACKING,
    VehicleMode.HOLD,
    VehicleMode.LANDING,
)


@dataclass(frozen=True)
class VehicleConfig:
    vehicle_id: int
    autopilot_url: str = "udpin://0.0.0.0:14540"
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    keys: Keys = field(default_factory=Keys)
    # 100 Hz: PX4 holds the last setpoint until the next, so on a lossy link each lost one
    # leaves a stale setpoint for a period; at 50 Hz that jerk was enough to swing the load.
    rate_hz: float = 100.0
    telemetry_rate_hz: float = 50.0
    limits: Limits = field(default_factory=Limits)
    attitude_mode: bool = False
    attitude_gains: AttitudeGains = field(default_factory=AttitudeGains)
    groundstation_timeout_s: float = 1.0
    groundstation_lost_land_delay_s: float = 5.0
    discovery_timeout_s: float = 60.0
    mavlink_signing_key: bytes | None = None  # sign the autopilot link (MAVLink 2, 32 bytes)
    # Sample the trajectory this far ahead of now, up to this bound: the measured one-way
    # latency of the autopilot link, so each setpoint takes effect at the time it is for.
    max_latency_lookahead_s: float = 0.3

    def __post_init__(self) -> None:
        if not 1 <= self.vehicle_id <= 255:
            raise ValueError(f"vehicle_id must be 1..255, got {self.vehicle_id}")
        if not (math.isfinite(self.rate_hz) and 1.0 <= self.rate_hz <= 250.0):
            raise ValueError(f"rate_hz must be in [1, 250], got {self.rate_hz}")
        if not (math.isfinite(self.telemetry_rate_hz) and 1.0 <= self.telemetry_rate_hz <= 250.0):
            raise ValueError(f"telemetry_rate_hz must be in [1, 250], got {self.telemetry_rate_hz}")
        if not (
            math.isfinite(self.max_latency_lookahead_s)
            and 0.0 <= self.max_latency_lookahead_s <= 1.0
        ):
            raise ValueError(
                f"max_latency_lookahead_s must be in [0, 1], got {self.max_latency_lookahead_s}"
            )
        for name in (
            "groundstation_timeout_s",
            "groundstation_lost_land_delay_s",
            "discovery_timeout_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be > 0, got {value}")


@dataclass
class ActiveTrajectory:
    """A trajectory in flight. ``start_unix_s`` is the ground station's start (shared by every
    vehicle, Unix time); ``clock`` gives the time into the trajectory: wall seconds to the
    start, then the autopilot's seconds since that instant (``vehicle.autopilot_clock``)."""

    trajectory: Trajectory
    start_unix_s: float
    clock: TrajectoryClock = field(init=False)

    def __post_init__(self) -> None:
        # This machine's monotonic time of the start (monotonic: an NTP step does not move it).
        self.clock = TrajectoryClock(self.start_unix_s - time.time() + time.monotonic())


class VehicleNode:
    """State machine of one vehicle process around an autopilot link and a Zenoh bridge."""

    def __init__(self, config: VehicleConfig, autopilot: AutopilotLink, bridge: VehicleBridge):
        self.config = config
        self.autopilot = autopilot
        self.bridge = bridge
        self.mode = VehicleMode.CONNECTING
        self.reason = "waiting for the autopilot"
        self.failsafe = ""
        self.trajectories: OrderedDict[str, Trajectory] = OrderedDict()
        self.active: ActiveTrajectory | None = None
        self.hold_point = np.full(3, np.nan)
        self.hold_yaw = 0.0
        self.reference = np.full(3, np.nan)
        # Set while self.active flies a consensus slot (its trajectory is the follower's).
        self.consensus: ConsensusFollower | None = None
        self.consensus_state = ""
        # Set while the vehicle flies streamed offsets (mode TRACKING, no active trajectory).
        self.offsets: OffsetStream | None = None
        self.offsets_state = ""
        self._offsets_counted: dict[str, int] = {}
        self.frame_mode = OWN_FRAME
        self.counters = {
            "rejected_inputs": 0,
            "clamped_setpoints": 0,
            "failsafe_events": 0,
            "commands_accepted": 0,
            "setpoints_sent": 0,
        }
        self._failsafe_since = math.inf
        self._failsafe_landing = False
        self._entering_offboard = False
        self._offboard_lost_since = math.inf
        self._lost_airborne = False  # the autopilot link went while the vehicle flew
        self._status_dirty = True
        self._command_lock = asyncio.Lock()
        self._tasks: set[asyncio.Task[None]] = set()
        self._seq = 0
        self._start_monotonic = time.monotonic()
        self._telemetry_lock = threading.Lock()
        self._position_new = False
        self._load_new = False
        self._last_telemetry_monotonic = -math.inf

    # --- modes -----------------------------------------------------------------------------

    def _set_mode(self, mode: VehicleMode, reason: str) -> None:
        if mode != self.mode or reason != self.reason:
            self.mode = mode
            self.reason = reason
            self._status_dirty = True

    def _hold_here(self) -> None:
        state = self.autopilot.state
        self.hold_point = np.array(state.position_ned_m, dtype=float)
        self.hold_yaw = _yaw(state.quaternion_wxyz)

    # --- the loops ------------------------------------------------------------------------

    async def run(self, stop: asyncio.Event) -> None:
        loops = [
            asyncio.create_task(self._control_loop(stop)),
            asyncio.create_task(self._telemetry_loop(stop)),
            asyncio.create_task(self._status_loop(stop)),
        ]
        stopper = asyncio.create_task(stop.wait())
        try:
            done, _ = await asyncio.wait([stopper, *loops], return_when=asyncio.FIRST_COMPLETED)
            for task in done:
                if task is not stopper and not task.cancelled() and task.exception():
                    # A loop died: the vehicle must not keep reporting a healthy mode.
                    raise RuntimeError(f"vehicle loop failed: {task.exception()!r}")
        finally:
            stopper.cancel()
            for task in loops + list(self._tasks):
                task.cancel()
            await asyncio.gather(*loops, *self._tasks, return_exceptions=True)

    async def _control_loop(self, stop: asyncio.Event) -> None:
        period = 1.0 / self.config.rate_hz
        next_tick = time.monotonic()
        while not stop.is_set():
            for query in self.bridge.poll_commands():
                task = asyncio.create_task(self._answer(query))
                self._tasks.add(task)
                task.add_done_callback(self._tasks.discard)
            self._supervise(time.monotonic())
            sent = time.monotonic()
            await self._send_setpoint()
            if time.monotonic() - sent > 5 * period:
                self.counters["slow_setpoints"] = self.counters.get("slow_setpoints", 0) + 1
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < -period:
                next_tick = time.monotonic()  # overran: do not burst to catch up
            await asyncio.sleep(max(0.0, delay))

    # Telemetry is published from the autopilot's sample callbacks (MAVSDK's thread) as soon as
    # a sample is complete, at most at ``telemetry_rate_hz``; a loop task republishes every
    # three periods when samples stop, so the ground station still sees the vehicle.

    def _on_position_sample(self) -> None:
        with self._telemetry_lock:
            self._position_new = True
            self._publish_if_complete()

    def _on_load_sample(self) -> None:
        with self._telemetry_lock:
            self._load_new = True
            self._publish_if_complete()

    def _publish_if_complete(self) -> None:
        """A sample is complete when a new position has arrived and, while a load stream is
        live, the load message of the same instant too (the plant sends both in one tick, in
        either order); its stamp is then the plant's sample time. Caller holds the lock."""
        if not self._position_new:
            return
        load = self.autopilot.state.load
        load_live = load is not None and time.monotonic() - load.received_monotonic_s < LOAD_FRESH_S
        if load_live and not self._load_new:
            return
        if time.monotonic() - self._last_telemetry_monotonic < 0.8 / self.config.telemetry_rate_hz:
            return  # faster than the telemetry rate: the next complete sample goes out
        self._publish_telemetry()

    def _publish_telemetry(self) -> None:
        self._position_new = self._load_new = False
        self._last_telemetry_monotonic = time.monotonic()
        self.bridge.publish_telemetry(self.telemetry().encode())

    async def _telemetry_loop(self, stop: asyncio.Event) -> None:
        period = 1.0 / self.config.telemetry_rate_hz
        self.autopilot.on_position_sample = self._on_position_sample
        self.autopilot.on_load_sample = self._on_load_sample
        try:
            while not stop.is_set():
                # Republishing a stale sample counts as latency at the ground; only do it when
                # the stream has really stopped (three periods), not for a late one.
                silent_for = time.monotonic() - self._last_telemetry_monotonic
                await asyncio.sleep(max(period, 3.0 * period - silent_for))
                with self._telemetry_lock:
                    if time.monotonic() - self._last_telemetry_monotonic >= 3.0 * period:
                        self._publish_telemetry()
        finally:
            self.autopilot.on_position_sample = None
            self.autopilot.on_load_sample = None
            self._telemetry_lock.acquire()  # a publish under way on MAVSDK's thread ends first
            self._telemetry_lock.release()

    async def _status_loop(self, stop: asyncio.Event) -> None:
        last = 0.0
        while not stop.is_set():
            now = time.monotonic()
            if self._status_dirty or now - last >= 1.0:
                self._status_dirty = False
                last = now
                self.bridge.publish_status(self.status().encode())
            await asyncio.sleep(0.02)

    # --- supervision (failsafes) -------------------------------------------------------------

    def _supervise(self, now: float) -> None:
        state = self.autopilot.state
        if not state.connected:
            if self.mode != VehicleMode.AUTOPILOT_LOST and self.mode != VehicleMode.CONNECTING:
                self._lost_airborne = self.mode in AIRBORNE
                self.active = None
                self._set_mode(VehicleMode.AUTOPILOT_LOST, "autopilot link lost; reconnecting")
            return
        if self.mode in (VehicleMode.CONNECTING, VehicleMode.AUTOPILOT_LOST):
            # Back (or first contact): report what the autopilot does, never resume offboard;
            # but only once its mode and landed state have arrived (a restarted process knows
            # nothing yet, and "IDLE" would be a lie about a vehicle in the air).
            if (
                len(state.status_fresh) < 3
                or state.flight_mode_name == "UNKNOWN"
                or state.landed_state_name == "UNKNOWN"
            ):
                return
            if state.armed and state.in_air:
                self._set_mode(
                    VehicleMode.HOLD,
                    f"autopilot link up; autopilot in "
                    f"{state.flight_mode_name}; send a command to continue",
                )
            elif state.armed:
                self._set_mode(VehicleMode.ARMED, "autopilot link up, armed")
            elif self._lost_airborne and not state.in_air:
                # Lost in the air, back disarmed on the ground: it rebooted (or crashed, or
                # landed on its own). It stays as it is until the ground station starts again.
                self._set_mode(
                    VehicleMode.IDLE,
                    "autopilot link up: the autopilot is disarmed on the ground, though it was "
                    "lost in the air (restarted?); nothing resumed",
                )
            else:
                self._set_mode(VehicleMode.IDLE, "autopilot link up")
            self._lost_airborne = False
            return

        if self.mode in (VehicleMode.IDLE, VehicleMode.ARMED) and state.armed and state.in_air:
            # The armed flag can arrive after the landed state: correct the report, still
            # without taking control.
            self._set_mode(
                VehicleMode.HOLD,
                f"autopilot in the air in {state.flight_mode_name}; send a command to continue",
            )
            return

        if self.mode == VehicleMode.TAKING_OFF:
            target = self.hold_point[2]
            if (
                state.flight_mode_name == "HOLD"
                and abs(state.position_ned_m[2] - target) < 0.25
                and not self._entering_offboard
            ):
                self._entering_offboard = True
                task = asyncio.create_task(self._enter_offboard_hover())
                self._tasks.add(task)
                task.add_done_callback(self._tasks.discard)
        if (
            self.mode
            in (VehicleMode.LANDING, VehicleMode.ARMED, VehicleMode.TAKING_OFF, VehicleMode.HOLD)
            and not state.armed
        ):
            self.active = None
            self.failsafe = ""
            self._set_mode(VehicleMode.IDLE, "landed and disarmed")

        # The autopilot left offboard on its own (its failsafe, RC, another client).
        offboard_modes = (VehicleMode.HOVER, VehicleMode.TRACKING)
        # HOVER and TRACKING are entered with offboard started, so offboard inactive here means
        # the autopilot left it (the link drops it once OFFBOARD was shown); before OFFBOARD was
        # first shown, the mode is that of a heartbeat sent before the switch.
        if self.mode in offboard_modes:
            left = not self.autopilot.offboard_active or (
                state.flight_mode_name != "OFFBOARD" and self.autopilot.offboard_settled
            )
            if left:
                self._offboard_lost_since = min(self._offboard_lost_since, now)
                if now - self._offboard_lost_since > 1.0:
                    self._offboard_lost_since = math.inf
                    self.active = None
                    self.counters["failsafe_events"] += 1
                    self._set_mode(
                        VehicleMode.HOLD, f"autopilot left offboard ({state.flight_mode_name})"
                    )
            else:
                self._offboard_lost_since = math.inf

        # Ground station lost: hold at once, land after the delay.
        watch = self.bridge.watch
        silent = watch.silent_for(now)
        lost = (not watch.alive) or silent > self.config.groundstation_timeout_s
        if self.mode in offboard_modes and lost and not self.failsafe:
            self.failsafe = "groundstation_lost"
            self._failsafe_since = now
            self._failsafe_landing = False
            self.counters["failsafe_events"] += 1
            self.active = None
            self._hold_here()
            self._set_mode(
                VehicleMode.HOLD,
                f"ground station lost (silent {silent:.1f} s); "
                "holding, landing after "
                f"{self.config.groundstation_lost_land_delay_s:.0f} s",
            )
        if (
            self.failsafe == "groundstation_lost"
            and self.mode == VehicleMode.HOLD
            and now - self._failsafe_since > self.config.groundstation_lost_land_delay_s
            and not self._failsafe_landing
        ):
            self._failsafe_landing = True  # one attempt; a failure is reported, not retried
            self._set_mode(VehicleMode.LANDING, "ground station lost: landing")
            task = asyncio.create_task(self._land_quietly())
            self._tasks.add(task)
            task.add_done_callback(self._tasks.discard)

        self._supervise_consensus(now)
        self._supervise_offsets(now)
        if self.mode == VehicleMode.TRACKING and self.active is not None:
            t = self.trajectory_time_s(self.active)
            if t > self.active.trajectory.duration_s:
                end = self.active.trajectory.sample(self.active.trajectory.duration_s)
                self.hold_point = np.array(end.position_ned_m)
                if self.active.trajectory.has_yaw:
                    self.hold_yaw = end.yaw_rad
                finished = self.active.trajectory.trajectory_id
                self.active = None
                self._set_mode(VehicleMode.HOVER, f"trajectory {finished} done; hovering")

    async def _enter_offboard_hover(self) -> None:
        """After take-off: offboard hover at the reached point. Under the command lock, so a
        command (land, say) runs before or after it, never in the middle."""
        try:
            async with self._command_lock:
                if self.mode != VehicleMode.TAKING_OFF:
                    return  # a command took over while we waited
                # The autopilot calls the take-off done within 0.1 m and holds at the asked
                # altitude; hover there too, not where the climb happened to be.
                take_off_down_m = float(self.hold_point[2])
                self._hold_here()
                self.hold_point[2] = take_off_down_m
                for attempt in range(1, OFFBOARD_ATTEMPTS + 1):
                    try:
                        await self.autopilot.start_offboard(self.hold_point, self.hold_yaw)
                        break
                    except AutopilotError as error:
                        # A lossy link can lose every retransmission of the mode switch or of
                        # its answer (MAVSDK gives up after 2 s); try again while it is up.
                        if attempt == OFFBOARD_ATTEMPTS or not self.autopilot.state.connected:
                            self._set_mode(VehicleMode.HOLD, f"could not enter offboard: {error}")
                            return
                        self.counters["offboard_retries"] = (
                            self.counters.get("offboard_retries", 0) + 1
                        )
                self._set_mode(VehicleMode.HOVER, "take-off complete; hovering in offboard")
        finally:
            self._entering_offboard = False

    async def _land_quietly(self) -> None:
        try:
            if self.autopilot.offboard_active:
                await self.autopilot.stop_offboard()
            await self.autopilot.land()
        except AutopilotError as error:
            self._set_mode(VehicleMode.HOLD, f"failsafe land failed: {error}")

    # --- setpoints -----------------------------------------------------------------------------

    def lookahead_s(self) -> float:
        """How far ahead of now the trajectory is sampled: the autopilot link's measured
        one-way latency (TIMESYNC), at most ``max_latency_lookahead_s``; 0 while unmeasured."""
        latency = self.autopilot.state.link_latency_s
        if not math.isfinite(latency):
            return 0.0
        return min(max(latency, 0.0), self.config.max_latency_lookahead_s)

    def trajectory_time_s(self, active: ActiveTrajectory) -> float:
        """Time into ``active`` now, s, on the autopilot's clock once it has started."""
        return active.clock.t_s(self.autopilot.state.autopilot_clock, time.monotonic())

    def current_setpoint(self) -> Setpoint | None:
        if self.mode == VehicleMode.TRACKING and self.active is not None:
            # The look-ahead is wall time on the link; the trajectory moves on by rate x it.
            rate = self.autopilot.state.autopilot_clock.rate
            t = self.trajectory_time_s(self.active) + self.lookahead_s() * rate
            sample = self.active.trajectory.sample(t)
            yaw = sample.yaw_rad if self.active.trajectory.has_yaw else self.hold_yaw
            acceleration = sample.acceleration_ned_m_s2
            if self.consensus is not None and self.active.trajectory is self.consensus.trajectory:
                acceleration = acceleration + self._consensus_term()
            return Setpoint(sample.position_ned_m, sample.velocity_ned_m_s, acceleration, yaw)
        if self.mode == VehicleMode.TRACKING and self.offsets is not None:
            return self.offsets.setpoint()
        if self.mode in (VehicleMode.HOVER, VehicleMode.HOLD) and np.all(
            np.isfinite(self.hold_point)
        ):
            zero = np.zeros(3)
            return Setpoint(self.hold_point.copy(), zero, zero.copy(), self.hold_yaw)
        return None

    async def _send_setpoint(self) -> None:
        if not self.autopilot.offboard_active:
            self.reference = np.full(3, np.nan)
            return
        setpoint = self.current_setpoint()
        if setpoint is None:
            return
        try:
            setpoint, clamped = clamp_setpoint(setpoint, self.config.limits)
        except ValueError:
            self.counters["rejected_inputs"] += 1
            return
        if clamped:
            self.counters["clamped_setpoints"] += 1
        self.reference = setpoint.position_ned_m
        try:
            if self.config.attitude_mode:
                state = self.autopilot.state
                roll, pitch, yaw, thrust = attitude_setpoint(
                    setpoint,
                    np.array(state.position_ned_m),
                    np.array(state.velocity_ned_m_s),
                    self.config.attitude_gains,
                    self.config.limits,
                )
                await self.autopilot.send_attitude_setpoint(roll, pitch, yaw, thrust)
            else:
                await self.autopilot.send_trajectory_setpoint(
                    setpoint.position_ned_m,
                    setpoint.velocity_ned_m_s,
                    setpoint.acceleration_ned_m_s2,
                    setpoint.yaw_rad,
                )
            self.counters["setpoints_sent"] += 1
        except AutopilotError:
            pass  # the link supervision reports it; the loop keeps its rate
        except ValueError:
            # Non-finite state in attitude mode (estimator loss): nothing sent, counted.
            self.counters["rejected_inputs"] += 1

    # --- commands ------------------------------------------------------------------------------

    async def _answer(self, query: object) -> None:
        payload = getattr(query, "payload", None)
        raw = payload.to_bytes() if payload is not None else b""
        try:
            command = Command.decode(raw)
        except MessageError as error:
            self.counters["rejected_inputs"] += 1
            self._status_dirty = True
            reply = CommandReply(False, f"malformed command: {error}", "")
        else:
            async with self._command_lock:
                reply = await self.execute(command)
        try:
            query.reply(query.key_expr, reply.encode())  # type: ignore[attr-defined]
        finally:
            query.drop()  # type: ignore[attr-defined]

    async def execute(self, command: Command) -> CommandReply:
        """Run one command; reject with a reason rather than raise."""
        self._status_dirty = True  # the counters change either way
        try:
            reason = await self._execute(command)
        except MessageError as error:
            self.counters["rejected_inputs"] += 1
            return CommandReply(False, str(error), command.kind.value)
        except AutopilotError as error:
            return CommandReply(False, f"autopilot: {error}", command.kind.value)
        if reason:
            self.counters["rejected_inputs"] += 1
            return CommandReply(False, reason, command.kind.value)
        self.counters["commands_accepted"] += 1
        self._status_dirty = True
        return CommandReply(True, "", command.kind.value)

    async def _execute(self, command: Command) -> str:
        """Returns '' when done, else why the command was refused."""
        state = self.autopilot.state
        kind = command.kind
        if not state.connected:
            return "autopilot not connected"
        if kind == CommandKind.LOAD_TRAJECTORY:
            assert command.trajectory is not None
            # Off the event loop: checking a long trajectory must not stall the setpoint stream.
            await asyncio.to_thread(validate_trajectory, command.trajectory, self.config.limits)
            self.trajectories[command.trajectory.trajectory_id] = command.trajectory
            self.trajectories.move_to_end(command.trajectory.trajectory_id)
            while len(self.trajectories) > MAX_STORED_TRAJECTORIES:
                self.trajectories.popitem(last=False)
            return ""
        # Any other valid command from the ground station ends a ground-station failsafe.
        if kind == CommandKind.ARM:
            if self.mode != VehicleMode.IDLE:
                return f"arm needs mode IDLE, vehicle is {self.mode.name}"
            await self.autopilot.arm()
            # Until the armed heartbeat arrives, the supervision would read the old "not armed"
            # as a disarm (on a busy host it did, and the take-off after it was refused).
            deadline = time.monotonic() + ARM_CONFIRM_S
            while not state.armed:
                if time.monotonic() > deadline:
                    return (
                        "the autopilot acknowledged the arm but did not report armed within "
                        f"{ARM_CONFIRM_S:g} s"
                    )
                await asyncio.sleep(0.02)
            self._set_mode(VehicleMode.ARMED, "armed")
            return ""
        if kind == CommandKind.DISARM:
            if state.in_air:
                return "disarm refused: in the air (land first)"
            await self.autopilot.disarm()
            self._set_mode(VehicleMode.IDLE, "disarmed")
            return ""
        if kind == CommandKind.TAKEOFF:
            assert command.altitude_m is not None
            if self.mode != VehicleMode.ARMED:
                return f"takeoff needs mode ARMED, vehicle is {self.mode.name}"
            altitude = command.altitude_m
            limits = self.config.limits
            if not limits.min_altitude_m <= altitude <= limits.max_altitude_m:
                return (
                    f"altitude_m {altitude} outside [min_altitude_m {limits.min_altitude_m}, "
                    f"max_altitude_m {limits.max_altitude_m}]"
                )
            self.hold_point = np.array(state.position_ned_m, dtype=float)
            self.hold_point[2] -= altitude
            await self.autopilot.takeoff(altitude)
            self._set_mode(VehicleMode.TAKING_OFF, f"taking off to {altitude:.2f} m")
            return ""
        if kind == CommandKind.LAND:
            if self.mode not in AIRBORNE:
                return f"land needs the vehicle in the air, it is {self.mode.name}"
            self._end_consensus_by(kind)
            self.active = None
            self.failsafe = ""
            if self.autopilot.offboard_active:
                await self.autopilot.stop_offboard()
            await self.autopilot.land()
            self._set_mode(VehicleMode.LANDING, "landing")
            return ""
        if kind in (CommandKind.HOLD, CommandKind.ABORT):
            if self.mode not in AIRBORNE:
                return f"{kind.value} needs the vehicle in the air, it is {self.mode.name}"
            self._end_consensus_by(kind)
            self.active = None
            self.failsafe = ""
            self._hold_here()
            if self.autopilot.offboard_active:
                self._set_mode(VehicleMode.HOVER, f"{kind.value}: hovering in place")
            else:
                await self.autopilot.hold()
                self._set_mode(VehicleMode.HOLD, f"{kind.value}: autopilot hold")
            return ""
        if kind == CommandKind.START_CONSENSUS:
            assert command.consensus is not None
            return await self._start_consensus(command.consensus)
        if kind == CommandKind.START_OFFSETS:
            assert command.offsets is not None
            return self._start_offsets(command.offsets)
        if kind == CommandKind.SET_FRAME:
            assert command.frame is not None
            return await self._set_frame(command.frame)
        if kind == CommandKind.START_TRAJECTORY:
            assert command.trajectory_id is not None and command.start_unix_s is not None
            trajectory = self.trajectories.get(command.trajectory_id)
            if trajectory is None:
                known = ", ".join(self.trajectories) or "none"
                return f"unknown trajectory_id {command.trajectory_id!r} (loaded: {known})"
            if self.mode not in (VehicleMode.HOVER, VehicleMode.TRACKING, VehicleMode.HOLD):
                return f"start_trajectory needs the vehicle hovering, it is {self.mode.name}"
            now = time.time()
            if not now - 1.0 <= command.start_unix_s <= now + 120.0:
                return (
                    f"start_unix_s is {command.start_unix_s - now:+.2f} s from now; "
                    "must be within [-1, 120] s"
                )
            first = trajectory.sample(0.0).position_ned_m
            distance = float(np.linalg.norm(first - np.array(state.position_ned_m)))
            if distance > self.config.limits.max_start_distance_m:
                return (
                    f"trajectory starts {distance:.2f} m from the vehicle, more than "
                    f"max_start_distance_m {self.config.limits.max_start_distance_m}"
                )
            if not self.autopilot.offboard_active:
                self._hold_here()
                await self.autopilot.start_offboard(self.hold_point, self.hold_yaw)
            self.failsafe = ""
            self.active = ActiveTrajectory(trajectory, command.start_unix_s)
            self._set_mode(VehicleMode.TRACKING, f"tracking {trajectory.trajectory_id}")
            return ""
        return f"unsupported command {kind.value}"

    async def _set_frame(self, frame: FleetFrame) -> str:
        """Fly in ``frame`` from now on; '' or why not (nothing changes then)."""
        if self.mode != VehicleMode.IDLE:
            # Positions would jump under a loaded trajectory or a hold point.
            return (
                "set_frame needs the vehicle on the ground and disarmed (IDLE), it is "
                f"{self.mode.name}"
            )
        before = self.autopilot.frame
        if frame.mode == FrameMode.SHARED:
            self._frame_changed(frame, before, self.autopilot.set_frame(None))
            return ""
        assert frame.origin is not None
        state = self.autopilot.state
        if state.local_origin is None:
            return (
                "the autopilot has reported no GPS origin (GPS_GLOBAL_ORIGIN) yet: wait for its "
                'GPS fix and estimator, or, for motion capture, declare frame = "shared"'
            )
        if state.gps_fix_type < MIN_GPS_FIX_TYPE:
            return (
                f"GPS fix type {state.gps_fix_type}, needs {MIN_GPS_FIX_TYPE} (a 3D fix): wait "
                "for the fix"
            )
        transform = FrameTransform(state.local_origin, frame.origin)
        local = state.local_position_ned_m
        if not all(math.isfinite(v) for v in local):
            return "no local position from the autopilot yet"
        position = transform.position_to_fleet(local)
        global_position = await self.autopilot.global_position()
        if global_position is not None:
            from_global = ned_from_geodetic(frame.origin, global_position)
            mismatch = math.dist(position[:2], from_global[:2])
            if mismatch > MAX_FRAME_MISMATCH_M:
                return (
                    f"the autopilot's GPS origin {state.local_origin.describe()} does not describe "
                    f"its local frame: its global position is {mismatch:.2f} m from its local one "
                    f"(more than {MAX_FRAME_MISMATCH_M} m); its estimator may have reset"
                )
        limits = self.config.limits
        north, east = position[0], position[1]
        if not (
            limits.north_min_m <= north <= limits.north_max_m
            and limits.east_min_m <= east <= limits.east_max_m
        ):
            return (
                f"the vehicle stands at north {north:.1f} m, east {east:.1f} m of the fleet origin "
                f"{frame.origin.describe()}, outside the geofence (north {limits.north_min_m:g}.."
                f"{limits.north_max_m:g} m, east {limits.east_min_m:g}..{limits.east_max_m:g} m): "
                "check the fleet origin and this vehicle's GPS"
            )
        self._frame_changed(frame, before, self.autopilot.set_frame(frame.origin, frame.altitude))
        return ""

    def _frame_changed(
        self, frame: FleetFrame, before: FrameTransform, after: FrameTransform
    ) -> None:
        if after != before:
            # Trajectories loaded before were planned in the frame before.
            self.trajectories.clear()
            self.reference = np.full(3, np.nan)
        self.frame_mode = frame.mode.value

    # --- messages ------------------------------------------------------------------------------

    def telemetry(self) -> Telemetry:
        state = self.autopilot.state
        load = state.load
        self._seq += 1
        return Telemetry(
            vehicle_id=self.config.vehicle_id,
            seq=self._seq,
            t_s=time.monotonic() - self._start_monotonic,
            sample_unix_s=self._sample_time(),
            position_ned_m=_finite3(state.position_ned_m),
            velocity_ned_m_s=_finite3(state.velocity_ned_m_s),
            quaternion_wxyz=tuple(
                _finite_or(v, d)
                for v, d in zip(state.quaternion_wxyz, (1.0, 0.0, 0.0, 0.0), strict=True)  # type: ignore[arg-type]
            ),
            rates_frd_rad_s=_finite3(state.rates_frd_rad_s),
            load_angles_rad=load.angles_rad if load else (math.nan, math.nan),
            load_rates_rad_s=load.rates_rad_s if load else (math.nan, math.nan),
            load_position_ned_m=load.position_ned_m if load else (math.nan,) * 3,
            reference_position_ned_m=(
                float(self.reference[0]),
                float(self.reference[1]),
                float(self.reference[2]),
            ),
            armed=state.armed,
            mode=self.mode,
            flight_mode=int(state.flight_mode),
            load_valid=self._load_fresh(),
            autopilot_connected=state.connected,
            battery_remaining=state.battery_remaining,
            battery_voltage_v=state.battery_voltage_v,
        )

    def _load_fresh(self) -> bool:
        load = self.autopilot.state.load
        return load is not None and time.monotonic() - load.received_monotonic_s < LOAD_FRESH_S

    def _sample_time(self) -> float:
        """Unix time of the current sample: the load tracker's stamp while its stream is live
        (the plant's own sample time), else when the position arrived."""
        state = self.autopilot.state
        load = state.load
        if load is not None and time.monotonic() - load.received_monotonic_s < LOAD_FRESH_S:
            return load.sample_unix_s
        return _finite_or(state.position_sample_unix_s, time.time())

    def status(self) -> Status:
        active = self.active.trajectory.trajectory_id if self.active else ""
        return Status(
            vehicle_id=self.config.vehicle_id,
            mode=self.mode,
            reason=self.reason,
            failsafe=self.failsafe,
            active_trajectory=active,
            loaded_trajectories=tuple(self.trajectories),
            counters=dict(self.counters)
            | self._latency_counters()
            | {
                "autopilot_clock_resets": self.autopilot.clock.resets,
                "gps_origin_changes": self.autopilot.state.origin_changes,
                "frame_messages_rejected": self.autopilot.state.frame_messages_rejected,
            },
            autopilot_connected=self.autopilot.state.connected,
            autopilot_url=self.config.autopilot_url,
            consensus=self.consensus_state,
            offsets=self.offsets_state,
            autopilot_clock_rate=self._clock_rate(),
            frame=self._frame_status(),
        )

    def _frame_status(self) -> FrameStatus:
        state = self.autopilot.state
        return FrameStatus(
            mode=self.frame_mode,
            fleet_origin=self.autopilot.frame.fleet_origin,
            local_origin=state.local_origin,
            home=state.home,
            gps_fix_type=state.gps_fix_type,
        )

    def _clock_rate(self) -> float:
        """The autopilot's clock rate (autopilot s per wall s) to 4 digits (beyond is fit
        noise), NaN while unmeasured."""
        mapping = self.autopilot.state.autopilot_clock
        return round(mapping.rate, 4) if mapping.rate_measured else math.nan

    def _latency_counters(self) -> dict[str, int]:
        """The autopilot link's one-way latency and the look-ahead flown, in ms (absent while
        unmeasured)."""
        latency = self.autopilot.state.link_latency_s
        if not math.isfinite(latency):
            return {}
        return {
            "link_latency_ms": round(1000.0 * latency),
            "lookahead_ms": round(1000.0 * self.lookahead_s()),
        }

    # --- consensus (a follower of Palunko section 7.2; the law is vehicle/consensus.py) ---------

    async def _start_consensus(self, plan: ConsensusPlan) -> str:
        """Accept a consensus plan: subscribe to the neighbours, wait for their telemetry,
        check the shifted trajectory like any other, and track it with kappa_i added."""
        if plan.vehicle_id != self.config.vehicle_id:
            return (
                f"consensus plan is for vehicle {plan.vehicle_id}, this is {self.config.vehicle_id}"
            )
        if self.mode not in (VehicleMode.HOVER, VehicleMode.TRACKING, VehicleMode.HOLD):
            return f"start_consensus needs the vehicle hovering, it is {self.mode.name}"
        now = time.time()
        if not now - 1.0 <= plan.start_unix_s <= now + 120.0:
            return (
                f"start_unix_s is {plan.start_unix_s - now:+.2f} s from now; "
                "must be within [-1, 120] s"
            )
        follower = ConsensusFollower(plan, now)
        await asyncio.to_thread(validate_trajectory, follower.trajectory, self.config.limits)
        first = follower.trajectory.sample(0.0).position_ned_m
        distance = float(np.linalg.norm(first - np.array(self.autopilot.state.position_ned_m)))
        if distance > self.config.limits.max_start_distance_m:
            return (
                f"formation slot starts {distance:.2f} m from the vehicle, more than "
                f"max_start_distance_m {self.config.limits.max_start_distance_m}"
            )

        keys = self.config.keys

        def on_sample(sample: object) -> None:  # Zenoh's thread: decode, record, return
            follower.table.record_payload(
                keys.vehicle_id_of(str(sample.key_expr)),  # type: ignore[attr-defined]
                sample.payload.to_bytes(),  # type: ignore[attr-defined]
                time.monotonic(),
            )

        self._end_consensus()
        self.bridge.follow_telemetry(follower.neighbour_ids, on_sample)
        deadline = time.monotonic() + min(2.0, 4 * plan.stale_after_s)
        while follower.missing(time.monotonic()) and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        missing = follower.missing(time.monotonic())
        if missing:
            self.bridge.follow_telemetry([], None)
            return f"no fresh telemetry from neighbour(s) {missing}"
        if not self.autopilot.offboard_active:
            self._hold_here()
            try:
                await self.autopilot.start_offboard(self.hold_point, self.hold_yaw)
            except AutopilotError:
                self.bridge.follow_telemetry([], None)
                raise
        self.failsafe = ""
        self.consensus = follower
        self.active = ActiveTrajectory(follower.trajectory, plan.start_unix_s)
        self.consensus_state = f"following {', '.join(map(str, follower.neighbour_ids))}"
        self._set_mode(VehicleMode.TRACKING, f"consensus {plan.consensus_id}")
        return ""

    def _end_consensus_by(self, kind: CommandKind) -> None:
        """A command ends the consensus: said so now, since the supervision would only see the
        mode of before the command's awaits finish."""
        if self.consensus is not None:
            self.consensus_state = f"ended: {kind.value} command"
            self._end_consensus()
            self._status_dirty = True

    def _end_consensus(self) -> None:
        if self.consensus is not None:
            self.counters["consensus_rejected_telemetry"] = self.consensus.table.rejected
            self.consensus = None
            self.bridge.follow_telemetry([], None)

    def _consensus_term(self) -> np.ndarray:
        assert self.consensus is not None
        state = self.autopilot.state
        try:
            term = self.consensus.term(
                np.array(state.position_ned_m),
                np.array(state.velocity_ned_m_s),
                _finite_or(state.position_sample_unix_s, time.time()),
                state.autopilot_clock.rate,
            )
        except ValueError:
            # No neighbour data or a non-finite own state: fly the trajectory alone this tick;
            # the supervision holds the vehicle if a neighbour stays silent.
            self.counters["consensus_term_failures"] = (
                self.counters.get("consensus_term_failures", 0) + 1
            )
            return np.zeros(3)
        self.consensus.last_term = term
        return term

    def _supervise_consensus(self, now: float) -> None:
        follower = self.consensus
        if follower is None:
            return
        if self.active is None or self.active.trajectory is not follower.trajectory:
            # Ended by a command, a failsafe or the trajectory's end.
            done = self.mode == VehicleMode.HOVER and "done" in self.reason
            self.consensus_state = "done" if done else f"ended: {self.reason}"
            self._end_consensus()
            self._status_dirty = True
            return
        if follower.table.rejected != self.counters.get("consensus_rejected_telemetry", 0):
            self.counters["consensus_rejected_telemetry"] = follower.table.rejected
            self._status_dirty = True
        decision = follower.stop_decision(
            now,
            time.time(),
            np.array(self.autopilot.state.position_ned_m),
            self.trajectory_time_s(self.active),
        )
        if decision is None:
            return
        self.active = None
        self.hold_point = decision.hold_point_ned_m
        self.counters["consensus_holds"] = self.counters.get("consensus_holds", 0) + 1
        self.consensus_state = f"holding: {decision.reason}"
        self._end_consensus()
        self._set_mode(VehicleMode.HOVER, f"consensus: {decision.reason}")

    # --- streamed offsets (an online learner's actions; vehicle/offset_stream.py) -------------

    def _start_offsets(self, plan: OffsetStreamPlan) -> str:
        """Fly the hover point plus the offsets streamed on this vehicle's offset key."""
        if self.mode != VehicleMode.HOVER or not self.autopilot.offboard_active:
            return f"start_offsets needs the vehicle hovering in offboard, it is {self.mode.name}"
        if not np.all(np.isfinite(self.hold_point)):
            return "start_offsets needs a hover point"
        self._end_offsets()
        stream = OffsetStream(
            plan, self.hold_point, self.hold_yaw, self.config.limits, time.monotonic()
        )

        def on_sample(sample: object) -> None:  # Zenoh's thread: decode, check, record, return
            payload = getattr(sample, "payload", None)
            stream.receive(payload.to_bytes() if payload is not None else b"", time.monotonic())

        self.offsets = stream
        self._offsets_counted = {}
        self.bridge.follow_offsets(on_sample)
        self.offsets_state = f"streaming {plan.stream_id}"
        self._set_mode(VehicleMode.TRACKING, f"streaming offsets {plan.stream_id}")
        return ""

    def _end_offsets(self) -> None:
        if self.offsets is not None:
            self.bridge.follow_offsets(None)
            self._count_offsets(self.offsets)
            self.offsets = None

    def _count_offsets(self, stream: OffsetStream) -> None:
        """Add what the stream counted since the last look to the status counters (totals
        over every stream); a rejected offset is rejected input like any other bad message."""
        for name, value in (
            ("offsets_accepted", stream.accepted),
            ("offsets_rejected", stream.rejected),
            ("offsets_late", stream.dropped_old),
        ):
            new = value - self._offsets_counted.get(name, 0)
            if new:
                self._offsets_counted[name] = value
                self.counters[name] = self.counters.get(name, 0) + new
                if name == "offsets_rejected":
                    # Not for the others: they change every step, and status is not telemetry.
                    self.counters["rejected_inputs"] += new
                    self._status_dirty = True

    def _supervise_offsets(self, now: float) -> None:
        stream = self.offsets
        if stream is None:
            return
        if self.mode != VehicleMode.TRACKING or self.active is not None:
            # Another command (hold, land, a trajectory) or a failsafe took over.
            self._end_offsets()
            self.offsets_state = f"ended: {stream.describe()}"
            self._status_dirty = True
            return
        self._count_offsets(stream)
        if stream.rejected:
            self.offsets_state = f"streaming {stream.describe()}"
        if stream.stale(now):
            silent = stream.silent_for(now)
            self.counters["offset_streams_stale"] = self.counters.get("offset_streams_stale", 0) + 1
            self._end_offsets()
            self.offsets_state = f"stale: {stream.describe()}"
            self._hold_here()
            self._set_mode(
                VehicleMode.HOVER,
                f"offset stream {stream.plan.stream_id} stale: no valid offset for {silent:.2f} s "
                f"(stale_after_s {stream.plan.stale_after_s}); hovering in place",
            )


def _yaw(q: tuple[float, float, float, float]) -> float:
    w, x, y, z = q
    if not all(math.isfinite(v) for v in q):
        return 0.0
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _finite_or(value: float, default: float) -> float:
    return value if math.isfinite(value) else default


def _finite3(values: tuple[float, float, float]) -> tuple[float, float, float]:
    return (_finite_or(values[0], 0.0), _finite_or(values[1], 0.0), _finite_or(values[2], 0.0))


async def run_vehicle(config: VehicleConfig, stop: asyncio.Event) -> None:
    with VehicleBridge(config.vehicle_id, config.keys, config.zenoh) as bridge:
        # Publish CONNECTING status before the (possibly long) autopilot discovery.
        waiting = Status(
            config.vehicle_id,
            VehicleMode.CONNECTING,
            "waiting for the autopilot",
            "",
            "",
            (),
            {},
            False,
            config.autopilot_url,
        )
        bridge.publish_status(waiting.encode())
        link = AutopilotLink(
            config.autopilot_url,
            discovery_timeout_s=config.discovery_timeout_s,
            telemetry_rate_hz=config.telemetry_rate_hz,
            signing_key=config.mavlink_signing_key,
        )
        discovery = asyncio.create_task(link.__aenter__())
        stopper = asyncio.create_task(stop.wait())
        done, _ = await asyncio.wait({discovery, stopper}, return_when=asyncio.FIRST_COMPLETED)
        if discovery not in done:
            discovery.cancel()
            with contextlib.suppress(BaseException):
                await discovery
            return
        stopper.cancel()
        discovery.result()
        try:
            node = VehicleNode(config, link, bridge)
            await node.run(stop)
        finally:
            await link.__aexit__(None, None, None)


def main(config: VehicleConfig) -> None:
    """Run one vehicle process until SIGINT/SIGTERM; shutdown always completes."""

    async def runner() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        print(
            f"vehicle {config.vehicle_id}: autopilot {config.autopilot_url}, "
            f"keys {config.keys.vehicle(config.vehicle_id)}/*",
            file=sys.stderr,
            flush=True,
        )
        await run_vehicle(config, stop)

    # MAVSDK's asyncio API runs its blocking C calls in the loop's default executor. asyncio.run
    # would join those threads without a limit at exit, so one call stuck inside MAVSDK could
    # keep the process alive forever: own the executor and bound the wait instead.
    executor = ThreadPoolExecutor(max_workers=8, thread_name_prefix="mavsdk-call")
    loop = asyncio.new_event_loop()
    loop.set_default_executor(executor)
    try:
        loop.run_until_complete(runner())
    finally:
        executor.shutdown(wait=False, cancel_futures=True)
        loop.close()
    deadline = time.monotonic() + EXIT_GRACE_S
    for thread in threading.enumerate():
        if thread is not threading.current_thread() and not thread.daemon:
            thread.join(timeout=max(0.0, deadline - time.monotonic()))
    stuck = [
        t.name
        for t in threading.enumerate()
        if t is not threading.current_thread() and not t.daemon and t.is_alive()
    ]
    if stuck:
        print(
            f"vehicle {config.vehicle_id}: stopped; {len(stuck)} MAVSDK call(s) did not "
            f"return within {EXIT_GRACE_S:.0f} s ({', '.join(stuck)}): exiting anyway",
            file=sys.stderr,
            flush=True,
        )
        os._exit(0)
    print(f"vehicle {config.vehicle_id}: stopped", file=sys.stderr, flush=True)

"""Online load-tracking learning through the running stack (``loadlift learn lspi --online``):
the same agent and Algorithm 1 as in-process, but the plant is ``python -m sim_link`` and the
vehicle ``python -m vehicle``, each its own OS process (started as ``loadlift sitl`` starts
them), and the learner acts at the vehicle's real rate (50 Hz, Palunko's) on live telemetry.

Per step the ground station integrates the agent's velocity setpoint into a position offset
and streams (offset, velocity, acceleration) to the hovering vehicle on its offset key
(``vehicle.interface.SetpointOffset``; the vehicle checks each against its limits and holds
if the stream goes stale); then it waits for the next tick and reads the newest telemetry:
the vehicle's position and velocity and the load's position, whose velocity is the finite
difference over the plant's sample times (telemetry carries the load's angles and position,
not its velocity).
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from groundstation.fleet import Fleet, FleetError
from groundstation.learning.agent import Observation
from groundstation.link import FleetLink, GroundZenohSettings, TelemetryRecord
from groundstation.processes import (
    Child,
    free_tcp_port,
    free_udp_block,
    sim_link_port_args,
    spawn,
    wait_plant_ready,
)
from vehicle.interface import (
    Command,
    CommandKind,
    OffsetStreamPlan,
    SetpointOffset,
    VehicleMode,
)

VEHICLE_ID = 1


class OnlineError(RuntimeError):
    """The stack did not do what online learning needs; the text says what and why."""


@dataclass(frozen=True)
class OnlineSettings:
    altitude_m: float = 1.5
    max_offset_m: float = 3.0  # the stream's bound around the hover point
    stale_after_s: float = 0.25  # the vehicle holds after this long without a valid offset
    startup_timeout_s: float = 90.0
    settle_s: float = 2.0  # hover this long before learning, so the load hangs still
    telemetry_timeout_s: float = 0.5  # no new telemetry for this long ends the run


class OnlineStack:
    """sim_link (one hummingbird, the reference slung load, the cascade controller) and one
    vehicle process, with the ground station's Zenoh session listening for them. A context
    manager: leaving it stops both processes (vehicle first) whatever happened."""

    def __init__(self, logs: Path | None = None, settings: OnlineSettings | None = None) -> None:
        self.settings = settings or OnlineSettings()
        self.logs = logs or Path(tempfile.mkdtemp(prefix="loadlift-learn-"))
        self.logs.mkdir(parents=True, exist_ok=True)
        self.children: list[Child] = []
        self.link: FleetLink | None = None

    def __enter__(self) -> OnlineStack:
        try:
            self._start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _start(self) -> None:
        base = free_udp_block(4)
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.link = FleetLink(settings=GroundZenohSettings(listen=(endpoint,)), keep_history=False)
        self.children.append(
            spawn(
                "sim_link",
                [
                    "-m",
                    "sim_link",
                    *sim_link_port_args(base, 1),
                    "--load",
                    "slung",
                    "--controller",
                    "cascade",
                ],
                self.logs,
            )
        )
        wait_plant_ready(self.children[-1], 600.0)
        self.children.append(
            spawn(
                f"vehicle {VEHICLE_ID}",
                [
                    "-m",
                    "vehicle",
                    "--id",
                    str(VEHICLE_ID),
                    "--autopilot",
                    f"udpin://0.0.0.0:{base}",
                    "--zenoh-connect",
                    endpoint,
                ],
                self.logs,
            )
        )

    def check_children(self) -> None:
        for child in self.children:
            if child.popen.poll() is not None:
                raise OnlineError(
                    f"{child.name} exited with code {child.popen.returncode}:\n{child.tail()}"
                )

    def take_off(self) -> Fleet:
        """Arm, take off and hover in offboard (nothing to do if it already hovers)."""
        assert self.link is not None
        fleet = Fleet(self.link, [VEHICLE_ID])
        try:
            fleet.wait_present(self.settings.startup_timeout_s)
            if fleet.mode(VEHICLE_ID) != VehicleMode.HOVER:
                fleet.take_off(self.settings.altitude_m, self.settings.startup_timeout_s)
        except FleetError as error:
            self.check_children()
            raise OnlineError(str(error)) from None
        return fleet

    def close(self) -> None:
        for child in reversed(self.children):  # the vehicle first, the plant last
            child.stop()
        self.children = []
        if self.link is not None:
            self.link.close()
            self.link = None


class StackEnvironment:
    """``TrackingEnvironment`` on a live vehicle hovering under ``link``, stepped in real time:
    ``step`` sends one offset and returns the telemetry of the next tick. ``prepare`` fixes the
    hover point (the stream's anchor) before the reference is built around it; ``reset``
    starts the stream."""

    def __init__(
        self,
        link: FleetLink,
        vehicle_id: int,
        step_s: float,
        cable_length_m: float,
        settings: OnlineSettings | None = None,
        check_alive: Callable[[], None] | None = None,
    ) -> None:
        if not (math.isfinite(step_s) and 0.005 <= step_s <= 1.0):
            raise ValueError(f"step_s must be in [0.005, 1] s online, got {step_s}")
        self.link = link
        self.vehicle_id = vehicle_id
        self.step_s = step_s
        self.cable_length_m = cable_length_m
        self.settings = settings or OnlineSettings()
        self.hover_ned_m: tuple[float, float, float] = (math.nan, math.nan, math.nan)
        self._publish = link.offset_publisher(vehicle_id)
        self._check_alive = check_alive
        self._offset_ned_m = np.zeros(3)
        self._seq = 0
        self._next_tick = 0.0
        self._last: TelemetryRecord | None = None
        self._load_velocity = np.zeros(3)
        self.late_steps = 0  # ticks the ground station missed by more than a step
        self.repeated_samples = 0  # steps that saw no new telemetry sample
        self.steps = 0
        self.counters_at_start: dict[str, int] = {}  # the vehicle's, when the stream started

    def prepare(self) -> tuple[float, float, float]:
        """Hover ``settle_s`` (the load comes to rest), then return the hover point: the
        setpoint the vehicle holds, which becomes the stream's anchor."""
        time.sleep(self.settings.settle_s)
        reference = self._latest_telemetry().telemetry.reference_position_ned_m
        if not all(math.isfinite(v) for v in reference):
            raise OnlineError(f"vehicle {self.vehicle_id} is not holding a setpoint")
        self.hover_ned_m = (float(reference[0]), float(reference[1]), float(reference[2]))
        return self.hover_ned_m

    def reset(self) -> Observation:
        """Start the offset stream (anchored at the vehicle's hover point) at offset zero."""
        plan = OffsetStreamPlan(
            f"lspi-{int(time.time())}", self.settings.max_offset_m, self.settings.stale_after_s
        )
        status = self.link.status(self.vehicle_id)
        self.counters_at_start = dict(status.counters) if status is not None else {}
        reply = self.link.send(self.vehicle_id, Command(CommandKind.START_OFFSETS, offsets=plan))
        if not reply.accepted:
            raise OnlineError(f"vehicle {self.vehicle_id} rejected start_offsets: {reply.reason}")
        self._offset_ned_m = np.zeros(3)
        self._seq = 0
        self._last = self._latest_telemetry()
        self._load_velocity = np.zeros(3)
        self._next_tick = time.monotonic() + self.step_s
        return self._observation(self._last)

    def step(self, velocity_ne_m_s: np.ndarray, acceleration_ne_m_s2: np.ndarray) -> Observation:
        dt = self.step_s
        velocity = np.array([velocity_ne_m_s[0], velocity_ne_m_s[1], 0.0])
        acceleration = np.array([acceleration_ne_m_s2[0], acceleration_ne_m_s2[1], 0.0])
        # The position offset is the integral of the velocity setpoint, so the vehicle's
        # position loop agrees with the velocity it is told to fly.
        self._offset_ned_m = self._offset_ned_m + velocity * dt
        self._seq += 1
        self._publish(
            SetpointOffset(
                self._seq,
                time.time(),
                _vector(self._offset_ned_m),
                _vector(velocity),
                _vector(acceleration),
            ).encode()
        )
        now = time.monotonic()
        if now > self._next_tick + dt:
            self.late_steps += 1
            self._next_tick = now  # overran: do not burst to catch up
        else:
            time.sleep(max(0.0, self._next_tick - now))
        self._next_tick += dt
        self.steps += 1
        record = self._next_sample()
        self._update_load_velocity(record)
        self._last = record
        if self.steps % 25 == 0:
            self._check_vehicle()
        return self._observation(record)

    def stop(self) -> None:
        """End the stream (the vehicle hovers where it is) and wait for the status that
        reports it, with the stream's final counts."""
        reply = self.link.send(self.vehicle_id, Command(CommandKind.HOLD), timeout_s=3.0)
        if not reply.accepted:
            return  # a vehicle that is gone or no longer flying has no stream to end
        deadline = time.monotonic() + 1.5
        while time.monotonic() < deadline:
            status = self.link.status(self.vehicle_id)
            if status is not None and status.offsets.startswith(("ended", "stale")):
                return
            time.sleep(0.02)

    # -- helpers --------------------------------------------------------------------------

    def _latest_telemetry(self) -> TelemetryRecord:
        """The newest telemetry with a live load, no older than ``telemetry_timeout_s``."""
        timeout = self.settings.telemetry_timeout_s
        deadline = time.monotonic() + timeout
        while True:
            record = self.link.latest(self.vehicle_id)
            if (
                record is not None
                and record.telemetry.load_valid
                and time.time() - record.arrival_unix_s < timeout
            ):
                return record
            if time.monotonic() > deadline:
                if self._check_alive is not None:
                    self._check_alive()
                raise OnlineError(
                    f"no telemetry with the load from vehicle {self.vehicle_id} for {timeout} s"
                )
            time.sleep(0.002)

    def _next_sample(self) -> TelemetryRecord:
        """The newest telemetry; if it is the one the last step saw, wait up to half a step
        for the next (vehicle and ground station tick at the same rate, not in phase)."""
        deadline = time.monotonic() + 0.5 * self.step_s
        while True:
            record = self._latest_telemetry()
            if self._last is None or record.telemetry.seq != self._last.telemetry.seq:
                return record
            if time.monotonic() > deadline:
                self.repeated_samples += 1
                return record
            time.sleep(0.001)

    def _update_load_velocity(self, record: TelemetryRecord) -> None:
        last = self._last
        if last is None:
            return
        dt = record.telemetry.sample_unix_s - last.telemetry.sample_unix_s
        if dt > 1e-4:
            moved = np.subtract(
                record.telemetry.load_position_ned_m, last.telemetry.load_position_ned_m
            )
            self._load_velocity = moved / dt

    def _check_vehicle(self) -> None:
        status = self.link.status(self.vehicle_id)
        if status is not None and status.mode != VehicleMode.TRACKING:
            raise OnlineError(
                f"vehicle {self.vehicle_id} left the offset stream: {status.mode.name} "
                f"({status.reason}; {status.offsets})"
            )

    def _observation(self, record: TelemetryRecord) -> Observation:
        t = record.telemetry
        return Observation(
            t.sample_unix_s,
            np.array(t.position_ned_m),
            np.array(t.velocity_ned_m_s),
            np.array(t.load_position_ned_m),
            self._load_velocity.copy(),
        )


def _vector(values: np.ndarray) -> tuple[float, float, float]:
    return (float(values[0]), float(values[1]), float(values[2]))

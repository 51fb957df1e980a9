"""A world of N simulated vehicles, each behind its own PX4-SITL-like MAVLink endpoint, run in
(scaled) real time.

The plant runs in one arena NED frame whose origin is the home position; vehicle i starts on
the ground ``spacing_m * i`` east of it (or on the shared payload's ring). What each vehicle
reports over MAVLink is in its own local frame (``Frames``): by default that frame starts at
its spawn point, as PX4's EKF2 starts it where the vehicle booted; with ``Frames.SHARED`` every
vehicle reports in the arena frame, like motion capture. The event log and the stats stay in
the arena frame.
"""

from __future__ import annotations

import math
import selectors
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim_link.autopilot.controller import ControllerGains
from sim_link.autopilot.laws import ControllerKind, LawGains
from sim_link.autopilot.payload_fleet import PayloadFleet
from sim_link.autopilot.px4 import AutopilotParams, Px4Autopilot
from sim_link.autopilot.vehicle_sim import SimulatedVehicle
from sim_link.faults import FaultController, FaultyEndpoint, parse_fault
from sim_link.mavlink_endpoint import Frames, Home
from sim_link.physics.params import FixedLoad, Load, LoadKind, SlungLoad, _vector3, preset
from sim_link.physics.shared_payload import SharedPayload, ring_positions_ned_m

MAX_VEHICLES = 16


@dataclass(frozen=True)
class WorldConfig:
    """Everything ``python -m sim_link`` can be told. Ports follow PX4 SITL for instance i."""

    vehicles: int = 1
    speed: float = 1.0
    preset: str = "hummingbird"
    load: LoadKind = LoadKind.SLUNG
    load_mass_kg: float = 0.1
    cable_length_m: float = 0.6
    fixed_load_position_frd_m: tuple[float, float, float] = (0.0, 0.0, 0.05)
    cog_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    home: Home = field(default_factory=Home)
    spacing_m: float = 2.0
    frames: Frames = Frames.PER_VEHICLE  # where each vehicle's local NED frame starts
    dt_s: float = 0.001
    tick_s: float = 0.004
    bind_host: str = "0.0.0.0"
    remote_host: str = "127.0.0.1"
    offboard_remote_port_base: int = 14540
    offboard_local_port_base: int = 14580
    gcs_local_port_base: int = 18570
    gcs_remote_port: int = 14550
    duration_s: float | None = None
    autopilot: AutopilotParams = field(default_factory=AutopilotParams)
    gains: ControllerGains = field(default_factory=ControllerGains)
    controller: ControllerKind = ControllerKind.CASCADE  # flight-control law of every vehicle
    law_gains: LawGains | None = None  # gains of a non-cascade law (its defaults when None)
    mavlink_signing_key: bytes | None = None  # MAVLink 2 signing on every link (32 bytes)
    faults: tuple[str, ...] = ()  # fault SPECs (sim_link.faults), @t= in simulated seconds
    fault_port: int | None = None  # UDP port on 127.0.0.1 for live fault SPECs
    events_path: Path | None = None  # JSON-lines log of faults, mode changes and poses
    # One payload carried by every vehicle on its own cable (load must then be NONE); the
    # vehicles start on a ring of this radius around home, the payload on the ground below.
    shared_payload: SharedPayload | None = None
    payload_ring_radius_m: float = 0.85

    def __post_init__(self) -> None:
        if not 1 <= self.vehicles <= MAX_VEHICLES:
            raise ValueError(f"vehicles must be 1..{MAX_VEHICLES}, got {self.vehicles}")
        if not (math.isfinite(self.speed) and 0.05 <= self.speed <= 50.0):
            raise ValueError(f"speed must be in [0.05, 50], got {self.speed}")
        preset(self.preset)
        if not isinstance(self.frames, Frames):
            known = ", ".join(f.value for f in Frames)
            raise ValueError(f"frames must be one of {known}; got {self.frames!r}")
        if not isinstance(self.load, LoadKind):
            raise ValueError(f"load must be one of none, fixed, slung; got {self.load!r}")
        _vector3("cog_offset_m", self.cog_offset_m)
        if not isinstance(self.controller, ControllerKind):
            known = ", ".join(k.value for k in ControllerKind)
            raise ValueError(f"controller must be one of {known}; got {self.controller!r}")
        if self.law_gains is not None:
            expected = self.controller.default_gains()
            if expected is None or type(self.law_gains) is not type(expected):
                raise ValueError(
                    f"law_gains: {type(self.law_gains).__name__} do not fit controller "
                    f"{self.controller.value}"
                )
        self.make_load()  # raises ValueError naming the load field
        if self.shared_payload is not None:
            if self.load != LoadKind.NONE:
                raise ValueError("a shared payload replaces the vehicles' own loads: use load none")
            radius = self.payload_ring_radius_m
            if not (math.isfinite(radius) and 0.3 <= radius <= 10.0):
                raise ValueError(f"payload_ring_radius_m must be in [0.3, 10], got {radius}")
            if self.vehicles > 1 and self.shared_payload.cable_length_m < 1.1 * radius:
                raise ValueError(
                    f"shared payload cable_length_m ({self.shared_payload.cable_length_m}) must be "
                    f">= 1.1 x payload_ring_radius_m ({radius}) to lift the payload"
                )
        for text in self.faults:
            spec = parse_fault(text)  # FaultError (a ValueError) names the field
            if not spec.kind.in_plant:
                raise ValueError(f"fault {text!r}: {spec.kind.value} is a launcher fault")
            if not 1 <= (spec.vehicle_id or 0) <= self.vehicles:
                raise ValueError(f"fault {text!r}: vehicle must be 1..{self.vehicles}")
        steps = self.tick_s / self.dt_s
        if abs(steps - round(steps)) > 1e-9 or round(steps) < 1:
            raise ValueError(
                f"tick_s ({self.tick_s}) must be a whole multiple of dt_s ({self.dt_s})"
            )
        for name in (
            "offboard_remote_port_base",
            "offboard_local_port_base",
            "gcs_local_port_base",
        ):
            base = getattr(self, name)
            if not 1 <= base <= 65535 - self.vehicles:
                raise ValueError(f"{name} must be in 1..{65535 - self.vehicles}, got {base}")
        if not 1 <= self.gcs_remote_port <= 65535:
            raise ValueError(f"gcs_remote_port must be in 1..65535, got {self.gcs_remote_port}")
        if not (math.isfinite(self.spacing_m) and self.spacing_m >= 0.0):
            raise ValueError(f"spacing_m must be >= 0, got {self.spacing_m}")
        if self.duration_s is not None and not (
            math.isfinite(self.duration_s) and self.duration_s > 0
        ):
            raise ValueError(f"duration_s must be > 0, got {self.duration_s}")

    def make_load(self) -> Load | None:
        if self.load == LoadKind.SLUNG:
            return SlungLoad(self.load_mass_kg, self.cable_length_m)
        if self.load == LoadKind.FIXED:
            return FixedLoad(self.load_mass_kg, self.fixed_load_position_frd_m)
        return None


class World:
    """The N-vehicle simulation and its MAVLink endpoints. Use as a context manager."""

    def __init__(self, config: WorldConfig) -> None:
        self.config = config
        self.t_s = 0.0
        self.overruns = 0
        self.endpoints: list[FaultyEndpoint] = []
        self.faults: FaultController | None = None
        self._steps_per_tick = round(config.tick_s / config.dt_s)
        self.fleet: PayloadFleet | None = None
        payload = config.shared_payload
        if payload is not None:
            starts = ring_positions_ned_m(config.vehicles, config.payload_ring_radius_m)
        else:
            starts = np.array([(0.0, config.spacing_m * i, 0.0) for i in range(config.vehicles)])
        try:
            for i in range(config.vehicles):
                autopilot = Px4Autopilot(_vehicle(config, starts[i]), config.autopilot)
                self.endpoints.append(
                    FaultyEndpoint(
                        i,
                        autopilot,
                        config.home,
                        bind_host=config.bind_host,
                        remote_host=config.remote_host,
                        offboard_local_port=config.offboard_local_port_base + i,
                        offboard_remote_port=config.offboard_remote_port_base + i,
                        gcs_local_port=config.gcs_local_port_base + i,
                        gcs_remote_port=config.gcs_remote_port,
                        signing_key=config.mavlink_signing_key,
                        frames=config.frames,
                    )
                )
            if payload is not None:
                self.fleet = PayloadFleet(
                    [endpoint.autopilot.vehicle for endpoint in self.endpoints], payload
                )
                for endpoint in self.endpoints:
                    endpoint.shared_payload = payload
            self.faults = FaultController(
                self.endpoints,
                tuple(parse_fault(text) for text in config.faults),
                config.fault_port,
                config.events_path,
            )
        except BaseException:
            self.close()
            raise
        self._selector = selectors.DefaultSelector()
        for endpoint in self.endpoints:
            for sock in endpoint.sockets():
                self._selector.register(sock, selectors.EVENT_READ, endpoint)
        if self.faults.sock is not None:
            self._selector.register(self.faults.sock, selectors.EVENT_READ, None)

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        selector = getattr(self, "_selector", None)
        if selector is not None:
            selector.close()
        for endpoint in self.endpoints:
            endpoint.close()
        if self.faults is not None:
            self.faults.close()

    def tick(self) -> None:
        """Advance the whole world by one tick of simulated time and publish telemetry."""
        for endpoint in self.endpoints:
            endpoint.autopilot.update(self.t_s)
        if self.fleet is not None:
            self.fleet.advance(self._steps_per_tick)
            self.fleet.cable_samples()
        else:
            for endpoint in self.endpoints:
                endpoint.autopilot.vehicle.advance(self._steps_per_tick)
        self.t_s += self.config.tick_s
        for endpoint in self.endpoints:
            endpoint.publish(self.t_s)
        if self.faults is not None:
            self.faults.tick(self.t_s)

    def service_sockets(self, timeout_s: float) -> None:
        for key, _ in self._selector.select(max(0.0, timeout_s)):
            endpoint: FaultyEndpoint | None = key.data
            if endpoint is None:
                if self.faults is not None:
                    self.faults.service(self.t_s)
                continue
            endpoint.receive(key.fileobj, self.t_s)  # type: ignore[arg-type]

    def run(self, stop: threading.Event) -> None:
        """Run in scaled real time until ``stop`` is set or the configured duration ends."""
        speed = self.config.speed
        wall_start = time.monotonic()
        sim_start = self.t_s
        while not stop.is_set():
            if self.config.duration_s is not None and self.t_s >= self.config.duration_s:
                break
            self.tick()
            target = wall_start + (self.t_s - sim_start) / speed
            while True:
                now = time.monotonic()
                remaining = target - now
                if remaining <= 0.0:
                    break
                # Delayed datagrams (link faults) go out on time, not at the next tick.
                due = min(e.next_due_s() for e in self.endpoints)
                self.service_sockets(min(remaining, max(0.0, due - now)))
                for endpoint in self.endpoints:
                    endpoint.pump(self.t_s)
            self.service_sockets(0.0)
            if time.monotonic() - target > 0.25:
                # Fell behind (machine busy): resynchronize rather than sprint to catch up.
                self.overruns += 1
                wall_start = time.monotonic()
                sim_start = self.t_s

    def stats(self) -> dict[str, object]:
        vehicles = []
        for endpoint in self.endpoints:
            links = {link.name: vars(link.stats).copy() for link in endpoint.links}
            vehicles.append(
                {
                    "id": endpoint.system_id,
                    "links": links,
                    "counters": dict(endpoint.autopilot.counters),
                    "setpoint_timing": endpoint.setpoint_timing(),
                }
            )
        faults: dict[str, object] = {}
        if self.faults is not None and (self.faults.applied or self.faults.link_stats()):
            faults = {"applied": self.faults.applied, "link": self.faults.link_stats()}
        payload: dict[str, object] = {}
        if self.fleet is not None:
            body = self.fleet.body
            payload = {
                "position_ned_m": [round(float(v), 3) for v in body.position_ned_m],
                "tensions_n": [round(float(v), 3) for v in body.tensions_n],
            }
        return {
            "t_s": round(self.t_s, 3),
            "overruns": self.overruns,
            "vehicles": vehicles,
            **({"faults": faults} if faults else {}),
            **({"shared_payload": payload} if payload else {}),
        }


def _vehicle(config: WorldConfig, start_ned_m: np.ndarray) -> SimulatedVehicle:
    payload = config.shared_payload
    vehicle = SimulatedVehicle(
        preset(config.preset),
        config.make_load(),
        config.cog_offset_m,
        config.gains,
        config.dt_s,
        controller=config.controller,
        law_gains=config.law_gains,
        carried_mass_kg=0.0 if payload is None else payload.mass_kg / config.vehicles,
    )
    vehicle.reset([float(v) for v in start_ned_m])
    return vehicle


def warm_up(config: WorldConfig) -> float:
    """Compile (or load from numba's cache) every kernel the world's tick runs, on a scratch
    plant with no sockets, so the first real tick keeps time and a client that is already
    looking for the autopilot is not left waiting. Returns the seconds it took."""
    started = time.monotonic()
    vehicles = [_vehicle(config, np.zeros(3)) for _ in range(max(1, min(config.vehicles, 2)))]
    autopilot = Px4Autopilot(vehicles[0], config.autopilot)
    autopilot.update(0.0)
    steps = round(config.tick_s / config.dt_s)
    if config.shared_payload is not None:
        fleet = PayloadFleet(vehicles, config.shared_payload)
        fleet.advance(steps)
        fleet.cable_samples()
    else:
        vehicles[0].advance(steps)
    return time.monotonic() - started


def main(config: WorldConfig) -> None:
    """Run the world until SIGINT/SIGTERM (or ``config.duration_s``), then close every socket."""
    stop = threading.Event()

    def request_stop(signum: int, _frame: object) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        print(
            "sim_link: preparing the plant (the first run compiles it)", file=sys.stderr, flush=True
        )
        prepared_s = warm_up(config)
        with World(config) as world:
            ports = ", ".join(
                f"vehicle {e.system_id}: "
                + ", ".join(
                    f"{link.name} udp {link.sock.getsockname()[1]}->{link.remote[1]}"
                    for link in e.links
                )
                for e in world.endpoints
            )
            signing = ", MAVLink signing on" if config.mavlink_signing_key else ""
            payload = config.shared_payload
            load = (
                f"shared payload {payload.mass_kg:g} kg on {payload.cable_length_m:g} m cables"
                if payload is not None
                else config.load.value
            )
            print(
                f"sim_link: {config.vehicles} vehicle(s), load {load}, "
                f"controller {config.controller.value}, {config.frames.value} frames, "
                f"speed x{config.speed}{signing}; {ports}"
                f"; ready after {prepared_s:.1f} s",
                file=sys.stderr,
                flush=True,
            )
            world.run(stop)
            if world.faults is not None:
                world.faults.events.write("stop", world.t_s, stats=world.stats())
            print(
                f"sim_link: stopped at t={world.t_s:.2f} s; {world.stats()}",
                file=sys.stderr,
                flush=True,
            )
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

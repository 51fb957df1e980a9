"""The ground station's Zenoh side: presence (liveliness token and heartbeat), telemetry and
status from every vehicle, and commands as request/reply with timeouts.

Telemetry callbacks run on Zenoh's threads: they decode, append to a bounded buffer and return.
Nothing here blocks inside a callback.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from vehicle.interface import (
    Command,
    CommandReply,
    Heartbeat,
    Keys,
    MessageError,
    Status,
    Telemetry,
    describe_zenoh_open_error,
)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class GroundZenohSettings:
    """By default the ground station listens where vehicles connect (tcp/127.0.0.1:7447)."""

    config_file: Path | None = None
    listen: Sequence[str] = ("tcp/127.0.0.1:7447",)
    connect: Sequence[str] = ()

    def build(self) -> zenoh.Config:
        if self.config_file is not None:
            return zenoh.Config.from_file(str(self.config_file))
        config = zenoh.Config()
        config.insert_json5("mode", '"peer"')
        config.insert_json5("scouting/multicast/enabled", "false")
        if self.listen:
            config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        if self.connect:
            config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        return config


@dataclass
class TelemetryRecord:
    telemetry: Telemetry
    arrival_unix_s: float


@dataclass
class VehicleView:
    vehicle_id: int
    alive: bool = False
    status: Status | None = None
    latest: TelemetryRecord | None = None
    history: deque[TelemetryRecord] = field(default_factory=lambda: deque(maxlen=200_000))


class FleetLink:
    """One ground-station Zenoh session. Use as a context manager."""

    def __init__(
        self,
        keys: Keys | None = None,
        settings: GroundZenohSettings | None = None,
        *,
        heartbeat_hz: float = 5.0,
        on_telemetry: Callable[[TelemetryRecord], None] | None = None,
        keep_history: bool = True,
    ) -> None:
        self.keys = keys or Keys()
        self.vehicles: dict[int, VehicleView] = {}
        self.bad_messages = 0
        self._misattributed_keys: set[str] = set()
        self._lock = threading.Lock()
        self._on_telemetry = on_telemetry
        self._keep_history = keep_history
        try:
            self._session = zenoh.open((settings or GroundZenohSettings()).build())
        except zenoh.ZError as error:
            raise RuntimeError(describe_zenoh_open_error(str(error), "--zenoh-listen")) from None
        self._stop = threading.Event()
        self._heartbeat_period_s = 1.0 / heartbeat_hz
        try:
            self._token = self._session.liveliness().declare_token(self.keys.groundstation_alive)
            self._heartbeat = self._session.declare_publisher(self.keys.groundstation_heartbeat)
            self._telemetry_sub = self._session.declare_subscriber(
                self.keys.telemetry(), self._telemetry_sample
            )
            self._status_sub = self._session.declare_subscriber(
                self.keys.status(), self._status_sample
            )
            self._alive_sub = self._session.liveliness().declare_subscriber(
                self.keys.alive(), self._alive_sample, history=True
            )
        except BaseException:
            self._session.close()
            raise
        self._heartbeat_thread = threading.Thread(
            target=self._beat, name="gs-heartbeat", daemon=True
        )
        self._heartbeat_thread.start()

    def __enter__(self) -> FleetLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        self._heartbeat_thread.join(timeout=2.0)
        if not self._session.is_closed():
            self._session.close()

    def pause_heartbeat(self, paused: bool) -> None:
        """Stop (or resume) the heartbeat while keeping the session: a silent ground station."""
        self._paused = paused

    _paused = False

    def _beat(self) -> None:
        sequence = 0
        while not self._stop.wait(self._heartbeat_period_s):
            if self._paused:
                continue
            sequence += 1
            try:
                self._heartbeat.put(Heartbeat(time.time(), sequence).encode())
            except Exception:  # session closing under us
                return

    def _view(self, vehicle_id: int) -> VehicleView:
        view = self.vehicles.get(vehicle_id)
        if view is None:
            view = self.vehicles[vehicle_id] = VehicleView(vehicle_id)
        return view

    # Zenoh threads.
    def _telemetry_sample(self, sample: zenoh.Sample) -> None:
        arrival = time.time()
        try:
            telemetry = Telemetry.decode(sample.payload.to_bytes())
        except MessageError:
            self.bad_messages += 1
            return
        if not self._from_its_key(sample, telemetry.vehicle_id, "telemetry"):
            return
        record = TelemetryRecord(telemetry, arrival)
        with self._lock:
            view = self._view(telemetry.vehicle_id)
            view.latest = record
            if self._keep_history:
                view.history.append(record)
        if self._on_telemetry is not None:
            self._on_telemetry(record)

    def _status_sample(self, sample: zenoh.Sample) -> None:
        try:
            status = Status.decode(sample.payload.to_bytes())
        except MessageError:
            self.bad_messages += 1
            return
        if not self._from_its_key(sample, status.vehicle_id, "status"):
            return
        with self._lock:
            self._view(status.vehicle_id).status = status

    def _from_its_key(self, sample: zenoh.Sample, vehicle_id: int, what: str) -> bool:
        """A message counts only for the vehicle whose key it came on: one vehicle cannot
        speak for another."""
        key = str(sample.key_expr)
        if self.keys.vehicle_id_of(key) == vehicle_id:
            return True
        self.bad_messages += 1
        if key not in self._misattributed_keys:
            self._misattributed_keys.add(key)
            log.warning(
                "%s on %s claims vehicle_id %d: dropped (and every such one)", what, key, vehicle_id
            )
        return False

    def _alive_sample(self, sample: zenoh.Sample) -> None:
        vehicle_id = self.keys.vehicle_id_of(str(sample.key_expr))
        if vehicle_id is None:
            return
        with self._lock:
            self._view(vehicle_id).alive = sample.kind == zenoh.SampleKind.PUT

    # Callers.
    def alive_vehicles(self) -> list[int]:
        with self._lock:
            return sorted(v.vehicle_id for v in self.vehicles.values() if v.alive)

    def status(self, vehicle_id: int) -> Status | None:
        with self._lock:
            view = self.vehicles.get(vehicle_id)
            return view.status if view else None

    def latest(self, vehicle_id: int) -> TelemetryRecord | None:
        with self._lock:
            view = self.vehicles.get(vehicle_id)
            return view.latest if view else None

    def history(self, vehicle_id: int) -> list[TelemetryRecord]:
        with self._lock:
            view = self.vehicles.get(vehicle_id)
            return list(view.history) if view else []

    def telemetry_publisher(self, vehicle_id: int) -> Callable[[bytes], None]:
        """A publisher on a vehicle's telemetry key (a virtual consensus leader speaks as one)."""
        publisher = self._session.declare_publisher(
            self.keys.telemetry(vehicle_id),
            congestion_control=zenoh.CongestionControl.DROP,
            express=True,
        )
        return publisher.put

    def offset_publisher(self, vehicle_id: int) -> Callable[[bytes], None]:
        """A publisher on a vehicle's offset key (streamed per-step setpoints)."""
        publisher = self._session.declare_publisher(
            self.keys.offset(vehicle_id),
            congestion_control=zenoh.CongestionControl.DROP,
            express=True,
        )
        return publisher.put

    def send(self, vehicle_id: int, command: Command, timeout_s: float = 10.0) -> CommandReply:
        return self.send_raw(vehicle_id, command.encode(), timeout_s)

    def send_raw(self, vehicle_id: int, payload: bytes, timeout_s: float = 10.0) -> CommandReply:
        """Send a command payload; the reply, or a rejection saying nobody answered."""
        sent = time.monotonic()
        replies = self._session.get(
            self.keys.command(vehicle_id), payload=payload, timeout=timeout_s
        )
        for reply in replies:
            if reply.ok is None:
                return CommandReply(False, f"error reply: {reply.err}", "")
            try:
                return CommandReply.decode(reply.ok.payload.to_bytes())
            except MessageError as error:
                return CommandReply(False, f"malformed reply: {error}", "")
        waited = time.monotonic() - sent
        if waited < 0.9 * timeout_s:
            # Zenoh ends a query at once when no queryable matches: nobody is there.
            return CommandReply(
                False, f"vehicle {vehicle_id} is not reachable (no vehicle process answers)", ""
            )
        return CommandReply(False, f"no reply from vehicle {vehicle_id} within {timeout_s} s", "")

"""The vehicle's Zenoh side: telemetry and status publishers, the command queryable, its
liveliness token, and the ground-station watch.

Zenoh callbacks run on Zenoh's own threads, so they only record a timestamp; commands are
pulled from the queryable's channel by the vehicle's event loop (``poll_commands``) and
answered from there.
"""

from __future__ import annotations

import contextlib
import json
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from vehicle.interface import Heartbeat, Keys, MessageError, describe_zenoh_open_error


@dataclass(frozen=True)
class ZenohSettings:
    """A JSON5 config file wins; otherwise peer mode with explicit endpoints and no multicast
    scouting (deterministic on a lab network and in tests)."""

    config_file: Path | None = None
    connect: Sequence[str] = ("tcp/127.0.0.1:7447",)
    listen: Sequence[str] = ()

    def build(self) -> zenoh.Config:
        if self.config_file is not None:
            try:
                return zenoh.Config.from_file(str(self.config_file))
            except Exception as error:  # zenoh raises its own error type
                raise ValueError(f"zenoh config {self.config_file}: {error}") from error
        config = zenoh.Config()
        config.insert_json5("mode", '"peer"')
        config.insert_json5("scouting/multicast/enabled", "false")
        if self.connect:
            config.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        if self.listen:
            config.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        return config


@dataclass
class GroundStationWatch:
    """Last signs of life from the ground station; written from Zenoh threads."""

    alive: bool = False
    last_traffic_monotonic_s: float = -1e9
    heartbeats: int = 0
    bad_heartbeats: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def traffic(self) -> None:
        with self._lock:
            self.last_traffic_monotonic_s = time.monotonic()

    def silent_for(self, now_monotonic_s: float) -> float:
        with self._lock:
            return now_monotonic_s - self.last_traffic_monotonic_s


class VehicleBridge:
    """Zenoh session of one vehicle process. Use as a context manager."""

    def __init__(self, vehicle_id: int, keys: Keys, settings: ZenohSettings) -> None:
        self.vehicle_id = vehicle_id
        self.keys = keys
        self.watch = GroundStationWatch()
        self._neighbours: list[zenoh.Subscriber[None]] = []
        self._offsets: zenoh.Subscriber[None] | None = None
        try:
            self._session = zenoh.open(settings.build())
        except zenoh.ZError as error:
            raise RuntimeError(describe_zenoh_open_error(str(error), "--zenoh-listen")) from None
        try:
            self._telemetry = self._session.declare_publisher(
                keys.telemetry(vehicle_id),
                congestion_control=zenoh.CongestionControl.DROP,
                express=True,
            )
            self._status = self._session.declare_publisher(keys.status(vehicle_id))
            self._commands = self._session.declare_queryable(keys.command(vehicle_id))
            self._token = self._session.liveliness().declare_token(keys.alive(vehicle_id))
            self._gs_alive = self._session.liveliness().declare_subscriber(
                keys.groundstation_alive, self._on_groundstation_liveliness, history=True
            )
            self._gs_heartbeat = self._session.declare_subscriber(
                keys.groundstation_heartbeat, self._on_heartbeat
            )
        except BaseException:
            self._session.close()
            raise

    def __enter__(self) -> VehicleBridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._session.is_closed():
            return
        self.follow_telemetry([], None)
        self.follow_offsets(None)
        for entity in (
            self._token,
            self._gs_alive,
            self._gs_heartbeat,
            self._commands,
            self._status,
            self._telemetry,
        ):
            # Already gone with the session, perhaps; closing must not fail.
            with contextlib.suppress(Exception):
                entity.undeclare()
        try:
            self._session.close()
        except zenoh.ZError as error:
            # On a cut or stalled link the close can time out: the session is gone either way,
            # and the vehicle's shutdown must not turn into a failure for it.
            print(
                f"vehicle {self.vehicle_id}: Zenoh session closed uncleanly: {error}",
                file=sys.stderr,
                flush=True,
            )

    # Zenoh threads: record and return at once.
    def _on_groundstation_liveliness(self, sample: zenoh.Sample) -> None:
        self.watch.alive = sample.kind == zenoh.SampleKind.PUT
        self.watch.traffic()

    def _on_heartbeat(self, sample: zenoh.Sample) -> None:
        try:
            Heartbeat.decode(sample.payload.to_bytes())
        except MessageError:
            self.watch.bad_heartbeats += 1
            return
        self.watch.heartbeats += 1
        self.watch.traffic()

    # Event-loop side.
    def publish_telemetry(self, payload: bytes) -> None:
        self._telemetry.put(payload)

    def publish_status(self, payload: bytes) -> None:
        self._status.put(payload)

    def follow_telemetry(
        self, vehicle_ids: Sequence[int], on_sample: Callable[[zenoh.Sample], None] | None
    ) -> None:
        """Subscribe to these vehicles' telemetry (consensus neighbours), replacing any earlier
        subscription; ``on_sample`` runs on Zenoh's threads and must return at once."""
        for subscriber in self._neighbours:
            with contextlib.suppress(Exception):
                subscriber.undeclare()
        self._neighbours = []
        if on_sample is None:
            return
        for vehicle_id in vehicle_ids:
            self._neighbours.append(
                self._session.declare_subscriber(self.keys.telemetry(vehicle_id), on_sample)
            )

    def follow_offsets(self, on_sample: Callable[[zenoh.Sample], None] | None) -> None:
        """Subscribe to this vehicle's offset key (replacing any earlier subscription; None
        ends it); ``on_sample`` runs on Zenoh's threads and must return at once."""
        if self._offsets is not None:
            with contextlib.suppress(Exception):
                self._offsets.undeclare()
            self._offsets = None
        if on_sample is not None:
            self._offsets = self._session.declare_subscriber(
                self.keys.offset(self.vehicle_id), on_sample
            )

    def poll_commands(self, limit: int = 16) -> list[zenoh.Query]:
        """Queries waiting in the queryable's channel (never blocks)."""
        queries = []
        for _ in range(limit):
            query = self._commands.try_recv()
            if query is None:
                break
            queries.append(query)
        if queries:
            self.watch.traffic()
        return queries

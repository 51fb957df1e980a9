"""Fault injection in the plant: MAVLink link faults, motor failures, CoG jumps and wind gusts.

Fault SPEC grammar (``python -m sim_link --fault SPEC`` and ``loadlift sitl --fault SPEC``)::

    SPEC   := KIND [":" ARGS] ["@t=" SECONDS]
    ARGS   := KEY "=" VALUE ("," KEY "=" VALUE)*

    link:vehicle=N[,loss=PCT][,latency_ms=MS][,jitter_ms=MS][,duplicate=PCT][,corrupt=PCT]
         [,seed=S]        offboard-link faults of vehicle N, both directions; all zero clears
    motor:vehicle=N,index=I[,off=1|0]   motor I (0-3) off (PX4 "failure motor off") or back on
    cog:vehicle=N,x_m=X,y_m=Y,z_m=Z    the CoG jumps to (X, Y, Z) body FRD [m] (slipping battery)
    gust:vehicle=N,north_n=F,east_n=F,down_n=F[,duration_s=S]   a force at the body origin
                                                  (NED, N) for S seconds (default 1 s)
    kill:groundstation | kill:vehicle=N | restart:vehicle=N      process faults (launcher only)
    kill:plant | restart:plant[,down_s=S]   sim_link killed; restarted (killed first if it
                 runs, then down S seconds, default 4, as a reboot is): a fresh plant on the
                 same ports, every vehicle disarmed on the ground

``@t=`` is simulated seconds since the plant started for ``python -m sim_link``, and seconds
since the first vehicle armed for ``loadlift sitl``; without it a fault applies at once.

Link faults act on the datagrams of a vehicle's offboard link, the one the vehicle process
uses: each datagram is dropped with probability ``loss``, otherwise delayed by ``latency_ms``
plus a uniform ``+-jitter_ms`` (so jittered datagrams can reorder, as with netem), duplicated
with probability ``duplicate`` and has one random bit flipped with probability ``corrupt``.
Delays are wall-clock time, as a network's are.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import json
import math
import random
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum
from pathlib import Path
from typing import IO, Any

from sim_link.mavlink_endpoint import VehicleEndpoint
from sim_link.physics import dynamics as dyn


class FaultError(ValueError):
    """A fault SPEC that does not parse or is out of range; the message names the field."""


class FaultKind(Enum):
    LINK = "link"
    MOTOR = "motor"
    COG = "cog"
    GUST = "gust"
    KILL = "kill"
    RESTART = "restart"

    @property
    def in_plant(self) -> bool:
        return self in (FaultKind.LINK, FaultKind.MOTOR, FaultKind.COG, FaultKind.GUST)


# Per kind: allowed keys with their (low, high) range; required keys.
_KEYS: dict[FaultKind, dict[str, tuple[float, float]]] = {
    FaultKind.LINK: {
        "vehicle": (1, 16),
        "loss": (0.0, 100.0),
        "latency_ms": (0.0, 10_000.0),
        "jitter_ms": (0.0, 10_000.0),
        "duplicate": (0.0, 100.0),
        "corrupt": (0.0, 100.0),
        "seed": (0, 2**31),
    },
    FaultKind.MOTOR: {"vehicle": (1, 16), "index": (0, 3), "off": (0, 1)},
    FaultKind.COG: {
        "vehicle": (1, 16),
        "x_m": (-0.5, 0.5),
        "y_m": (-0.5, 0.5),
        "z_m": (-0.5, 0.5),
    },
    FaultKind.GUST: {
        "vehicle": (1, 16),
        "north_n": (-50.0, 50.0),
        "east_n": (-50.0, 50.0),
        "down_n": (-50.0, 50.0),
        "duration_s": (0.001, 600.0),
    },
    FaultKind.KILL: {"vehicle": (1, 16)},
    FaultKind.RESTART: {"vehicle": (1, 16), "down_s": (0.0, 600.0)},
}
_REQUIRED: dict[FaultKind, tuple[str, ...]] = {
    FaultKind.LINK: ("vehicle",),
    FaultKind.MOTOR: ("vehicle", "index"),
    FaultKind.COG: ("vehicle",),
    FaultKind.GUST: ("vehicle",),
    FaultKind.KILL: (),
    FaultKind.RESTART: (),
}
# Process targets written as a bare word (``kill:groundstation``, ``restart:plant``).
_PROCESS_TARGETS = {FaultKind.KILL: ("groundstation", "plant"), FaultKind.RESTART: ("plant",)}
_INTEGER_KEYS = {"vehicle", "index", "off", "seed"}


@dataclass(frozen=True)
class FaultSpec:
    """One parsed fault. ``target`` is "groundstation" or "plant" for a process fault on
    them (``kill:groundstation``, ``restart:plant``), else "vehicle"."""

    kind: FaultKind
    values: dict[str, float] = field(default_factory=dict)
    at_s: float | None = None
    target: str = "vehicle"
    text: str = ""

    @property
    def vehicle_id(self) -> int | None:
        value = self.values.get("vehicle")
        return None if value is None else int(value)

    def get(self, key: str, default: float = 0.0) -> float:
        return self.values.get(key, default)

    def without_time(self) -> str:
        return self.text.split("@", 1)[0]


def parse_fault(text: str) -> FaultSpec:
    """Parse one SPEC (grammar in the module docstring); raises FaultError naming the field."""
    source = text.strip()
    body, at_s = source, None
    if "@" in source:
        body, when = source.split("@", 1)
        if not when.startswith("t="):
            raise FaultError(f"fault {text!r}: time must be written @t=SECONDS, got @{when}")
        at_s = _number(text, "t", when[2:])
        if not 0.0 <= at_s <= 86_400.0:
            raise FaultError(f"fault {text!r}: t must be in [0, 86400] s, got {at_s}")
    name, _, args = body.partition(":")
    try:
        kind = FaultKind(name.strip())
    except ValueError:
        known = ", ".join(k.value for k in FaultKind)
        raise FaultError(f"fault {text!r}: kind must be one of {known}, got {name!r}") from None
    values: dict[str, float] = {}
    target = "vehicle"
    allowed = _KEYS[kind]
    for item in filter(None, (part.strip() for part in args.split(","))):
        if item in _PROCESS_TARGETS.get(kind, ()):
            target = item
            continue
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep:
            if kind in _PROCESS_TARGETS:
                words = " or ".join(_PROCESS_TARGETS[kind])
                raise FaultError(
                    f"fault {text!r}: {kind.value} takes {words} or vehicle=N, got {item!r}"
                )
            raise FaultError(f"fault {text!r}: expected KEY=VALUE, got {item!r}")
        if key not in allowed:
            keys = ", ".join(sorted(allowed))
            raise FaultError(f"fault {text!r}: {kind.value} takes {keys}; unknown key {key!r}")
        if key in values:
            raise FaultError(f"fault {text!r}: {key} given twice")
        value = _number(text, key, raw)
        low, high = allowed[key]
        if not low <= value <= high:
            raise FaultError(f"fault {text!r}: {key} must be in [{low:g}, {high:g}], got {raw}")
        if key in _INTEGER_KEYS and value != int(value):
            raise FaultError(f"fault {text!r}: {key} must be a whole number, got {raw}")
        values[key] = value
    if kind in _PROCESS_TARGETS:
        words = " or ".join(_PROCESS_TARGETS[kind])
        if target == "vehicle" and "vehicle" not in values:
            raise FaultError(f"fault {text!r}: {kind.value} needs {words} or vehicle=N")
        extra = set(values) - ({"down_s"} if target == "plant" else set())
        if target != "vehicle" and extra:
            raise FaultError(f"fault {text!r}: {kind.value}:{target} takes no other keys")
        if target == "vehicle" and "down_s" in values:
            raise FaultError(f"fault {text!r}: down_s is for restart:plant only")
    for key in _REQUIRED[kind]:
        if key not in values:
            raise FaultError(f"fault {text!r}: {kind.value} needs {key}=")
    return FaultSpec(kind, values, at_s, target, source)


def _number(text: str, key: str, raw: str) -> float:
    try:
        value = float(raw)
    except ValueError:
        raise FaultError(f"fault {text!r}: {key} must be a number, got {raw!r}") from None
    if not math.isfinite(value):
        raise FaultError(f"fault {text!r}: {key} must be finite, got {raw!r}")
    return value


# --- link faults -------------------------------------------------------------------------------


@dataclass
class LinkFaultStats:
    datagrams: int = 0
    dropped: int = 0
    duplicated: int = 0
    corrupted: int = 0
    delayed: int = 0


@dataclass
class LinkFaultModel:
    """What happens to each datagram of one link (both directions)."""

    loss: float = 0.0  # probability, 0-1
    latency_s: float = 0.0
    jitter_s: float = 0.0
    duplicate: float = 0.0
    corrupt: float = 0.0
    seed: int = 0
    stats: LinkFaultStats = field(default_factory=LinkFaultStats)

    def __post_init__(self) -> None:
        self._rng = random.Random(self.seed)

    @classmethod
    def from_spec(cls, spec: FaultSpec) -> LinkFaultModel:
        return cls(
            loss=spec.get("loss") / 100.0,
            latency_s=spec.get("latency_ms") / 1000.0,
            jitter_s=spec.get("jitter_ms") / 1000.0,
            duplicate=spec.get("duplicate") / 100.0,
            corrupt=spec.get("corrupt") / 100.0,
            seed=int(spec.get("seed")),
        )

    @property
    def active(self) -> bool:
        return any((self.loss, self.latency_s, self.jitter_s, self.duplicate, self.corrupt))

    def deliveries(self, data: bytes) -> list[tuple[float, bytes]]:
        """(delay_s, payload) for each copy of ``data`` that gets through."""
        self.stats.datagrams += 1
        rng = self._rng
        if rng.random() < self.loss:
            self.stats.dropped += 1
            return []
        copies = 1
        if rng.random() < self.duplicate:
            copies = 2
            self.stats.duplicated += 1
        out = []
        for _ in range(copies):
            payload = data
            if payload and rng.random() < self.corrupt:
                flipped = bytearray(payload)
                bit = rng.randrange(8 * len(flipped))
                flipped[bit // 8] ^= 1 << (bit % 8)
                payload = bytes(flipped)
                self.stats.corrupted += 1
            delay = self.latency_s
            if self.jitter_s > 0.0:
                delay += rng.uniform(-self.jitter_s, self.jitter_s)
            delay = max(0.0, delay)
            if delay > 0.0:
                self.stats.delayed += 1
            out.append((delay, payload))
        return out


class FaultyEndpoint(VehicleEndpoint):
    """A vehicle endpoint whose offboard link can lose, delay, duplicate and corrupt datagrams.

    Without a fault model it behaves exactly like ``VehicleEndpoint``. Delayed datagrams wait
    in a queue that ``pump`` releases (the world calls it every tick and while it waits)."""

    def __init__(self, *args: Any, monotonic: Callable[[], float] = time.monotonic, **kw: Any):
        super().__init__(*args, **kw)
        self.link_faults: LinkFaultModel | None = None
        self._monotonic = monotonic
        self._queue: list[tuple[float, int, str, Any, bytes, tuple[str, int]]] = []
        self._order = itertools.count()

    def set_link_faults(self, model: LinkFaultModel | None) -> None:
        self.link_faults = model if model is not None and model.active else None

    def _faulty(self, link: Any) -> LinkFaultModel | None:
        return self.link_faults if link.name == "offboard" else None

    def _handle_datagram(
        self, link: Any, data: bytes, address: tuple[str, int], t_s: float
    ) -> None:
        model = self._faulty(link)
        if model is None:
            super()._handle_datagram(link, data, address, t_s)
            return
        for delay, payload in model.deliveries(data):
            if delay <= 0.0:
                super()._handle_datagram(link, payload, address, t_s)
            else:
                self._enqueue(delay, "in", link, payload, address)

    def _flush(self, link: Any) -> None:
        model = self._faulty(link)
        if model is None:
            super()._flush(link)
            return
        chunks = list(self._out.chunks)
        self._out.chunks.clear()
        for chunk in chunks:
            for delay, payload in model.deliveries(chunk):
                if delay <= 0.0:
                    self._sendto(link, payload, link.remote)
                else:
                    self._enqueue(delay, "out", link, payload, link.remote)

    def _enqueue(
        self, delay: float, direction: str, link: Any, data: bytes, address: tuple[str, int]
    ) -> None:
        due = self._monotonic() + delay
        heapq.heappush(self._queue, (due, next(self._order), direction, link, data, address))

    def _sendto(self, link: Any, data: bytes, address: tuple[str, int]) -> None:
        try:
            link.sock.sendto(data, address)
            link.stats.sent += 1
        except OSError:
            link.stats.send_errors += 1

    def next_due_s(self) -> float:
        """Monotonic time of the next delayed datagram (inf when none waits)."""
        return self._queue[0][0] if self._queue else math.inf

    def pump(self, t_s: float) -> None:
        """Deliver every delayed datagram that is due."""
        now = self._monotonic()
        while self._queue and self._queue[0][0] <= now:
            _, _, direction, link, data, address = heapq.heappop(self._queue)
            if direction == "in":
                super()._handle_datagram(link, data, address, t_s)
            else:
                self._sendto(link, data, address)


# --- plant faults -------------------------------------------------------------------------


def set_motor_failed(endpoint: VehicleEndpoint, index: int, failed: bool) -> None:
    """Motor ``index`` (0-3) off or back on; the flight controller is not told."""
    if not 0 <= index <= 3:
        raise FaultError(f"motor index must be 0-3, got {index}")
    endpoint.autopilot.vehicle.plant.param_vector[dyn.P_MOTOR_FAILED + index] = (
        1.0 if failed else 0.0
    )


def set_external_force(endpoint: VehicleEndpoint, force_ned_n: tuple[float, float, float]) -> None:
    endpoint.autopilot.vehicle.plant.param_vector[dyn.P_EXT_FORCE : dyn.P_EXT_FORCE + 3] = (
        force_ned_n
    )


class EventLog:
    """JSON lines of what happened in the plant (faults, flight-mode changes, poses), for the
    launcher's fault summary. Every line carries ``unix_s`` (wall) and ``t_s`` (simulated)."""

    def __init__(self, path: Path | None) -> None:
        self._file: IO[str] | None = path.open("w", buffering=1) if path is not None else None

    def write(self, event: str, t_s: float, **fields: Any) -> None:
        if self._file is None:
            return
        record = {"event": event, "unix_s": round(time.time(), 4), "t_s": round(t_s, 4), **fields}
        self._file.write(json.dumps(record) + "\n")

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


POSE_PERIOD_S = 0.05  # 20 Hz poses in the event log: enough for hold drift and landing


class FaultController:
    """Applies scheduled and live faults to a world's endpoints and logs what the plant does.

    Live faults arrive as UDP datagrams on 127.0.0.1:``port`` (one SPEC each, without
    ``@t=``); the controller answers each with ``ok`` or ``error: ...``."""

    def __init__(
        self,
        endpoints: list[FaultyEndpoint],
        schedule: tuple[FaultSpec, ...] = (),
        port: int | None = None,
        events_path: Path | None = None,
    ) -> None:
        self.endpoints = endpoints
        self.pending = sorted(schedule, key=lambda s: s.at_s or 0.0)
        for spec in self.pending:
            self._check(spec)
        self.applied: list[dict[str, Any]] = []
        self.events = EventLog(events_path)
        self._gusts_end: dict[int, float] = {}
        self._link_models: dict[int, list[LinkFaultModel]] = {}
        self._last_pose_t = -math.inf
        self._last_modes: dict[int, tuple[str, bool, str, bool]] = {}
        self.sock: socket.socket | None = None
        if port is not None:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            try:
                sock.bind(("127.0.0.1", port))
            except OSError as error:
                sock.close()
                raise OSError(f"cannot bind fault port 127.0.0.1:{port}: {error}") from error
            sock.setblocking(False)
            self.sock = sock

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
        self.events.close()

    def _check(self, spec: FaultSpec) -> None:
        if not spec.kind.in_plant:
            raise FaultError(f"fault {spec.text!r}: {spec.kind.value} faults are the launcher's")
        vehicle = spec.vehicle_id or 0
        if not 1 <= vehicle <= len(self.endpoints):
            raise FaultError(
                f"fault {spec.text!r}: vehicle must be 1..{len(self.endpoints)}, got {vehicle}"
            )

    def apply(self, spec: FaultSpec, t_s: float) -> None:
        self._check(spec)
        endpoint = self.endpoints[int(spec.vehicle_id or 1) - 1]
        if spec.kind == FaultKind.LINK:
            model = LinkFaultModel.from_spec(spec)
            endpoint.set_link_faults(model)
            self._link_models.setdefault(endpoint.system_id, []).append(model)
        elif spec.kind == FaultKind.MOTOR:
            failed = spec.get("off", 1.0) > 0.5
            set_motor_failed(endpoint, int(spec.get("index")), failed)
        elif spec.kind == FaultKind.COG:
            endpoint.autopilot.vehicle.set_cog_offset(
                (spec.get("x_m"), spec.get("y_m"), spec.get("z_m"))
            )
        elif spec.kind == FaultKind.GUST:
            set_external_force(
                endpoint, (spec.get("north_n"), spec.get("east_n"), spec.get("down_n"))
            )
            self._gusts_end[endpoint.system_id] = t_s + spec.get("duration_s", 1.0)
        self.applied.append({"spec": spec.text, "t_s": round(t_s, 4), "unix_s": time.time()})
        self.events.write("fault", t_s, spec=spec.without_time(), vehicle=endpoint.system_id)

    def service(self, t_s: float) -> None:
        """Read live fault requests from the control socket."""
        if self.sock is None:
            return
        while True:
            try:
                data, address = self.sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            try:
                spec = parse_fault(data.decode("utf-8", errors="replace"))
                if spec.at_s is not None:
                    raise FaultError(f"fault {spec.text!r}: live faults apply at once; drop @t=")
                self.apply(spec, t_s)
                reply = b"ok"
            except FaultError as error:
                reply = f"error: {error}".encode()
            with contextlib.suppress(OSError):
                self.sock.sendto(reply, address)

    def tick(self, t_s: float) -> None:
        """Apply due scheduled faults, end gusts, deliver delayed datagrams, log the plant."""
        while self.pending and (self.pending[0].at_s or 0.0) <= t_s:
            self.apply(self.pending.pop(0), t_s)
        for system_id, end in list(self._gusts_end.items()):
            if t_s >= end:
                set_external_force(self.endpoints[system_id - 1], (0.0, 0.0, 0.0))
                del self._gusts_end[system_id]
                self.events.write("gust_end", t_s, vehicle=system_id)
        for endpoint in self.endpoints:
            endpoint.pump(t_s)
        self._log_plant(t_s)

    def _log_plant(self, t_s: float) -> None:
        pose_due = t_s - self._last_pose_t >= POSE_PERIOD_S
        if pose_due:
            self._last_pose_t = t_s
        for endpoint in self.endpoints:
            ap = endpoint.autopilot
            mode = (ap.mode.name, ap.armed, ap.landed_state.name, ap.failsafe)
            if self._last_modes.get(endpoint.system_id) != mode:
                self._last_modes[endpoint.system_id] = mode
                self.events.write(
                    "mode",
                    t_s,
                    vehicle=endpoint.system_id,
                    mode=mode[0],
                    armed=mode[1],
                    landed=mode[2],
                    failsafe=mode[3],
                )
            if pose_due:
                x = ap.vehicle.state_vector
                self.events.write(
                    "pose",
                    t_s,
                    vehicle=endpoint.system_id,
                    position_ned_m=[round(float(v), 4) for v in x[dyn.PX : dyn.PX + 3]],
                    velocity_ned_m_s=[round(float(v), 4) for v in x[dyn.VX : dyn.VX + 3]],
                )

    def link_stats(self) -> dict[int, dict[str, int]]:
        """Per vehicle: datagrams seen, dropped, duplicated, corrupted, delayed by link faults
        (totals over every link fault it had)."""
        out: dict[int, dict[str, int]] = {}
        for system_id, models in self._link_models.items():
            total = LinkFaultStats()
            for model in models:
                for name, value in vars(model.stats).items():
                    setattr(total, name, getattr(total, name) + value)
            out[system_id] = dict(vars(total))
        return out

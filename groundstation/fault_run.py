"""``loadlift sitl --fault SPEC``: inject faults during a run and report what happened.

The SPEC grammar is sim_link's (``sim_link.faults``); ``@t=`` counts from the moment the first
vehicle arms (the plant's event log says when), so a time lands at the same point of the
mission however long the processes took to start. Plant faults (link, motor, cog, gust) go to
sim_link's fault port; process faults are the launcher's: ``kill:groundstation``,
``kill:vehicle=N`` and ``kill:plant`` SIGKILL the process group (a crash, no clean shutdown),
``restart:vehicle=N`` starts that vehicle process again, ``restart:plant`` starts a fresh
sim_link on the same ports (killing the running one first and keeping it down ``down_s``, 4 s
by default: a crash and a reboot). A fresh plant
has every vehicle disarmed on the ground; its event log is a new file that the report reads
after the first.

What happened comes from two witnesses that no fault can silence: sim_link's event log (true
flight modes and 20 Hz poses of the plant) and a passive Zenoh observer (no liveliness token,
no heartbeat, so it cannot stand in for the ground station) that the vehicles also connect to
and that records their status transitions and telemetry.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from groundstation.processes import Child
from sim_link.faults import FaultKind, FaultSpec, parse_fault
from vehicle.interface import Keys, MessageError, Status, Telemetry

# A restarted plant stays down this long (s) by default: a PX4 reboot takes seconds, longer
# than MAVSDK's 3 s without a HEARTBEAT, so the vehicle sees its autopilot go.
RESTART_DOWN_S = 4.0
SETTLE_TIMEOUT_S = 90.0  # after the ground station is gone: wait this long for every landing


@dataclass
class AppliedFault:
    spec: FaultSpec
    applied_unix_s: float | None = None
    result: str = "pending"


@dataclass
class VehicleTransition:
    unix_s: float
    vehicle_id: int
    mode: str
    failsafe: str
    reason: str


class Observer:
    """A passive Zenoh peer: vehicle status transitions and telemetry sample times."""

    def __init__(self, keys: Keys, listen: str) -> None:
        config = zenoh.Config()
        config.insert_json5("mode", '"peer"')
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("listen/endpoints", json.dumps([listen]))
        self._lock = threading.Lock()
        self.transitions: list[VehicleTransition] = []
        self.telemetry_times: dict[int, list[float]] = {}
        self._last: dict[int, tuple[str, str]] = {}
        self._session = zenoh.open(config)
        self._subs = [
            self._session.declare_subscriber(keys.status(), self._on_status),
            self._session.declare_subscriber(keys.telemetry(), self._on_telemetry),
        ]

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        if not self._session.is_closed():
            # A peer on a stalled link can hold the close past Zenoh's timeout; a witness must
            # not turn that into a failed run.
            with contextlib.suppress(zenoh.ZError):
                self._session.close()

    # Zenoh threads: decode, record, return.
    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            status = Status.decode(sample.payload.to_bytes())
        except MessageError:
            return
        key = (status.mode.name, status.failsafe)
        with self._lock:
            if self._last.get(status.vehicle_id) != key:
                self._last[status.vehicle_id] = key
                self.transitions.append(
                    VehicleTransition(time.time(), status.vehicle_id, key[0], key[1], status.reason)
                )

    def _on_telemetry(self, sample: zenoh.Sample) -> None:
        try:
            telemetry = Telemetry.decode(sample.payload.to_bytes())
        except MessageError:
            return
        with self._lock:
            self.telemetry_times.setdefault(telemetry.vehicle_id, []).append(
                telemetry.sample_unix_s
            )

    def snapshot(self) -> tuple[list[VehicleTransition], dict[int, list[float]]]:
        with self._lock:
            return list(self.transitions), {k: list(v) for k, v in self.telemetry_times.items()}


@dataclass
class PlantLog:
    """sim_link's event log, read incrementally; after a plant restart, one file per plant
    process (``add``), read in order. Each event carries ``plant_start`` (0: the first)."""

    path: Path
    events: list[dict[str, Any]] = field(default_factory=list)
    _paths: list[Path] = field(default_factory=list)
    _offsets: dict[Path, int] = field(default_factory=dict)
    _partial: dict[Path, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._paths.append(self.path)

    def add(self, path: Path) -> None:
        """The log of a restarted plant."""
        self.read()
        self._paths.append(path)

    def read(self) -> None:
        for index, path in enumerate(self._paths):
            if not path.exists():
                continue
            with path.open() as handle:
                handle.seek(self._offsets.get(path, 0))
                text = handle.read()
                self._offsets[path] = handle.tell()
            lines = (self._partial.get(path, "") + text).split("\n")
            self._partial[path] = lines.pop()
            for line in lines:
                with contextlib.suppress(json.JSONDecodeError):
                    event = json.loads(line)
                    event["plant_start"] = index
                    self.events.append(event)

    def first_arm_unix_s(self) -> float | None:
        for event in self.events:
            if event["event"] == "mode" and event["armed"]:
                return float(event["unix_s"])
        return None

    def modes(self, vehicle_id: int) -> list[dict[str, Any]]:
        return [e for e in self.events if e["event"] == "mode" and e["vehicle"] == vehicle_id]

    def poses(self, vehicle_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(times, positions NED, velocities NED) of one vehicle's 20 Hz poses."""
        rows = [e for e in self.events if e["event"] == "pose" and e["vehicle"] == vehicle_id]
        times = np.array([e["unix_s"] for e in rows])
        positions = np.array([e["position_ned_m"] for e in rows]).reshape(-1, 3)
        velocities = np.array([e["velocity_ned_m_s"] for e in rows]).reshape(-1, 3)
        return times, positions, velocities

    def settled(self, vehicle_ids: list[int]) -> bool:
        """Every vehicle disarmed on the ground (its latest mode event)."""
        for vehicle_id in vehicle_ids:
            modes = self.modes(vehicle_id)
            if not modes or modes[-1]["armed"] or modes[-1]["landed"] != "ON_GROUND":
                return False
        return True

    def link_stats(self) -> dict[str, Any]:
        for event in reversed(self.events):
            if event["event"] == "stop":
                faults = event["stats"].get("faults", {})
                return {str(k): v for k, v in faults.get("link", {}).items()}
        return {}


class FaultRun:
    """Schedules the faults of one ``loadlift sitl`` run and reports their effects."""

    def __init__(
        self,
        specs: list[FaultSpec],
        vehicle_ids: list[int],
        fault_port: int,
        events_path: Path,
        observer_endpoint: str,
        keys: Keys | None = None,
    ) -> None:
        self.faults = [AppliedFault(spec) for spec in sorted(specs, key=lambda s: s.at_s or 0.0)]
        self.vehicle_ids = vehicle_ids
        self.fault_port = fault_port
        self.plant = PlantLog(events_path)
        self.observer = Observer(keys or Keys(), observer_endpoint)
        self.killed: set[str] = set()
        self._plant_due: tuple[float, Callable[[], tuple[Child, Path]]] | None = None
        self.station_gone_unix_s: float | None = None
        self.anchor_unix_s: float | None = None

    def close(self) -> None:
        self.observer.close()

    @property
    def station_killed(self) -> bool:
        return "groundstation" in self.killed

    def poll(
        self,
        children: dict[str, Child],
        respawn_vehicle: Callable[[int], Child],
        respawn_plant: Callable[[], tuple[Child, Path]] | None = None,
    ) -> None:
        """Read the plant log; apply every fault that is due. ``respawn_plant`` starts a fresh
        sim_link and returns it with the path of its event log."""
        self.plant.read()
        if self._plant_due is not None and time.time() >= self._plant_due[0]:
            respawn, self._plant_due = self._plant_due[1], None
            children["sim_link"], events_path = respawn()
            self.plant.add(events_path)
            self.killed.discard("sim_link")
        if self.anchor_unix_s is None:
            self.anchor_unix_s = self.plant.first_arm_unix_s()
            if self.anchor_unix_s is None:
                return
        for fault in self.faults:
            if fault.applied_unix_s is not None:
                continue
            if time.time() < self.anchor_unix_s + (fault.spec.at_s or 0.0):
                break
            fault.applied_unix_s = time.time()
            fault.result = self._apply(fault.spec, children, respawn_vehicle, respawn_plant)

    def _apply(
        self,
        spec: FaultSpec,
        children: dict[str, Child],
        respawn_vehicle: Callable[[int], Child],
        respawn_plant: Callable[[], tuple[Child, Path]] | None = None,
    ) -> str:
        if spec.kind.in_plant:
            if "sim_link" in self.killed:
                return "error: sim_link is not running"
            return _send_to_plant(self.fault_port, spec.without_time())
        name = {"groundstation": "groundstation", "plant": "sim_link"}.get(
            spec.target, f"vehicle {spec.vehicle_id}"
        )
        if spec.kind == FaultKind.RESTART and spec.target == "plant":
            if respawn_plant is None:
                return "error: this launcher cannot restart the plant"
            child = children.get(name)
            self.killed.add(name)
            if child is not None and child.popen.poll() is None:
                with contextlib.suppress(ProcessLookupError):  # a crash first, then the reboot
                    os.killpg(child.popen.pid, signal.SIGKILL)
                child.popen.wait()
            self._plant_due = (time.time() + spec.get("down_s", RESTART_DOWN_S), respawn_plant)
            return "ok"
        if spec.kind == FaultKind.KILL:
            child = children.get(name)
            if name == "sim_link" and self._plant_due is not None:
                self._plant_due = None  # killed again before its reboot: it stays down
                return "ok"
            if child is None or child.popen.poll() is not None:
                return f"error: {name} is not running"
            self.killed.add(name)
            with contextlib.suppress(ProcessLookupError):
                os.killpg(child.popen.pid, signal.SIGKILL)
            child.popen.wait()
            return "ok"
        if spec.kind == FaultKind.RESTART:
            child = children.get(name)
            if child is not None and child.popen.poll() is None:
                return f"error: {name} is still running; kill it first"
            children[name] = respawn_vehicle(int(spec.vehicle_id or 0))
            self.killed.discard(name)
            return "ok"
        raise AssertionError(spec.kind)

    def finished(self, station: Child) -> bool:
        """The ground station has exited (or was killed): done once every vehicle is down and
        disarmed, or after SETTLE_TIMEOUT_S. Faults still pending then are not applied."""
        now = time.time()
        if self.station_gone_unix_s is None:
            self.station_gone_unix_s = now
        self.plant.read()
        timed_out = now - self.station_gone_unix_s > SETTLE_TIMEOUT_S
        if (self.plant.settled(self.vehicle_ids) and self._reconnected()) or timed_out:
            for fault in self.faults:
                if fault.applied_unix_s is None:
                    fault.result = "not applied: the run ended first"
            return True
        return False

    def _reconnected(self) -> bool:
        """After a plant restart: the fresh plant is up and every vehicle process has said what
        it found there (a status other than the lost link), so the report shows it."""
        restarts = [
            f.applied_unix_s
            for f in self.faults
            if f.spec.kind == FaultKind.RESTART
            and f.spec.target == "plant"
            and f.applied_unix_s is not None
        ]
        if not restarts:
            return True
        if self._plant_due is not None:
            return False
        transitions, _ = self.observer.snapshot()
        for vehicle_id in self.vehicle_ids:
            after = [
                t for t in transitions if t.vehicle_id == vehicle_id and t.unix_s > restarts[-1]
            ]
            if not after or after[-1].mode in ("AUTOPILOT_LOST", "CONNECTING"):
                return False
        return True

    def report(self, recording_path: Path | None) -> dict[str, Any]:
        """The ``faults`` and ``data_lost`` parts of the launcher's summary."""
        self.plant.read()
        transitions, telemetry = self.observer.snapshot()
        anchor = self.anchor_unix_s
        applied = sorted(f.applied_unix_s for f in self.faults if f.applied_unix_s is not None)
        entries = []
        for fault in self.faults:
            entry: dict[str, Any] = {"spec": fault.spec.text, "result": fault.result}
            if fault.applied_unix_s is None or anchor is None:
                entries.append(entry)
                continue
            start = fault.applied_unix_s
            end = min((t for t in applied if t > start), default=math.inf)
            entry["applied_s"] = round(start - anchor, 3)
            if fault.spec.target == "vehicle" and fault.spec.vehicle_id is not None:
                targets = [fault.spec.vehicle_id]
            else:
                targets = list(self.vehicle_ids)
            entry["vehicles"] = {
                str(v): self._vehicle_effects(v, start, end, transitions) for v in targets
            }
            if fault.spec.kind == FaultKind.RESTART and fault.spec.target == "plant":
                entry["fresh_plant"] = self._fresh_plant(start)
            entries.append(entry)
        data_lost: dict[str, Any] = {"mavlink": self.plant.link_stats()}
        cut = next(
            (
                f.applied_unix_s
                for f in self.faults
                if f.spec.kind == FaultKind.KILL and f.spec.target == "groundstation"
            ),
            None,
        )
        if recording_path is not None:
            data_lost["recording"] = recording_check(recording_path, telemetry, cut)
        return {
            "fault_anchor": "first arm",
            "fault_anchor_unix_s": anchor,
            "faults": entries,
            "data_lost": data_lost,
        }

    def _fresh_plant(self, start: float) -> dict[str, Any]:
        """What each vehicle of the plant started at ``start`` did: armed at all, how fast and
        how high it went (a fresh plant is on the ground; nothing may fly it without a new
        start from the ground station)."""
        index = max(
            (e["plant_start"] for e in self.plant.events if e["unix_s"] >= start), default=0
        )
        out: dict[str, Any] = {"plant_start": index}
        for vehicle_id in self.vehicle_ids:
            own = [
                e
                for e in self.plant.events
                if e.get("plant_start") == index and e.get("vehicle") == vehicle_id
            ]
            modes = [e for e in own if e["event"] == "mode"]
            poses = [e for e in own if e["event"] == "pose"]
            out[str(vehicle_id)] = {
                "up_after_s": round(own[0]["unix_s"] - start, 3) if own else None,
                "armed": any(m["armed"] for m in modes),
                "modes": sorted({m["mode"] for m in modes}),
                "max_speed_m_s": round(
                    max((float(np.linalg.norm(p["velocity_ned_m_s"])) for p in poses), default=0.0),
                    3,
                ),
                "max_height_m": round(
                    max((-float(p["position_ned_m"][2]) for p in poses), default=0.0), 3
                ),
            }
        return out

    def _vehicle_effects(
        self, vehicle_id: int, start: float, end: float, transitions: list[VehicleTransition]
    ) -> dict[str, Any]:
        """Plant and vehicle-process transitions after ``start`` (until the next fault), the
        hold's drift and when the vehicle was down and disarmed."""
        events: list[dict[str, Any]] = []
        for mode in self.plant.modes(vehicle_id):
            if start <= mode["unix_s"] < end:
                events.append(
                    {
                        "source": "plant",
                        "mode": mode["mode"],
                        "armed": mode["armed"],
                        "landed": mode["landed"],
                        "failsafe": mode["failsafe"],
                        "after_s": round(mode["unix_s"] - start, 3),
                        **({"plant_start": mode["plant_start"]} if mode["plant_start"] else {}),
                    }
                )
        for t in transitions:
            if t.vehicle_id == vehicle_id and start <= t.unix_s < end:
                events.append(
                    {
                        "source": "vehicle",
                        "mode": t.mode,
                        "failsafe": t.failsafe,
                        "reason": t.reason,
                        "after_s": round(t.unix_s - start, 3),
                    }
                )
        events.sort(key=lambda e: e["after_s"])
        result: dict[str, Any] = {"transitions": events}
        # The hold, landing and disarm of the plant that was flying at the fault; a fresh plant
        # after a restart starts in HOLD, disarmed, on the ground, which is none of these.
        current = max(
            (e["plant_start"] for e in self.plant.events if e["unix_s"] <= start), default=0
        )
        own = [e for e in events if e.get("plant_start", 0) <= current]
        times, positions, velocities = self.plant.poses(vehicle_id)
        if times.size:
            at = int(np.argmin(np.abs(times - start)))
            result["position_at_fault_ned_m"] = [round(float(v), 3) for v in positions[at]]
            result["speed_at_fault_m_s"] = round(float(np.linalg.norm(velocities[at])), 3)
        # The hold: from the first HOLD (vehicle process or plant) to the first landing, which
        # may come after a later fault (a restart, say).
        hold = next((e for e in own if e["mode"] == "HOLD"), None)
        if hold is not None:
            hold_t = start + hold["after_s"]
            landings = [
                m["unix_s"]
                for m in self.plant.modes(vehicle_id)
                if m["mode"] == "LAND" and m["unix_s"] >= hold_t and m["plant_start"] <= current
            ] + [
                t.unix_s
                for t in transitions
                if t.vehicle_id == vehicle_id and t.mode == "LANDING" and t.unix_s >= hold_t
            ]
            land_t = min(landings, default=math.inf)
            land = {"after_s": round(land_t - start, 3)} if math.isfinite(land_t) else None
            window = (times >= hold_t) & (times <= land_t)
            result["hold_after_s"] = hold["after_s"]
            if np.any(window):
                hold_position = positions[np.argmax(window)]
                drift = np.linalg.norm(positions[window] - hold_position, axis=1)
                result["hold_drift_m"] = round(float(drift.max()), 3)
                result["hold_duration_s"] = round(float(min(land_t, times.max()) - hold_t), 3)
            if land is not None:
                result["land_after_s"] = land["after_s"]
        down = next((e for e in own if e["source"] == "plant" and not e["armed"]), None)
        if down is not None:
            result["disarmed_after_s"] = down["after_s"]
        return result


def check_faults(texts: tuple[str, ...] | list[str], vehicle_ids: list[int]) -> list[FaultSpec]:
    """Parse every SPEC and check its vehicle against the mission; ValueError names both."""
    specs = []
    for text in texts:
        spec = parse_fault(text)
        if spec.target == "vehicle" and spec.vehicle_id not in vehicle_ids:
            raise ValueError(
                f"fault {text!r}: vehicle {spec.vehicle_id} is not in the mission "
                f"(vehicles {', '.join(map(str, vehicle_ids))})"
            )
        specs.append(spec)
    return specs


def _send_to_plant(port: int, spec: str) -> str:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(2.0)
        try:
            sock.sendto(spec.encode(), ("127.0.0.1", port))
            return sock.recv(4096).decode(errors="replace")
        except OSError as error:
            return f"error: sim_link did not answer on its fault port: {error}"


def recording_check(
    path: Path, telemetry: dict[int, list[float]], cut_unix_s: float | None
) -> dict[str, Any]:
    """Is the recording readable, and does it hold every telemetry sample the observer saw
    between its first and last recorded sample? After the last one is the tail a kill cut off
    (the file is written in one-second batches)."""
    if not path.exists():
        return {"readable": False, "error": "no recording file"}
    from groundstation.viz.rerun_sink import read_recording

    try:
        contents = read_recording(path)
    except Exception as error:  # a truncated or corrupt file: report it, plainly
        return {"readable": False, "error": str(error)}
    out: dict[str, Any] = {"readable": True, "vehicles": {}}
    limit = cut_unix_s if cut_unix_s is not None else math.inf
    for vehicle_id, sent in sorted(telemetry.items()):
        component = contents.components.get(
            (f"/world/vehicle{vehicle_id}", "Transform3D:translation")
        )
        recorded = (
            np.unique(component.times_ns) / 1e9
            if component is not None and component.times_ns is not None
            else np.array([])
        )
        sent_times = np.unique(np.array(sent))
        before = sent_times[sent_times <= limit]
        entry: dict[str, Any] = {
            "sent_before_cut": int(before.size),
            "recorded": int(recorded.size),
        }
        if recorded.size:
            first, last = float(recorded.min()), float(recorded.max())
            # The ground station joins after the observer: earlier samples it never saw.
            covered = before[(before >= first - 1e-3) & (before <= last + 1e-3)]
            nearest = np.searchsorted(recorded, covered).clip(1, max(1, recorded.size - 1))
            gap = np.minimum(
                np.abs(recorded[np.minimum(nearest, recorded.size - 1)] - covered),
                np.abs(recorded[nearest - 1] - covered),
            )
            entry["missing_before_last_recorded"] = int(np.sum(gap > 1e-3))
            entry["tail_lost"] = int(np.sum(before > last + 1e-3))
            if cut_unix_s is not None:
                entry["tail_lost_s"] = round(cut_unix_s - last, 3)
        else:
            entry["missing_before_last_recorded"] = 0
            entry["tail_lost"] = int(before.size)
        out["vehicles"][str(vehicle_id)] = entry
    return out

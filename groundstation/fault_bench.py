"""Reliability benchmarks: ``loadlift bench fuzz``, ``bench soak`` and ``bench link-faults``.

- ``fuzz --cases N``: the hypothesis fuzzing of the vehicle's input edge (``python -m
  vehicle.fuzz``) and of the plant's MAVLink endpoint (``python -m sim_link.fuzz``), run side by
  side as two processes (70 % / 30 % of the cases), then ``--live-cases`` hostile command
  payloads over real Zenoh to a real vehicle process hovering on sim_link. A crash is an
  exception a property did not expect, or a vehicle process that dies or stops answering; a
  non-finite setpoint sent is one the vehicle side would hand the autopilot, one the plant's
  controller accepted, or one the plant counted on its offboard link during the live stage.
- ``soak``: N vehicles streaming telemetry at R Hz into the ground station's link and a Rerun
  recording for a duration: messages lost on the link (sequence gaps) and in the recording,
  and the memory (RSS) of every process at the start and the end.
- ``link-faults``: the default mission clean and with MAVLink loss and latency on every
  vehicle's offboard link; residual swing and tracking of both.
"""

from __future__ import annotations

import json
import math
import os
import random
import subprocess
import sys
import tempfile
import threading
import time
from array import array
from pathlib import Path
from typing import Any

import numpy as np
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

from groundstation.bench_link import _sim_stats, _wait
from groundstation.link import FleetLink, GroundZenohSettings, TelemetryRecord
from groundstation.processes import (
    REPO_ROOT,
    Child,
    free_tcp_port,
    free_udp_block,
    sim_link_port_args,
    spawn,
    wait_plant_ready,
)
from vehicle.interface import (
    MAGIC,
    SCHEMA_VERSION,
    Command,
    CommandKind,
    Keys,
    MessageType,
    SampledTrajectory,
    VehicleMode,
)


def run_fault_bench(args: Any) -> dict[str, Any]:
    if args.target == "fuzz":
        return bench_fuzz(args.cases, args.live_cases)
    if args.target == "soak":
        return bench_soak(args.vehicles, args.soak_rate_hz, args.soak_s)
    if args.target == "link-faults":
        return bench_link_faults(args.loss, args.latency_ms)
    raise ValueError(f"unknown benchmark {args.target}")


def _progress() -> Progress:
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:.0f}/{task.total:.0f}"),
        TimeElapsedColumn(),
        console=None,
        transient=True,
        redirect_stdout=False,
    )


# --- fuzz -------------------------------------------------------------------------------------


def bench_fuzz(cases: int, live_cases: int = 1000) -> dict[str, Any]:
    if cases < 10:
        raise ValueError(f"--cases must be >= 10, got {cases}")
    if live_cases < 0:
        raise ValueError(f"--live-cases must be >= 0, got {live_cases}")
    vehicle_cases = round(0.7 * cases)
    plant_cases = cases - vehicle_cases
    started = time.perf_counter()
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    workers = {
        "vehicle": subprocess.Popen(
            [sys.executable, "-m", "vehicle.fuzz", "--cases", str(vehicle_cases), "--json"],
            cwd=REPO_ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        ),
        "plant": subprocess.Popen(
            [sys.executable, "-m", "sim_link.fuzz", "--cases", str(plant_cases), "--json"],
            cwd=REPO_ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        ),
    }
    results: dict[str, dict[str, Any]] = {}
    with _progress() as progress:
        task = progress.add_task("fuzzing (vehicle + plant)", total=len(workers))
        for name, worker in workers.items():
            out, err = worker.communicate()
            progress.advance(task)
            try:
                results[name] = json.loads(out.strip().splitlines()[-1])
            except (IndexError, json.JSONDecodeError):
                results[name] = {
                    "cases": 0,
                    "crashes": 1,
                    "nonfinite_setpoints_sent": 0,
                    "crash_examples": [f"{name} fuzzer exited {worker.returncode}: {err[-2000:]}"],
                }
        live = _live_fuzz(live_cases, progress) if live_cases else {"cases": 0}
    total = {
        "benchmark": "fuzz",
        "cases": results["vehicle"]["cases"] + results["plant"]["cases"] + live["cases"],
        "crashes": results["vehicle"]["crashes"]
        + results["plant"]["crashes"]
        + live.get("crashes", 0),
        "nonfinite_setpoints_sent": results["vehicle"]["nonfinite_setpoints_sent"]
        + results["plant"]["nonfinite_setpoints_sent"]
        + live.get("nonfinite_setpoints_sent", 0),
        "wall_s": round(time.perf_counter() - started, 1),
        "vehicle": results["vehicle"],
        "plant": results["plant"],
        "live": live,
        "targets": {"cases": 100_000, "crashes": 0, "nonfinite_setpoints_sent": 0},
    }
    return total


def _hostile_payloads(rng: random.Random, hover_ned_m: np.ndarray) -> bytes:
    """One command payload: mostly well-framed, often broken, sometimes valid."""
    kinds = [k.value for k in CommandKind if k not in (CommandKind.LAND, CommandKind.DISARM)]
    pick = rng.randrange(6)
    hostile_numbers = [math.nan, math.inf, -math.inf, 1e308, -1e308, 0.0, -1.0, 1e9]
    if pick == 0:
        return bytes(rng.randrange(256) for _ in range(rng.randrange(0, 200)))
    if pick == 1:  # a trajectory near the vehicle, with some hostile numbers in it
        n = rng.randrange(2, 40)
        t = np.arange(n) * rng.choice([0.02, 0.1, 0.5])
        position = hover_ned_m + np.cumsum(
            np.random.default_rng(rng.randrange(2**32)).normal(0, 0.02, (n, 3)), axis=0
        )
        body = SampledTrajectory(f"fuzz{rng.randrange(1000)}", t, position).to_json()
        if rng.random() < 0.5:
            rows = body["position_ned_m"]
            rows[rng.randrange(n)][rng.randrange(3)] = rng.choice(hostile_numbers)
        text = json.dumps({"kind": "load_trajectory", "trajectory": body}, allow_nan=True)
        return MAGIC + bytes((SCHEMA_VERSION, int(MessageType.COMMAND))) + text.encode()
    if pick == 2:  # a start at a hostile time, or of an unknown trajectory
        body = {
            "kind": "start_trajectory",
            "trajectory_id": rng.choice(["fuzz1", "nope", "", "x" * 80, 7]),
            "start_unix_s": rng.choice([time.time() + 0.1, *hostile_numbers]),
        }
        text = json.dumps(body, allow_nan=True)
        return MAGIC + bytes((SCHEMA_VERSION, int(MessageType.COMMAND))) + text.encode()
    if pick == 3:  # any kind, hostile fields
        body = {
            "kind": rng.choice([*kinds, "warp", 3, None]),
            "altitude_m": rng.choice([1.5, *hostile_numbers, "high", None]),
        }
        text = json.dumps(body, allow_nan=True)
        return MAGIC + bytes((SCHEMA_VERSION, int(MessageType.COMMAND))) + text.encode()
    valid = Command(CommandKind.HOLD).encode()
    data = bytearray(valid)
    for _ in range(rng.randrange(1, 4)):  # a mutated valid command
        index = rng.randrange(len(data))
        data[index] ^= 1 << rng.randrange(8)
    return bytes(data)


def _live_fuzz(cases: int, progress: Progress) -> dict[str, Any]:
    """Hostile payloads through the real command handler of a real vehicle process."""
    base = free_udp_block(4)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    logs = Path(tempfile.mkdtemp(prefix="loadlift-bench-fuzz-"))
    processes: list[Child] = []
    rng = random.Random(20261213)
    counts: dict[str, Any] = {"cases": 0, "crashes": 0, "no_reply": 0, "accepted": 0, "rejected": 0}
    link = FleetLink(Keys(), GroundZenohSettings(listen=(endpoint,)), keep_history=False)
    try:
        processes.append(spawn("sim_link", ["-m", "sim_link", *sim_link_port_args(base, 1)], logs))
        wait_plant_ready(processes[-1], 600.0)
        processes.append(spawn("vehicle 1", _vehicle_args(1, base, endpoint), logs))
        vehicle = processes[-1]
        task = progress.add_task("live fuzz (vehicle process)", total=cases + 2)
        _wait(lambda: _mode(link, 1) == VehicleMode.IDLE, 120, "the vehicle to connect")
        for command in (Command(CommandKind.ARM), Command(CommandKind.TAKEOFF, altitude_m=1.5)):
            reply = link.send(1, command)
            if not reply.accepted:
                raise RuntimeError(f"vehicle rejected {command.kind.value}: {reply.reason}")
            progress.advance(task)
        _wait(lambda: _mode(link, 1) == VehicleMode.HOVER, 60, "the vehicle to hover")
        record = link.latest(1)
        hover = np.array(record.telemetry.position_ned_m) if record else np.array([0, 0, -1.5])
        for _ in range(cases):
            reply = link.send_raw(1, _hostile_payloads(rng, hover), timeout_s=3.0)
            counts["cases"] += 1
            if reply.reason.startswith("no reply"):
                counts["no_reply"] += 1
            elif reply.accepted:
                counts["accepted"] += 1
            else:
                counts["rejected"] += 1
            progress.advance(task)
            if vehicle.popen.poll() is not None:
                counts["crashes"] += 1
                break
        counts["crashes"] += counts["no_reply"]
        status = link.status(1)
        counts["vehicle_mode_at_end"] = status.mode.name if status else None
        counts["vehicle_rejected_inputs"] = (
            int(status.counters.get("rejected_inputs", 0)) if status else None
        )
        if status is not None and status.mode in (
            VehicleMode.HOVER,
            VehicleMode.TRACKING,
            VehicleMode.HOLD,
        ):
            link.send(1, Command(CommandKind.LAND))
            _wait(lambda: _mode(link, 1) == VehicleMode.IDLE, 60, "the vehicle to land")
    finally:
        link.close()
        for process in reversed(processes):
            process.stop()
    counts["vehicle_exit_code"] = processes[-1].popen.returncode if len(processes) > 1 else None
    stats = _sim_stats(
        processes[0].log_path.read_text().splitlines() if processes[0].log_path else []
    )
    offboard = (stats.get("vehicles") or [{}])[0].get("links", {}).get("offboard", {})
    counts["nonfinite_setpoints_sent"] = int(offboard.get("nonfinite_setpoints", 0))
    counts["plant_rejected_setpoints"] = int(offboard.get("rejected_setpoints", 0))
    counts["plant_accepted_setpoints"] = int(
        (stats.get("vehicles") or [{}])[0].get("counters", {}).get("offboard_setpoints", 0)
    )
    return counts


def _mode(link: FleetLink, vehicle_id: int) -> VehicleMode | None:
    status = link.status(vehicle_id)
    return status.mode if status else None


def _vehicle_args(vehicle_id: int, base: int, endpoint: str, *extra: str) -> list[str]:
    return [
        "-m",
        "vehicle",
        "--id",
        str(vehicle_id),
        "--autopilot",
        f"udpin://0.0.0.0:{base + vehicle_id - 1}",
        "--zenoh-connect",
        endpoint,
        *extra,
    ]


# --- soak -------------------------------------------------------------------------------------


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return round(int(line.split()[1]) / 1024.0, 1)
    except OSError:
        return None
    return None


def bench_soak(
    vehicles: int = 4, rate_hz: float = 100.0, duration_s: float = 600.0
) -> dict[str, Any]:
    """Telemetry from N vehicles (on the ground, streaming) into the link and a recording."""
    if not 1 <= vehicles <= 16:
        raise ValueError(f"vehicles must be 1..16, got {vehicles}")
    if not (math.isfinite(duration_s) and duration_s >= 5.0):
        raise ValueError(f"--soak-s must be >= 5, got {duration_s}")
    from groundstation.viz.rerun_sink import RerunSink, ViewerMode, read_recording

    base = free_udp_block(3 * vehicles + 1)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    logs = Path(tempfile.mkdtemp(prefix="loadlift-bench-soak-"))
    recording = logs / "soak.rrd"
    ids = list(range(1, vehicles + 1))
    measuring = threading.Event()
    # Compact arrays: the bench's own bookkeeping must not be what grows the memory.
    seqs_seen: dict[int, array[int]] = {i: array("Q") for i in ids}
    times_seen: dict[int, array[float]] = {i: array("d") for i in ids}
    lock = threading.Lock()
    sink = RerunSink(recording_path=recording, viewer=ViewerMode.NONE, vehicle_ids=ids)

    def on_telemetry(record: TelemetryRecord) -> None:
        if measuring.is_set():
            telemetry = record.telemetry
            if telemetry.vehicle_id in seqs_seen:
                with lock:
                    seqs_seen[telemetry.vehicle_id].append(telemetry.seq)
                    times_seen[telemetry.vehicle_id].append(telemetry.sample_unix_s)
            sink.log_telemetry(record)

    processes: list[Child] = []
    link = FleetLink(
        Keys(),
        GroundZenohSettings(listen=(endpoint,)),
        on_telemetry=on_telemetry,
        keep_history=False,
    )
    memory: dict[str, dict[str, float | None]] = {}
    try:
        # No load: its message comes at motion-capture rate (50 Hz) and a vehicle publishes a
        # sample only when position and load of the same instant are in, which caps it there.
        sim_args = ["-m", "sim_link", *sim_link_port_args(base, vehicles), "--load", "none"]
        processes.append(spawn("sim_link", sim_args, logs))
        wait_plant_ready(processes[-1], 600.0)
        for i in ids:
            processes.append(
                spawn(
                    f"vehicle {i}",
                    _vehicle_args(i, base, endpoint, "--telemetry-rate-hz", str(rate_hz)),
                    logs,
                )
            )
        _wait(
            lambda: all(_mode(link, i) == VehicleMode.IDLE for i in ids),
            180,
            "every vehicle to connect (IDLE)",
        )
        time.sleep(2.0)  # streams at their rate
        pids = {"groundstation (this process)": os.getpid()} | {
            p.name: p.popen.pid for p in processes
        }
        memory = {name: {"start_mb": _rss_mb(pid)} for name, pid in pids.items()}
        measuring.set()
        started = time.monotonic()
        with _progress() as progress:
            task = progress.add_task(f"soak ({vehicles} x {rate_hz:g} Hz)", total=duration_s)
            while (elapsed := time.monotonic() - started) < duration_s:
                time.sleep(min(1.0, duration_s - elapsed))
                progress.update(task, completed=min(duration_s, time.monotonic() - started))
                for name, pid in pids.items():
                    rss = _rss_mb(pid)
                    if rss is not None:
                        memory[name]["peak_mb"] = max(memory[name].get("peak_mb") or 0.0, rss)
                dead = [p.name for p in processes if p.popen.poll() is not None]
                if dead:
                    raise RuntimeError(f"{', '.join(dead)} exited during the soak")
        measuring.clear()
        for name, pid in pids.items():
            memory[name]["end_mb"] = end = _rss_mb(pid)
            start = memory[name]["start_mb"]
            if start is not None and end is not None:
                memory[name]["growth_mb"] = round(end - start, 1)
    finally:
        link.close()
        sink.close()
        for process in reversed(processes):
            process.stop()
    contents = read_recording(recording)
    per_vehicle = {}
    for i in ids:
        with lock:
            seqs = np.unique(np.frombuffer(seqs_seen[i], dtype=np.uint64).astype(np.int64))
            sent_times = np.unique(np.round(np.frombuffer(times_seen[i]), 4))
        published = int(seqs.max() - seqs.min() + 1) if seqs.size else 0
        component = contents.components.get((f"/world/vehicle{i}", "Transform3D:translation"))
        recorded = (
            np.unique(np.round(component.times_ns / 1e9, 4))
            if component is not None and component.times_ns is not None
            else np.array([])
        )
        per_vehicle[str(i)] = {
            "published": published,
            "received": int(seqs.size),
            "lost_on_link": published - int(seqs.size),
            "recorded": int(recorded.size),
            "lost_in_recording": int(np.sum(~np.isin(sent_times, recorded))),
            "rate_hz": round(seqs.size / duration_s, 1),
        }
    return {
        "benchmark": "soak",
        "vehicles": vehicles,
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "messages_received": sum(v["received"] for v in per_vehicle.values()),
        "messages_lost_on_link": sum(v["lost_on_link"] for v in per_vehicle.values()),
        "messages_lost_in_recording": sum(v["lost_in_recording"] for v in per_vehicle.values()),
        "recording_mb": round(recording.stat().st_size / 1e6, 1),
        "per_vehicle": per_vehicle,
        "memory": memory,
        "targets": {"messages_lost_in_recording": 0, "memory": "flat (end ~ start)"},
    }


# --- link faults ----------------------------------------------------------------------------


def bench_link_faults(
    loss_pct: float, latency_ms: float, mission: str = "default"
) -> dict[str, Any]:
    """The mission clean, then with ``loss_pct`` % loss and ``latency_ms`` on every offboard
    link from the first arm; residual swing of both and their ratio (target <= 2)."""
    fault = f"link:vehicle={{id}},loss={loss_pct:g},latency_ms={latency_ms:g}@t=0"
    # The clean run gets an empty link fault: the same witnesses (event log, observer) as the
    # faulty one, and the plant's setpoint timing of both.
    no_fault = "link:vehicle={id}@t=0"
    runs: dict[str, dict[str, Any]] = {}
    load_average = {"start": round(os.getloadavg()[0], 2)}
    with _progress() as progress:
        task = progress.add_task("missions (clean, faulty)", total=2)
        for name, faults in (("clean", [no_fault.format(id=1)]), ("faulty", [fault.format(id=1)])):
            runs[name] = _sitl_json(mission, faults)
            progress.advance(task)
    load_average["end"] = round(os.getloadavg()[0], 2)

    def vehicle(run: dict[str, Any]) -> dict[str, Any]:
        return (run.get("vehicles") or [{}])[0]

    clean, faulty = vehicle(runs["clean"]), vehicle(runs["faulty"])
    swing_clean = clean.get("residual_swing_deg")
    swing_faulty = faulty.get("residual_swing_deg")
    ratio = (
        round(swing_faulty / swing_clean, 3)
        if isinstance(swing_clean, float) and isinstance(swing_faulty, float) and swing_clean > 0
        else None
    )
    return {
        "benchmark": "link-faults",
        "mission": mission,
        "loss_pct": loss_pct,
        "latency_ms": latency_ms,
        "clean_ok": runs["clean"].get("ok"),
        "faulty_ok": runs["faulty"].get("ok"),
        "residual_swing_deg_clean": swing_clean,
        "residual_swing_deg_faulty": swing_faulty,
        "residual_swing_ratio": ratio,
        "tracking_rms_m_clean": clean.get("tracking_rms_m"),
        "tracking_rms_m_faulty": faulty.get("tracking_rms_m"),
        "mavlink_lost": runs["faulty"].get("data_lost", {}).get("mavlink"),
        "link_latency_ms_faulty": faulty.get("link_latency_ms"),
        "lookahead_ms_faulty": faulty.get("lookahead_ms"),
        # Setpoint arrival at the plant: gaps beyond the loss show a stalled vehicle process
        # (CPU contention), which no link fix can help.
        "setpoint_timing": {name: _setpoint_timing(run) for name, run in runs.items()},
        "load_average_1min": load_average,
        "errors": {k: v.get("error") for k, v in runs.items() if v.get("error")},
        "targets": {"faulty_ok": True, "residual_swing_ratio": 2.0},
    }


def _setpoint_timing(run: dict[str, Any]) -> dict[str, Any] | None:
    """Vehicle 1's setpoint periods at the plant, from its event log's stop record."""
    logs = run.get("logs")
    path = Path(logs) / "plant_events.jsonl" if isinstance(logs, str) else None
    if path is None or not path.exists():
        return None
    for line in reversed(path.read_text().splitlines()):
        try:
            event = json.loads(line)
        except json.JSONDecodeError:
            continue
        if event.get("event") == "stop":
            vehicles = event.get("stats", {}).get("vehicles") or [{}]
            return dict(vehicles[0].get("setpoint_timing") or {}) or None
    return None


def _sitl_json(mission: str, faults: list[str]) -> dict[str, Any]:
    args = [sys.executable, "-m", "groundstation", "sitl", "--mission", mission, "--json"]
    for fault in faults:
        args += ["--fault", fault]
    result = subprocess.run(
        args, cwd=REPO_ROOT, capture_output=True, text=True, timeout=600, check=False
    )
    try:
        return dict(json.loads(result.stdout.strip().splitlines()[-1]))
    except (IndexError, json.JSONDecodeError):
        return {
            "ok": False,
            "error": f"loadlift sitl exited {result.returncode}: {result.stderr[-1000:]}",
        }

"""``loadlift bench link --vehicles N --json``: the whole link, measured.

Starts ``python -m sim_link --vehicles N`` and N ``python -m vehicle`` processes, takes them
all to an offboard hover through the ground station's Zenoh link, and for ``--duration-s``
measures telemetry latency (the autopilot's sample time to arrival at the ground station),
telemetry drops (sequence gaps), and the setpoint period as the plant receives it.
"""

from __future__ import annotations

import ast
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from groundstation.link import FleetLink, GroundZenohSettings, TelemetryRecord
from groundstation.processes import Child, free_tcp_port, free_udp_block, spawn, wait_plant_ready
from vehicle.interface import Command, CommandKind, Keys, VehicleMode


def _wait(predicate: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise RuntimeError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def bench_link(
    vehicles: int = 4, duration_s: float = 20.0, rate_hz: float = 50.0, secure: bool = False
) -> dict[str, Any]:
    """``secure``: Zenoh over mutual TLS with access control, and MAVLink signing (fresh
    credentials from ``loadlift certs``' generator), to measure what they cost."""
    if not 1 <= vehicles <= 16:
        raise ValueError(f"vehicles must be 1..16, got {vehicles}")
    base = free_udp_block(3 * vehicles + 1)
    remote, local, gcs_local, gcs = base, base + vehicles, base + 2 * vehicles, base + 3 * vehicles
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    processes: list[Child] = []
    logs = Path(tempfile.mkdtemp(prefix="loadlift-bench-link-"))
    latencies: dict[int, list[float]] = {i: [] for i in range(1, vehicles + 1)}
    sequences: dict[int, list[int]] = {i: [] for i in range(1, vehicles + 1)}
    measuring = threading.Event()
    zenoh_settings = GroundZenohSettings(listen=(endpoint,))
    sim_security: list[str] = []
    vehicle_zenoh = {i: ["--zenoh-connect", endpoint] for i in range(1, vehicles + 1)}
    if secure:
        from groundstation.security import CertsConfig, write_credentials

        tls = endpoint.replace("tcp/", "tls/")
        written = write_credentials(
            CertsConfig(logs / "credentials", vehicles, listen_endpoint=tls, connect_endpoint=tls)
        )
        zenoh_settings = GroundZenohSettings(
            config_file=Path(written["groundstation"]["zenoh_config"])
        )
        key = written["vehicles"][0]["mavlink_signing_key"]  # sim_link: one key for all
        sim_security = ["--mavlink-signing-key", key]
        for v in written["vehicles"]:
            vehicle_zenoh[v["id"]] = ["--zenoh-config", v["zenoh_config"], *sim_security]

    def on_telemetry(record: TelemetryRecord) -> None:
        if measuring.is_set():
            vehicle_id = record.telemetry.vehicle_id
            if vehicle_id in latencies:
                latencies[vehicle_id].append(record.arrival_unix_s - record.telemetry.sample_unix_s)
                sequences[vehicle_id].append(record.telemetry.seq)

    link = FleetLink(
        Keys(),
        zenoh_settings,
        on_telemetry=on_telemetry,
        keep_history=False,
    )
    try:
        sim = spawn(
            "sim_link",
            [
                "-m",
                "sim_link",
                "--vehicles",
                str(vehicles),
                "--offboard-port-base",
                str(remote),
                "--local-port-base",
                str(local),
                "--gcs-local-port-base",
                str(gcs_local),
                "--gcs-port",
                str(gcs),
                *sim_security,
            ],
            logs,
        )
        processes.append(sim)
        wait_plant_ready(sim, 600.0)
        for i in range(vehicles):
            processes.append(
                spawn(
                    f"vehicle {i + 1}",
                    [
                        "-m",
                        "vehicle",
                        "--id",
                        str(i + 1),
                        "--autopilot",
                        f"udpin://0.0.0.0:{remote + i}",
                        *vehicle_zenoh[i + 1],
                        "--rate-hz",
                        str(rate_hz),
                        "--telemetry-rate-hz",
                        str(rate_hz),
                    ],
                    logs,
                )
            )
        ids = list(range(1, vehicles + 1))

        def all_in(mode: VehicleMode) -> bool:
            return all((s := link.status(i)) is not None and s.mode == mode for i in ids)

        _wait(lambda: all_in(VehicleMode.IDLE), 120, "every vehicle to connect (IDLE)")
        for command in (Command(CommandKind.ARM), Command(CommandKind.TAKEOFF, altitude_m=1.5)):
            for i in ids:
                reply = link.send(i, command)
                if not reply.accepted:
                    raise RuntimeError(f"vehicle {i} rejected {command.kind.value}: {reply.reason}")
        _wait(lambda: all_in(VehicleMode.HOVER), 60, "every vehicle to hover in offboard")
        time.sleep(1.0)
        measuring.set()
        time.sleep(duration_s)
        measuring.clear()
        for i in ids:
            link.send(i, Command(CommandKind.LAND))
        _wait(lambda: all_in(VehicleMode.IDLE), 60, "every vehicle to land")
    finally:
        link.close()
        for process in reversed(processes):
            process.stop()
    sim_log = processes[0].log_path
    sim_stats = _sim_stats(sim_log.read_text().splitlines() if sim_log else [])
    all_latencies_ms = np.concatenate([np.array(v) for v in latencies.values()]) * 1000.0
    received = sum(len(s) for s in sequences.values())
    expected = sum(max(s) - min(s) + 1 for s in sequences.values() if s)
    timings = [v.get("setpoint_timing", {}) for v in sim_stats.get("vehicles", [])]
    return {
        "benchmark": "link",
        "vehicles": vehicles,
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "secure": secure,
        "telemetry_samples": int(received),
        "telemetry_latency_ms_p50": _percentile(all_latencies_ms, 50),
        "telemetry_latency_ms_p99": _percentile(all_latencies_ms, 99),
        "telemetry_latency_ms_max": _percentile(all_latencies_ms, 100),
        "telemetry_drop_fraction": round(1.0 - received / expected, 6) if expected else None,
        "setpoint_period_ms_p50": max(
            (t.get("setpoint_period_ms_p50", 0.0) for t in timings), default=None
        ),
        "setpoint_period_ms_p99": max(
            (t.get("setpoint_period_ms_p99", 0.0) for t in timings), default=None
        ),
        "setpoint_gaps_over_500ms": sum(t.get("setpoint_gaps_over_500ms", 0) for t in timings),
        "sim_overruns": sim_stats.get("overruns"),
        "targets": {
            "telemetry_latency_ms_p50": 3.0,
            "telemetry_latency_ms_p99": 10.0,
            "setpoint_period_ms_p99": 25.0,
            "setpoint_gaps_over_500ms": 0,
            "telemetry_drop_fraction": 0.0,
        },
    }


def _percentile(values: np.ndarray, q: float) -> float | None:
    return round(float(np.percentile(values, q)), 3) if values.size else None


def _sim_stats(lines: list[str]) -> dict[str, Any]:
    for line in reversed(lines):
        marker = "; {"
        if line.startswith("sim_link: stopped at") and marker in line:
            try:
                value = ast.literal_eval(line[line.index(marker) + 2 :])
            except (ValueError, SyntaxError):
                return {}
            return value if isinstance(value, dict) else {}
    return {}

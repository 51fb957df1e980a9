"""``loadlift bench fleet``: the fleet frame measured through the whole stack.

Flies the consensus missions with each vehicle in its own local frame:
- sim_link with per-vehicle frames;
- the same with one shared (motion-capture) frame;
- the shared payload;
- four PX4 SIH instances spawned 2 m apart, when a PX4 build is given.

It reports, per run, the followers' sync error after 3 s (horizontal and vertical), the
minimum separation and how far each local frame's origin landed from its spawn point. For
PX4 SIH it also measures what the frames cannot remove: one SIH instance hovering in its own
Hold mode with no loadlift in the loop, its true drift and its estimate's error against
SIH's ground truth (``px4-listener``).
"""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from groundstation import px4_sitl
from groundstation.bench_report import table, write_report
from groundstation.processes import REPO_ROOT

SPACING_M = 2.0  # sim_link and the SIH launcher lay vehicle i out 2 m * i east
HOVER_RECORD_S = 20.0


def _mission_with_shared_frame(folder: Path) -> Path:
    source = REPO_ROOT / "groundstation" / "config" / "missions" / "consensus.toml"
    path = folder / "consensus-shared-frame.toml"
    text = source.read_text().replace('name = "consensus"', 'name = "consensus-shared-frame"')
    path.write_text(text + '\n[fleet]\nframe = "shared"\n')
    return path


def _sitl(args: list[str], logs: Path) -> dict[str, Any]:
    result = subprocess.run(
        [sys.executable, "-m", "groundstation", "sitl", *args, "--json", "--logs", str(logs)],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=900,
    )
    lines = result.stdout.strip().splitlines()
    try:
        return dict(json.loads(lines[-1]))
    except (IndexError, ValueError):
        return {"ok": False, "error": result.stderr[-500:]}


def _row(case: str, summary: dict[str, Any], line_spawn: bool) -> dict[str, Any]:
    followers = [v for v in summary.get("vehicles", []) if v.get("role") == "follower"]

    def worst(key: str) -> float | None:
        values = [v.get(key) for v in followers]
        finite = [v for v in values if isinstance(v, int | float)]
        return max(finite) if finite and len(finite) == len(values) else None

    origins = summary.get("frame", {}).get("local_origins_ned_m", {}) if line_spawn else {}
    placement = [math.hypot(n, e - SPACING_M * (int(i) - 1)) for i, (n, e, _d) in origins.items()]
    return {
        "case": case,
        "ok": bool(summary.get("ok")),
        "error": summary.get("error"),
        "sync_error_max_after_3s_m": summary.get("sync_error_max_after_3s_m"),
        "sync_horizontal_m": worst("sync_error_max_after_3s_horizontal_m"),
        "sync_vertical_m": worst("sync_error_max_after_3s_vertical_m"),
        "min_separation_m": summary.get("min_separation_m"),
        "payload_residual_vs_cubic": summary.get("payload_residual_vs_cubic"),
        "origin_placement_max_m": round(max(placement), 3) if placement else None,
        "targets": summary.get("targets"),
    }


def _listen(workdir: Path, instance: int, topic: str) -> tuple[float, float] | None:
    """x, y of one sample of a PX4 topic, through the instance's px4-listener."""
    result = subprocess.run(
        [str(workdir / "bin" / "px4-listener"), "--instance", str(instance), topic, "-n", "1"],
        capture_output=True,
        text=True,
        timeout=10,
    )
    values = []
    for axis in "xy":
        match = re.search(rf"^\s+{axis}: (-?[\d.]+)", result.stdout, re.M)
        if match is None:
            return None
        values.append(float(match.group(1)))
    return values[0], values[1]


def sih_hover_drift(px4_dir: Path, folder: Path) -> dict[str, Any]:
    """One SIH instance takes off and holds with its own Hold (loiter); its true position and
    its estimate are sampled for ``HOVER_RECORD_S``."""
    import os

    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    slots = px4_sitl.reserve_instances(1)
    base = slots.base
    workdir = folder / "sih-hover"
    instance = px4_sitl.start_instance(px4_dir, base, workdir, px4_sitl.MODEL_SIH, {})
    try:
        px4_sitl.wait_ready([instance], 120.0)
        link = mavutil.mavlink_connection(
            f"udpin:0.0.0.0:{px4_sitl.OFFBOARD_PORT_BASE + base}",
            source_system=245,
            source_component=190,
        )
        try:
            if link.wait_heartbeat(timeout=10) is None:
                raise RuntimeError("SIH instance sent no heartbeat")
            for command, params in (
                (400, [1.0]),
                (22, [math.nan, 0, 0, math.nan] + [math.nan] * 3),
            ):
                padded = [*params, *([0.0] * (7 - len(params)))]
                link.mav.command_long_send(link.target_system, 1, command, 0, *padded)
                link.recv_match(type="COMMAND_ACK", blocking=True, timeout=2.0)
            time.sleep(10.0)  # the climb: PX4's take-off takes this long to reach its altitude
            truth, error = [], []
            deadline = time.monotonic() + HOVER_RECORD_S
            while time.monotonic() < deadline:
                estimate = _listen(workdir, base, "vehicle_local_position")
                true = _listen(workdir, base, "vehicle_local_position_groundtruth")
                if estimate and true:
                    truth.append(true)
                    error.append(math.dist(estimate, true))
        finally:
            link.close()
    finally:
        instance.stop()
        slots.release()
    if not truth:
        raise RuntimeError("no SIH position samples")
    north = [p[0] for p in truth]
    east = [p[1] for p in truth]
    return {
        "samples": len(truth),
        "true_drift_north_m": round(max(north) - min(north), 3),
        "true_drift_east_m": round(max(east) - min(east), 3),
        "estimate_error_max_m": round(max(error), 3),
    }


def bench_fleet(
    runs: int, px4_dir: Path | None = None, report: Path | None = None
) -> dict[str, Any]:
    px4 = px4_sitl.find_px4_dir(px4_dir) if px4_dir is not None else None
    folder = Path(tempfile.mkdtemp(prefix="loadlift-bench-fleet-"))
    cases: list[tuple[str, list[str]]] = [
        ("sim_link per-vehicle", ["--mission", "consensus", "--vehicles", "4"]),
        ("sim_link shared frame", ["--mission", str(_mission_with_shared_frame(folder))]),
        ("sim_link shared payload", ["--mission", "consensus-payload"]),
    ]
    if px4 is not None:
        cases.append(
            (
                "PX4 SIH",
                ["--autopilot", "px4-sih", "--px4-dir", str(px4), "--mission", "consensus"]
                + ["--vehicles", "4"],
            )
        )
    rows = []
    for case, args in cases:
        for run in range(runs):
            print(f"bench fleet: {case}, run {run + 1}/{runs}", file=sys.stderr, flush=True)
            logs = folder / f"{case.replace(' ', '-')}-{run}"
            rows.append(_row(case, _sitl(args, logs), line_spawn="payload" not in case))
    result: dict[str, Any] = {"runs": rows}
    if px4 is not None:
        print("bench fleet: PX4 SIH hovering alone", file=sys.stderr, flush=True)
        result["sih_hover"] = sih_hover_drift(px4, folder)
    if report is not None:
        _write(report, result, runs)
    return result


def _write(path: Path, result: dict[str, Any], runs: int) -> None:
    header = [
        "case",
        "ok",
        "sync after 3 s (m)",
        "horizontal / vertical (m)",
        "min separation (m)",
        "payload vs cubic",
        "origin placement (m)",
    ]
    rows = [
        [
            r["case"],
            r["ok"],
            r["sync_error_max_after_3s_m"],
            f"{r['sync_horizontal_m']} / {r['sync_vertical_m']}",
            r["min_separation_m"],
            r["payload_residual_vs_cubic"],
            r["origin_placement_max_m"],
        ]
        for r in result["runs"]
    ]
    sections = [("Consensus in the fleet frame", table(header, rows))]
    hover = result.get("sih_hover")
    if hover:
        sections.append(
            (
                "PX4 SIH hovering alone (no loadlift in the loop)",
                table(
                    ["true drift north (m)", "true drift east (m)", "estimate error max (m)"],
                    [
                        [
                            hover["true_drift_north_m"],
                            hover["true_drift_east_m"],
                            hover["estimate_error_max_m"],
                        ]
                    ],
                )
                + f"\n\nOver {HOVER_RECORD_S:g} s of its own Hold, {hover['samples']} samples of "
                "vehicle_local_position against vehicle_local_position_groundtruth.",
            )
        )
    intro = (
        f"`loadlift bench fleet --runs {runs}`: the consensus missions with every vehicle in its "
        "own local frame, placed in the fleet frame through its GPS origin "
        "([fleet-frames.md](../fleet-frames.md)). Sync error: the worst follower's, in the fleet "
        "frame, from 3 s after the start. Origin placement: the largest distance between a "
        "vehicle's local origin in the fleet frame and its spawn point (2 m apart east)."
    )
    write_report(path, "Fleet frames", intro, sections)

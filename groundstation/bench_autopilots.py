"""``loadlift bench autopilots``: sim_link's PX4 stand-in measured against real PX4 firmware
flying the same plant (``sim_link --hil``).

For each backend: the reference maneuver (2 m north in 4 s with the 0.1 kg, 0.6 m load) flown
through the whole stack with the cubic and with the closed-loop DP plan (tracking RMS and
residual swing from ``loadlift sitl --json``), and two offboard step responses flown with
MAVSDK from a 1.5 m hover: 1 m north, then 90 deg of yaw (rise time, overshoot, settling).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from groundstation import px4_sitl
from groundstation.processes import (
    REPO_ROOT,
    free_udp_block,
    sim_link_port_args,
    spawn,
    wait_plant_ready,
)

BACKENDS = ("sim_link", "px4")
METHODS = ("cubic", "dp")
STEP_NORTH_M = 1.0
STEP_YAW_RAD = math.pi / 2
STEP_RECORD_S = 8.0


def _mission_file(method: str, folder: Path) -> Path:
    """The shipped reference mission with its trajectory method replaced."""
    source = REPO_ROOT / "groundstation" / "config" / "missions" / "default.toml"
    lines = []
    for line in source.read_text().splitlines():
        if line.startswith("method ="):
            line = f'method = "{method}"'
        elif line.startswith("name ="):
            line = f'name = "reference-{method}"'
        elif line.startswith("dp_model") and method != "dp":
            continue
        lines.append(line)
    path = folder / f"reference-{method}.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _fly_mission(backend: str, method: str, px4_dir: Path, logs: Path) -> dict[str, Any]:
    mission = _mission_file(method, logs)
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "groundstation",
            "sitl",
            "--mission",
            str(mission),
            "--autopilot",
            backend,
            *(["--px4-dir", str(px4_dir)] if backend == "px4" else []),
            "--json",
            "--logs",
            str(logs / f"{backend}-{method}"),
        ],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    lines = result.stdout.strip().splitlines()
    summary = json.loads(lines[-1]) if lines else {}
    if not summary.get("ok"):
        raise RuntimeError(
            f"{backend} {method}: the mission failed: {summary.get('error', result.stderr[-500:])}"
        )
    (vehicle,) = summary["vehicles"]
    return {
        "tracking_rms_m": vehicle["tracking_rms_m"],
        "tracking_max_m": vehicle["tracking_max_m"],
        "residual_swing_deg": vehicle["residual_swing_deg"],
    }


@contextlib.contextmanager
def _autopilot(backend: str, px4_dir: Path, logs: Path) -> Iterator[str]:
    """A MAVSDK URL of one autopilot flying the plant with the reference load."""
    if backend == "px4":
        with px4_sitl.px4_on_the_plant(px4_dir, logs / "px4-steps") as instances:
            yield instances[0].offboard_url
        return
    base = free_udp_block(4)
    child = spawn("sim_link-steps", ["-m", "sim_link", *sim_link_port_args(base, 1)], logs)
    try:
        wait_plant_ready(child, 120.0)
        yield f"udpin://0.0.0.0:{base}"
    finally:
        child.stop()


def _fly_steps(url: str, logs: Path) -> dict[str, list[list[float]]]:
    """The steps, flown by ``python -m vehicle.step_response`` (MAVSDK is the vehicle side's)."""
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "vehicle.step_response",
            "--autopilot",
            url,
            "--north-m",
            str(STEP_NORTH_M),
            "--yaw-deg",
            str(math.degrees(STEP_YAW_RAD)),
            "--record-s",
            str(STEP_RECORD_S),
        ],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=180,
    )
    (logs / "step_response.log").write_text(result.stderr)
    lines = result.stdout.strip().splitlines()
    if result.returncode != 0 or not lines:
        raise RuntimeError(f"the step flight on {url} failed:\n{result.stderr[-800:]}")
    traces: dict[str, list[list[float]]] = json.loads(lines[-1])
    return traces


def step_metrics(t: np.ndarray, y: np.ndarray, final: float, band: float) -> dict[str, float]:
    """Rise time (10 % to 90 %), overshoot (fraction of the step) and the time after which the
    response stays within ``band`` of ``final`` (inf if it never does)."""
    start = float(y[0])
    span = final - start
    progress = (y - start) / span
    rise_10 = t[np.argmax(progress >= 0.1)] if np.any(progress >= 0.1) else math.inf
    rise_90 = t[np.argmax(progress >= 0.9)] if np.any(progress >= 0.9) else math.inf
    outside = np.nonzero(np.abs(y - final) > band)[0]
    settled = (
        0.0
        if outside.size == 0
        else float(t[outside[-1]])
        if outside[-1] + 1 < t.size
        else math.inf
    )
    return {
        "rise_time_s": round(float(rise_90 - rise_10), 3),
        "overshoot": round(max(0.0, float(np.max(progress)) - 1.0), 3),
        "settling_time_s": round(settled, 3),
    }


def _step_results(traces: dict[str, list[list[float]]]) -> dict[str, Any]:
    north = np.array(traces["north"])
    yaw = np.array(traces["yaw"])
    return {
        "north_step": step_metrics(north[:, 0], north[:, 1], STEP_NORTH_M, 0.05 * STEP_NORTH_M),
        "yaw_step": step_metrics(yaw[:, 0], yaw[:, 2], STEP_YAW_RAD, math.radians(5.0)),
    }


def bench_autopilots(
    px4_dir: Path | None, plot: Path | None = None, report: Path | None = None
) -> dict[str, Any]:
    """Both backends, every measurement; raises ``px4_sitl.Px4Error`` without PX4."""
    directory = px4_sitl.find_px4_dir(px4_dir)
    logs = Path(tempfile.mkdtemp(prefix="loadlift-bench-autopilots-"))
    results: dict[str, Any] = {}
    traces: dict[str, dict[str, list[list[float]]]] = {}
    for backend in BACKENDS:
        missions = {m: _fly_mission(backend, m, directory, logs) for m in METHODS}
        with _autopilot(backend, directory, logs) as url:
            traces[backend] = _fly_steps(url, logs)
        results[backend] = {"missions": missions, **_step_results(traces[backend])}
        results[backend]["dp_residual_vs_cubic"] = round(
            missions["dp"]["residual_swing_deg"] / missions["cubic"]["residual_swing_deg"], 3
        )
    ratios = {
        method: round(
            results["sim_link"]["missions"][method]["tracking_rms_m"]
            / results["px4"]["missions"][method]["tracking_rms_m"],
            3,
        )
        for method in METHODS
    }
    out = {
        "benchmark": "autopilots",
        "logs": str(logs),
        **results,
        "standin_tracking_rms_vs_px4": ratios,
        "standin_within_25_percent": all(abs(r - 1.0) <= 0.25 for r in ratios.values()),
    }
    if plot is not None:
        _plot(traces, results, plot)
        out["plot"] = str(plot)
    if report is not None:
        _report(out, report, plot)
        out["report"] = str(report)
    return out


def _report(out: dict[str, Any], path: Path, plot: Path | None) -> None:
    from groundstation.bench_report import table, write_report

    rows = []
    for method in METHODS:
        for backend in BACKENDS:
            m = out[backend]["missions"][method]
            rows.append(
                [method, backend, m["tracking_rms_m"], m["tracking_max_m"], m["residual_swing_deg"]]
            )
    steps = []
    for backend in BACKENDS:
        for step in ("north_step", "yaw_step"):
            s = out[backend][step]
            steps.append(
                [
                    step.replace("_", " "),
                    backend,
                    s["rise_time_s"],
                    s["overshoot"],
                    s["settling_time_s"],
                ]
            )
    ratios = out["standin_tracking_rms_vs_px4"]
    sections = [
        (
            "Reference maneuver through the stack",
            table(
                [
                    "plan",
                    "autopilot",
                    "tracking RMS (m)",
                    "tracking max (m)",
                    "residual swing (deg)",
                ],
                rows,
            )
            + "\n\n"
            + f"DP residual / cubic residual: sim_link {out['sim_link']['dp_residual_vs_cubic']}, "
            f"PX4 {out['px4']['dp_residual_vs_cubic']}. Stand-in tracking RMS / PX4's: "
            f"cubic {ratios['cubic']}, dp {ratios['dp']} (within 25 %: "
            f"{'yes' if out['standin_within_25_percent'] else 'no'}).",
        ),
        (
            "Offboard steps from a 1.5 m hover",
            table(["step", "autopilot", "rise 10-90 % (s)", "overshoot", "settled (s)"], steps)
            + "\n\nSettled: within 5 % of 1 m (north) or 5 deg (yaw) from then on.",
        ),
    ]
    if plot is not None:
        relative = os.path.relpath(plot.resolve(), path.resolve().parent)
        sections.append(("Figure", f"![step responses and bars]({relative})"))
    write_report(
        path,
        "sim_link's PX4 stand-in against real PX4 on the same plant",
        "`loadlift bench autopilots --plot PNG --report MD`: the hummingbird with the 0.1 kg "
        "load on 0.6 m, flown by sim_link's stand-in and by real PX4 SITL over the HIL "
        "interface (docs/px4-hil.md).",
        sections,
    )


def _plot(
    traces: dict[str, dict[str, list[list[float]]]], results: dict[str, Any], path: Path
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(2, 2, figsize=(11, 7.5))
    labels = {"sim_link": "sim_link stand-in", "px4": "real PX4 (HIL)"}
    for backend, trace in traces.items():
        north = np.array(trace["north"])
        yaw = np.array(trace["yaw"])
        axes[0, 0].plot(north[:, 0], north[:, 1], label=labels[backend])
        axes[0, 1].plot(yaw[:, 0], np.degrees(yaw[:, 2]), label=labels[backend])
    axes[0, 0].axhline(STEP_NORTH_M, color="grey", lw=0.8, ls="--")
    axes[0, 0].set(title="1 m north step (offboard position)", xlabel="s", ylabel="north, m")
    axes[0, 1].axhline(90.0, color="grey", lw=0.8, ls="--")
    axes[0, 1].set(title="90 deg yaw step", xlabel="s", ylabel="yaw, deg")
    width = 0.35
    x = np.arange(len(METHODS))
    for k, backend in enumerate(BACKENDS):
        missions = results[backend]["missions"]
        axes[1, 0].bar(
            x + (k - 0.5) * width,
            [missions[m]["tracking_rms_m"] for m in METHODS],
            width,
            label=labels[backend],
        )
        axes[1, 1].bar(
            x + (k - 0.5) * width,
            [missions[m]["residual_swing_deg"] for m in METHODS],
            width,
            label=labels[backend],
        )
    for axis, title, unit in (
        (axes[1, 0], "reference maneuver: tracking RMS", "m"),
        (axes[1, 1], "reference maneuver: residual swing", "deg"),
    ):
        axis.set_xticks(x, METHODS)
        axis.set(title=title, ylabel=unit)
    for axis in axes.flat:
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8)
    figure.suptitle("sim_link's PX4 stand-in and real PX4 on the same plant")
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)

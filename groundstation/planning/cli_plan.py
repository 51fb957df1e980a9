"""``loadlift plan swing-free`` and ``loadlift analyze psd``: the command-line edge of the
swing-free planners (Palunko chapter 5) and of the load-swing spectral analysis (table 5.1).

``plan swing-free`` plans the reference maneuver (hover 1.5 m up, ``--distance-m`` north in
``--duration-s``) with one method, flies it and the cubic on the full in-process plant, and
reports the residual swing of both. ``--cable-length-error 0.2`` plans with a cable 20% longer
than the plant's (the model-free Nelder-Mead planner learns on the plant itself and ignores it).
``--payload shared`` flies a ring of vehicles carrying one payload instead (Palunko section 7.2),
where the swing is the payload's about the formation. The last stdout line is one JSON object
with ``--json``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.progress import Progress, TaskID

METHODS = ("cubic", "zv", "zvd", "dp", "nelder-mead")


def add_plan_parser(subparsers: Any) -> None:
    """Register ``plan swing-free`` on an ``argparse`` subparsers object."""
    plan = subparsers.add_parser("plan", help="plan trajectories (swing-free: Palunko chapter 5)")
    kinds = plan.add_subparsers(dest="plan_kind", required=True, metavar="KIND")
    swing = kinds.add_parser(
        "swing-free",
        help="plan the reference maneuver swing-free and fly it on the built-in plant",
        description=(
            "Plan the reference maneuver (hover 1.5 m up, move north) with METHOD, fly it and "
            "the cubic on the full in-process plant (quadrotor, slung load, PX4-like "
            "controller), and report the residual swing: the largest load angle in the 5 s "
            "after the move ends."
        ),
    )
    swing.add_argument(
        "--method",
        choices=METHODS,
        required=True,
        help="cubic (the baseline), zv/zvd input shaping, dp (see --dp-model), nelder-mead",
    )
    swing.add_argument("--distance-m", type=float, default=2.0)
    swing.add_argument("--duration-s", type=float, default=4.0)
    swing.add_argument(
        "--cable-length-error",
        type=float,
        default=0.0,
        metavar="F",
        help="plan with a cable (1 + F) times the true length (the plant keeps the true one)",
    )
    swing.add_argument(
        "--dp-model",
        choices=["kinematic", "closed-loop"],
        default="closed-loop",
        help=(
            "dp: the vehicle with its tracking controller, or Palunko's kinematic vehicle "
            "(a double integrator: about 0.27 of the cubic on this plant, see docs/planning.md)"
        ),
    )
    swing.add_argument(
        "--tracking-model",
        type=Path,
        default=None,
        metavar="MODEL.json",
        help="dp closed-loop: plan with this identified tracking model (`loadlift tune "
        "--identify`) instead of the stand-in's gains; the flight stays on the stand-in",
    )
    swing.add_argument(
        "--max-rollouts",
        type=int,
        default=None,
        help="nelder-mead: flights allowed for learning (default: 300; 150 with --payload shared)",
    )
    swing.add_argument(
        "--payload",
        choices=["slung", "shared"],
        default="slung",
        help="slung: one vehicle, 0.1 kg on 0.6 m; shared: --vehicles in a ring (radius 0.85 m) "
        "carrying one 0.2 kg payload on 1.2 m cables (methods cubic and nelder-mead)",
    )
    swing.add_argument(
        "--vehicles", type=int, default=4, help="shared payload: vehicles carrying it (2-4)"
    )
    swing.add_argument(
        "--plot",
        type=Path,
        default=None,
        metavar="PATH.png",
        help="draw cubic vs planned position and load angles",
    )
    swing.add_argument(
        "--save-logs",
        type=Path,
        default=None,
        metavar="DIR",
        help="write cubic.csv and METHOD.csv load-angle logs (input of `analyze psd`)",
    )
    swing.add_argument("--json", action="store_true", help="last stdout line is a JSON summary")
    swing.set_defaults(handler=run_plan_swing_free)
    from groundstation.planning.cli_navigation import add_plan_mission_parser

    add_plan_mission_parser(kinds)


def add_analyze_parser(subparsers: Any) -> Any:
    """Register ``analyze psd`` on an ``argparse`` subparsers object; returns the ``analyze``
    kinds, so other analyses can register beside it."""
    analyze = subparsers.add_parser("analyze", help="analyze flight logs")
    kinds = analyze.add_subparsers(dest="analyze_kind", required=True, metavar="KIND")
    psd = kinds.add_parser(
        "psd",
        help="total power of the load-angle signals (Welch PSD), like Palunko's table 5.1",
        description=(
            "Total power of phi_L and theta_L [deg^2] from Welch's power spectral density. "
            "FILE: CSV with header t,phi,theta (s, rad), NPZ with arrays t, phi, theta, or a "
            "Rerun recording (.rrd, from `loadlift sitl --record`; times from the vehicle's "
            "first sample). "
            "Give the initial-trajectory log first and the optimized one second to compare."
        ),
    )
    psd.add_argument("files", type=Path, nargs="+", metavar="FILE")
    psd.add_argument("--start-s", type=float, default=None, help="analyze from this time")
    psd.add_argument("--end-s", type=float, default=None, help="analyze up to this time")
    psd.add_argument(
        "--vehicle", type=int, default=1, help="the vehicle whose load to analyze in a recording"
    )
    psd.add_argument("--json", action="store_true", help="last stdout line is a JSON summary")
    psd.set_defaults(handler=run_analyze_psd)
    return kinds


def run_plan_swing_free(args: argparse.Namespace) -> int:
    # Imported here so `loadlift --help` stays fast (numba compiles on first use).
    from groundstation.planning.cubic import cubic_chain
    from groundstation.planning.dp import plan_dp, plan_dp_closed_loop
    from groundstation.planning.evaluate import InProcessPlant, Plant, evaluate_log
    from groundstation.planning.nelder_mead import NelderMeadConfig, plan_nelder_mead
    from groundstation.planning.shaping import ShaperKind, plan_shaped
    from groundstation.planning.swing import (
        LoadSwingModel,
        PlanResult,
        SwingFreeProblem,
        TrackingModel,
    )
    from sim_link.physics.params import REFERENCE_SLUNG_LOAD, hummingbird

    try:
        if not (math.isfinite(args.distance_m) and args.distance_m != 0.0):
            raise ValueError(f"--distance-m must be finite and non-zero, got {args.distance_m}")
        if not (math.isfinite(args.duration_s) and 0.5 <= args.duration_s <= 60.0):
            raise ValueError(f"--duration-s must be in [0.5, 60], got {args.duration_s}")
        if not (math.isfinite(args.cable_length_error) and -0.9 <= args.cable_length_error <= 9):
            raise ValueError(
                f"--cable-length-error must be in [-0.9, 9], got {args.cable_length_error}"
            )
        if args.max_rollouts is None:
            args.max_rollouts = 150 if args.payload == "shared" else 300
        if args.max_rollouts < 10 or (args.payload == "shared" and args.max_rollouts < 18):
            low = 18 if args.payload == "shared" else 10
            raise ValueError(f"--max-rollouts must be >= {low}, got {args.max_rollouts}")
        shared = args.payload == "shared"
        if shared and args.method not in ("cubic", "nelder-mead"):
            raise ValueError(
                f"--payload shared takes --method cubic or nelder-mead, got {args.method} (the "
                "model-based planners model one slung load; nelder-mead learns on the fleet)"
            )
        if shared and not 2 <= args.vehicles <= 4:
            raise ValueError(f"--vehicles must be 2..4 with --payload shared, got {args.vehicles}")
        tracking_file = getattr(args, "tracking_model", None)
        if tracking_file is not None and not (
            args.method == "dp" and args.dp_model == "closed-loop"
        ):
            raise ValueError("--tracking-model needs --method dp with --dp-model closed-loop")
        identified = None
        if tracking_file is not None:
            from groundstation.planning.identify import load_model

            identified = load_model(tracking_file)
        problem = SwingFreeProblem.reference_maneuver(args.distance_m, args.duration_s)
        error = args.cable_length_error
        model = LoadSwingModel.from_plant(
            hummingbird, REFERENCE_SLUNG_LOAD, cable_length_error=error
        )
    except ValueError as failure:
        print(f"loadlift plan swing-free: error: {failure}", file=sys.stderr)
        return 2

    plant: Plant
    if shared:
        from groundstation.planning.payload_plant import SharedPayloadPlant

        plant = SharedPayloadPlant(hummingbird, vehicles=args.vehicles)
    else:
        plant = InProcessPlant(hummingbird, REFERENCE_SLUNG_LOAD)
    points = problem.points()
    cubic = cubic_chain(points[0], points[1:], problem.segment_duration_s)
    started = time.perf_counter()
    result: PlanResult
    if args.method == "cubic":
        result = PlanResult("cubic", cubic)
    elif args.method in ("zv", "zvd"):
        result = plan_shaped(problem, model, ShaperKind(args.method))
    elif args.method == "dp" and args.dp_model == "closed-loop":
        tracking = identified or TrackingModel.from_plant(
            hummingbird, REFERENCE_SLUNG_LOAD, cable_length_error=error
        )
        result = plan_dp_closed_loop(problem, tracking)
    elif args.method == "dp":
        result = plan_dp(problem, model)
    else:
        with Progress(console=Console(stderr=True), transient=True) as progress:
            task = progress.add_task("nelder-mead rollouts", total=args.max_rollouts)
            counted = _Counted(plant, progress, task)
            if shared:
                from groundstation.planning.payload_plant import plan_shared_payload

                result = plan_shared_payload(
                    "nelder-mead", problem, counted, "nelder-mead", args.max_rollouts
                )
            else:
                config = NelderMeadConfig(max_rollouts=args.max_rollouts)
                result = plan_nelder_mead(problem, counted, config)
    plan_time_s = time.perf_counter() - started

    logs = plant.evaluate([cubic, result.trajectory], hold_s=5.0)
    cubic_eval, planned = (evaluate_log(log) for log in logs)
    summary: dict[str, Any] = {
        "method": args.method,
        "residual_swing_deg": round(planned.residual_swing_deg, 4),
        "cubic_residual_swing_deg": round(cubic_eval.residual_swing_deg, 4),
        "residual_ratio": round(planned.residual_swing_deg / cubic_eval.residual_swing_deg, 4),
        "plan_time_s": round(plan_time_s, 4),
        "iterations": result.iterations,
        "rollouts": result.rollouts,
        "move_duration_s": round(result.trajectory.duration_s, 4),
        "max_swing_deg": round(planned.max_swing_deg, 4),
        "tracking_rms_m": round(planned.tracking_rms_m, 4),
        "final_position_error_m": round(planned.final_position_error_m, 4),
        "distance_m": args.distance_m,
        "duration_s": args.duration_s,
        "cable_length_error": error,
        "model_free": args.method == "nelder-mead",
        "payload": args.payload,
    }
    if shared:
        summary["vehicles"] = args.vehicles
    if args.method == "dp":
        summary["dp_model"] = args.dp_model
    if tracking_file is not None:
        summary["tracking_model"] = str(tracking_file)
    if args.plot is not None:
        try:
            plot_flights(args.plot, logs, args.method)
        except OSError as failure:
            print(
                f"loadlift plan swing-free: error: cannot write {args.plot}: {failure}",
                file=sys.stderr,
            )
            return 1
        summary["plot"] = str(args.plot)
    if args.save_logs is not None:
        from groundstation.analysis.psd import write_log

        try:
            args.save_logs.mkdir(parents=True, exist_ok=True)
            for name, log in (("cubic", logs[0]), (args.method, logs[1])):
                angles = log.load_angles_rad
                write_log(args.save_logs / f"{name}.csv", log.t_s, angles[:, 0], angles[:, 1])
        except OSError as failure:
            print(f"loadlift plan swing-free: error: cannot write logs: {failure}", file=sys.stderr)
            return 1
    if args.json:
        print(json.dumps(summary))
    else:
        for key, value in summary.items():
            print(f"{key:28s} {value}")
    return 0


class _Counted:
    """A ``Plant`` that advances a progress bar by every flight it makes."""

    def __init__(self, plant: Any, progress: Progress, task: TaskID) -> None:
        self._plant = plant
        self._progress = progress
        self._task = task

    def evaluate(self, trajectories: Any, hold_s: float) -> Any:
        logs = self._plant.evaluate(trajectories, hold_s)
        self._progress.advance(self._task, len(trajectories))
        return logs


def plot_flights(path: Path, logs: list[Any], method: str) -> None:
    """Cubic vs planned: north reference and flown position, and the load angles."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    figure, (top, bottom) = plt.subplots(2, 1, sharex=True, figsize=(9, 6.5))
    colours = {"cubic": "tab:gray", "planned": "tab:blue"}
    for log, label in zip(logs, ("cubic", "planned"), strict=True):
        colour = colours[label]
        name = "cubic" if label == "cubic" else method
        top.plot(log.t_s, log.reference_position_ned_m[:, 0], "--", color=colour, lw=1)
        top.plot(log.t_s, log.position_ned_m[:, 0], color=colour, label=f"{name} (flown)")
        bottom.plot(
            log.t_s, np.degrees(log.load_angles_rad[:, 1]), color=colour, label=f"{name} theta_L"
        )
        bottom.plot(
            log.t_s, np.degrees(log.load_angles_rad[:, 0]), ":", color=colour, label=f"{name} phi_L"
        )
        bottom.axvspan(log.move_end_s, log.move_end_s + 5.0, color=colour, alpha=0.08)
    top.set_ylabel("north [m] (dashed: reference)")
    top.legend(loc="lower right")
    top.grid(alpha=0.3)
    bottom.set_ylabel("load angle [deg]")
    bottom.set_xlabel("time [s] (shaded: residual window)")
    bottom.legend(loc="upper right", ncol=2, fontsize="small")
    bottom.grid(alpha=0.3)
    figure.suptitle(f"Swing-free reference maneuver: cubic vs {method}")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)


def run_analyze_psd(args: argparse.Namespace) -> int:
    from groundstation.analysis.psd import load_angle_power, read_log

    results: list[dict[str, Any]] = []
    for path in args.files:
        try:
            log = read_log(path, args.vehicle).between(args.start_s, args.end_s)
            powers = load_angle_power(log)
        except (OSError, ValueError) as failure:
            print(f"loadlift analyze psd: error: {path}: {failure}", file=sys.stderr)
            return 2
        results.append(
            {
                "file": str(path),
                "samples": len(log.t_s),
                "from_s": round(float(log.t_s[0]), 3),
                "to_s": round(float(log.t_s[-1]), 3),
                **{f"{p.signal}_total_power_deg2": round(p.total_power_deg2, 6) for p in powers},
                **{f"{p.signal}_peak_hz": round(p.peak_frequency_hz, 4) for p in powers},
            }
        )
    summary: dict[str, Any] = {"files": results}
    if len(results) == 2:  # initial vs optimized, as table 5.1
        for signal in ("phi", "theta"):
            before = results[0][f"{signal}_total_power_deg2"]
            after = results[1][f"{signal}_total_power_deg2"]
            summary[f"{signal}_power_ratio"] = round(after / before, 6) if before > 0 else None
    if args.json:
        print(json.dumps(summary))
    else:
        print(
            f"{'file':40s} {'from-to [s]':>13s} {'P_tot phi [deg^2]':>18s}"
            f" {'P_tot theta [deg^2]':>20s}"
        )
        for row in results:
            print(
                f"{row['file']:40s} {row['from_s']:6.2f}-{row['to_s']:<6.2f}"
                f" {row['phi_total_power_deg2']:18.6g} {row['theta_total_power_deg2']:20.6g}"
            )
        for signal in ("phi", "theta"):
            if f"{signal}_power_ratio" in summary:
                print(f"{signal} power ratio (second / first): {summary[f'{signal}_power_ratio']}")
    return 0

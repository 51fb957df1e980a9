"""Command-line glue for the analyses, to hang under any ``argparse`` tree.

- ``add_analyze_parsers(kinds)`` registers ``cog`` and ``stability`` on the subparsers of an
  ``analyze`` command (``loadlift analyze cog ...``);
- ``add_tune_parser(commands)`` registers ``tune`` on the top-level subparsers.

Each sets ``handler`` (``args.handler(args) -> int``, the exit code). With ``--json`` the last
stdout line is one JSON object. ``python -m sim_link.analysis`` runs them on their own.
Heavy imports (numba kernels) happen in the handlers, so ``--help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

CONTROLLERS = ("cascade", "lead-lag", "fl", "adaptive-fl")
LOADS = ("none", "fixed", "slung")
TUNABLE = ("lead-lag", "cascade")


def add_analyze_parsers(analyze_subparsers: Any) -> None:
    """Register ``cog`` and ``stability`` on the subparsers object of an ``analyze`` command."""
    cog = analyze_subparsers.add_parser(
        "cog",
        help="a CoG step in hover (slipping battery) with one controller (seed fig. 4.4-4.6)",
        description=(
            "Hover at 1.5 m in free air; at t = 5 s the vehicle's CoG moves from the origin to "
            "(2, 2, 0) cm (a slipping battery); run 15 s. --load fixed adds a 0.1 kg load "
            "gripped off-centre at (3, -3, 5) cm from the start; --load slung the reference "
            "0.1 kg on 0.6 m. Prints the largest position error after the step, the RMS error "
            "over the last 5 s, whether the flight stayed stable and, for adaptive-fl, the CoG "
            "estimate and its error fraction |estimate - true| / |true|."
        ),
    )
    cog.add_argument("--controller", choices=CONTROLLERS, required=True, help="control law")
    cog.add_argument("--load", choices=LOADS, default="none", help="load carried")
    cog.add_argument("--json", action="store_true", help="last stdout line is a JSON summary")
    cog.add_argument("--plot", type=Path, metavar="PATH.png", help="draw position, attitude, CoG")
    cog.set_defaults(handler=run_cog)

    stability = analyze_subparsers.add_parser(
        "stability",
        help="closed-loop eigenvalues at hover over CoG offsets and inertias (seed fig. 4.1-4.2)",
        description=(
            "Linearize plant + controller at hover (one controller period as a sampled-data "
            "map, Jacobian by central differences) over CoG offsets 0-5 cm along (1, 1, 0) and "
            "plant inertias 0.1-3x nominal (the controller keeps the nominal model). Prints the "
            "largest real part of the continuous-time eigenvalues per grid point and the "
            "boundary where it crosses 0."
        ),
    )
    stability.add_argument("--controller", choices=CONTROLLERS, default="fl", help="control law")
    stability.add_argument("--load", choices=LOADS, default="none", help="load carried")
    stability.add_argument("--json", action="store_true", help="last stdout line is JSON")
    stability.add_argument(
        "--plot", type=Path, metavar="PATH.png", help="draw eigenvalue loci and the boundary"
    )
    stability.set_defaults(handler=run_stability)


def add_tune_parser(subparsers: Any, controller_required: bool = True) -> argparse.ArgumentParser:
    """Register ``tune`` on a top-level subparsers object; returns its parser, so a caller can
    add modes beside the controller tuning (the ground station's ``--identify``), with
    ``controller_required`` False and its own check."""
    tune = subparsers.add_parser(
        "tune",
        help="self-tune a baseline controller on step responses (Palunko section 3.3)",
        description=(
            "Minimize the integral of |error| of step responses axis by axis (inner loops "
            "first) with SciPy's Powell method under bounds, keeping the closed loop stable at "
            "hover after every axis. Prints the cost before and after and the tuned gains."
        ),
    )
    tune.add_argument(
        "--controller", choices=TUNABLE, required=controller_required, help="controller to tune"
    )
    tune.add_argument(
        "--axes",
        default=None,
        help="comma-separated stages (lead-lag: roll,pitch,yaw,x,y,z; cascade: "
        "roll_pitch,yaw,xy,z); default all",
    )
    tune.add_argument(
        "--max-evaluations", type=int, default=60, help="step-response simulations per axis"
    )
    tune.add_argument("--json", action="store_true", help="last stdout line is a JSON summary")
    tune.add_argument(
        "--output", type=Path, metavar="GAINS.json", help="write the tuned gains here"
    )
    tune.set_defaults(handler=run_tune)
    return tune


def _fail(command: str, error: Exception, code: int) -> int:
    print(f"{command}: error: {error}", file=sys.stderr)
    return code


def _stable_up_to(
    offsets: Sequence[float],
    row: Sequence[float | None],
    row_status: Sequence[str],
    boundary_m: float | None,
) -> str:
    """Where a row of the stability table stops being stable, for the human table."""
    if boundary_m is not None:
        return f"{100 * boundary_m:.2f}"
    for offset, value, state in zip(offsets, row, row_status, strict=True):
        if value is None:
            lost = "no equilibrium" if state == "no_equilibrium" else "inertia not positive"
            return f"< {100 * offset:.1f} ({lost} there)"
        if value >= 0.0:
            return f"< {100 * offset:.1f}"
    return f">= {100 * offsets[-1]:.1f} (the whole grid)"


def _print(result: dict[str, Any], as_json: bool, lines: Sequence[str]) -> None:
    # With --json, stdout carries the JSON alone (pipe it to jq); the table goes to stderr.
    for line in lines:
        print(line, file=sys.stderr if as_json else sys.stdout)
    if as_json:
        print(json.dumps(result, allow_nan=False))


def run_cog(args: argparse.Namespace) -> int:
    from sim_link.analysis.cog import cog_step

    try:
        result = cog_step(args.controller, args.load, plot_path=args.plot)
    except ValueError as error:
        return _fail("analyze cog", error, 2)
    except (OSError, RuntimeError) as error:
        return _fail("analyze cog", error, 1)
    lines = [
        f"controller {result['controller']}, load {result['load']}: CoG "
        f"{result['cog_before_m']} -> {result['cog_after_m']} m at t = {result['step_time_s']} s",
        f"  position error max after the step: {result['position_error_max_after_step_m']} m",
        f"  position error RMS over the last 5 s: {result['position_error_rms_last_5s_m']} m",
        f"  stable: {result['stable']} (max tilt {result['tilt_max_deg']} deg)",
    ]
    if "cog_estimate_m" in result:
        lines.append(
            f"  CoG estimate {result['cog_estimate_m']} m, error fraction "
            f"{result['cog_estimate_error_fraction']} (x, y: "
            f"{result['cog_estimate_error_fraction_xy']})"
        )
    if "plot" in result:
        lines.append(f"  plot: {result['plot']}")
    _print(result, args.json, lines)
    return 0


def run_stability(args: argparse.Namespace) -> int:
    from sim_link.analysis.stability import stability_grid

    try:
        result = stability_grid(args.controller, load=args.load, plot_path=args.plot)
    except ValueError as error:
        return _fail("analyze stability", error, 2)
    except (OSError, RuntimeError) as error:
        return _fail("analyze stability", error, 1)
    offsets = result["cog_offsets_m"]
    header = (
        "inertia \\ CoG [cm] "
        + " ".join(f"{100 * v:7.1f}" for v in offsets)
        + "   stable up to [cm]"
    )
    lines = [
        f"controller {result['controller']}, load {result['load']}: max Re(lambda) [1/s] at "
        "hover (n/a: inertia about the CoG not positive definite; noeq: no equilibrium found)",
        header,
    ]
    marks = {"unphysical": "    n/a", "no_equilibrium": "   noeq"}
    rows = zip(
        result["inertia_scales"],
        result["max_real_part"],
        result["status"],
        result["boundary_cog_offset_m"],
        strict=True,
    )
    for scale, row, row_status, boundary in rows:
        cells = " ".join(
            marks[state] if v is None else f"{v:7.2f}"
            for v, state in zip(row, row_status, strict=True)
        )
        lines.append(f"x{scale:<17g} {cells}   {_stable_up_to(offsets, row, row_status, boundary)}")
    lines.append(f"nominal hover stable: {result['nominal']['stable']}")
    if "plot" in result:
        lines.append(f"plot: {result['plot']}")
    _print(result, args.json, lines)
    return 0


def run_tune(args: argparse.Namespace) -> int:
    from sim_link.analysis.tuning import tune

    axes = [a.strip() for a in args.axes.split(",") if a.strip()] if args.axes else None
    try:
        result = tune(
            args.controller,
            axes=axes,
            max_evaluations_per_axis=args.max_evaluations,
            output_path=args.output,
        )
    except ValueError as error:
        return _fail("tune", error, 2)
    except OSError as error:
        return _fail("tune", error, 1)
    lines = [f"tuning {result['controller']}: J = int |e| dt of the step responses"]
    for axis in result["axes"]:
        lines.append(
            f"  {axis['axis']:<10} J {axis['cost_before']:.4f} -> {axis['cost_after']:.4f}"
            f" ({axis['evaluations']} simulations, {'kept' if axis['accepted'] else 'undone'})"
        )
    lines.append(
        f"  total      J {result['cost_before']:.4f} -> {result['cost_after']:.4f}; stable at "
        f"hover: {result['stable']} (max Re {result['max_real_part']})"
    )
    if "output" in result:
        lines.append(f"  gains written to {result['output']}")
    _print(result, args.json, lines)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """``python -m sim_link.analysis``: ``cog``, ``stability`` and ``tune`` on their own."""
    parser = argparse.ArgumentParser(
        prog="python -m sim_link.analysis",
        description="CoG steps, closed-loop stability and self-tuning of the flight controllers.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_analyze_parsers(commands)
    add_tune_parser(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.handler(args))

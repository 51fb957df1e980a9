"""``loadlift plan mission FILE``: the mid-level planner's four cases on a mission with
obstacles, each planned and flown on the full in-process plant (Palunko section 7.1).

Prints per case ``total_time_s`` (start to the last waypoint), ``vehicle_collisions`` and
``load_collisions`` (contact episodes of the flown vehicle and load, as spheres, with the
mission's boxes) and ``min_clearance_m`` (the closest either body came; negative inside an
obstacle). With ``--json`` the last stdout line is one JSON object; ``--plot PATH.png`` draws
the plan view: obstacles, and the vehicle's and the load's flown paths per case.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

CASE_CHOICES = ("all", "swing-free", "fastest", "planner-current", "planner-next")


def add_plan_mission_parser(plan_kinds: Any) -> None:
    """Register ``plan mission`` on the ``plan`` command's subparsers."""
    mission = plan_kinds.add_parser(
        "mission",
        help="mid-level planner: plan a mission through its obstacles, compare the four cases",
        description=(
            "Plan FILE's path (a mission with [[obstacles]]) for the four cases of Palunko's "
            "section 7.1 - swing-free (load at rest at every waypoint), fastest (vehicle "
            "limits, obstacles ignored), planner-current (allowed load angle from the "
            "segment's own clearance), planner-next (allowed angle also from the next "
            "segment's) - fly each on the full in-process plant and count the collisions of "
            "the vehicle and the load with the obstacles."
        ),
    )
    mission.add_argument("file", help="mission file or shipped mission name (e.g. maze)")
    mission.add_argument("--case", choices=CASE_CHOICES, default="all", help="which case(s)")
    mission.add_argument(
        "--hold-s", type=float, default=3.0, help="hover at the last waypoint after the path"
    )
    mission.add_argument("--plot", type=Path, default=None, metavar="PATH.png")
    mission.add_argument("--json", action="store_true", help="last stdout line is a JSON summary")
    mission.set_defaults(handler=run_plan_mission)


def run_plan_mission(args: argparse.Namespace) -> int:
    from rich.console import Console

    from groundstation.mission import MissionError, load_mission
    from groundstation.planning.navigation import (
        CASES,
        fly_cases,
        mission_hover_point,
        problem_from_mission,
    )
    from sim_link.physics.params import SlungLoad, hummingbird

    console = Console(stderr=True)
    try:
        if not (0.0 <= args.hold_s <= 60.0):
            raise ValueError(f"--hold-s must be in [0, 60], got {args.hold_s}")
        mission = load_mission(args.file)
        if not mission.obstacles:
            console.print(
                f"{mission.source}: no [[obstacles]]; every case is safe",
                style="yellow",
                markup=False,
            )
        load = mission.plant.make_load()
        if not isinstance(load, SlungLoad):
            raise ValueError(f"{mission.source}: plant.load: the mid-level planner needs 'slung'")
        problem = problem_from_mission(mission, mission_hover_point(mission))
        cases = CASES if args.case == "all" else (args.case,)
        with console.status(f"planning and flying {len(cases)} case(s) on the full plant"):
            results = fly_cases(
                problem,
                hummingbird,
                load,
                cases,
                hold_s=args.hold_s,
                controller=mission.plant.controller,
            )
    except (MissionError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2

    rows = [r.as_dict() for r in results]
    swing_free = next((r for r in rows if r["case"] == "swing-free"), None)
    print(
        f"mission {mission.name}: {len(problem.waypoints_ned_m)} segments, "
        f"{len(problem.obstacles)} obstacles, delta_safe {problem.delta_safe_m} m, "
        f"vehicle radius {problem.bodies.vehicle_radius_m} m, "
        f"load radius {problem.bodies.load_radius_m} m"
    )
    header = (
        f"{'case':<16s} {'total_time_s':>12s} {'vs swing-free':>13s} {'vehicle_coll':>12s} "
        f"{'load_coll':>9s} {'min_clearance_m':>15s} {'max_swing_deg':>13s}"
    )
    print(header)
    for r in rows:
        ratio = f"{r['total_time_s'] / swing_free['total_time_s']:.3f}" if swing_free else "-"
        print(
            f"{r['case']:<16s} {r['total_time_s']:12.2f} {ratio:>13s} "
            f"{r['vehicle_collisions']:12d} {r['load_collisions']:9d} "
            f"{_metres(r['min_clearance_m']):>15s} {r['max_load_swing_deg']:13.1f}"
        )
    if args.plot is not None:
        plot_plan_view(args.plot, problem, results)
        print(f"plot: {args.plot}")
    if args.json:
        print(
            json.dumps(
                {
                    "mission": mission.name,
                    "delta_safe_m": problem.delta_safe_m,
                    "vehicle_radius_m": problem.bodies.vehicle_radius_m,
                    "load_radius_m": problem.bodies.load_radius_m,
                    "cases": rows,
                }
            )
        )
    return 0


def _metres(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def plot_plan_view(path: Path, problem: Any, results: list[Any]) -> None:
    """Plan view (east right, north up) of the obstacles and each case's flown paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    columns = len(results)
    figure, axes = plt.subplots(1, columns, figsize=(4.2 * columns, 4.8), squeeze=False)
    points = problem.points()
    for axis, result in zip(axes[0], results, strict=True):
        for box in problem.obstacles:
            (n0, e0, _), (n1, e1, _) = box.min_ned_m, box.max_ned_m
            axis.add_patch(Rectangle((e0, n0), e1 - e0, n1 - n0, color="0.45"))
        axis.plot(points[:, 1], points[:, 0], "k:", lw=0.8, label="waypoints")
        axis.plot(points[:, 1], points[:, 0], "ko", ms=3)
        flown = result.path
        axis.plot(flown.vehicle_ned_m[:, 1], flown.vehicle_ned_m[:, 0], lw=1.2, label="vehicle")
        axis.plot(flown.load_ned_m[:, 1], flown.load_ned_m[:, 0], lw=1.0, label="load")
        c = result.collisions
        axis.set_title(
            f"{result.plan.case.value}: {result.plan.total_time_s:.1f} s\n"
            f"collisions vehicle {c.vehicle_collisions}, load {c.load_collisions}, "
            f"min clearance {c.min_clearance_m:.2f} m",
            fontsize=9,
        )
        axis.set_xlabel("east [m]")
        axis.set_ylabel("north [m]")
        axis.set_aspect("equal")
        axis.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8, loc="lower left")
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)

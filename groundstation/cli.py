"""The ``loadlift`` umbrella command. Subcommands import their modules lazily so ``--help`` is
instant and one subcommand's dependencies never slow another."""

from __future__ import annotations

import argparse
import json
import math
import sys
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

# Each benchmark option's allowed range: (attribute, low, high).
_BENCH_RANGES: dict[str, list[tuple[str, float, float]]] = {
    "plant": [("steps", 1000, 10_000_000), ("batch", 1, 4096)],
    "link": [("vehicles", 1, 16), ("duration_s", 1.0, 3600.0), ("rate_hz", 1.0, 500.0)],
    "fuzz": [("cases", 1, 10_000_000), ("live_cases", 0, 1_000_000)],
    "soak": [("vehicles", 1, 16), ("soak_s", 1.0, 86_400.0), ("soak_rate_hz", 1.0, 1000.0)],
    "link-faults": [("loss", 0.0, 100.0), ("latency_ms", 0.0, 5000.0)],
    "hil": [("duration_s", 1.0, 3600.0)],
    "autopilots": [],
    "fleet": [("runs", 1, 20)],
}


def _instance_counts(text: str) -> list[int]:
    try:
        counts = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated whole numbers such as 1,4, got {text!r}"
        ) from None
    return counts


def _bench_input_error(args: argparse.Namespace) -> str:
    for name, low, high in _BENCH_RANGES[args.target]:
        value = getattr(args, name)
        if not (math.isfinite(value) and low <= value <= high):
            option = "--" + name.replace("_", "-")
            return f"{option} must be in [{low}, {high}], got {value}"
    return ""


def _bench(args: argparse.Namespace) -> int:
    problem = _bench_input_error(args)
    if problem:
        print(f"loadlift bench {args.target}: error: {problem}", file=sys.stderr)
        return 2
    if args.target == "plant":
        from sim_link.bench import bench_plant

        result = bench_plant(steps=args.steps, batch=args.batch)
    elif args.target == "link":
        from groundstation.bench_link import bench_link

        try:
            result = bench_link(args.vehicles, args.duration_s, args.rate_hz, args.secure)
        except (RuntimeError, ValueError) as error:
            print(f"loadlift bench link: error: {error}", file=sys.stderr)
            return 1
    elif args.target == "hil":
        from groundstation.bench_hil import bench_hil
        from groundstation.px4_sitl import MAX_INSTANCES, Px4Error

        counts = args.px4_instances
        if not counts or any(not 1 <= n <= MAX_INSTANCES for n in counts):
            print(
                f"loadlift bench hil: error: --px4-instances must list counts in "
                f"[1, {MAX_INSTANCES}], got {counts}",
                file=sys.stderr,
            )
            return 2
        try:
            result = bench_hil(counts, args.duration_s, args.px4_dir, args.report)
        except (Px4Error, RuntimeError, OSError) as error:
            print(f"loadlift bench hil: error: {error}", file=sys.stderr)
            return 1
    elif args.target == "autopilots":
        from groundstation.bench_autopilots import bench_autopilots
        from groundstation.px4_sitl import Px4Error

        try:
            result = bench_autopilots(args.px4_dir, args.plot, args.report)
        except (Px4Error, RuntimeError, OSError) as error:
            print(f"loadlift bench autopilots: error: {error}", file=sys.stderr)
            return 1
    elif args.target == "fleet":
        from groundstation.bench_fleet import bench_fleet
        from groundstation.px4_sitl import Px4Error

        try:
            result = bench_fleet(args.runs, args.px4_dir, args.report)
        except (Px4Error, RuntimeError, OSError) as error:
            print(f"loadlift bench fleet: error: {error}", file=sys.stderr)
            return 1
    else:
        from groundstation.fault_bench import run_fault_bench
        from groundstation.fault_cli import FAULT_BENCHES

        if args.target not in FAULT_BENCHES:  # argparse restricts the choices
            raise AssertionError(args.target)
        try:
            result = run_fault_bench(args)
        except (RuntimeError, ValueError) as error:
            print(f"loadlift bench {args.target}: error: {error}", file=sys.stderr)
            return 1
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            if isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
                for row in value:  # one line per run
                    print(f"{key:40s} " + "  ".join(f"{k}={v}" for k, v in row.items()))
            else:
                print(f"{key:40s} {value}")
    return 0


def _benchmark_names(text: str) -> tuple[str, ...]:
    from groundstation.bench_suite import NAMES

    names = tuple(name.strip() for name in text.split(",") if name.strip())
    unknown = [name for name in names if name not in NAMES]
    if not names or unknown:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated benchmarks from {','.join(NAMES)}, got {text!r}"
        )
    return names


def _add_report_parser(benchmarks: Any) -> None:
    report = benchmarks.add_parser(
        "report",
        help="run the benchmarks this machine can, write one dated results page",
        description=(
            "Run the benchmarks one after another, each as its own `loadlift bench NAME "
            "--json` process: plant, link, link-faults, fuzz and soak always; hil, autopilots "
            "and fleet when a real PX4 SITL build is found (--px4-dir, else $LOADLIFT_PX4_DIR, "
            "else ../shared/px4-sitl). Then write one page, DIR/YYYY-MM-DD-report.md (today's; "
            "a second run on the same day replaces it): the machine, the command, and each "
            "benchmark's numbers against its targets (pass or miss). Skipped benchmarks and "
            "progress go to stderr. Without PX4 a report takes about 4 minutes; hil adds "
            "about half a minute, autopilots and fleet about 4 minutes each. Exit code 0 "
            "when every benchmark ran (a missed target is a result, not an error), 1 when "
            "one failed (the page says which), 2 when nothing ran."
        ),
    )
    report.add_argument(
        "--out",
        type=Path,
        default=Path("docs") / "results",
        metavar="DIR",
        help="folder for the page, made if missing (default: docs/results)",
    )
    report.add_argument(
        "--quick",
        action="store_true",
        help="short runs with one vehicle (under a minute without PX4), to check the "
        "benchmarks work; leaves out link-faults, autopilots and fleet, which fly whole "
        "missions",
    )
    report.add_argument(
        "--only",
        type=_benchmark_names,
        default=(),
        metavar="NAME,NAME",
        help="run only these benchmarks (plant, link, link-faults, fuzz, soak, hil, "
        "autopilots, fleet); naming a PX4 one makes PX4 required",
    )
    report.add_argument(
        "--px4-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="PX4 SITL build with bin/px4 and etc/ for hil, autopilots and fleet; given, it "
        "must hold one (default: $LOADLIFT_PX4_DIR, else ../shared/px4-sitl, else they are "
        "skipped)",
    )
    report.add_argument(
        "--no-px4",
        action="store_true",
        help="skip the benchmarks that need real PX4, even where a build is found",
    )
    report.add_argument(
        "--json",
        action="store_true",
        help="last stdout line: one JSON object (the page, each benchmark's command, result "
        "and targets met, the skipped ones and why)",
    )
    report.set_defaults(handler=_bench_report)


def _bench_report(args: argparse.Namespace) -> int:
    from groundstation.bench_suite import ReportConfig, main

    if args.no_px4 and args.px4_dir is not None:
        print(
            "loadlift bench report: error: --no-px4 and --px4-dir contradict each other: give one",
            file=sys.stderr,
        )
        return 2
    return main(
        ReportConfig(
            out_dir=args.out,
            quick=args.quick,
            only=args.only,
            px4_dir=args.px4_dir,
            no_px4=args.no_px4,
            json_output=args.json,
        )
    )


def _run(args: argparse.Namespace) -> int:
    from groundstation.link import GroundZenohSettings
    from groundstation.mission import MissionError, load_mission
    from groundstation.station import StationConfig, main
    from vehicle.interface import Keys, zenoh_settings_problem

    if (args.mission is None) == (args.mission_option is None):
        print(
            "loadlift run: error: name one mission: `loadlift run MISSION` (see `loadlift "
            "missions`)",
            file=sys.stderr,
        )
        return 2
    try:
        mission = load_mission(args.mission or args.mission_option, args.vehicles, args.trajectory)
    except MissionError as error:
        print(f"loadlift run: error: {error}", file=sys.stderr)
        return 2
    problem = zenoh_settings_problem(
        args.zenoh_config, args.zenoh_listen or (), args.zenoh_connect or ()
    )
    if problem:
        print(f"loadlift run: error: {problem}", file=sys.stderr)
        return 2
    if not (math.isfinite(args.discovery_timeout_s) and args.discovery_timeout_s > 0.0):
        print(
            "loadlift run: error: --discovery-timeout-s must be > 0, got "
            f"{args.discovery_timeout_s}",
            file=sys.stderr,
        )
        return 2
    zenoh = GroundZenohSettings(
        config_file=args.zenoh_config,
        listen=tuple(args.zenoh_listen) if args.zenoh_listen else ("tcp/127.0.0.1:7447",),
        connect=tuple(args.zenoh_connect or ()),
    )
    try:
        summary = main(
            StationConfig(
                mission=mission,
                zenoh=zenoh,
                keys=Keys(args.prefix, args.fleet),
                record_path=args.record,
                viewer=args.viewer,
                json_output=args.json,
                discovery_timeout_s=args.discovery_timeout_s,
            )
        )
    except Exception as error:  # Zenoh (bad endpoint, bad config), the viewer: say it, plainly
        print(f"loadlift run: error: {error}", file=sys.stderr)
        return 1
    return 0 if summary.get("ok") else 1


def _sitl(args: argparse.Namespace) -> int:
    from groundstation.launcher import SitlConfig, run_sitl

    return run_sitl(
        SitlConfig(
            mission=args.mission,
            vehicles=args.vehicles,
            record_path=args.record,
            viewer=args.viewer,
            speed=args.speed,
            json_output=args.json,
            logs_dir=args.logs,
            timeout_s=args.timeout_s,
            trajectory_file=args.trajectory,
            zenoh_tls=args.zenoh_tls,
            mavlink_signing=args.mavlink_signing,
            faults=tuple(args.fault),
            autopilot=args.autopilot,
            px4_dir=args.px4_dir,
            sensor_noise=args.sensor_noise,
        )
    )


def _missions(args: argparse.Namespace) -> int:
    from groundstation.mission import resolve_mission_path, shipped_missions

    names = shipped_missions()
    width = max(len(n) for n in names)
    for name in names:
        path = resolve_mission_path(name)
        try:
            description = str(tomllib.loads(path.read_text()).get("description", ""))
        except (OSError, tomllib.TOMLDecodeError):
            description = ""
        print(f"{name:{width}s}  {description}\n{'':{width}s}  {path}")
    return 0


def _sim(args: argparse.Namespace) -> int:
    from sim_link.__main__ import cli

    return cli(args.sim_args)


def _add_sim_link_analyses(commands: Any, analyses: Any) -> None:
    """The plant-side analyses (CoG step, stability) and the self-tuning."""
    from groundstation.planning.cli_identify import add_identify_arguments
    from sim_link.analysis.cli import add_analyze_parsers, add_tune_parser

    add_analyze_parsers(analyses)
    add_identify_arguments(add_tune_parser(commands, controller_required=False))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="loadlift",
        description="Fly PX4 quadrotors that carry loads: the built-in plant, benchmarks, demos.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    bench = commands.add_parser(
        "bench",
        help="measure speed, latency and robustness (JSON with --json)",
        description="Benchmarks; each prints a table, or one JSON object with --json. "
        "`loadlift bench NAME --help` lists a benchmark's options.",
    )
    benchmarks = bench.add_subparsers(dest="target", required=True, metavar="BENCHMARK")

    def benchmark(name: str, summary: str) -> argparse.ArgumentParser:
        subparser = benchmarks.add_parser(name, help=summary, description=summary)
        subparser.add_argument("--json", action="store_true", help="print one JSON object")
        subparser.set_defaults(handler=_bench)
        return subparser

    plant = benchmark("plant", "how fast the plant runs, with the controller in the loop")
    plant.add_argument("--steps", type=int, default=120_000, help="plant steps per timing")
    plant.add_argument("--batch", type=int, default=256, help="rollouts in the batched timing")
    link = benchmark(
        "link",
        "sim_link + vehicle processes + Zenoh: telemetry latency, setpoint period, gaps, drops",
    )
    link.add_argument("--vehicles", type=int, default=4, help="vehicle processes")
    link.add_argument("--duration-s", type=float, default=20.0, help="measured time")
    link.add_argument("--rate-hz", type=float, default=50.0, help="setpoint and telemetry rate")
    link.add_argument(
        "--secure",
        action="store_true",
        help="Zenoh mutual TLS + access control and MAVLink signing (docs/security.md)",
    )
    hil = benchmark(
        "hil",
        "real PX4 SITL flying sim_link's plant (HIL, lockstep): real-time factor, sensor "
        "rate, lockstep round trip, for each number of PX4 instances",
    )
    hil.add_argument(
        "--px4-instances",
        type=_instance_counts,
        default=[1, 4],
        metavar="N,N",
        help="fleet sizes to measure, comma-separated, each 1-10 (default: 1,4)",
    )
    hil.add_argument(
        "--duration-s", type=float, default=20.0, help="measured wall time per size, s"
    )
    hil.add_argument(
        "--report",
        type=Path,
        default=None,
        metavar="PATH.md",
        help="also write a dated Markdown results page (docs/results/)",
    )
    hil.add_argument(
        "--px4-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="PX4 SITL build with bin/px4 and etc/ (default: $LOADLIFT_PX4_DIR)",
    )
    autopilots = benchmark(
        "autopilots",
        "sim_link's PX4 stand-in against real PX4 on the same plant: the reference maneuver "
        "(cubic and dp) through the stack, a 1 m north and a 90 deg yaw step",
    )
    autopilots.add_argument(
        "--px4-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="PX4 SITL build with bin/px4 and etc/ (default: $LOADLIFT_PX4_DIR)",
    )
    autopilots.add_argument(
        "--plot", type=Path, default=None, metavar="PATH.png", help="step responses and bars"
    )
    autopilots.add_argument(
        "--report",
        type=Path,
        default=None,
        metavar="PATH.md",
        help="also write a dated Markdown results page (docs/results/)",
    )
    fleet = benchmark(
        "fleet",
        "consensus with every vehicle in its own local frame, placed in the fleet frame: "
        "sim_link (per-vehicle and shared frames, the shared payload) and, with --px4-dir, "
        "four PX4 SIH instances and one SIH hovering alone",
    )
    fleet.add_argument("--runs", type=int, default=3, help="runs of each case, 1-20 (default 3)")
    fleet.add_argument(
        "--px4-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="PX4 SITL build with bin/px4 and etc/; without it the PX4 SIH cases are skipped",
    )
    fleet.add_argument(
        "--report",
        type=Path,
        default=None,
        metavar="PATH.md",
        help="also write a dated Markdown results page (docs/results/)",
    )
    from groundstation.fault_cli import add_fault_bench_options

    add_fault_bench_options(benchmark)
    _add_report_parser(benchmarks)

    viewer_help = (
        "live Rerun view: spawn the native viewer, serve the web viewer (prints its URL), or none"
    )

    run = commands.add_parser(
        "run",
        help="fly a mission with vehicles that are already running",
        description=(
            "Run MISSION (a TOML file, or the name of a shipped mission) against vehicle "
            "processes that are already up: real PX4 with `python -m vehicle`, PX4 SITL, or "
            "sim_link. Listens for them on Zenoh."
        ),
    )
    run.add_argument(
        "mission",
        nargs="?",
        help="mission file or shipped mission name (see `missions`); or give it as --mission",
    )
    run.add_argument("--mission", dest="mission_option", metavar="MISSION", help=argparse.SUPPRESS)
    run.add_argument(
        "--vehicles",
        type=int,
        default=None,
        help="fly with vehicle ids 1..N instead of the mission's list",
    )
    run.add_argument(
        "--record", type=Path, default=None, metavar="PATH.rrd", help="write a Rerun recording"
    )
    run.add_argument(
        "--viewer", choices=["spawn", "serve", "none"], default="none", help=viewer_help
    )
    run.add_argument("--json", action="store_true", help="last stdout line is a JSON summary")
    run.add_argument(
        "--trajectory",
        default=None,
        metavar="FILE.json",
        help="fly this saved trajectory (`loadlift learn lspi --save-trajectory`) from the "
        "hover point instead of the mission's",
    )
    run.add_argument("--zenoh-config", type=Path, default=None, metavar="FILE.json5")
    run.add_argument(
        "--zenoh-listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="default tcp/127.0.0.1:7447 (where vehicles connect)",
    )
    run.add_argument("--zenoh-connect", action="append", default=None, metavar="ENDPOINT")
    run.add_argument("--prefix", default="loadlift")
    run.add_argument("--fleet", default="default")
    run.add_argument("--discovery-timeout-s", type=float, default=90.0)
    run.set_defaults(handler=_run)

    sitl = commands.add_parser(
        "sitl",
        help="run sim_link, N vehicle processes and the ground station, fly a mission",
        description=(
            "Start `python -m sim_link`, N `python -m vehicle` processes and the ground "
            "station as separate processes, run the mission (default: the reference "
            "maneuver), print a summary and shut everything down, also on Ctrl-C or when a "
            "child dies."
        ),
    )
    sitl.add_argument(
        "--vehicles",
        type=int,
        default=None,
        help="number of vehicles (default: the mission's vehicle list)",
    )
    sitl.add_argument("--mission", default="default", help="mission file or shipped mission name")
    sitl.add_argument(
        "--record", type=Path, default=None, metavar="PATH.rrd", help="write a Rerun recording"
    )
    sitl.add_argument(
        "--viewer", choices=["spawn", "serve", "none"], default="none", help=viewer_help
    )
    sitl.add_argument(
        "--speed",
        type=float,
        default=1.0,
        help="plant speed factor (simulated s per wall s); the vehicles fly their "
        "trajectories on the plant's clock",
    )
    sitl.add_argument("--json", action="store_true", help="last stdout line is a JSON summary")
    sitl.add_argument(
        "--trajectory",
        default=None,
        metavar="FILE.json",
        help="fly this saved trajectory (`loadlift learn lspi --save-trajectory`) from the "
        "hover point instead of the mission's",
    )
    sitl.add_argument(
        "--logs",
        type=Path,
        default=None,
        help="folder for the children's logs (default: a temp folder)",
    )
    sitl.add_argument(
        "--timeout-s", type=float, default=600.0, help="give up on the mission after this long"
    )
    sitl.add_argument(
        "--zenoh-tls",
        action="store_true",
        help="fresh credentials in LOGS/credentials: Zenoh over mutual TLS with access control",
    )
    sitl.add_argument(
        "--autopilot",
        choices=["sim_link", "px4", "px4-sih"],
        default="sim_link",
        help="who flies: sim_link (the built-in PX4 stand-in flying the plant), px4 (real PX4 "
        "SITL firmware flying sim_link's plant over PX4's simulator interface, loads "
        "included) or px4-sih (real PX4 with its own SIH physics, no load)",
    )
    sitl.add_argument(
        "--px4-dir",
        type=Path,
        default=None,
        metavar="DIR",
        help="PX4 SITL build with bin/px4 and etc/ (a PX4 checkout's build/px4_sitl_default) "
        "for --autopilot px4 / px4-sih (default: $LOADLIFT_PX4_DIR)",
    )
    sitl.add_argument(
        "--sensor-noise",
        type=float,
        default=1.0,
        metavar="SCALE",
        help="with --autopilot px4: scale of the plant's sensor noise model, 0-100 (0: ideal "
        "sensors; docs/px4-hil.md)",
    )
    sitl.add_argument(
        "--mavlink-signing",
        action="store_true",
        help="a fresh MAVLink 2 signing key shared by sim_link and the vehicle processes "
        "(--autopilot sim_link only)",
    )
    from groundstation.fault_cli import add_fault_argument

    add_fault_argument(sitl)
    sitl.set_defaults(handler=_sitl)

    from groundstation.planning.cli_plan import add_analyze_parser, add_plan_parser

    add_plan_parser(commands)
    from groundstation.learning.cli_learn import add_learn_parser

    add_learn_parser(commands)
    analyses = add_analyze_parser(commands)
    _add_sim_link_analyses(commands, analyses)

    from groundstation.security import add_certs_parser

    add_certs_parser(commands)

    missions = commands.add_parser(
        "missions",
        help="list the shipped missions",
        description="List the shipped missions with their descriptions and files.",
    )
    missions.set_defaults(handler=_missions)

    sim = commands.add_parser(
        "sim", help="run the plant (same as python -m sim_link)", add_help=False
    )
    sim.add_argument("sim_args", nargs=argparse.REMAINDER)
    sim.set_defaults(handler=_sim)
    return parser


def _worth_saying(default: object) -> bool:
    # Identity for the flags: 0.0 == False, and a zero default is worth saying.
    return not (default is None or default is False or default is argparse.SUPPRESS) and (
        default != [] and default != ()
    )


class _DefaultsFormatter(argparse.HelpFormatter):
    """Appends "(default: ...)" to an option's help unless the help already speaks of its
    default, the option is required, or it has no default worth saying (None, a flag)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if (
            "default" in text.lower()
            or action.required
            or not _worth_saying(default)
            or isinstance(action, argparse._StoreConstAction | argparse._HelpAction)
        ):
            return text
        return f"{text} (default: %(default)s)".strip()


def _show_defaults(parser: argparse.ArgumentParser) -> None:
    """Every (sub)command's --help lists the defaults, also of options without a help text."""
    parser.formatter_class = _DefaultsFormatter
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                _show_defaults(child)
        elif not action.help and _worth_saying(action.default):
            action.help = "(default: %(default)s)"


def main(argv: Sequence[str] | None = None) -> int:
    arguments = list(sys.argv[1:] if argv is None else argv)
    if arguments[:1] == ["sim"]:
        # Everything after "sim" belongs to sim_link's own parser (--help included).
        from sim_link.__main__ import cli

        return cli(arguments[1:])
    parser = build_parser()
    _show_defaults(parser)
    args, unknown = parser.parse_known_args(arguments)
    if unknown:
        # Said by the subcommand that was given them, with its usage (not loadlift's).
        _chosen_parser(parser, args).error(f"unrecognized arguments: {' '.join(unknown)}")
    return int(args.handler(args))


def _chosen_parser(parser: argparse.ArgumentParser, args: argparse.Namespace) -> Any:
    """The innermost subcommand parser that ``args`` went through."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            name = getattr(args, action.dest, None)
            if name in action.choices:
                return _chosen_parser(action.choices[name], args)
    return parser


if __name__ == "__main__":
    sys.exit(main())

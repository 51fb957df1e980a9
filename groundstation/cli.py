"""The ``loadlift`` umbrella command. Subcommands import their modules lazily so ``--help`` is
instant and one subcommand's dependencies never slow another."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence


def _bench(args: argparse.Namespace) -> int:
    if args.target == "plant":
        from sim_link.bench import bench_plant

        result = bench_plant(steps=args.steps, batch=args.batch)
    else:  # argparse restricts the choices
        raise AssertionError(args.target)
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:40s} {value}")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from groundstation.demo import run_demo

    return run_demo(json_output=args.json, speed=args.speed)


def _sim(args: argparse.Namespace) -> int:
    from sim_link.__main__ import cli

    return cli(args.sim_args)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="loadlift",
        description="Fly PX4 quadrotors that carry loads: the built-in plant, benchmarks, demos.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    bench = commands.add_parser("bench", help="measure speed (JSON with --json)")
    bench.add_argument("target", choices=["plant"], help="what to measure")
    bench.add_argument("--json", action="store_true", help="print one JSON object")
    bench.add_argument("--steps", type=int, default=120_000, help="plant steps per timing")
    bench.add_argument("--batch", type=int, default=256, help="rollouts in the batched timing")
    bench.set_defaults(handler=_bench)

    demo = commands.add_parser(
        "demo",
        help="fly the reference maneuver on the built-in plant through MAVSDK",
        description=(
            "Start `python -m sim_link`, connect MAVSDK, take off to 1.5 m, fly 2 m north in 4 s "
            "on a cubic trajectory in offboard, hold 5 s, land, and report the load's residual "
            "swing."
        ),
    )
    demo.add_argument("--json", action="store_true", help="last stdout line is a JSON summary")
    demo.add_argument("--speed", type=float, default=1.0, help="sim speed factor")
    demo.set_defaults(handler=_demo)

    sim = commands.add_parser(
        "sim", help="run the plant (same as python -m sim_link)", add_help=False
    )
    sim.add_argument("sim_args", nargs=argparse.REMAINDER)
    sim.set_defaults(handler=_sim)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.handler(args))


if __name__ == "__main__":
    sys.exit(main())

"""``loadlift tune --identify FLIGHT``: fit the closed-loop tracking model to a flight (see
``identify``), and ``loadlift tune --write-excitation FILE.json``: the flight to fit it on.

These hang on sim_link's ``tune`` parser (``add_tune_parser``), which tunes the stand-in's own
controller; ``--identify`` instead learns how an autopilot (the stand-in or real PX4) tracks,
for the ground station's planners.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def add_identify_arguments(tune: argparse.ArgumentParser) -> None:
    """``--identify`` and its options on the ``tune`` parser; its handler dispatches."""
    group = tune.add_argument_group(
        "identification (instead of --controller)",
        "Fit the closed-loop DP's and the navigation planner's tracking model (position, "
        "velocity and attitude gains of the autopilot's cascade, as it flies) to a flight by "
        "least squares on the vehicle's position and the load angle, and write it as a model "
        "file (--output) that missions take as trajectory.tracking_model and `loadlift plan "
        "swing-free` as --tracking-model. Fly the excitation for it: `loadlift tune "
        "--write-excitation EXC.json`, then `loadlift sitl --autopilot px4 --trajectory "
        "EXC.json --record FLIGHT.rrd --json`.",
    )
    group.add_argument(
        "--identify",
        type=Path,
        default=None,
        metavar="FLIGHT.rrd",
        help="a Rerun recording of `loadlift sitl --record` (mission default, slung load)",
    )
    group.add_argument(
        "--reference",
        type=Path,
        default=None,
        metavar="TRAJECTORY.json",
        help="the trajectory file the flight flew (--trajectory): its exact velocity and "
        "acceleration instead of the recorded setpoints' derivatives",
    )
    group.add_argument(
        "--clock-rate",
        type=float,
        default=1.0,
        help="the autopilot's clock rate in the flight (its summary's autopilot_clock_rate)",
    )
    group.add_argument("--vehicle", type=int, default=1, help="the vehicle to identify")
    group.add_argument(
        "--write-excitation",
        type=Path,
        default=None,
        metavar="FILE.json",
        help="write the identification flight's trajectory (for `loadlift sitl --trajectory`)",
    )
    sim_link_handler = tune.get_default("handler")

    def handler(args: argparse.Namespace) -> int:
        if args.identify is not None or args.write_excitation is not None:
            if args.controller is not None:
                return _fail("--identify and --write-excitation take no --controller")
            return run_identify(args)
        if args.controller is None:
            return _fail("one of --controller, --identify or --write-excitation is required")
        return int(sim_link_handler(args))

    tune.set_defaults(handler=handler)


def _fail(message: str, code: int = 2) -> int:
    print(f"loadlift tune: error: {message}", file=sys.stderr)
    return code


def run_identify(args: argparse.Namespace) -> int:
    from groundstation.planning.identify import (
        IdentificationError,
        identify,
        read_recording_flight,
        save_excitation,
        save_model,
        with_known_reference,
    )
    from groundstation.planning.swing import TrackingModel
    from sim_link.physics.params import REFERENCE_SLUNG_LOAD, hummingbird

    result: dict[str, Any] = {}
    lines = []
    try:
        if args.write_excitation is not None:
            result["excitation"] = save_excitation(args.write_excitation)
            lines.append(
                f"excitation ({result['excitation']['duration_s']} s) written to "
                f"{args.write_excitation}; fly it: loadlift sitl --trajectory "
                f"{args.write_excitation} --record FLIGHT.rrd"
            )
        if args.identify is not None:
            if args.output is None:
                raise IdentificationError("--identify needs --output MODEL.json")
            flight = read_recording_flight(args.identify, args.vehicle, args.clock_rate)
            derivatives = None
            if args.reference is not None:
                from groundstation.learning.flown import load_trajectory_file

                flight, derivatives, start = with_known_reference(
                    flight, load_trajectory_file(args.reference)
                )
                result["reference_start_s"] = round(start, 3)
            initial = TrackingModel.from_plant(hummingbird, REFERENCE_SLUNG_LOAD)
            identification = identify(flight, initial, derivatives=derivatives)
            save_model(identification, args.output)
            result["identification"] = identification.summary()
            result["output"] = str(args.output)
            s = result["identification"]
            lines.append(
                f"identified from {args.identify} ({s['samples']} samples): "
                + ", ".join(f"{k} {v}" for k, v in s["parameters"].items())
                + f", reference delay {s['delay_s']} s"
            )
            lines.append(
                f"  fit RMS: position {s['initial_position_rms_m']} -> {s['position_rms_m']} m, "
                f"load angle {s['initial_angle_rms_deg']} -> {s['angle_rms_deg']} deg "
                "(the stand-in's gains -> identified)"
            )
            lines.append(f"  model written to {args.output}")
    except ValueError as error:
        return _fail(str(error))
    except OSError as error:
        return _fail(str(error), 1)
    for line in lines:
        print(line, file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(result, allow_nan=False))
    return 0

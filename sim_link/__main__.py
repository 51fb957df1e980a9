"""``python -m sim_link``: the built-in plant behind PX4-SITL-like MAVLink endpoints."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

from sim_link.autopilot.controller import ControllerGains
from sim_link.autopilot.laws import ControllerKind, LawGains, gains_from_dict
from sim_link.hil import MAX_INSTANCES, HilConfig, SensorNoise
from sim_link.hil import main as hil_main
from sim_link.mavlink_endpoint import Frames, Home
from sim_link.physics.params import PRESETS
from sim_link.physics.shared_payload import SharedPayload
from sim_link.signing import load_signing_key
from sim_link.world import MAX_VEHICLES, LoadKind, WorldConfig, main

SHARED = "shared"


def _triple(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected three comma-separated numbers, got {text!r}")
    try:
        return (float(parts[0]), float(parts[1]), float(parts[2]))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected numbers, got {text!r}") from None


class _DefaultsFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows an option's default unless its help already says it or there is none (None)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default is None or "default" in text.lower():
            return text
        return super()._get_help_string(action) or text


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m sim_link",
        description=(
            "Simulate N quadrotors (optionally carrying loads) with a PX4-like flight controller. "
            "Each vehicle speaks MAVLink 2 on PX4 SITL's ports: instance i (system id i+1) sends "
            "its offboard/API link to UDP 14540+i (listen there with udpin://0.0.0.0:14540+i) "
            "and its ground-control link to 14550."
        ),
        formatter_class=_DefaultsFormatter,
    )
    parser.add_argument(
        "--vehicles",
        type=int,
        default=1,
        help=f"number of vehicles (1-{MAX_VEHICLES}; 1-{MAX_INSTANCES} with --hil)",
    )
    parser.add_argument(
        "--speed", type=float, default=1.0, help="simulated seconds per wall second"
    )
    parser.add_argument(
        "--preset", choices=sorted(PRESETS), default="hummingbird", help="vehicle parameters"
    )
    parser.add_argument(
        "--load",
        choices=[*(k.value for k in LoadKind), SHARED],
        default="slung",
        help="load carried by every vehicle; shared: one payload on a cable from each vehicle "
        "(the vehicles start on a ring around home, the payload on the ground below)",
    )
    parser.add_argument(
        "--load-mass-kg",
        type=float,
        default=None,
        help="load mass (default 0.1 per vehicle; shared payload 0.2)",
    )
    parser.add_argument(
        "--cable-length-m",
        type=float,
        default=None,
        help="slung load cable (default 0.6; each shared-payload cable 1.2)",
    )
    parser.add_argument(
        "--payload-ring-radius-m",
        type=float,
        default=0.85,
        help="shared payload: radius of the ring the vehicles start on",
    )
    parser.add_argument(
        "--fixed-load-position-frd-m",
        type=_triple,
        default=(0.0, 0.0, 0.05),
        metavar="X,Y,Z",
        help="fixed load centre of mass in the body frame",
    )
    parser.add_argument(
        "--cog-offset-m",
        type=_triple,
        default=(0.0, 0.0, 0.0),
        metavar="X,Y,Z",
        help="vehicle CoG offset from the body origin, FRD",
    )
    parser.add_argument(
        "--controller",
        choices=[k.value for k in ControllerKind],
        default=None,
        help="flight-control law: cascade (PX4-like, the default), lead-lag (Palunko 3.1), fl "
        "(feedback linearization, 3.2) or adaptive-fl (adaptive CoG estimate, 4.2; streams "
        "DEBUG_VECT COG_EST)",
    )
    parser.add_argument(
        "--gains",
        type=Path,
        default=None,
        metavar="GAINS.json",
        help="controller gains file, e.g. written by `loadlift tune --output`; sets the "
        "controller when --controller is not given",
    )
    parser.add_argument(
        "--home",
        type=_triple,
        default=(47.397742, 8.545594, 488.0),
        metavar="LAT,LON,ALT",
        help="home position (deg, deg, m AMSL)",
    )
    parser.add_argument(
        "--spacing-m", type=float, default=2.0, help="vehicle i starts this far east of vehicle i-1"
    )
    parser.add_argument(
        "--frames",
        choices=[f.value for f in Frames],
        default=None,
        help="local NED frame of each vehicle on MAVLink (default per-vehicle); per-vehicle: "
        "each vehicle's local NED starts at its spawn point, as PX4's EKF2 does "
        "(GPS_GLOBAL_ORIGIN says where); shared: one arena frame for all, as motion capture "
        "(origin at --home)",
    )
    parser.add_argument(
        "--duration-s",
        type=float,
        default=None,
        help="stop after this much simulated time (default: run until Ctrl-C)",
    )
    parser.add_argument(
        "--remote-host",
        default="127.0.0.1",
        help="where the MAVLink links send (the vehicle process / GCS host)",
    )
    parser.add_argument(
        "--offboard-port-base",
        type=int,
        default=14540,
        help="offboard link remote port of instance 0",
    )
    parser.add_argument(
        "--local-port-base", type=int, default=14580, help="offboard link local port of instance 0"
    )
    parser.add_argument(
        "--gcs-local-port-base",
        type=int,
        default=18570,
        help="ground-control local port of instance 0",
    )
    parser.add_argument("--gcs-port", type=int, default=14550, help="ground-control remote port")
    parser.add_argument(
        "--mavlink-signing-key",
        type=Path,
        default=None,
        metavar="FILE",
        help="MAVLink 2 signing (as PX4): sign everything sent, ignore unsigned or wrongly "
        "signed input; FILE holds the 32-byte key as 64 hex digits (loadlift certs writes one)",
    )
    parser.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="SPEC",
        help="inject a fault (repeatable): link:vehicle=N,loss=PCT,latency_ms=MS,jitter_ms=MS,"
        "duplicate=PCT,corrupt=PCT | motor:vehicle=N,index=I[,off=0|1] | "
        "cog:vehicle=N,x_m=X,y_m=Y,z_m=Z | gust:vehicle=N,north_n=F,east_n=F,down_n=F,"
        "duration_s=S; append @t=SECONDS (simulated time) to schedule it",
    )
    parser.add_argument(
        "--fault-port",
        type=int,
        default=None,
        help="accept live fault SPECs (no @t=) as UDP datagrams on 127.0.0.1:PORT",
    )
    hil = parser.add_argument_group(
        "HIL (--hil)",
        "sim_link as PX4's simulator: real PX4 firmware (PX4_SIM_MODEL=none_iris) connects to "
        "TCP 4560+i and flies the plant in lockstep; the load goes to the vehicle process",
    )
    hil.add_argument(
        "--hil",
        action="store_true",
        help="serve PX4's simulator_mavlink interface instead of the built-in flight controller",
    )
    hil.add_argument(
        "--hil-port-base", type=int, default=4560, help="TCP port PX4 instance 0 connects to"
    )
    hil.add_argument(
        "--system-id-base",
        type=int,
        default=1,
        help="MAVLink system id of the first PX4 (PX4 SITL instance i has i+1); the load "
        "message of vehicle i goes out under system id BASE+i",
    )
    hil.add_argument(
        "--sensor-noise",
        type=float,
        default=1.0,
        metavar="SCALE",
        help="scale of the sensor noise and bias model, 0-100 (0: ideal sensors)",
    )
    hil.add_argument("--seed", type=int, default=0, help="random seed of the sensor noise (>= 0)")
    parser.add_argument(
        "--events",
        type=Path,
        default=None,
        metavar="PATH.jsonl",
        help="write faults, flight-mode changes and 20 Hz poses as JSON lines",
    )
    return parser


def _controller_and_gains(
    args: argparse.Namespace,
) -> tuple[ControllerKind, ControllerGains | None, LawGains | None]:
    controller = ControllerKind(args.controller) if args.controller else None
    if args.gains is None:
        return controller or ControllerKind.CASCADE, None, None
    try:
        data = json.loads(args.gains.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise ValueError(f"--gains {args.gains}: cannot read: {error}") from None
    try:
        kind, gains = gains_from_dict(data)
    except ValueError as error:
        raise ValueError(f"--gains {args.gains}: {error}") from None
    if controller is not None and controller != kind:
        raise ValueError(
            f"--gains {args.gains} holds {kind.value} gains but --controller is {controller.value}"
        )
    if isinstance(gains, ControllerGains):
        return kind, gains, None
    return kind, None, gains


def config_from_args(argv: Sequence[str] | None = None) -> WorldConfig:
    args = build_parser().parse_args(argv)
    controller, cascade_gains, law_gains = _controller_and_gains(args)
    lat, lon, alt = args.home
    signing_key = load_signing_key(args.mavlink_signing_key) if args.mavlink_signing_key else None
    shared = args.load == SHARED
    payload = (
        SharedPayload(
            mass_kg=0.2 if args.load_mass_kg is None else args.load_mass_kg,
            cable_length_m=1.2 if args.cable_length_m is None else args.cable_length_m,
        )
        if shared
        else None
    )
    return WorldConfig(
        vehicles=args.vehicles,
        speed=args.speed,
        preset=args.preset,
        load=LoadKind.NONE if shared else LoadKind(args.load),
        load_mass_kg=0.1 if args.load_mass_kg is None else args.load_mass_kg,
        cable_length_m=0.6 if args.cable_length_m is None else args.cable_length_m,
        shared_payload=payload,
        payload_ring_radius_m=args.payload_ring_radius_m,
        fixed_load_position_frd_m=args.fixed_load_position_frd_m,
        cog_offset_m=args.cog_offset_m,
        home=Home(lat, lon, alt),
        spacing_m=args.spacing_m,
        frames=Frames(args.frames or Frames.PER_VEHICLE.value),
        duration_s=args.duration_s,
        remote_host=args.remote_host,
        offboard_remote_port_base=args.offboard_port_base,
        offboard_local_port_base=args.local_port_base,
        gcs_local_port_base=args.gcs_local_port_base,
        gcs_remote_port=args.gcs_port,
        controller=controller,
        law_gains=law_gains,
        gains=cascade_gains or ControllerGains(),
        mavlink_signing_key=signing_key,
        faults=tuple(args.fault),
        fault_port=args.fault_port,
        events_path=args.events,
    )


_NOT_WITH_HIL = {
    "controller": "PX4 is the flight controller",
    "gains": "PX4 is the flight controller",
    "fault": "faults are injected by the built-in autopilot",
    "fault_port": "faults are injected by the built-in autopilot",
    "mavlink_signing_key": "PX4 signs its own links",
    "events": "the event log is the built-in autopilot's",
    "frames": "PX4's EKF2 sets each vehicle's local frame",
}


def hil_config_from_args(args: argparse.Namespace) -> HilConfig:
    for name, why in _NOT_WITH_HIL.items():
        value = getattr(args, name)
        if value not in (None, [], ()):
            option = "--" + name.replace("_", "-")
            raise ValueError(f"{option} does not apply with --hil ({why})")
    shared = args.load == SHARED
    lat, lon, alt = args.home
    return HilConfig(
        vehicles=args.vehicles,
        speed=args.speed,
        preset=args.preset,
        load=LoadKind.NONE if shared else LoadKind(args.load),
        shared_payload=SharedPayload(
            mass_kg=0.2 if args.load_mass_kg is None else args.load_mass_kg,
            cable_length_m=1.2 if args.cable_length_m is None else args.cable_length_m,
        )
        if shared
        else None,
        payload_ring_radius_m=args.payload_ring_radius_m,
        load_mass_kg=0.1 if args.load_mass_kg is None else args.load_mass_kg,
        cable_length_m=0.6 if args.cable_length_m is None else args.cable_length_m,
        fixed_load_position_frd_m=args.fixed_load_position_frd_m,
        home=Home(lat, lon, alt),
        spacing_m=args.spacing_m,
        hil_port_base=args.hil_port_base,
        system_id_base=args.system_id_base,
        load_host=args.remote_host,
        load_port_base=args.offboard_port_base,
        noise=SensorNoise().scaled(args.sensor_noise),
        seed=args.seed,
        duration_s=args.duration_s,
    )


_HIL_ONLY = {
    "hil_port_base": 4560,
    "system_id_base": 1,
    "sensor_noise": 1.0,
    "seed": 0,
}


def cli(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
        if not args.hil:
            for name, default in _HIL_ONLY.items():
                if getattr(args, name) != default:
                    option = "--" + name.replace("_", "-")
                    raise ValueError(f"{option} applies only with --hil")
        if args.hil:
            hil_config = hil_config_from_args(args)
        else:
            config = config_from_args(argv)
    except ValueError as error:
        print(f"sim_link: error: {error}", file=sys.stderr)
        return 2
    try:
        if args.hil:
            hil_main(hil_config)
            return 0
        main(config)
    except OSError as error:
        print(f"sim_link: error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(cli())

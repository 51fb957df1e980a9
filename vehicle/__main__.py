"""``python -m vehicle``: one vehicle process (MAVSDK to the autopilot, Zenoh to the ground)."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path

from vehicle.interface import Keys, zenoh_settings_problem
from vehicle.mavlink_signing import load_signing_key
from vehicle.offboard_loop import VehicleConfig, main
from vehicle.safety import AttitudeGains, Limits
from vehicle.zenoh_bridge import ZenohSettings


def _floats(count: int):  # type: ignore[no-untyped-def]
    def parse(text: str) -> tuple[float, ...]:
        parts = text.split(",")
        if len(parts) != count:
            raise argparse.ArgumentTypeError(f"expected {count} comma-separated numbers")
        try:
            return tuple(float(p) for p in parts)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected numbers, got {text!r}") from None

    return parse


class _DefaultsFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows an option's default unless its help already says it or there is none (None)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default is None or action.required or "default" in text.lower():
            return text
        return super()._get_help_string(action) or text


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m vehicle",
        description=(
            "One vehicle process: flies PX4 (SITL, hardware) or sim_link through MAVSDK in "
            "offboard, takes commands and trajectories from the ground station over Zenoh, and "
            "publishes telemetry. Only --autopilot differs between the plant and real PX4."
        ),
        formatter_class=_DefaultsFormatter,
    )
    parser.add_argument(
        "--id",
        type=int,
        required=True,
        dest="vehicle_id",
        help="vehicle id (1..255); Zenoh keys <prefix>/<fleet>/vehicle/<id>/...",
    )
    parser.add_argument(
        "--autopilot",
        default=None,
        help="MAVSDK connection URL (default udpin://0.0.0.0:14539+id, i.e. PX4 "
        "SITL instance id-1); e.g. serial:///dev/ttyACM0:921600",
    )
    parser.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE.json5",
        help="Zenoh config (routers, TLS, access control); overrides the "
        "--zenoh-* endpoint options",
    )
    parser.add_argument(
        "--zenoh-connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to connect to (repeatable; default tcp/127.0.0.1:7447, "
        "where the ground station listens)",
    )
    parser.add_argument(
        "--zenoh-listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to listen on as well (repeatable), e.g. for a ground station that connects",
    )
    parser.add_argument("--prefix", default="loadlift", help="Zenoh key prefix")
    parser.add_argument("--fleet", default="default", help="fleet name in the keys")
    parser.add_argument(
        "--rate-hz",
        type=float,
        default=VehicleConfig.rate_hz,
        help="offboard setpoint rate, 1-250 (default %(default)s; on a lossy link a lost "
        "setpoint is replaced one period later)",
    )
    parser.add_argument(
        "--telemetry-rate-hz", type=float, default=50.0, help="telemetry to the ground, 1-250"
    )
    parser.add_argument(
        "--max-latency-lookahead-s",
        type=float,
        default=VehicleConfig.max_latency_lookahead_s,
        help="sample the trajectory ahead of now by the autopilot link's measured one-way "
        "latency (MAVLink TIMESYNC), at most this much; 0 turns it off (default %(default)s)",
    )
    parser.add_argument(
        "--attitude-mode",
        action="store_true",
        help="send attitude + thrust from the vehicle's own outer loop",
    )
    parser.add_argument(
        "--hover-thrust",
        type=float,
        default=AttitudeGains().hover_thrust,
        help="normalized hover thrust for --attitude-mode (PX4 MPC_THR_HOVER)",
    )
    parser.add_argument(
        "--max-speed-m-s",
        type=float,
        default=Limits().max_speed_m_s,
        help="trajectories faster than this are refused; setpoints are clamped to it",
    )
    parser.add_argument(
        "--max-acceleration-m-s2",
        type=float,
        default=Limits().max_acceleration_m_s2,
        help="trajectories accelerating harder are refused; setpoints are clamped to it",
    )
    parser.add_argument(
        "--max-tilt-deg",
        type=float,
        default=round(math.degrees(Limits().max_tilt_rad), 3),
        help="tilt limit of the vehicle's own attitude commands (--attitude-mode)",
    )
    parser.add_argument(
        "--min-altitude-m",
        type=float,
        default=Limits().min_altitude_m,
        help="geofence floor: lowest altitude above home (take-offs and trajectories)",
    )
    parser.add_argument(
        "--max-altitude-m",
        type=float,
        default=Limits().max_altitude_m,
        help="geofence ceiling: highest altitude above home (take-offs and trajectories)",
    )
    parser.add_argument(
        "--geofence-m",
        type=_floats(4),
        default=(-20.0, 20.0, -20.0, 20.0),
        metavar="N_MIN,N_MAX,E_MIN,E_MAX",
        help="horizontal geofence, local NED",
    )
    parser.add_argument(
        "--groundstation-timeout-s",
        type=float,
        default=1.0,
        help="ground station silent this long: hold",
    )
    parser.add_argument(
        "--land-delay-s",
        type=float,
        default=5.0,
        help="after holding for a lost ground station, land after this long",
    )
    parser.add_argument(
        "--mavlink-signing-key",
        type=Path,
        default=None,
        metavar="FILE",
        help="sign the autopilot link with MAVLink 2 signing (the autopilot must hold the same "
        "key, e.g. PX4 via SETUP_SIGNING over USB); FILE holds 64 hex digits. udpin:// only",
    )
    parser.add_argument(
        "--discovery-timeout-s",
        type=float,
        default=60.0,
        help="give up if no autopilot appears within this time",
    )
    return parser


def config_from_args(argv: Sequence[str] | None = None) -> VehicleConfig:
    args = build_parser().parse_args(argv)
    north_min, north_max, east_min, east_max = args.geofence_m
    limits = Limits(
        max_speed_m_s=args.max_speed_m_s,
        max_acceleration_m_s2=args.max_acceleration_m_s2,
        max_tilt_rad=math.radians(args.max_tilt_deg),
        min_altitude_m=args.min_altitude_m,
        max_altitude_m=args.max_altitude_m,
        north_min_m=north_min,
        north_max_m=north_max,
        east_min_m=east_min,
        east_max_m=east_max,
    )
    problem = zenoh_settings_problem(
        args.zenoh_config, args.zenoh_listen or (), args.zenoh_connect or ()
    )
    if problem:
        raise ValueError(problem)
    zenoh = ZenohSettings(
        config_file=args.zenoh_config,
        connect=tuple(args.zenoh_connect) if args.zenoh_connect else ("tcp/127.0.0.1:7447",),
        listen=tuple(args.zenoh_listen or ()),
    )
    url = args.autopilot or f"udpin://0.0.0.0:{14539 + args.vehicle_id}"
    return VehicleConfig(
        vehicle_id=args.vehicle_id,
        autopilot_url=url,
        zenoh=zenoh,
        keys=Keys(args.prefix, args.fleet),
        rate_hz=args.rate_hz,
        telemetry_rate_hz=args.telemetry_rate_hz,
        max_latency_lookahead_s=args.max_latency_lookahead_s,
        limits=limits,
        attitude_mode=args.attitude_mode,
        attitude_gains=AttitudeGains(hover_thrust=args.hover_thrust),
        groundstation_timeout_s=args.groundstation_timeout_s,
        groundstation_lost_land_delay_s=args.land_delay_s,
        discovery_timeout_s=args.discovery_timeout_s,
        mavlink_signing_key=(
            load_signing_key(args.mavlink_signing_key) if args.mavlink_signing_key else None
        ),
    )


def cli(argv: Sequence[str] | None = None) -> int:
    try:
        config = config_from_args(argv)
    except ValueError as error:
        print(f"vehicle: error: {error}", file=sys.stderr)
        return 2
    try:
        main(config)
    except Exception as error:  # report, do not dump a traceback on the operator
        print(f"vehicle {config.vehicle_id}: error: {error}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(cli())

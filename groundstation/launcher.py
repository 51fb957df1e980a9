"""``loadlift sitl``: the whole system on one machine, each part its own OS process.

Starts ``python -m sim_link``, N ``python -m vehicle`` and ``python -m groundstation run``,
waits for the mission, prints the summary, and shuts everything down — also on Ctrl-C, on a
failure, or when a child dies. The mission file is validated before anything starts. The
children's logs go to ``<logs>/<name>.log``; their tails are shown when something fails.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from groundstation import px4_sitl
from groundstation.fault_run import FaultRun, check_faults
from groundstation.mission import Mission, MissionError, load_mission
from groundstation.processes import (
    Child,
    free_tcp_port,
    free_udp_block,
    sim_link_port_args,
    spawn,
    wait_plant_ready,
)
from vehicle.interface import FrameMode


@dataclass(frozen=True)
class SitlConfig:
    mission: str = "default"
    vehicles: int | None = None
    record_path: Path | None = None
    viewer: str = "none"
    speed: float = 1.0
    json_output: bool = False
    logs_dir: Path | None = None
    timeout_s: float = 600.0
    trajectory_file: str | None = None  # a saved trajectory to fly instead of the mission's
    zenoh_tls: bool = False  # fresh credentials: mutual TLS and access control on Zenoh
    mavlink_signing: bool = False  # a fresh MAVLink 2 signing key for the autopilot links
    faults: tuple[str, ...] = ()  # fault SPECs (sim_link.faults grammar), @t= after first arm
    autopilot: str = "sim_link"  # sim_link | px4 (real PX4 flying the plant, HIL) | px4-sih
    px4_dir: Path | None = None  # PX4 SITL build (bin/px4, etc/); else $LOADLIFT_PX4_DIR
    sensor_noise: float = 1.0  # scale of the HIL plant's sensor noise model (--autopilot px4)


AUTOPILOTS = ("sim_link", "px4", "px4-sih")
PX4_READY_TIMEOUT_S = 120.0


def _vehicle_limit_args(mission: Mission) -> list[str]:
    limits = mission.limits
    return [
        "--max-speed-m-s",
        str(limits.max_speed_m_s),
        "--max-acceleration-m-s2",
        str(limits.max_acceleration_m_s2),
        "--max-tilt-deg",
        str(math.degrees(limits.max_tilt_rad)),
        "--min-altitude-m",
        str(limits.min_altitude_m),
        "--max-altitude-m",
        str(limits.max_altitude_m),
        # "=" form: the value starts with "-", which argparse would take for an option.
        f"--geofence-m={limits.north_min_m},{limits.north_max_m},"
        f"{limits.east_min_m},{limits.east_max_m}",
    ]


@dataclass
class _SecureArgs:
    sim_link: list[str]
    vehicles: dict[int, list[str]]
    groundstation: list[str]


def _secure_args(config: SitlConfig, mission: Mission, logs: Path, endpoint: str) -> _SecureArgs:
    """Credentials in ``logs/credentials`` and the options that hand them to each process."""
    secured = _SecureArgs([], {}, [])
    if not (config.zenoh_tls or config.mavlink_signing):
        return secured
    from groundstation.security import CertsConfig, write_credentials

    ids = [spec.id for spec in mission.vehicles]
    written = write_credentials(
        CertsConfig(
            logs / "credentials",
            vehicles=max(ids),
            listen_endpoint=endpoint,
            connect_endpoint=endpoint,
            force=True,
        )
    )
    by_id = {v["id"]: v for v in written["vehicles"]}
    if config.mavlink_signing:
        # sim_link takes one key for all its vehicles: every vehicle gets that one.
        key = by_id[ids[0]]["mavlink_signing_key"]
        secured.sim_link = ["--mavlink-signing-key", key]
        for vehicle_id in ids:
            secured.vehicles[vehicle_id] = ["--mavlink-signing-key", key]
    if config.zenoh_tls:
        for vehicle_id in ids:
            secured.vehicles[vehicle_id] = [
                *secured.vehicles.get(vehicle_id, []),
                "--zenoh-config",
                by_id[vehicle_id]["zenoh_config"],
            ]
        secured.groundstation = ["--zenoh-config", written["groundstation"]["zenoh_config"]]
    else:
        for vehicle_id in ids:
            secured.vehicles[vehicle_id] += ["--zenoh-connect", endpoint.replace("tls/", "tcp/")]
    return secured


def _backend_refusal(config: SitlConfig, mission: Mission) -> str | None:
    """Why this run cannot fly with the autopilot it names (None when it can)."""
    if config.autopilot not in AUTOPILOTS:
        return f"--autopilot must be one of {', '.join(AUTOPILOTS)}, got {config.autopilot!r}"
    if not (math.isfinite(config.sensor_noise) and 0.0 <= config.sensor_noise <= 100.0):
        return f"--sensor-noise must be in [0, 100], got {config.sensor_noise}"
    if config.sensor_noise != 1.0 and config.autopilot != "px4":
        return "--sensor-noise is the HIL plant's: use it with --autopilot px4"
    if config.autopilot == "sim_link":
        if config.px4_dir is not None:
            return "--px4-dir is for --autopilot px4 or px4-sih (sim_link needs no PX4 build)"
        return None
    if config.faults:
        return "--fault injects faults into sim_link's built-in autopilot: use --autopilot sim_link"
    if config.mavlink_signing:
        return "--mavlink-signing is sim_link's; PX4 SITL's links are not signed here"
    if mission.plant.load == "shared" and config.autopilot == "px4-sih":
        return f"mission {mission.name} carries a shared payload: SIH flies no load (use px4)"
    if len(mission.vehicles) > px4_sitl.MAX_INSTANCES:
        return f"at most {px4_sitl.MAX_INSTANCES} PX4 instances run side by side"
    return None


def _px4_parameters(mission: Mission) -> dict[str, str]:
    """The airframe parameters for the mission's plant (its load, or its share of a shared
    payload)."""
    from sim_link.physics.params import preset
    from sim_link.px4_airframe import parameter_environment

    shared = mission.plant.shared_payload()
    carried = 0.0 if shared is None else shared.mass_kg / len(mission.vehicles)
    env = parameter_environment(
        preset("hummingbird"), mission.plant.make_load(), carried_mass_kg=carried
    )
    return {name.removeprefix("PX4_PARAM_"): value for name, value in env.items()}


def _sih_spawn_parameters(east_m: float) -> dict[str, str]:
    """SIH's own spawn point: ``east_m`` east of home (as sim_link lays vehicles out)."""
    from sim_link.mavlink_endpoint import Home

    home = Home()
    lat, lon, alt = home.to_global(0.0, east_m, 0.0)
    return {"SIH_LOC_LAT0": f"{lat:.7f}", "SIH_LOC_LON0": f"{lon:.7f}", "SIH_LOC_H0": f"{alt:g}"}


def run_sitl(config: SitlConfig) -> int:
    """The launcher; returns the process exit code."""
    try:
        mission = load_mission(config.mission, config.vehicles, config.trajectory_file)
    except MissionError as error:
        print(f"loadlift sitl: error: {error}", file=sys.stderr)
        return 2
    if not (math.isfinite(config.speed) and 0.05 <= config.speed <= 50.0):
        print(
            f"loadlift sitl: error: --speed must be in [0.05, 50], got {config.speed}",
            file=sys.stderr,
        )
        return 2
    if not (math.isfinite(config.timeout_s) and config.timeout_s > 0.0):
        print(
            f"loadlift sitl: error: --timeout-s must be > 0, got {config.timeout_s}",
            file=sys.stderr,
        )
        return 2
    px4_dir: Path | None = None
    refusal = _backend_refusal(config, mission)
    if refusal:
        print(f"loadlift sitl: error: {refusal}", file=sys.stderr)
        return 2
    if config.autopilot != "sim_link":
        try:
            px4_dir = px4_sitl.find_px4_dir(config.px4_dir)
        except px4_sitl.Px4Error as error:
            print(f"loadlift sitl: error: {error}", file=sys.stderr)
            return 2
    if config.speed != 1.0 and mission.consensus is not None:
        # The vehicles fly on the plant's clock (their autopilot's, via TIMESYNC) and the
        # default runner converts its waits with the rate they report; the consensus runner
        # does not yet.
        print(
            "loadlift sitl: note: with --speed the vehicles fly on the plant's clock, but the "
            "ground station's consensus runner (its virtual leader, waits and sync metrics) "
            "still runs on wall time",
            file=sys.stderr,
        )
    try:
        specs = check_faults(config.faults, [v.id for v in mission.vehicles])
    except ValueError as error:
        print(f"loadlift sitl: error: --fault: {error}", file=sys.stderr)
        return 2
    if specs and config.zenoh_tls:
        # The fault report watches the vehicles through a plain Zenoh observer session.
        print("loadlift sitl: error: --fault and --zenoh-tls cannot be combined", file=sys.stderr)
        return 2
    vehicles = len(mission.vehicles)
    logs = config.logs_dir or Path(tempfile.mkdtemp(prefix="loadlift-sitl-"))
    logs.mkdir(parents=True, exist_ok=True)
    # One block for every UDP port of the run: two blocks probed one after the other can
    # overlap (each probe frees its ports), and sim_link then finds its fault port taken.
    plant_ports = 3 * vehicles + 1
    base = free_udp_block(plant_ports + (1 if specs else 0))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    secured = _secure_args(config, mission, logs, endpoint.replace("tcp/", "tls/"))
    children: list[Child] = []
    named: dict[str, Child] = {}
    fault_run: FaultRun | None = None
    fault_args: list[str] = []
    observer_args: list[str] = []
    events_path = logs / "plant_events.jsonl"
    if specs:
        fault_port = base + plant_ports
        observer = f"tcp/127.0.0.1:{free_tcp_port()}"
        fault_args = ["--fault-port", str(fault_port)]
        observer_args = ["--zenoh-connect", observer]
    summary: dict[str, Any] = {"ok": False, "mission": mission.name}
    interrupted = False

    def on_signal(signum: int, _frame: object) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_signal)

    def start_plant() -> tuple[Child, Path]:
        """sim_link, or a fresh one after a plant restart (a new log and event log; it is
        stopped last, with the first)."""
        starts = sum(1 for c in children if c.name.startswith("sim_link"))
        events = events_path if starts == 0 else logs / f"plant_events.restart{starts}.jsonl"
        port_args = (
            [
                "--hil",
                "--vehicles",
                str(vehicles),
                "--hil-port-base",
                str(px4_sitl.SIMULATOR_PORT_BASE + px4_base),
                "--system-id-base",
                str(px4_base + 1),
                "--offboard-port-base",
                str(px4_sitl.OFFBOARD_PORT_BASE + px4_base),
                "--sensor-noise",
                str(config.sensor_noise),
            ]
            if config.autopilot == "px4"
            else sim_link_port_args(base, vehicles)
        )
        plant_args = (
            []
            if config.autopilot == "px4"
            else [
                "--controller",
                mission.plant.controller,
                # The plant lays out the frames the mission declares: each vehicle its own (as
                # PX4 with GPS), or one arena frame (as motion capture).
                "--frames",
                "shared" if mission.fleet.frame == FrameMode.SHARED else "per-vehicle",
                *secured.sim_link,
                *fault_args,
                *(["--events", str(events)] if specs else []),
            ]
        )
        child = spawn(
            "sim_link" if starts == 0 else f"sim_link restart {starts}",
            [
                "-m",
                "sim_link",
                *port_args,
                "--speed",
                str(config.speed),
                "--load",
                mission.plant.load,
                "--load-mass-kg",
                str(mission.plant.load_mass_kg),
                "--cable-length-m",
                str(mission.plant.cable_length_m),
                "--payload-ring-radius-m",
                str(mission.plant.payload_ring_radius_m),
                *plant_args,
            ],
            logs,
        )
        children.insert(0, child)
        named["sim_link"] = child
        return child, events

    px4_instances: list[px4_sitl.Px4Instance] = []
    px4_slots: px4_sitl.InstanceSlots | None = None
    px4_base = 0
    if px4_dir is not None:
        try:
            px4_slots = px4_sitl.reserve_instances(vehicles)
        except px4_sitl.Px4Error as error:
            print(f"loadlift sitl: error: {error}", file=sys.stderr)
            return 1
        px4_base = px4_slots.base

    def start_px4() -> None:
        """N PX4 instances. SIH: each spawns at its own point and keeps its own local frame,
        as on a field. HIL: each local frame is moved onto the plant's arena frame (its origin
        set before arming), because the plant's load feed, like a motion-capture feed, is in
        that frame."""
        assert px4_dir is not None
        from sim_link.mavlink_endpoint import Home

        sih = config.autopilot == "px4-sih"
        parameters = {} if sih else _px4_parameters(mission)
        for index in range(vehicles):
            spawn_point = _sih_spawn_parameters(2.0 * index) if sih else {}
            px4_instances.append(
                px4_sitl.start_instance(
                    px4_dir,
                    px4_base + index,
                    logs / f"px4-{index}",
                    px4_sitl.MODEL_SIH if sih else px4_sitl.MODEL_HIL,
                    {**parameters, **spawn_point},
                )
            )
        px4_sitl.wait_ready(px4_instances, min(config.timeout_s, PX4_READY_TIMEOUT_S))
        if sih:
            return
        home = Home()
        for instance in px4_instances:
            px4_sitl.set_global_origin(
                instance.instance, home.latitude_deg, home.longitude_deg, home.altitude_m
            )

    try:
        if config.autopilot != "px4-sih":
            plant, _ = start_plant()
            wait_plant_ready(plant, config.timeout_s)
        if px4_dir is not None:
            start_px4()
        if specs:
            fault_run = FaultRun(
                specs, [v.id for v in mission.vehicles], fault_port, events_path, observer
            )

        def start_vehicle(vehicle_id: int) -> Child:
            index = next(i for i, v in enumerate(mission.vehicles) if v.id == vehicle_id)
            key = f"vehicle {vehicle_id}"
            starts = sum(
                1 for c in children if c.name == key or c.name.startswith(f"{key} restart ")
            )
            child = spawn(
                key if starts == 0 else f"{key} restart {starts}",  # keeps the first log
                [
                    "-m",
                    "vehicle",
                    "--id",
                    str(vehicle_id),
                    "--autopilot",
                    px4_instances[index].offboard_url
                    if px4_instances
                    else f"udpin://0.0.0.0:{base + index}",
                    *(secured.vehicles.get(vehicle_id) or ["--zenoh-connect", endpoint]),
                    *observer_args,
                    *_vehicle_limit_args(mission),
                ],
                logs,
            )
            children.insert(-1 if "groundstation" in named else len(children), child)
            named[key] = child
            return child

        for spec in mission.vehicles:
            start_vehicle(spec.id)
        station_args = [
            "-m",
            "groundstation",
            "run",
            # Children run in the repository root: hand them absolute paths.
            str(Path(mission.source).resolve()),
            *(secured.groundstation or ["--zenoh-listen", endpoint]),
            "--json",
            "--viewer",
            config.viewer,
        ]
        if config.vehicles is not None:
            station_args += ["--vehicles", str(config.vehicles)]
        if mission.trajectory.file is not None:
            station_args += ["--trajectory", mission.trajectory.file]
        if config.record_path is not None:
            station_args += ["--record", str(config.record_path.resolve())]
        station = spawn("groundstation", station_args, logs, to_terminal=True)
        children.append(station)
        named["groundstation"] = station
        deadline = time.monotonic() + config.timeout_s
        while True:
            if fault_run is not None:
                fault_run.poll(named, start_vehicle, start_plant)
            # A dead child first: the ground station may notice it (and exit) in the same
            # instant, and then the child's death is the cause worth reporting.
            for name, child in named.items():
                killed = fault_run is not None and name in fault_run.killed
                if name != "groundstation" and not killed and child.popen.poll() is not None:
                    raise RuntimeError(
                        f"{child.name} exited with code {child.popen.returncode} "
                        f"during the mission:\n{child.tail()}"
                    )
            for instance in px4_instances:
                if instance.popen.poll() is not None:
                    raise RuntimeError(
                        f"PX4 instance {instance.instance} exited with code "
                        f"{instance.popen.returncode} during the mission:\n{instance.tail()}"
                    )
            if station.popen.poll() is not None and (
                fault_run is None or fault_run.finished(station)
            ):
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"mission did not finish within {config.timeout_s:.0f} s")
            time.sleep(0.05 if fault_run is not None else 0.1)
        assert station.popen.stdout is not None
        output = station.popen.stdout.read().strip().splitlines()
        try:
            summary = json.loads(output[-1]) if output else {}
        except json.JSONDecodeError:
            summary = {}
        if fault_run is not None and fault_run.station_killed:
            summary = {
                "ok": fault_run.plant.settled([v.id for v in mission.vehicles]),
                "mission": mission.name,
                "note": "the ground station was killed by a fault: no mission summary; ok "
                "means every vehicle landed and disarmed on its own",
            }
        if not summary:
            summary = {
                "ok": False,
                "mission": mission.name,
                "error": f"ground station exited with code {station.popen.returncode} "
                "without a summary",
            }
    except KeyboardInterrupt:
        interrupted = True
        summary = {"ok": False, "mission": mission.name, "error": "interrupted"}
    except RuntimeError as error:  # px4_sitl.Px4Error too
        summary = {"ok": False, "mission": mission.name, "error": str(error)}
    finally:
        # A second Ctrl-C must not cut the cleanup short: the children have their own sessions
        # and would be left running.
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        previous_int = signal.signal(signal.SIGINT, signal.SIG_IGN)
        plant_children = [c for c in children if c.name.startswith("sim_link")]
        for child in reversed(children):  # ground station first, then the vehicles
            if child not in plant_children:
                child.stop()
        for instance in px4_instances:  # the autopilots before the plant they fly
            instance.stop()
        if px4_slots is not None:
            px4_slots.release()
        for child in plant_children:
            child.stop()
        signal.signal(signal.SIGINT, previous_int)
        signal.signal(signal.SIGTERM, previous)
        if fault_run is not None:
            try:
                summary.update(fault_run.report(config.record_path))
            finally:
                fault_run.close()
    summary["autopilot"] = config.autopilot
    summary["logs"] = str(logs)
    if config.json_output:
        print(json.dumps(summary))
    else:
        print(
            f"mission {summary.get('mission')}: {'ok' if summary.get('ok') else 'FAILED'} "
            f"(autopilot {config.autopilot})"
        )
        for key in ("error", "land_error"):
            if key in summary:
                print(f"  {key.replace('_', ' ')}: {summary[key]}")
        for warning in summary.get("warnings", []):
            print(f"  warning: {warning}")
        for vehicle in summary.get("vehicles", []):
            print("  " + "  ".join(f"{k}={v}" for k, v in vehicle.items()))
        if "note" in summary:
            print(f"  note: {summary['note']}")
        for fault in summary.get("faults", []):
            where = f" at {fault['applied_s']} s" if "applied_s" in fault else ""
            print(f"  fault {fault['spec']}{where}: {fault.get('result', '')}")
            for vehicle_id, effects in fault.get("vehicles", {}).items():
                labels = (
                    ("hold_after_s", "hold after {} s"),
                    ("hold_drift_m", "drift {} m"),
                    ("land_after_s", "landing after {} s"),
                    ("disarmed_after_s", "disarmed after {} s"),
                )
                steps = ", ".join(
                    text.format(effects[key]) for key, text in labels if key in effects
                )
                print(f"    vehicle {vehicle_id}: {steps or 'no failsafe transition'}")
        if "recording" in summary:
            print(f"  recording: {summary['recording']}  (view: rerun {summary['recording']})")
        print(f"  logs: {logs}")
    if interrupted:
        return 130
    return 0 if summary.get("ok") else 1

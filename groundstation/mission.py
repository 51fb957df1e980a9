"""Mission files (TOML): vehicles and their loads, waypoints, obstacles, the trajectory method,
limits. Validation is strict — an unknown key is an error too — and every error names the
file, the field and the rule, before any process starts.

Shipped missions live in ``groundstation/config/missions``; ``load_mission("default")`` finds
them by name.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from groundstation.consensus.spec import ConsensusSpec, parse_consensus
from sim_link.autopilot.laws import ControllerKind
from sim_link.physics.params import FixedLoad, SlungLoad
from sim_link.physics.shared_payload import SharedPayload, ring_positions_ned_m
from vehicle.interface import AltitudeReference, FrameMode, Geodetic, Limits

TRAJECTORY_METHODS = ("cubic", "zv", "zvd", "dp", "nelder-mead", "navigate", "file")
NAVIGATION_CASES = ("swing-free", "fastest", "planner-current", "planner-next")
DP_MODELS = ("kinematic", "closed-loop")
LOAD_KINDS = ("none", "fixed", "slung", "shared")  # shared: one payload, a cable per vehicle
MAX_OBSTACLES = 256


class MissionError(ValueError):
    """``<file>: <field>: <rule>``."""


@dataclass(frozen=True)
class PlantSpec:
    load: str = "slung"
    load_mass_kg: float = 0.1
    cable_length_m: float = 0.6
    controller: str = "cascade"  # sim_link's flight-control law (`loadlift sitl`)
    payload_ring_radius_m: float = 0.85  # shared: the ring the vehicles start on around home

    def shared_payload(self) -> SharedPayload | None:
        """load "shared": one payload of ``load_mass_kg`` on a ``cable_length_m`` cable from each
        vehicle (sim_link ``--load shared``)."""
        if self.load != "shared":
            return None
        return SharedPayload(mass_kg=self.load_mass_kg, cable_length_m=self.cable_length_m)

    def make_load(self) -> SlungLoad | FixedLoad | None:
        """Each vehicle's own load as the planners model it (and sim_link simulates it)."""
        if self.load == "slung":
            return SlungLoad(self.load_mass_kg, self.cable_length_m)
        if self.load == "fixed":
            return FixedLoad(self.load_mass_kg, (0.0, 0.0, 0.05))
        return None


@dataclass(frozen=True)
class TrajectorySpec:
    method: str
    dp_model: str
    altitude_m: float
    segment_duration_s: float
    hold_s: float
    waypoints_ned_m: tuple[tuple[float, float, float], ...]
    file: str | None = None  # method "file": a trajectory `loadlift learn --save-trajectory` wrote
    # dp (closed-loop) and navigate: an identified tracking model (`loadlift tune --identify`)
    tracking_model: str | None = None


@dataclass(frozen=True)
class VehicleSpec:
    id: int
    offset_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    parent: int | None = None  # consensus: the in-neighbour (see groundstation/consensus)


@dataclass(frozen=True)
class Obstacle:
    min_ned_m: tuple[float, float, float]
    max_ned_m: tuple[float, float, float]


@dataclass(frozen=True)
class NavigationSpec:
    """The mid-level planner's settings (``trajectory.method = "navigate"``)."""

    case: str = "planner-next"
    delta_safe_m: float = 0.1
    vehicle_radius_m: float = 0.27
    load_radius_m: float = 0.05


@dataclass(frozen=True)
class FleetSpec:
    """``[fleet]``: the frame the vehicles fly in (``vehicle.frames``). ``gps``: each vehicle's
    own local frame is placed through its GPS origin into the fleet frame around ``origin``
    (default: the first vehicle's home); ``shared``: the vehicles' local frames already are one
    frame (motion capture)."""

    frame: FrameMode = FrameMode.GPS
    origin: Geodetic | None = None
    altitude: AltitudeReference = AltitudeReference.TAKE_OFF


@dataclass(frozen=True)
class Mission:
    name: str
    description: str
    source: str
    plant: PlantSpec
    trajectory: TrajectorySpec
    vehicles: tuple[VehicleSpec, ...]
    limits: Limits
    obstacles: tuple[Obstacle, ...] = field(default=())
    navigation: NavigationSpec = field(default_factory=NavigationSpec)
    consensus: ConsensusSpec | None = None
    fleet: FleetSpec = field(default_factory=FleetSpec)


def shipped_missions() -> list[str]:
    folder = resources.files("groundstation.config") / "missions"
    return sorted(
        p.name.removesuffix(".toml") for p in folder.iterdir() if p.name.endswith(".toml")
    )


def resolve_mission_path(name_or_path: str) -> Path:
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise MissionError(f"{path}: no such mission file")
        return path
    shipped = resources.files("groundstation.config") / "missions" / f"{name_or_path}.toml"
    if not shipped.is_file():
        known = ", ".join(shipped_missions())
        raise MissionError(f"{name_or_path}: not a file and not a shipped mission ({known})")
    return Path(str(shipped))


def load_mission(
    name_or_path: str, vehicles: int | None = None, trajectory_file: str | None = None
) -> Mission:
    """Read and validate a mission; ``vehicles`` overrides the vehicle list with ids 1..N
    spaced as sim_link spawns them (2 m east apart); ``trajectory_file`` flies that saved
    trajectory (method "file") instead of the mission's."""
    path = resolve_mission_path(name_or_path)
    source = str(path)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as error:
        raise MissionError(f"{source}: not valid TOML ({error})") from None
    except OSError as error:
        raise MissionError(f"{source}: cannot read ({error.strerror})") from None
    if vehicles is not None and not 1 <= vehicles <= 16:
        raise MissionError(f"--vehicles must be 1..16, got {vehicles}")
    if trajectory_file is not None:
        from groundstation.learning.flown import load_trajectory_file

        try:
            load_trajectory_file(Path(trajectory_file))
        except ValueError as error:
            raise MissionError(f"--trajectory: {error}") from None
        table = data.setdefault("trajectory", {})
        if isinstance(table, dict):
            table["method"] = "file"
            table["file"] = str(Path(trajectory_file).resolve())
    return parse_mission(data, source, vehicles)


def parse_mission(data: dict[str, Any], source: str, vehicles: int | None = None) -> Mission:
    reader = _Reader(source)
    reader.keys(
        data,
        "",
        {
            "name",
            "description",
            "plant",
            "trajectory",
            "vehicles",
            "limits",
            "obstacles",
            "navigation",
            "consensus",
            "fleet",
        },
    )
    name = reader.string(data, "name")
    description = str(data.get("description", ""))

    plant_table = reader.table(data, "plant", required=False)
    reader.keys(
        plant_table,
        "plant",
        {"load", "load_mass_kg", "cable_length_m", "controller", "payload_ring_radius_m"},
    )
    controller = plant_table.get("controller", "cascade")
    controllers = [kind.value for kind in ControllerKind]
    if controller not in controllers:
        raise MissionError(
            f"{source}: plant.controller: must be one of {', '.join(controllers)}, "
            f"got {controller!r}"
        )
    load = plant_table.get("load", "slung")
    if load not in LOAD_KINDS:
        raise MissionError(
            f"{source}: plant.load: must be one of {', '.join(LOAD_KINDS)}, got {load!r}"
        )
    plant = PlantSpec(
        load=load,
        load_mass_kg=reader.number(plant_table, "plant.load_mass_kg", 0.1, low=1e-3, high=5.0),
        cable_length_m=reader.number(plant_table, "plant.cable_length_m", 0.6, low=0.05, high=5.0),
        controller=controller,
        payload_ring_radius_m=reader.number(
            plant_table, "plant.payload_ring_radius_m", 0.85, low=0.3, high=10.0
        ),
    )
    if load == "shared" and plant.cable_length_m < 1.1 * plant.payload_ring_radius_m:
        raise MissionError(
            f"{source}: plant.cable_length_m: must be >= 1.1 x plant.payload_ring_radius_m "
            f"({1.1 * plant.payload_ring_radius_m:.2f}) to lift the shared payload, got "
            f"{plant.cable_length_m}"
        )

    t = reader.table(data, "trajectory")
    reader.keys(
        t,
        "trajectory",
        {
            "method",
            "altitude_m",
            "segment_duration_s",
            "hold_s",
            "waypoints_ned_m",
            "dp_model",
            "file",
            "tracking_model",
        },
    )
    method = t.get("method", "cubic")
    if method not in TRAJECTORY_METHODS:
        raise MissionError(
            f"{source}: trajectory.method: must be one of "
            f"{', '.join(TRAJECTORY_METHODS)}, got {method!r}"
        )
    dp_model = t.get("dp_model", "closed-loop")
    if dp_model not in DP_MODELS:
        raise MissionError(
            f"{source}: trajectory.dp_model: must be one of {', '.join(DP_MODELS)}, "
            f"got {dp_model!r}"
        )
    waypoints = t.get("waypoints_ned_m")
    if not isinstance(waypoints, list) or not waypoints:
        raise MissionError(
            f"{source}: trajectory.waypoints_ned_m: must be a non-empty list of "
            "[north, east, down] offsets in metres"
        )
    points = tuple(
        reader.vector(w, f"trajectory.waypoints_ned_m[{i}]") for i, w in enumerate(waypoints)
    )
    trajectory_file = None
    if method == "file":
        trajectory_file = _trajectory_file(t.get("file"), source)
    tracking_model = None
    if "tracking_model" in t:
        tracking_model = _tracking_model_file(t["tracking_model"], source, method, dp_model)
    trajectory = TrajectorySpec(
        file=trajectory_file,
        tracking_model=tracking_model,
        method=method,
        dp_model=dp_model,
        altitude_m=reader.number(t, "trajectory.altitude_m", 1.5, low=0.3, high=100.0),
        segment_duration_s=reader.number(
            t, "trajectory.segment_duration_s", 4.0, low=0.2, high=600.0
        ),
        hold_s=reader.number(t, "trajectory.hold_s", 5.0, low=0.0, high=600.0),
        waypoints_ned_m=points,
    )

    if vehicles is not None and "consensus" in data:
        # A consensus mission's vehicles carry the graph: --vehicles N flies its first N.
        listed = data.get("vehicles")
        if not isinstance(listed, list) or not 1 <= vehicles <= len(listed):
            count = len(listed) if isinstance(listed, list) else 0
            raise MissionError(
                f"{source}: vehicles: this consensus mission lists {count} vehicle(s); "
                f"--vehicles must be 1..{count}, got {vehicles}"
            )
        plant_data = data.get("plant")
        shared = isinstance(plant_data, dict) and plant_data.get("load") == "shared"
        if shared and vehicles != len(listed):
            # The ring's slots, and so every offset, depend on how many vehicles carry it.
            raise MissionError(
                f"{source}: vehicles: this shared-payload mission's ring is laid out for "
                f"{len(listed)} vehicles; fly it with --vehicles {len(listed)} (or none), or "
                "edit its [[vehicles]] offsets"
            )
        data = dict(data, vehicles=listed[:vehicles])
        vehicles = None
    if vehicles is not None:
        if not 1 <= vehicles <= 16:
            raise MissionError(f"{source}: vehicles: must be 1..16, got {vehicles}")
        vehicle_specs = tuple(VehicleSpec(i) for i in range(1, vehicles + 1))
    else:
        raw_vehicles = data.get("vehicles", [{"id": 1}])
        if not isinstance(raw_vehicles, list) or not raw_vehicles:
            raise MissionError(f"{source}: vehicles: must be a non-empty array of tables")
        specs = []
        for i, v in enumerate(raw_vehicles):
            where = f"vehicles[{i}]"
            if not isinstance(v, dict):
                raise MissionError(f"{source}: {where}: must be a table")
            reader.keys(v, where, {"id", "offset_ned_m", "parent"})
            vehicle_id = v.get("id")
            if (
                not isinstance(vehicle_id, int)
                or isinstance(vehicle_id, bool)
                or not (1 <= vehicle_id <= 255)
            ):
                raise MissionError(f"{source}: {where}.id: must be an integer in 1..255")
            offset = reader.vector(v.get("offset_ned_m", [0.0, 0.0, 0.0]), f"{where}.offset_ned_m")
            parent = v.get("parent")
            if parent is not None and (
                not isinstance(parent, int) or isinstance(parent, bool) or not 1 <= parent <= 255
            ):
                raise MissionError(f"{source}: {where}.parent: must be an integer in 1..255")
            specs.append(VehicleSpec(vehicle_id, offset, parent))
        ids = [s.id for s in specs]
        if len(set(ids)) != len(ids):
            raise MissionError(f"{source}: vehicles: ids must be unique, got {ids}")
        vehicle_specs = tuple(specs)

    limits_table = reader.table(data, "limits", required=False)
    allowed = set(Limits.__dataclass_fields__)
    reader.keys(limits_table, "limits", allowed)
    try:
        limits = Limits(
            **{k: reader.number(limits_table, f"limits.{k}", 0.0) for k in limits_table}
        )
    except ValueError as error:
        raise MissionError(f"{source}: {error}") from None

    raw_obstacles = data.get("obstacles", [])
    if not isinstance(raw_obstacles, list):
        raise MissionError(
            f"{source}: obstacles: must be an array of tables ([[obstacles]] with min_ned_m "
            "and max_ned_m)"
        )
    if len(raw_obstacles) > MAX_OBSTACLES:
        raise MissionError(
            f"{source}: obstacles: at most {MAX_OBSTACLES} boxes, got {len(raw_obstacles)}"
        )
    obstacles = []
    for i, o in enumerate(raw_obstacles):
        where = f"obstacles[{i}]"
        if not isinstance(o, dict):
            raise MissionError(f"{source}: {where}: must be a table")
        reader.keys(o, where, {"min_ned_m", "max_ned_m"})
        low = reader.vector(o.get("min_ned_m"), f"{where}.min_ned_m")
        high = reader.vector(o.get("max_ned_m"), f"{where}.max_ned_m")
        for axis, a, b in zip(("north", "east", "down"), low, high, strict=True):
            if a >= b:
                raise MissionError(
                    f"{source}: {where}: min_ned_m must be < max_ned_m on every axis "
                    f"({axis}: {a} >= {b})"
                )
        obstacles.append(Obstacle(low, high))

    nav_table = reader.table(data, "navigation", required=False)
    reader.keys(
        nav_table, "navigation", {"case", "delta_safe_m", "vehicle_radius_m", "load_radius_m"}
    )
    case = nav_table.get("case", "planner-next")
    if case not in NAVIGATION_CASES:
        raise MissionError(
            f"{source}: navigation.case: must be one of {', '.join(NAVIGATION_CASES)}, got {case!r}"
        )
    navigation = NavigationSpec(
        case=case,
        delta_safe_m=reader.number(nav_table, "navigation.delta_safe_m", 0.1, low=0.0, high=5.0),
        vehicle_radius_m=reader.number(
            nav_table, "navigation.vehicle_radius_m", 0.27, low=0.0, high=5.0
        ),
        load_radius_m=reader.number(nav_table, "navigation.load_radius_m", 0.05, low=0.0, high=2.0),
    )
    if method == "navigate" and plant.load != "slung":
        raise MissionError(
            f"{source}: trajectory.method: navigate carries a slung load; plant.load is {load!r}"
        )

    consensus = None
    if "consensus" in data:
        consensus = parse_consensus(
            reader.table(data, "consensus"),
            [(v.id, v.parent, v.offset_ned_m) for v in vehicle_specs],
            reader.fail,
        )
    fleet = _fleet(reader.table(data, "fleet", required=False), reader)
    if plant.load == "shared":
        _check_shared_payload(source, plant, method, vehicle_specs)
    if not limits.min_altitude_m <= trajectory.altitude_m <= limits.max_altitude_m:
        raise MissionError(
            f"{source}: trajectory.altitude_m: {trajectory.altitude_m} is outside the vehicles' "
            f"[limits] min_altitude_m {limits.min_altitude_m} .. max_altitude_m "
            f"{limits.max_altitude_m}; lower it or raise the limit"
        )
    return Mission(
        name,
        description,
        source,
        plant,
        trajectory,
        vehicle_specs,
        limits,
        tuple(obstacles),
        navigation,
        consensus,
        fleet,
    )


def _fleet(table: dict[str, Any], reader: _Reader) -> FleetSpec:
    reader.keys(table, "fleet", {"frame", "origin", "altitude"})
    frame = table.get("frame", FrameMode.GPS.value)
    modes = [m.value for m in FrameMode]
    if frame not in modes:
        raise reader.fail(
            "fleet.frame",
            f"must be one of {', '.join(modes)} (gps: each vehicle's own GPS frame; shared: one "
            f"frame for all, as motion capture), got {frame!r}",
        )
    mode = FrameMode(frame)
    origin = None
    if "origin" in table:
        if mode != FrameMode.GPS:
            raise reader.fail("fleet.origin", "only a gps fleet frame has an origin")
        value = table["origin"]
        if not (
            isinstance(value, list)
            and len(value) == 3
            and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
        ):
            raise reader.fail(
                "fleet.origin", "must be [latitude_deg, longitude_deg, altitude_m AMSL]"
            )
        try:
            origin = Geodetic(*(float(v) for v in value))
        except ValueError as error:
            raise reader.fail("fleet.origin", str(error)) from None
    altitude = table.get("altitude", AltitudeReference.TAKE_OFF.value)
    references = [a.value for a in AltitudeReference]
    if altitude not in references:
        raise reader.fail(
            "fleet.altitude",
            f"must be one of {', '.join(references)} (take-off: heights above each vehicle's "
            f"take-off point; gps: from the GPS origins' altitudes), got {altitude!r}",
        )
    if altitude != AltitudeReference.TAKE_OFF.value and mode != FrameMode.GPS:
        raise reader.fail("fleet.altitude", "only a gps fleet frame has an altitude reference")
    return FleetSpec(mode, origin, AltitudeReference(altitude))


def _trajectory_file(value: object, source: str) -> str:
    """The saved trajectory's path (relative to the mission's folder), checked now."""
    if not isinstance(value, str) or not value:
        raise MissionError(
            f"{source}: trajectory.file: method 'file' needs the path of a trajectory "
            "`loadlift learn lspi --save-trajectory` wrote"
        )
    path = Path(value)
    if not path.is_absolute():
        path = Path(source).parent / path
    from groundstation.learning.flown import load_trajectory_file

    try:
        load_trajectory_file(path)
    except ValueError as error:
        raise MissionError(f"{source}: trajectory.file: {error}") from None
    return str(path)


def _tracking_model_file(value: object, source: str, method: str, dp_model: str) -> str:
    """The identified tracking model's path (relative to the mission's folder), checked now."""
    if not (method == "navigate" or (method == "dp" and dp_model == "closed-loop")):
        raise MissionError(
            f"{source}: trajectory.tracking_model: only the closed-loop DP (method 'dp', "
            f"dp_model 'closed-loop') and 'navigate' use a tracking model; method is {method!r}"
            + (f" with dp_model {dp_model!r}" if method == "dp" else "")
        )
    if not isinstance(value, str) or not value:
        raise MissionError(
            f"{source}: trajectory.tracking_model: must be the path of a model file "
            "`loadlift tune --identify` wrote"
        )
    path = Path(value)
    if not path.is_absolute():
        path = Path(source).parent / path
    from groundstation.planning.identify import load_model

    try:
        load_model(path)
    except ValueError as error:
        raise MissionError(f"{source}: trajectory.tracking_model: {error}") from None
    return str(path)


def _check_shared_payload(
    source: str, plant: PlantSpec, method: str, vehicles: tuple[VehicleSpec, ...]
) -> None:
    """A shared payload hangs from vehicles that start on sim_link's ring and keep it: the
    formation offsets must be the ring's, relative to the first vehicle."""
    if method not in ("cubic", "nelder-mead"):
        raise MissionError(
            f"{source}: trajectory.method: with plant.load shared it must be cubic or "
            f"nelder-mead (nelder-mead learns on the fleet), got {method!r}"
        )
    if not 2 <= len(vehicles) <= 4:
        raise MissionError(f"{source}: vehicles: a shared payload needs 2..4, got {len(vehicles)}")
    ring = ring_positions_ned_m(len(vehicles), plant.payload_ring_radius_m)
    for index, vehicle in enumerate(vehicles):
        expected = ring[index] - ring[0]
        if max(abs(a - b) for a, b in zip(vehicle.offset_ned_m, expected, strict=True)) > 1e-3:
            want = ", ".join(f"{v:.4f}" for v in expected)
            raise MissionError(
                f"{source}: vehicles[{index}].offset_ned_m: with a shared payload it must be the "
                f"ring position relative to vehicle {vehicles[0].id}: [{want}]"
            )


class _Reader:
    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, where: str, rule: str) -> MissionError:
        return MissionError(f"{self.source}: {where}: {rule}")

    def keys(self, table: dict[str, Any], where: str, allowed: set[str]) -> None:
        unknown = sorted(set(table) - allowed)
        if unknown:
            prefix = f"{where}." if where else ""
            raise self.fail(
                f"{prefix}{unknown[0]}", f"unknown key (allowed: {', '.join(sorted(allowed))})"
            )

    def table(self, data: dict[str, Any], name: str, required: bool = True) -> dict[str, Any]:
        value = data.get(name)
        if value is None:
            if required:
                raise self.fail(name, "missing table")
            return {}
        if not isinstance(value, dict):
            raise self.fail(name, "must be a table")
        return value

    def string(self, data: dict[str, Any], name: str) -> str:
        value = data.get(name)
        if not isinstance(value, str) or not value:
            raise self.fail(name, "must be a non-empty string")
        return value

    def number(
        self,
        data: dict[str, Any],
        name: str,
        default: float,
        *,
        low: float = -math.inf,
        high: float = math.inf,
    ) -> float:
        key = name.rsplit(".", 1)[-1]
        value = data.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(name, f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise self.fail(name, "must be finite")
        if not low <= value <= high:
            raise self.fail(name, f"must be in [{low}, {high}], got {value}")
        return value

    def vector(self, value: object, name: str) -> tuple[float, float, float]:
        if not isinstance(value, list) or len(value) != 3:
            raise self.fail(name, "must be [north, east, down] in metres")
        out = []
        for axis, v in zip(("north", "east", "down"), value, strict=True):
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise self.fail(f"{name}.{axis}", f"must be a finite number, got {v!r}")
            out.append(float(v))
        return (out[0], out[1], out[2])

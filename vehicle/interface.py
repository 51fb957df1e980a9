"""The wire contract between the ground station and the vehicle processes: every Zenoh key
expression and every message schema, versioned and validated. Both sides import this module
and nothing else of each other.

Encoding: every payload starts with ``MAGIC`` (2 bytes), the schema version (1 byte) and the
message type (1 byte). Telemetry, sent at 50 Hz and more, is a fixed ``struct`` layout; the
low-rate messages (status, commands, replies, trajectories) are UTF-8 JSON bodies with a
strict schema. Decoding never trusts its input: a malformed payload raises ``MessageError``
naming the field and the rule, and nothing half-decoded escapes.

Frames: every position, velocity and attitude on Zenoh (telemetry, trajectories, consensus
plans and neighbours, setpoint offsets, the geofence) is in the mission's *fleet frame*
(``vehicle.frames``): local NED around the fleet origin, which the ground station declares to
each vehicle with a ``SET_FRAME`` command before anything flies. Until then a vehicle's fleet
frame is its own autopilot's local frame. Each vehicle converts between its autopilot's local
frame and the fleet frame in ``vehicle.autopilot``, and reports in ``Status.frame`` what it
knows of its own frame (GPS origin, home, fix), so the ground station can check the fleet
before take-off.
"""

from __future__ import annotations

import enum
import json
import math
import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

# The fleet frame is part of this contract: the ground station reaches it through here.
from vehicle.frames import AltitudeReference as AltitudeReference
from vehicle.frames import FrameMode as FrameMode
from vehicle.frames import FrameTransform as FrameTransform
from vehicle.frames import Geodetic as Geodetic
from vehicle.frames import distance_m as distance_m

MAGIC = b"LL"
# 2: positions are in the fleet frame; SET_FRAME; Status.frame.
SCHEMA_VERSION = 2
MAX_TRAJECTORY_SAMPLES = 200_000
MAX_TRAJECTORY_SEGMENTS = 10_000
MAX_POLYNOMIAL_DEGREE = 15
MAX_TRAJECTORY_DURATION_S = 900.0
MAX_PAYLOAD_BYTES = 16 * 1024 * 1024
_NAME = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")

Vector3 = tuple[float, float, float]


class MessageError(ValueError):
    """A payload that does not follow the schema; ``field`` names what was wrong."""

    def __init__(self, field_name: str, rule: str) -> None:
        super().__init__(f"{field_name}: {rule}")
        self.field = field_name
        self.rule = rule


class MessageType(enum.IntEnum):
    TELEMETRY = 1
    STATUS = 2
    COMMAND = 3
    REPLY = 4
    HEARTBEAT = 5
    OFFSET = 6


# --- Zenoh settings from the command line ------------------------------------------------------

_ZENOH_ENDPOINT = re.compile(r"[a-z][a-z0-9-]*/[^?#\s]+(\?[^#\s]*)?(#\S*)?")
ZENOH_CONFIG_SUFFIXES = (".json5", ".json", ".yaml", ".yml")


def zenoh_settings_problem(
    config_file: Path | None, listen: Sequence[str], connect: Sequence[str]
) -> str:
    """'' if Zenoh can take these options, else what is wrong with which one: checked before a
    session opens, whose own errors are Rust debug dumps."""
    if config_file is not None:
        if not config_file.is_file():
            return f"--zenoh-config {config_file}: no such file"
        if config_file.suffix.lower() not in ZENOH_CONFIG_SUFFIXES:
            return (
                f"--zenoh-config {config_file}: Zenoh reads {', '.join(ZENOH_CONFIG_SUFFIXES)} "
                "files"
            )
    for option, endpoints in (("--zenoh-listen", listen), ("--zenoh-connect", connect)):
        for endpoint in endpoints:
            if not _ZENOH_ENDPOINT.fullmatch(endpoint):
                return (
                    f"{option} {endpoint!r}: an endpoint is PROTOCOL/ADDRESS, e.g. "
                    "tcp/127.0.0.1:7447 or tls/host:7447"
                )
    return ""


# --- key expressions ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Keys:
    """Key expressions under one configurable prefix: ``<prefix>/<fleet>/...``."""

    prefix: str = "loadlift"
    fleet: str = "default"

    def __post_init__(self) -> None:
        for name in ("prefix", "fleet"):
            value = getattr(self, name)
            if not isinstance(value, str) or not _NAME.fullmatch(value):
                raise ValueError(f"{name} must match [A-Za-z0-9_-]{{1,64}}, got {value!r}")

    @property
    def root(self) -> str:
        return f"{self.prefix}/{self.fleet}"

    def vehicle(self, vehicle_id: int) -> str:
        if not (
            isinstance(vehicle_id, int)
            and not isinstance(vehicle_id, bool)
            and 1 <= vehicle_id <= 255
        ):
            raise ValueError(f"vehicle_id must be an integer in 1..255, got {vehicle_id!r}")
        return f"{self.root}/vehicle/{vehicle_id}"

    def telemetry(self, vehicle_id: int | str = "*") -> str:
        return f"{self._vehicle_or_all(vehicle_id)}/telemetry"

    def status(self, vehicle_id: int | str = "*") -> str:
        return f"{self._vehicle_or_all(vehicle_id)}/status"

    def command(self, vehicle_id: int | str = "*") -> str:
        return f"{self._vehicle_or_all(vehicle_id)}/command"

    def offset(self, vehicle_id: int | str = "*") -> str:
        """Streamed per-step setpoint offsets (``SetpointOffset``), ground to vehicle."""
        return f"{self._vehicle_or_all(vehicle_id)}/offset"

    def alive(self, vehicle_id: int | str = "*") -> str:
        """Liveliness token of a vehicle process."""
        return f"{self._vehicle_or_all(vehicle_id)}/alive"

    @property
    def groundstation_alive(self) -> str:
        return f"{self.root}/groundstation/alive"

    @property
    def groundstation_heartbeat(self) -> str:
        return f"{self.root}/groundstation/heartbeat"

    def vehicle_id_of(self, key: str) -> int | None:
        match = re.match(rf"^{re.escape(self.root)}/vehicle/([1-9][0-9]{{0,2}})/", str(key))
        return int(match.group(1)) if match and int(match.group(1)) <= 255 else None

    def _vehicle_or_all(self, vehicle_id: int | str) -> str:
        if vehicle_id == "*":
            return f"{self.root}/vehicle/*"
        if isinstance(vehicle_id, str):
            raise ValueError(f"vehicle_id must be an integer or '*', got {vehicle_id!r}")
        return self.vehicle(vehicle_id)


# --- enums shared by both sides ----------------------------------------------------------------


class VehicleMode(enum.IntEnum):
    """The vehicle process's own state (not the autopilot's flight mode)."""

    CONNECTING = 0  # no autopilot yet
    IDLE = 1  # on the ground, disarmed
    ARMED = 2  # on the ground, armed
    TAKING_OFF = 3
    HOVER = 4  # offboard, holding a point
    TRACKING = 5  # offboard, flying a trajectory
    HOLD = 6  # failsafe or commanded hold in the autopilot's own hold mode
    LANDING = 7
    AUTOPILOT_LOST = 8


class CommandKind(enum.Enum):
    ARM = "arm"
    DISARM = "disarm"
    TAKEOFF = "takeoff"
    LAND = "land"
    HOLD = "hold"
    LOAD_TRAJECTORY = "load_trajectory"
    START_TRAJECTORY = "start_trajectory"
    ABORT = "abort"
    START_CONSENSUS = "start_consensus"
    START_OFFSETS = "start_offsets"
    SET_FRAME = "set_frame"


# --- limits (the vehicle enforces them; planners plan within them) ------------------------


@dataclass(frozen=True)
class Limits:
    """What the vehicle process lets through to the autopilot. Geofence in the fleet frame
    (module docstring); altitude is -down."""

    max_speed_m_s: float = 3.0
    max_acceleration_m_s2: float = 5.0
    max_tilt_rad: float = math.radians(35.0)
    min_altitude_m: float = 0.3
    max_altitude_m: float = 10.0
    north_min_m: float = -20.0
    north_max_m: float = 20.0
    east_min_m: float = -20.0
    east_max_m: float = 20.0
    max_start_distance_m: float = 1.0  # a trajectory must start this close to the vehicle

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not math.isfinite(value):
                raise ValueError(f"limit {f.name} must be finite, got {value!r}")
        for name in (
            "max_speed_m_s",
            "max_acceleration_m_s2",
            "max_tilt_rad",
            "max_start_distance_m",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"limit {name} must be > 0, got {getattr(self, name)}")
        if not self.max_tilt_rad < math.pi / 2:
            raise ValueError(f"limit max_tilt_rad must be < pi/2, got {self.max_tilt_rad}")
        for low, high in (
            ("north_min_m", "north_max_m"),
            ("east_min_m", "east_max_m"),
            ("min_altitude_m", "max_altitude_m"),
        ):
            if getattr(self, low) >= getattr(self, high):
                raise ValueError(f"limit {low} must be < {high}")

    def outside_geofence(self, position_ned_m: np.ndarray) -> str | None:
        """The first bound a position breaks, as text, or None."""
        north, east, down = (float(v) for v in position_ned_m)
        if not (math.isfinite(north) and math.isfinite(east) and math.isfinite(down)):
            return f"position ({north}, {east}, {down}) is not finite"
        altitude = -down
        checks = (
            (north < self.north_min_m, f"north {north:.2f} m < north_min_m {self.north_min_m}"),
            (north > self.north_max_m, f"north {north:.2f} m > north_max_m {self.north_max_m}"),
            (east < self.east_min_m, f"east {east:.2f} m < east_min_m {self.east_min_m}"),
            (east > self.east_max_m, f"east {east:.2f} m > east_max_m {self.east_max_m}"),
            (
                altitude < self.min_altitude_m,
                f"altitude {altitude:.2f} m < min_altitude_m {self.min_altitude_m}",
            ),
            (
                altitude > self.max_altitude_m,
                f"altitude {altitude:.2f} m > max_altitude_m {self.max_altitude_m}",
            ),
        )
        for broken, text in checks:
            if broken:
                return text
        return None


# --- framing -------------------------------------------------------------------------------


def _frame(kind: MessageType, body: bytes) -> bytes:
    return MAGIC + bytes((SCHEMA_VERSION, int(kind))) + body


def message_type(payload: bytes) -> MessageType:
    """Check the header and return the message type."""
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise MessageError("payload", "must be bytes")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise MessageError("payload", f"larger than {MAX_PAYLOAD_BYTES} bytes")
    if len(payload) < 4 or bytes(payload[:2]) != MAGIC:
        raise MessageError("header", "missing the loadlift magic bytes")
    if payload[2] != SCHEMA_VERSION:
        raise MessageError(
            "header.version", f"schema {payload[2]} unsupported (want {SCHEMA_VERSION})"
        )
    try:
        return MessageType(payload[3])
    except ValueError:
        raise MessageError("header.type", f"unknown message type {payload[3]}") from None


def _expect(payload: bytes, kind: MessageType) -> bytes:
    found = message_type(payload)
    if found != kind:
        raise MessageError("header.type", f"expected {kind.name}, got {found.name}")
    return bytes(payload[4:])


def _json_body(body: bytes) -> dict[str, Any]:
    def reject_constant(name: str) -> None:
        raise MessageError("body", f"non-finite number {name} is not allowed")

    try:
        value = json.loads(body.decode("utf-8"), parse_constant=reject_constant)
    except MessageError:
        raise
    except (ValueError, RecursionError) as error:  # JSONDecodeError, UnicodeDecodeError, ...
        raise MessageError("body", f"not valid UTF-8 JSON ({error})") from None
    if not isinstance(value, dict):
        raise MessageError("body", "must be a JSON object")
    return value


def _finite(name: str, value: object, lo: float = -math.inf, hi: float = math.inf) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise MessageError(name, "must be a number")
    try:
        number = float(value)
    except OverflowError:
        raise MessageError(name, "must be finite") from None
    if not math.isfinite(number):
        raise MessageError(name, "must be finite")
    if not lo <= number <= hi:
        raise MessageError(name, f"must be in [{lo}, {hi}], got {number}")
    return number


def _string(name: str, value: object, pattern: re.Pattern[str] = _NAME) -> str:
    if not isinstance(value, str) or not pattern.fullmatch(value):
        raise MessageError(name, f"must be a string matching {pattern.pattern}")
    return value


# --- telemetry (binary) ---------------------------------------------------------------------

_TELEMETRY = struct.Struct("<BIdd3d3d4d3d2d2d3d3dBBBBBff")


@dataclass(frozen=True)
class Telemetry:
    """One sample of a vehicle, as the ground station sees it. NED, FRD, SI.

    ``sample_unix_s`` is when the autopilot (or motion capture) took the sample, in Unix time;
    latency is arrival time minus it. ``reference_position_ned_m`` is the setpoint the vehicle
    is flying to (NaN when none).
    """

    vehicle_id: int
    seq: int
    t_s: float
    sample_unix_s: float
    position_ned_m: Vector3
    velocity_ned_m_s: Vector3
    quaternion_wxyz: tuple[float, float, float, float]
    rates_frd_rad_s: Vector3
    load_angles_rad: tuple[float, float]
    load_rates_rad_s: tuple[float, float]
    load_position_ned_m: Vector3
    reference_position_ned_m: Vector3
    armed: bool
    mode: VehicleMode
    flight_mode: int  # MAVSDK FlightMode value of the autopilot
    load_valid: bool
    autopilot_connected: bool
    battery_remaining: float  # 0..1, NaN when unknown
    battery_voltage_v: float

    def encode(self) -> bytes:
        return _frame(
            MessageType.TELEMETRY,
            _TELEMETRY.pack(
                self.vehicle_id,
                self.seq & 0xFFFFFFFF,
                self.t_s,
                self.sample_unix_s,
                *self.position_ned_m,
                *self.velocity_ned_m_s,
                *self.quaternion_wxyz,
                *self.rates_frd_rad_s,
                *self.load_angles_rad,
                *self.load_rates_rad_s,
                *self.load_position_ned_m,
                *self.reference_position_ned_m,
                int(self.armed),
                int(self.mode),
                int(self.flight_mode) & 0xFF,
                int(self.load_valid),
                int(self.autopilot_connected),
                self.battery_remaining,
                self.battery_voltage_v,
            ),
        )

    @classmethod
    def decode(cls, payload: bytes) -> Telemetry:
        body = _expect(payload, MessageType.TELEMETRY)
        if len(body) != _TELEMETRY.size:
            raise MessageError(
                "telemetry", f"body must be {_TELEMETRY.size} bytes, got {len(body)}"
            )
        v = _TELEMETRY.unpack(body)
        state = cls(
            vehicle_id=v[0],
            seq=v[1],
            t_s=v[2],
            sample_unix_s=v[3],
            position_ned_m=v[4:7],
            velocity_ned_m_s=v[7:10],
            quaternion_wxyz=v[10:14],
            rates_frd_rad_s=v[14:17],
            load_angles_rad=v[17:19],
            load_rates_rad_s=v[19:21],
            load_position_ned_m=v[21:24],
            reference_position_ned_m=v[24:27],
            armed=bool(v[27]),
            mode=_enum("telemetry.mode", VehicleMode, v[28]),
            flight_mode=v[29],
            load_valid=bool(v[30]),
            autopilot_connected=bool(v[31]),
            battery_remaining=v[32],
            battery_voltage_v=v[33],
        )
        if not 1 <= state.vehicle_id <= 255:
            raise MessageError("telemetry.vehicle_id", "must be in 1..255")
        for name in ("t_s", "sample_unix_s"):
            _finite(f"telemetry.{name}", getattr(state, name))
        for name in ("position_ned_m", "velocity_ned_m_s", "quaternion_wxyz", "rates_frd_rad_s"):
            for i, value in enumerate(getattr(state, name)):
                _finite(f"telemetry.{name}[{i}]", value)
        return state


def _enum(name: str, kind: type[enum.IntEnum], value: int) -> Any:
    try:
        return kind(value)
    except ValueError:
        raise MessageError(name, f"unknown value {value}") from None


# --- status, heartbeat, replies (JSON) --------------------------------------------------------


# --- frames ----------------------------------------------------------------------------------

OWN_FRAME = "own"
"""``FrameStatus.mode`` of a vehicle told no fleet frame yet: its own local frame."""
FRAME_STATUS_MODES = (OWN_FRAME, *(m.value for m in FrameMode))
MAX_GPS_FIX_TYPE = 8  # MAVLink GPS_FIX_TYPE: 0 none, 1 no fix, 2 2D, 3 3D, ... 6 RTK fixed, 8 PPP
MIN_GPS_FIX_TYPE = 3  # a gps fleet frame needs a 3D fix on every vehicle


# Zenoh's errors end with the library's own source locations (" at /.../tcp.rs:61."), which
# say nothing to an operator.
_ZENOH_SOURCE_LOCATION = re.compile(r" at /\S+?\.rs:\d+\.?")
_ZENOH_LISTENER_IN_USE = re.compile(r"listener bound to (\S+?): \[.*Address already in use")


def describe_zenoh_open_error(message: str, listen_option: str) -> str:
    """One line for a Zenoh session that would not open: what is wrong and what to do.
    ``listen_option`` names the option that sets the process's listen endpoint."""
    in_use = _ZENOH_LISTENER_IN_USE.search(message)
    if in_use is not None:
        return (
            f"cannot listen on {in_use.group(1)}: the address is in use (another loadlift "
            f"process may be running there); stop it or choose another endpoint with "
            f"{listen_option}"
        )
    return "Zenoh session did not open: " + _ZENOH_SOURCE_LOCATION.sub("", message).strip()


def geodetic_from_json(name: str, value: object) -> Geodetic:
    """``[latitude_deg, longitude_deg, altitude_m]``."""
    if not isinstance(value, list) or len(value) != 3:
        raise MessageError(name, "must be [latitude_deg, longitude_deg, altitude_m]")
    numbers = [_finite(f"{name}[{i}]", v) for i, v in enumerate(value)]
    try:
        return Geodetic(*numbers)
    except ValueError as error:
        raise MessageError(name, str(error)) from None


def _optional_geodetic(body: dict[str, Any], where: str, key: str) -> Geodetic | None:
    value = body.get(key)
    return None if value is None else geodetic_from_json(f"{where}.{key}", value)


@dataclass(frozen=True)
class FleetFrame:
    """The fleet frame a mission flies in (``SET_FRAME``): ``GPS`` with the fleet ``origin``
    (every vehicle is placed through its own GPS origin) and its ``altitude`` reference, or
    ``SHARED`` (motion capture: every vehicle's local frame already is the fleet frame; no
    origin)."""

    mode: FrameMode
    origin: Geodetic | None = None
    altitude: AltitudeReference = AltitudeReference.TAKE_OFF

    def __post_init__(self) -> None:
        if self.mode == FrameMode.GPS and self.origin is None:
            raise MessageError("frame.origin", "missing (a gps fleet frame needs its origin)")
        if self.mode == FrameMode.SHARED and self.origin is not None:
            raise MessageError("frame.origin", "must be absent for a shared frame")

    def to_json(self) -> dict[str, Any]:
        body: dict[str, Any] = {"mode": self.mode.value}
        if self.origin is not None:
            body["origin"] = self.origin.as_list()
            body["altitude"] = self.altitude.value
        return body

    @classmethod
    def from_json(cls, body: object) -> FleetFrame:
        if not isinstance(body, dict):
            raise MessageError("frame", "must be an object")
        try:
            mode = FrameMode(body.get("mode"))
        except ValueError:
            modes = ", ".join(m.value for m in FrameMode)
            raise MessageError("frame.mode", f"must be one of {modes}") from None
        try:
            altitude = AltitudeReference(body.get("altitude", AltitudeReference.TAKE_OFF.value))
        except ValueError:
            references = ", ".join(a.value for a in AltitudeReference)
            raise MessageError("frame.altitude", f"must be one of {references}") from None
        return cls(mode, _optional_geodetic(body, "frame", "origin"), altitude)


@dataclass(frozen=True)
class FrameStatus:
    """What a vehicle knows of its frames. ``mode`` is ``"own"`` until a ``SET_FRAME``, then
    the fleet frame's mode; ``fleet_origin`` the fleet origin (gps); ``local_origin`` its
    autopilot's local frame origin (GPS_GLOBAL_ORIGIN), ``home`` its home (HOME_POSITION),
    ``gps_fix_type`` the GPS fix (GPS_RAW_INT; 3 = 3D); None / 0 while not reported."""

    mode: str = OWN_FRAME
    fleet_origin: Geodetic | None = None
    local_origin: Geodetic | None = None
    home: Geodetic | None = None
    gps_fix_type: int = 0

    def to_json(self) -> dict[str, Any]:
        body: dict[str, Any] = {"mode": self.mode, "gps_fix_type": self.gps_fix_type}
        for key in ("fleet_origin", "local_origin", "home"):
            point = getattr(self, key)
            if point is not None:
                body[key] = point.as_list()
        return body

    @classmethod
    def from_json(cls, body: object) -> FrameStatus:
        if not isinstance(body, dict):
            raise MessageError("status.frame", "must be an object")
        mode = body.get("mode")
        if mode not in FRAME_STATUS_MODES:
            raise MessageError(
                "status.frame.mode", f"must be one of {', '.join(FRAME_STATUS_MODES)}"
            )
        fix = body.get("gps_fix_type", 0)
        if type(fix) is not int or not 0 <= fix <= MAX_GPS_FIX_TYPE:
            raise MessageError(
                "status.frame.gps_fix_type", f"must be an integer in 0..{MAX_GPS_FIX_TYPE}"
            )
        return cls(
            mode=str(mode),
            fleet_origin=_optional_geodetic(body, "status.frame", "fleet_origin"),
            local_origin=_optional_geodetic(body, "status.frame", "local_origin"),
            home=_optional_geodetic(body, "status.frame", "home"),
            gps_fix_type=fix,
        )


@dataclass(frozen=True)
class Status:
    """Published on every change of the vehicle's state, and once a second."""

    vehicle_id: int
    mode: VehicleMode
    reason: str
    failsafe: str  # "" when none; else what triggered it ("groundstation_lost", ...)
    active_trajectory: str  # "" when none
    loaded_trajectories: tuple[str, ...]
    counters: dict[str, int] = field(default_factory=dict)
    autopilot_connected: bool = False
    autopilot_url: str = ""
    consensus: str = ""  # a follower's consensus state ("following 1", "holding: ...")
    offsets: str = ""  # the offset stream's state and its last rejected offset, if any
    # Autopilot seconds per wall second, as the vehicle measures it (TIMESYNC); the vehicle
    # flies its trajectories on the autopilot's clock. ~1.0 on hardware; below 1 in SITL/HIL
    # lockstep slower than real time (sim_link --speed, PX4_SIM_SPEED_FACTOR, a busy host).
    # NaN (absent on the wire) while unmeasured.
    autopilot_clock_rate: float = math.nan
    frame: FrameStatus = field(default_factory=FrameStatus)

    def encode(self) -> bytes:
        body = {
            "vehicle_id": self.vehicle_id,
            "mode": self.mode.name,
            # Long texts are cut rather than make the whole status undecodable.
            "reason": self.reason[:_STATUS_MAX_TEXT],
            "failsafe": self.failsafe[:_STATUS_MAX_TEXT],
            "active_trajectory": self.active_trajectory,
            "loaded_trajectories": list(self.loaded_trajectories),
            "counters": dict(self.counters),
            "autopilot_connected": self.autopilot_connected,
            "autopilot_url": self.autopilot_url[:_STATUS_MAX_TEXT],
            "consensus": self.consensus[:_STATUS_MAX_TEXT],
            "offsets": self.offsets[:_STATUS_MAX_TEXT],
            "frame": self.frame.to_json(),
        }
        if math.isfinite(self.autopilot_clock_rate):
            body["autopilot_clock_rate"] = self.autopilot_clock_rate
        return _frame(MessageType.STATUS, json.dumps(body).encode())

    @classmethod
    def decode(cls, payload: bytes) -> Status:
        body = _json_body(_expect(payload, MessageType.STATUS))
        _require(body, "status", _STATUS_REQUIRED)
        mode = body["mode"]
        if not isinstance(mode, str) or mode not in VehicleMode.__members__:
            modes = ", ".join(VehicleMode.__members__)
            raise MessageError("status.mode", f"must be one of {modes}")
        vehicle_id = body["vehicle_id"]
        if type(vehicle_id) is not int or not 1 <= vehicle_id <= 255:
            raise MessageError("status.vehicle_id", "must be an integer in 1..255")
        trajectories = body["loaded_trajectories"]
        if not isinstance(trajectories, list) or len(trajectories) > _STATUS_MAX_ITEMS:
            raise MessageError(
                "status.loaded_trajectories", f"must be a list of at most {_STATUS_MAX_ITEMS} ids"
            )
        counters = body.get("counters", {})
        if not isinstance(counters, dict) or len(counters) > _STATUS_MAX_ITEMS:
            raise MessageError(
                "status.counters", f"must be an object of at most {_STATUS_MAX_ITEMS} entries"
            )
        for name, value in counters.items():
            if type(value) is not int or value < 0:
                raise MessageError(f"status.counters.{name}", "must be an integer >= 0")
        connected = body["autopilot_connected"]
        if not isinstance(connected, bool):
            raise MessageError("status.autopilot_connected", "must be true or false")
        rate = math.nan
        if "autopilot_clock_rate" in body:
            rate = _finite(
                "status.autopilot_clock_rate",
                body["autopilot_clock_rate"],
                MIN_CLOCK_RATE,
                MAX_CLOCK_RATE,
            )
        return cls(
            vehicle_id=vehicle_id,
            mode=VehicleMode[mode],
            reason=_text("status.reason", body["reason"]),
            failsafe=_text("status.failsafe", body["failsafe"]),
            active_trajectory=_text("status.active_trajectory", body["active_trajectory"]),
            loaded_trajectories=tuple(
                _text(f"status.loaded_trajectories[{i}]", t) for i, t in enumerate(trajectories)
            ),
            counters=dict(counters),
            autopilot_connected=connected,
            autopilot_url=_text("status.autopilot_url", body.get("autopilot_url", "")),
            consensus=_text("status.consensus", body.get("consensus", "")),
            offsets=_text("status.offsets", body.get("offsets", "")),
            autopilot_clock_rate=float(rate),
            frame=FrameStatus.from_json(body["frame"]) if "frame" in body else FrameStatus(),
        )


MIN_CLOCK_RATE = 0.01
MAX_CLOCK_RATE = 100.0
_STATUS_REQUIRED = (
    "vehicle_id",
    "mode",
    "reason",
    "failsafe",
    "active_trajectory",
    "loaded_trajectories",
    "autopilot_connected",
)
_STATUS_MAX_ITEMS = 64
_STATUS_MAX_TEXT = 512


def _text(name: str, value: object) -> str:
    if not isinstance(value, str) or len(value) > _STATUS_MAX_TEXT:
        raise MessageError(name, f"must be a string of at most {_STATUS_MAX_TEXT} characters")
    return value


@dataclass(frozen=True)
class Heartbeat:
    """The ground station's keep-alive; vehicles treat its absence as a lost ground station."""

    sent_unix_s: float
    sequence: int

    def encode(self) -> bytes:
        return _frame(MessageType.HEARTBEAT, struct.pack("<dQ", self.sent_unix_s, self.sequence))

    @classmethod
    def decode(cls, payload: bytes) -> Heartbeat:
        body = _expect(payload, MessageType.HEARTBEAT)
        if len(body) != 16:
            raise MessageError("heartbeat", "body must be 16 bytes")
        sent, sequence = struct.unpack("<dQ", body)
        return cls(_finite("heartbeat.sent_unix_s", sent), sequence)


@dataclass(frozen=True)
class CommandReply:
    accepted: bool
    reason: str
    command: str

    def encode(self) -> bytes:
        body = {"accepted": self.accepted, "reason": self.reason, "command": self.command}
        return _frame(MessageType.REPLY, json.dumps(body).encode())

    @classmethod
    def decode(cls, payload: bytes) -> CommandReply:
        body = _json_body(_expect(payload, MessageType.REPLY))
        if not isinstance(body.get("accepted"), bool):
            raise MessageError("reply.accepted", "must be true or false")
        return cls(body["accepted"], str(body.get("reason", "")), str(body.get("command", "")))


# --- trajectories -------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrajectorySample:
    position_ned_m: np.ndarray
    velocity_ned_m_s: np.ndarray
    acceleration_ned_m_s2: np.ndarray
    yaw_rad: float


@dataclass(frozen=True, eq=False)
class SampledTrajectory:
    """Samples at strictly increasing times (seconds from the trajectory's start).

    Position is interpolated with cubic Hermite splines on the velocities (linear when the
    velocities are absent); acceleration linearly. Before the start and after the end the
    trajectory holds its first and last point at rest.
    """

    trajectory_id: str
    t_s: np.ndarray  # (N,)
    position_ned_m: np.ndarray  # (N, 3)
    velocity_ned_m_s: np.ndarray | None = None  # (N, 3)
    acceleration_ned_m_s2: np.ndarray | None = None  # (N, 3)
    yaw_rad: np.ndarray | None = None  # (N,)

    def __post_init__(self) -> None:
        _string("trajectory.id", self.trajectory_id)
        t = _array("trajectory.t_s", self.t_s, (None,))
        n = t.shape[0]
        if not 2 <= n <= MAX_TRAJECTORY_SAMPLES:
            raise MessageError(
                "trajectory.t_s", f"needs 2..{MAX_TRAJECTORY_SAMPLES} samples, got {n}"
            )
        if t[0] != 0.0:
            raise MessageError("trajectory.t_s[0]", f"must be 0 (relative time), got {t[0]}")
        steps = np.diff(t)
        if np.any(steps <= 0.0):
            bad = int(np.argmax(steps <= 0.0))
            raise MessageError(f"trajectory.t_s[{bad + 1}]", "time must increase strictly")
        if t[-1] > MAX_TRAJECTORY_DURATION_S:
            raise MessageError(
                "trajectory.t_s",
                f"lasts {t[-1]:.1f} s, more than {MAX_TRAJECTORY_DURATION_S:.0f} s",
            )
        object.__setattr__(self, "t_s", t)
        object.__setattr__(
            self, "position_ned_m", _array("trajectory.position_ned_m", self.position_ned_m, (n, 3))
        )
        for name in ("velocity_ned_m_s", "acceleration_ned_m_s2"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, _array(f"trajectory.{name}", value, (n, 3)))
        if self.yaw_rad is not None:
            object.__setattr__(self, "yaw_rad", _array("trajectory.yaw_rad", self.yaw_rad, (n,)))

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    @property
    def has_yaw(self) -> bool:
        """False: the trajectory leaves the heading to the vehicle (it keeps its own)."""
        return self.yaw_rad is not None

    def sample(self, t_s: float) -> TrajectorySample:
        t = self.t_s
        zero = np.zeros(3)
        if t_s <= 0.0 or t_s >= t[-1]:
            index = 0 if t_s <= 0.0 else len(t) - 1
            yaw = float(self.yaw_rad[index]) if self.yaw_rad is not None else 0.0
            return TrajectorySample(self.position_ned_m[index].copy(), zero, zero.copy(), yaw)
        k = int(np.searchsorted(t, t_s, side="right")) - 1
        h = t[k + 1] - t[k]
        s = (t_s - t[k]) / h
        position, velocity, acceleration = self.interpolate(k, s, h)
        yaw = 0.0
        if self.yaw_rad is not None:
            yaw = float(self.yaw_rad[k] + s * (self.yaw_rad[k + 1] - self.yaw_rad[k]))
        return TrajectorySample(position, velocity, acceleration, yaw)

    def interpolate(
        self, k: np.ndarray | int, s: np.ndarray | float, h: np.ndarray | float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Position, velocity and acceleration at fraction ``s`` of segment ``k`` (``h`` s
        long): cubic Hermite position (linear without velocities), linear acceleration. Takes
        one segment (scalars) or many (arrays of ``k``; ``s`` and ``h`` shaped ``(N, 1)``)."""
        p0, p1 = self.position_ned_m[k], self.position_ned_m[k + 1]
        if self.velocity_ned_m_s is not None:
            v0, v1 = self.velocity_ned_m_s[k], self.velocity_ned_m_s[k + 1]
            h00, h10, h01, h11 = (
                2 * s**3 - 3 * s**2 + 1,
                s**3 - 2 * s**2 + s,
                -2 * s**3 + 3 * s**2,
                s**3 - s**2,
            )
            position = h00 * p0 + h10 * h * v0 + h01 * p1 + h11 * h * v1
            d00, d10, d01, d11 = (
                6 * s**2 - 6 * s,
                3 * s**2 - 4 * s + 1,
                -6 * s**2 + 6 * s,
                3 * s**2 - 2 * s,
            )
            velocity = (d00 * p0 + d10 * h * v0 + d01 * p1 + d11 * h * v1) / h
        else:
            position = p0 + s * (p1 - p0)
            velocity = (p1 - p0) / h
        if self.acceleration_ned_m_s2 is not None:
            a0, a1 = self.acceleration_ned_m_s2[k], self.acceleration_ned_m_s2[k + 1]
            acceleration = a0 + s * (a1 - a0)
        else:
            acceleration = np.zeros_like(position)
        return position, velocity, acceleration

    def to_json(self) -> dict[str, Any]:
        body: dict[str, Any] = {
            "kind": "sampled",
            "id": self.trajectory_id,
            "t_s": self.t_s.tolist(),
            "position_ned_m": self.position_ned_m.tolist(),
        }
        for name in ("velocity_ned_m_s", "acceleration_ned_m_s2", "yaw_rad"):
            value = getattr(self, name)
            if value is not None:
                body[name] = value.tolist()
        return body


@dataclass(frozen=True, eq=False)
class PolynomialTrajectory:
    """Piecewise polynomials: segment i covers [breaks_s[i], breaks_s[i+1]] and axis a is
    ``sum_k coefficients[i, a, k] * tau**k`` with tau the time since the segment's start
    (ascending powers). Axes 0-2 are north, east, down [m]; an optional axis 3 is yaw [rad]."""

    trajectory_id: str
    breaks_s: np.ndarray  # (M + 1,)
    coefficients: np.ndarray  # (M, 3 or 4, degree + 1)

    def __post_init__(self) -> None:
        _string("trajectory.id", self.trajectory_id)
        breaks = _array("trajectory.breaks_s", self.breaks_s, (None,))
        segments = breaks.shape[0] - 1
        if not 1 <= segments <= MAX_TRAJECTORY_SEGMENTS:
            raise MessageError(
                "trajectory.breaks_s", f"needs 2..{MAX_TRAJECTORY_SEGMENTS + 1} breaks"
            )
        if breaks[0] != 0.0:
            raise MessageError(
                "trajectory.breaks_s[0]", f"must be 0 (relative time), got {breaks[0]}"
            )
        if np.any(np.diff(breaks) <= 0.0):
            raise MessageError("trajectory.breaks_s", "breaks must increase strictly")
        coefficients = _array("trajectory.coefficients", self.coefficients, (segments, None, None))
        if coefficients.shape[1] not in (3, 4):
            raise MessageError("trajectory.coefficients", "needs 3 axes (NED) or 4 (NED + yaw)")
        if not 1 <= coefficients.shape[2] <= MAX_POLYNOMIAL_DEGREE + 1:
            raise MessageError(
                "trajectory.coefficients", f"degree must be 0..{MAX_POLYNOMIAL_DEGREE}"
            )
        if breaks[-1] > MAX_TRAJECTORY_DURATION_S:
            raise MessageError(
                "trajectory.breaks_s",
                f"lasts {breaks[-1]:.1f} s, more than {MAX_TRAJECTORY_DURATION_S:.0f} s",
            )
        object.__setattr__(self, "breaks_s", breaks)
        object.__setattr__(self, "coefficients", coefficients)

    @property
    def duration_s(self) -> float:
        return float(self.breaks_s[-1])

    @property
    def has_yaw(self) -> bool:
        """False: the trajectory leaves the heading to the vehicle (it keeps its own)."""
        return bool(self.coefficients.shape[1] == 4)

    def sample(self, t_s: float) -> TrajectorySample:
        clamped = min(max(t_s, 0.0), self.duration_s)
        i = min(
            int(np.searchsorted(self.breaks_s, clamped, side="right")) - 1, len(self.breaks_s) - 2
        )
        tau = clamped - self.breaks_s[i]
        c = self.coefficients[i]
        powers = np.arange(c.shape[1])
        value = c @ tau**powers
        velocity = (
            c[:, 1:] @ (powers[1:] * tau ** (powers[1:] - 1)) if c.shape[1] > 1 else 0 * value
        )
        if c.shape[1] > 2:
            acceleration = c[:, 2:] @ (powers[2:] * (powers[2:] - 1) * tau ** (powers[2:] - 2))
        else:
            acceleration = 0 * value
        moving = 0.0 < t_s < self.duration_s
        yaw = float(value[3]) if c.shape[0] == 4 else 0.0
        return TrajectorySample(
            value[:3].copy(),
            velocity[:3].copy() if moving else np.zeros(3),
            acceleration[:3].copy() if moving else np.zeros(3),
            yaw,
        )

    def to_json(self) -> dict[str, Any]:
        return {
            "kind": "polynomial",
            "id": self.trajectory_id,
            "breaks_s": self.breaks_s.tolist(),
            "coefficients": self.coefficients.tolist(),
        }


Trajectory = SampledTrajectory | PolynomialTrajectory


def _array(name: str, value: object, shape: tuple[int | None, ...]) -> np.ndarray:
    try:
        raw = np.array(value)
        if raw.dtype.kind == "O" and not all(
            isinstance(x, int | float) and not isinstance(x, bool) for x in raw.flat
        ):
            raise TypeError("not numbers")
        if raw.dtype.kind not in "iufO":  # no strings, no booleans
            raise TypeError("not numbers")
        array = raw.astype(float, copy=False)
    except (TypeError, ValueError, OverflowError):
        raise MessageError(name, "must be an array of numbers") from None
    if array.ndim != len(shape) or any(
        want is not None and got != want for got, want in zip(array.shape, shape, strict=True)
    ):
        want_text = "x".join("N" if s is None else str(s) for s in shape)
        raise MessageError(name, f"must have shape {want_text}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        index = np.unravel_index(int(np.argmax(~np.isfinite(array))), array.shape)
        raise MessageError(f"{name}[{','.join(map(str, index))}]", "must be finite")
    array.setflags(write=False)
    return array


def trajectory_from_json(body: object) -> Trajectory:
    if not isinstance(body, dict):
        raise MessageError("trajectory", "must be an object")
    kind = body.get("kind")
    identifier = body.get("id")
    if kind == "sampled":
        _require(body, "trajectory", ("t_s", "position_ned_m"))
        return SampledTrajectory(
            _string("trajectory.id", identifier),
            body["t_s"],
            body["position_ned_m"],
            body.get("velocity_ned_m_s"),
            body.get("acceleration_ned_m_s2"),
            body.get("yaw_rad"),
        )
    if kind == "polynomial":
        _require(body, "trajectory", ("breaks_s", "coefficients"))
        return PolynomialTrajectory(
            _string("trajectory.id", identifier), body["breaks_s"], body["coefficients"]
        )
    raise MessageError("trajectory.kind", "must be 'sampled' or 'polynomial'")


def _require(body: dict[str, Any], where: str, names: tuple[str, ...]) -> None:
    for name in names:
        if name not in body:
            raise MessageError(f"{where}.{name}", "missing")


# --- consensus (Palunko section 7.2) ------------------------------------------------------------

MAX_CONSENSUS_NEIGHBOURS = 8
MAX_FORMATION_OFFSET_M = 100.0
MAX_CONSENSUS_GAIN_M_S2 = 50.0


def _vehicle_id(name: str, value: object) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= 255:
        raise MessageError(name, f"must be an integer in 1..255, got {value!r}")
    return value


def _vector(name: str, value: object, limit: float) -> Vector3:
    if not isinstance(value, list | tuple | np.ndarray) or len(value) != 3:
        raise MessageError(name, "must be [north, east, down] in metres")
    north, east, down = (_finite(f"{name}[{i}]", v, -limit, limit) for i, v in enumerate(value))
    return (north, east, down)


@dataclass(frozen=True)
class ConsensusNeighbour:
    """An in-neighbour j of the follower (not the leader): whose telemetry it listens to, the
    edge weight a_ij and j's formation offset d_j."""

    vehicle_id: int
    weight: float
    offset_ned_m: Vector3

    def __post_init__(self) -> None:
        _vehicle_id("consensus.neighbours.vehicle_id", self.vehicle_id)
        _finite("consensus.neighbours.weight", self.weight, 0.0, 1000.0)
        object.__setattr__(
            self,
            "offset_ned_m",
            _vector("consensus.neighbours.offset_ned_m", self.offset_ned_m, MAX_FORMATION_OFFSET_M),
        )


@dataclass(frozen=True, eq=False)
class ConsensusPlan:
    """The ground station's consensus command for one follower (eq. 7.4).

    The follower flies ``leader_trajectory`` (the leader's, absolute NED) shifted by its own
    ``offset_ned_m`` from ``start_unix_s`` on, and adds kappa_i computed from the telemetry of
    its ``neighbours`` (weights a_ij) and of the leader (weight ``leader_weight`` = b_i, > 0
    iff the leader is an in-neighbour). The leader is a vehicle or a virtual one the ground
    station publishes under ``leader_id``; its offset is zero by definition. A neighbour whose
    telemetry is older than ``stale_after_s`` stops the follower's tracking: it holds.
    Gains: s1 > s2 + a_max and s2 > a_max (a_max = ``leader_max_acceleration_m_s2``);
    boundary layers 0 = the ideal sgn.
    """

    consensus_id: str
    vehicle_id: int
    offset_ned_m: Vector3
    leader_id: int
    leader_weight: float
    neighbours: tuple[ConsensusNeighbour, ...]
    s1_m_s2: float
    s2_m_s2: float
    leader_max_acceleration_m_s2: float
    boundary_position_m: float
    boundary_velocity_m_s: float
    leader_trajectory: Trajectory
    start_unix_s: float
    stale_after_s: float = 0.5

    def __post_init__(self) -> None:
        _string("consensus.id", self.consensus_id)
        _vehicle_id("consensus.vehicle_id", self.vehicle_id)
        _vehicle_id("consensus.leader_id", self.leader_id)
        object.__setattr__(
            self,
            "offset_ned_m",
            _vector("consensus.offset_ned_m", self.offset_ned_m, MAX_FORMATION_OFFSET_M),
        )
        _finite("consensus.leader_weight", self.leader_weight, 0.0, 1000.0)
        if not isinstance(self.neighbours, tuple) or not all(
            isinstance(n, ConsensusNeighbour) for n in self.neighbours
        ):
            raise MessageError("consensus.neighbours", "must be a tuple of ConsensusNeighbour")
        if len(self.neighbours) > MAX_CONSENSUS_NEIGHBOURS:
            raise MessageError(
                "consensus.neighbours",
                f"at most {MAX_CONSENSUS_NEIGHBOURS}, got {len(self.neighbours)}",
            )
        ids = [n.vehicle_id for n in self.neighbours]
        if len(set(ids)) != len(ids):
            raise MessageError("consensus.neighbours", f"vehicle ids must be unique, got {ids}")
        if self.vehicle_id in ids or self.leader_id in ids:
            raise MessageError(
                "consensus.neighbours",
                "must not list the vehicle itself or the leader (the leader's edge is "
                "leader_weight)",
            )
        if self.leader_id == self.vehicle_id:
            raise MessageError("consensus.leader_id", "a follower cannot be its own leader")
        if self.leader_weight + sum(n.weight for n in self.neighbours) <= 0.0:
            raise MessageError(
                "consensus.leader_weight", "leader_weight plus the neighbour weights must be > 0"
            )
        a_max = _finite(
            "consensus.leader_max_acceleration_m_s2",
            self.leader_max_acceleration_m_s2,
            0.0,
            MAX_CONSENSUS_GAIN_M_S2,
        )
        s2 = _finite("consensus.s2_m_s2", self.s2_m_s2, 0.0, MAX_CONSENSUS_GAIN_M_S2)
        s1 = _finite("consensus.s1_m_s2", self.s1_m_s2, 0.0, MAX_CONSENSUS_GAIN_M_S2)
        if not s2 > a_max:
            raise MessageError(
                "consensus.s2_m_s2", f"must be > leader_max_acceleration_m_s2 ({a_max}), got {s2}"
            )
        if not s1 > s2 + a_max:
            raise MessageError(
                "consensus.s1_m_s2",
                f"must be > s2_m_s2 + leader_max_acceleration_m_s2 ({s2 + a_max}), got {s1}",
            )
        _finite("consensus.boundary_position_m", self.boundary_position_m, 0.0, 20.0)
        _finite("consensus.boundary_velocity_m_s", self.boundary_velocity_m_s, 0.0, 20.0)
        if not isinstance(self.leader_trajectory, SampledTrajectory | PolynomialTrajectory):
            raise MessageError("consensus.leader_trajectory", "must be a trajectory")
        _finite("consensus.start_unix_s", self.start_unix_s, 0.0)
        _finite("consensus.stale_after_s", self.stale_after_s, 0.05, 10.0)

    def to_json(self) -> dict[str, Any]:
        return {
            "id": self.consensus_id,
            "vehicle_id": self.vehicle_id,
            "offset_ned_m": list(self.offset_ned_m),
            "leader_id": self.leader_id,
            "leader_weight": self.leader_weight,
            "neighbours": [
                {
                    "vehicle_id": n.vehicle_id,
                    "weight": n.weight,
                    "offset_ned_m": list(n.offset_ned_m),
                }
                for n in self.neighbours
            ],
            "s1_m_s2": self.s1_m_s2,
            "s2_m_s2": self.s2_m_s2,
            "leader_max_acceleration_m_s2": self.leader_max_acceleration_m_s2,
            "boundary_position_m": self.boundary_position_m,
            "boundary_velocity_m_s": self.boundary_velocity_m_s,
            "leader_trajectory": self.leader_trajectory.to_json(),
            "start_unix_s": self.start_unix_s,
            "stale_after_s": self.stale_after_s,
        }

    @classmethod
    def from_json(cls, body: object) -> ConsensusPlan:
        if not isinstance(body, dict):
            raise MessageError("consensus", "must be an object")
        allowed = {
            "id",
            "vehicle_id",
            "offset_ned_m",
            "leader_id",
            "leader_weight",
            "neighbours",
            "s1_m_s2",
            "s2_m_s2",
            "leader_max_acceleration_m_s2",
            "boundary_position_m",
            "boundary_velocity_m_s",
            "leader_trajectory",
            "start_unix_s",
            "stale_after_s",
        }
        unknown = sorted(set(body) - allowed)
        if unknown:
            raise MessageError(f"consensus.{unknown[0]}", "unknown field")
        _require(body, "consensus", tuple(sorted(allowed - {"stale_after_s"})))
        raw_neighbours = body["neighbours"]
        if not isinstance(raw_neighbours, list):
            raise MessageError("consensus.neighbours", "must be a list")
        if len(raw_neighbours) > MAX_CONSENSUS_NEIGHBOURS:
            raise MessageError("consensus.neighbours", f"at most {MAX_CONSENSUS_NEIGHBOURS}")
        neighbours = []
        for i, raw in enumerate(raw_neighbours):
            where = f"consensus.neighbours[{i}]"
            if not isinstance(raw, dict):
                raise MessageError(where, "must be an object")
            _require(raw, where, ("vehicle_id", "weight", "offset_ned_m"))
            neighbours.append(
                ConsensusNeighbour(
                    _vehicle_id(f"{where}.vehicle_id", raw["vehicle_id"]),
                    _finite(f"{where}.weight", raw["weight"], 0.0, 1000.0),
                    _vector(f"{where}.offset_ned_m", raw["offset_ned_m"], MAX_FORMATION_OFFSET_M),
                )
            )
        return cls(
            consensus_id=_string("consensus.id", body["id"]),
            vehicle_id=_vehicle_id("consensus.vehicle_id", body["vehicle_id"]),
            offset_ned_m=_vector(
                "consensus.offset_ned_m", body["offset_ned_m"], MAX_FORMATION_OFFSET_M
            ),
            leader_id=_vehicle_id("consensus.leader_id", body["leader_id"]),
            leader_weight=_finite("consensus.leader_weight", body["leader_weight"]),
            neighbours=tuple(neighbours),
            s1_m_s2=_finite("consensus.s1_m_s2", body["s1_m_s2"]),
            s2_m_s2=_finite("consensus.s2_m_s2", body["s2_m_s2"]),
            leader_max_acceleration_m_s2=_finite(
                "consensus.leader_max_acceleration_m_s2", body["leader_max_acceleration_m_s2"]
            ),
            boundary_position_m=_finite(
                "consensus.boundary_position_m", body["boundary_position_m"]
            ),
            boundary_velocity_m_s=_finite(
                "consensus.boundary_velocity_m_s", body["boundary_velocity_m_s"]
            ),
            leader_trajectory=trajectory_from_json(body["leader_trajectory"]),
            start_unix_s=_finite("consensus.start_unix_s", body["start_unix_s"]),
            stale_after_s=_finite("consensus.stale_after_s", body.get("stale_after_s", 0.5)),
        )


# --- streamed setpoint offsets (an online learner's per-step actions) -----------------------

MAX_OFFSET_M = 50.0  # what the wire accepts; the vehicle's plan and limits are tighter
MAX_OFFSET_STALE_S = 2.0


@dataclass(frozen=True)
class OffsetStreamPlan:
    """START_OFFSETS: a hovering vehicle flies its hover point (the anchor, fixed when the
    command is accepted) plus the latest ``SetpointOffset`` on its offset key. An offset more
    than ``max_offset_m`` from the anchor is rejected; with no valid offset for
    ``stale_after_s`` the stream ends and the vehicle hovers where it is."""

    stream_id: str
    max_offset_m: float = 3.0
    stale_after_s: float = 0.2

    def __post_init__(self) -> None:
        _string("offsets.stream_id", self.stream_id)
        _finite("offsets.max_offset_m", self.max_offset_m, 0.01, MAX_OFFSET_M)
        _finite("offsets.stale_after_s", self.stale_after_s, 0.02, MAX_OFFSET_STALE_S)

    def to_json(self) -> dict[str, Any]:
        return {
            "stream_id": self.stream_id,
            "max_offset_m": self.max_offset_m,
            "stale_after_s": self.stale_after_s,
        }

    @classmethod
    def from_json(cls, body: object) -> OffsetStreamPlan:
        if not isinstance(body, dict):
            raise MessageError("offsets", "must be a JSON object")
        _require(body, "offsets", ("stream_id", "max_offset_m", "stale_after_s"))
        return cls(
            _string("offsets.stream_id", body["stream_id"]),
            _finite("offsets.max_offset_m", body["max_offset_m"]),
            _finite("offsets.stale_after_s", body["stale_after_s"]),
        )


_OFFSET = struct.Struct("<Id3d3d3d")


@dataclass(frozen=True)
class SetpointOffset:
    """One step of a streamed setpoint, NED: the position offset from the stream's anchor with
    its velocity and acceleration feed-forward. ``seq`` grows by one per step (older or repeated
    ones are dropped); ``sent_unix_s`` is when the ground station sent it."""

    seq: int
    sent_unix_s: float
    offset_ned_m: Vector3
    velocity_ned_m_s: Vector3
    acceleration_ned_m_s2: Vector3

    def encode(self) -> bytes:
        return _frame(
            MessageType.OFFSET,
            _OFFSET.pack(
                self.seq & 0xFFFFFFFF,
                self.sent_unix_s,
                *self.offset_ned_m,
                *self.velocity_ned_m_s,
                *self.acceleration_ned_m_s2,
            ),
        )

    @classmethod
    def decode(cls, payload: bytes) -> SetpointOffset:
        """Checks the layout and that every number is finite and within the wire's bounds;
        the vehicle checks its own limits (``vehicle.offset_stream``)."""
        body = _expect(payload, MessageType.OFFSET)
        if len(body) != _OFFSET.size:
            raise MessageError("offset", f"body must be {_OFFSET.size} bytes, got {len(body)}")
        v = _OFFSET.unpack(body)
        _finite("offset.sent_unix_s", v[1], 0.0)
        vectors = {"offset_ned_m": v[2:5], "velocity_ned_m_s": v[5:8]}
        vectors["acceleration_ned_m_s2"] = v[8:11]
        for name, values in vectors.items():
            for i, value in enumerate(values):
                _finite(f"offset.{name}[{i}]", value, -MAX_OFFSET_M, MAX_OFFSET_M)
        return cls(v[0], v[1], v[2:5], v[5:8], v[8:11])


# --- commands ------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Command:
    """A request to a vehicle, answered with a ``CommandReply``.

    ``altitude_m`` (TAKEOFF, above the take-off point), ``trajectory`` (LOAD_TRAJECTORY),
    ``trajectory_id`` and ``start_unix_s`` (START_TRAJECTORY: when t = 0 of the trajectory is,
    in Unix time, so several vehicles start together), ``consensus`` (START_CONSENSUS),
    ``offsets`` (START_OFFSETS), ``frame`` (SET_FRAME: the fleet frame; on the ground only).

    Trajectory time: a trajectory's ``t_s`` are seconds of the autopilot's clock (the plant's:
    in SITL/HIL lockstep the simulator's, which can run slower or faster than wall time; on
    hardware wall time). The vehicle waits for ``start_unix_s`` on its Unix clock, and from that
    instant advances the trajectory by the autopilot's elapsed time (measured with TIMESYNC;
    ``Status.autopilot_clock_rate``). So vehicles started together start at one instant and,
    on one simulator, stay together; ``start_unix_s`` and every other ``*_unix_s`` keep their
    meaning of Unix (wall) time.
    """

    kind: CommandKind
    altitude_m: float | None = None
    trajectory: Trajectory | None = None
    trajectory_id: str | None = None
    start_unix_s: float | None = None
    consensus: ConsensusPlan | None = None
    offsets: OffsetStreamPlan | None = None
    frame: FleetFrame | None = None

    def __post_init__(self) -> None:
        if self.kind == CommandKind.SET_FRAME and not isinstance(self.frame, FleetFrame):
            raise MessageError("command.frame", "missing")
        if self.kind == CommandKind.START_OFFSETS and not isinstance(
            self.offsets, OffsetStreamPlan
        ):
            raise MessageError("command.offsets", "missing")
        if self.kind == CommandKind.START_CONSENSUS and not isinstance(
            self.consensus, ConsensusPlan
        ):
            raise MessageError("command.consensus", "missing")
        if self.kind == CommandKind.TAKEOFF:
            _finite("command.altitude_m", self.altitude_m, 0.1, 100.0)
        if self.kind == CommandKind.LOAD_TRAJECTORY and self.trajectory is None:
            raise MessageError("command.trajectory", "missing")
        if self.kind == CommandKind.START_TRAJECTORY:
            _string("command.trajectory_id", self.trajectory_id)
            _finite("command.start_unix_s", self.start_unix_s, 0.0)

    def encode(self) -> bytes:
        body: dict[str, Any] = {"kind": self.kind.value}
        if self.altitude_m is not None:
            body["altitude_m"] = self.altitude_m
        if self.trajectory is not None:
            body["trajectory"] = self.trajectory.to_json()
        if self.trajectory_id is not None:
            body["trajectory_id"] = self.trajectory_id
        if self.start_unix_s is not None:
            body["start_unix_s"] = self.start_unix_s
        if self.consensus is not None:
            body["consensus"] = self.consensus.to_json()
        if self.offsets is not None:
            body["offsets"] = self.offsets.to_json()
        if self.frame is not None:
            body["frame"] = self.frame.to_json()
        return _frame(MessageType.COMMAND, json.dumps(body, allow_nan=False).encode())

    @classmethod
    def decode(cls, payload: bytes) -> Command:
        body = _json_body(_expect(payload, MessageType.COMMAND))
        try:
            kind = CommandKind(body.get("kind"))
        except ValueError:
            kinds = ", ".join(k.value for k in CommandKind)
            raise MessageError("command.kind", f"must be one of {kinds}") from None
        trajectory = None
        if kind == CommandKind.LOAD_TRAJECTORY:
            if "trajectory" not in body:
                raise MessageError("command.trajectory", "missing")
            trajectory = trajectory_from_json(body["trajectory"])
        consensus = None
        if kind == CommandKind.START_CONSENSUS:
            if "consensus" not in body:
                raise MessageError("command.consensus", "missing")
            consensus = ConsensusPlan.from_json(body["consensus"])
        offsets = None
        if kind == CommandKind.START_OFFSETS:
            if "offsets" not in body:
                raise MessageError("command.offsets", "missing")
            offsets = OffsetStreamPlan.from_json(body["offsets"])
        frame = None
        if kind == CommandKind.SET_FRAME:
            if "frame" not in body:
                raise MessageError("command.frame", "missing")
            frame = FleetFrame.from_json(body["frame"])
        altitude = body.get("altitude_m")
        start = body.get("start_unix_s")
        trajectory_id = body.get("trajectory_id")
        return cls(
            kind,
            altitude_m=None if altitude is None else _finite("command.altitude_m", altitude),
            trajectory=trajectory,
            trajectory_id=None
            if trajectory_id is None
            else _string("command.trajectory_id", trajectory_id),
            start_unix_s=None if start is None else _finite("command.start_unix_s", start),
            consensus=consensus,
            offsets=offsets,
            frame=frame,
        )

"""MAVLink 2 endpoint of one simulated vehicle, behaving like PX4 SITL on its UDP links.

Two links per vehicle, as PX4 SITL instance i opens them: the offboard/API link (receives on
14580+i, sends to 14540+i) and the ground-control link (receives on 18570+i, sends to 14550).
Each link keeps its own message intervals (SET_MESSAGE_INTERVAL applies to the link it came
on, as in PX4). Corrupt, unknown or malformed traffic is counted and dropped; nothing in here
lets a bad packet reach the controller.

The load state is published from a separate component (``LOAD_COMPONENT_ID``, as a motion
capture system would) as DEBUG_FLOAT_ARRAY named "LOAD" (array_id 1); see ``LOAD_FIELDS``.
With the adaptive-fl controller the autopilot component also streams its CoG estimate as
DEBUG_VECT named "COG_EST" (x, y, z = r_G hat, body FRD, m; time_usec = time since boot).

Local frames (``Frames``): the plant runs in one arena NED frame whose origin is ``Home``. With
``Frames.PER_VEHICLE`` each endpoint's local NED frame starts at the vehicle's spawn point, as
PX4's EKF2 starts it where the vehicle booted: every local position that leaves (LOCAL_POSITION_NED,
ODOMETRY, HOME_POSITION x/y/z, the load message) has the origin subtracted, and every one that
comes in (SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED) has it added. GPS_GLOBAL_ORIGIN
names the origin's geodetic point. ``Frames.SHARED`` puts every origin at home (motion capture).
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import struct
import sys
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

from sim_link.autopilot import controller as ctl
from sim_link.autopilot.px4 import (
    MAV_SEVERITY_WARNING,
    CommandOutcome,
    FlightMode,
    LandedState,
    Px4Autopilot,
    Result,
    StatusText,
)
from sim_link.physics import dynamics as dyn
from sim_link.physics.plant import Plant
from sim_link.physics.shared_payload import CableSample, SharedPayload
from sim_link.signing import SignatureCheck, Verdict, signing_timestamp

AUTOPILOT_COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1
LOAD_COMPONENT_ID = mavlink.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
COG_ESTIMATE_NAME = b"COG_EST"
"""DEBUG_VECT name of the adaptive controller's CoG estimate (from the autopilot component)."""
LOAD_ARRAY_NAME = b"LOAD"
LOAD_ARRAY_ID = 1
LOAD_FIELDS = (
    "phi_rad",
    "theta_rad",
    "phi_rate_rad_s",
    "theta_rate_rad_s",
    "north_m",
    "east_m",
    "down_m",
    "v_north_m_s",
    "v_east_m_s",
    "v_down_m_s",
    "taut",
    "cable_length_m",
    "mass_kg",
)
"""DEBUG_FLOAT_ARRAY data[0:13] of the load message, in this order (NED, Palunko's load angles;
north/east/down in the vehicle's local frame). time_usec: Unix time of the sample, as a
motion-capture system stamps it."""
_LOAD_NORTH = LOAD_FIELDS.index("north_m")

FORCE_DISARM_MAGIC = 21196.0  # MAV_CMD_COMPONENT_ARM_DISARM param2 to force (PX4, MAVSDK kill)

# SET_POSITION_TARGET_LOCAL_NED type_mask bits.
FORCE_SET = 1 << 9
YAW_IGNORE = 1 << 10
YAW_RATE_IGNORE = 1 << 11
# SET_ATTITUDE_TARGET type_mask bits.
ATT_ROLL_RATE_IGNORE = 1
ATT_PITCH_RATE_IGNORE = 2
ATT_YAW_RATE_IGNORE = 4
ATT_THRUST_BODY_SET = 32
ATT_THROTTLE_IGNORE = 64
ATT_ATTITUDE_IGNORE = 128

# PX4's onboard-link ("onboard" mode) rates for the offboard link, Hz; the GCS link is slower.
ONBOARD_RATES_HZ: dict[str, float] = {
    "LOAD": 50.0,  # first: the position of the same tick then carries its stamp
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 5.0,
    "EXTENDED_SYS_STATE": 5.0,
    "ATTITUDE": 100.0,
    "ATTITUDE_QUATERNION": 50.0,
    "LOCAL_POSITION_NED": 50.0,
    "ODOMETRY": 30.0,
    "GLOBAL_POSITION_INT": 50.0,
    "GPS_RAW_INT": 5.0,
    "HOME_POSITION": 0.5,
    "GPS_GLOBAL_ORIGIN": 1.0,
    "BATTERY_STATUS": 1.0,
    "SYSTEM_TIME": 1.0,
    "COG_EST": 10.0,  # adaptive-fl only
}
GCS_RATES_HZ: dict[str, float] = {
    "LOAD": 10.0,  # first: the position of the same tick then carries its stamp
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "EXTENDED_SYS_STATE": 1.0,
    "ATTITUDE": 20.0,
    "ATTITUDE_QUATERNION": 10.0,
    "LOCAL_POSITION_NED": 10.0,
    "GLOBAL_POSITION_INT": 5.0,
    "GPS_RAW_INT": 1.0,
    "HOME_POSITION": 0.5,
    "GPS_GLOBAL_ORIGIN": 1.0,
    "BATTERY_STATUS": 0.5,
    "SYSTEM_TIME": 1.0,
    "COG_EST": 10.0,  # adaptive-fl only
}
MESSAGE_IDS: dict[str, int] = {
    "HEARTBEAT": mavlink.MAVLINK_MSG_ID_HEARTBEAT,
    "SYS_STATUS": mavlink.MAVLINK_MSG_ID_SYS_STATUS,
    "EXTENDED_SYS_STATE": mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    "ATTITUDE": mavlink.MAVLINK_MSG_ID_ATTITUDE,
    "ATTITUDE_QUATERNION": mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    "LOCAL_POSITION_NED": mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    "ODOMETRY": mavlink.MAVLINK_MSG_ID_ODOMETRY,
    "GLOBAL_POSITION_INT": mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    "GPS_RAW_INT": mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
    "HOME_POSITION": mavlink.MAVLINK_MSG_ID_HOME_POSITION,
    "GPS_GLOBAL_ORIGIN": mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN,
    "BATTERY_STATUS": mavlink.MAVLINK_MSG_ID_BATTERY_STATUS,
    "SYSTEM_TIME": mavlink.MAVLINK_MSG_ID_SYSTEM_TIME,
    "LOAD": mavlink.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY,
    "COG_EST": mavlink.MAVLINK_MSG_ID_DEBUG_VECT,
}
NAMES_BY_ID = {v: k for k, v in MESSAGE_IDS.items()}

SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)

EARTH_RADIUS_M = 6_371_000.0
"""PX4's CONSTANTS_RADIUS_OF_EARTH: the sphere of its MapProjection (EKF2, navigator)."""


class Frames(Enum):
    """Where each vehicle's local NED frame starts."""

    PER_VEHICLE = "per-vehicle"  # at its spawn point, as PX4's EKF2 (real GPS fleets)
    SHARED = "shared"  # at home for all: one arena frame, as motion capture


@dataclass(frozen=True)
class Home:
    latitude_deg: float = 47.397742
    longitude_deg: float = 8.545594
    altitude_m: float = 488.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.latitude_deg) and -90.0 <= self.latitude_deg <= 90.0):
            raise ValueError(f"home latitude_deg must be in [-90, 90], got {self.latitude_deg}")
        if not (math.isfinite(self.longitude_deg) and -180.0 <= self.longitude_deg <= 180.0):
            raise ValueError(f"home longitude_deg must be in [-180, 180], got {self.longitude_deg}")
        if not math.isfinite(self.altitude_m):
            raise ValueError(f"home altitude_m must be finite, got {self.altitude_m}")

    def to_global(self, north_m: float, east_m: float, down_m: float) -> tuple[float, float, float]:
        """The geodetic point (lat_deg, lon_deg, alt_m AMSL) of a NED offset from home, by
        PX4's azimuthal-equidistant ``MapProjection::reproject`` on its sphere, so PX4's EKF
        (which projects GPS back the same way) sees the plant's position exactly."""
        lat0 = math.radians(self.latitude_deg)
        lon0 = math.radians(self.longitude_deg)
        x_rad = north_m / EARTH_RADIUS_M
        y_rad = east_m / EARTH_RADIUS_M
        c = math.hypot(x_rad, y_rad)
        if c > 0.0:
            sin_c, cos_c = math.sin(c), math.cos(c)
            lat = math.asin(cos_c * math.sin(lat0) + x_rad * sin_c * math.cos(lat0) / c)
            lon = lon0 + math.atan2(
                y_rad * sin_c, c * math.cos(lat0) * cos_c - x_rad * math.sin(lat0) * sin_c
            )
        else:
            lat, lon = lat0, lon0
        return math.degrees(lat), math.degrees(lon), self.altitude_m - down_m

    def to_local(
        self, latitude_deg: float, longitude_deg: float, altitude_m: float
    ) -> tuple[float, float, float]:
        """The NED offset (north_m, east_m, down_m) of a geodetic point from home: PX4's
        ``MapProjection::project``, the inverse of ``to_global``."""
        lat0 = math.radians(self.latitude_deg)
        lat = math.radians(latitude_deg)
        d_lon = math.radians(longitude_deg - self.longitude_deg)
        cos_d_lon = math.cos(d_lon)
        arg = math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * cos_d_lon
        c = math.acos(max(-1.0, min(1.0, arg)))
        k = c / math.sin(c) if abs(c) > 0.0 else 1.0
        north = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * cos_d_lon)
        east = k * math.cos(lat) * math.sin(d_lon)
        return north * EARTH_RADIUS_M, east * EARTH_RADIUS_M, self.altitude_m - altitude_m


class _Buffer:
    """File-like sink pymavlink writes packed messages into."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.chunks.append(bytes(data))


@dataclass
class LinkStats:
    received: int = 0
    sent: int = 0
    bad_packets: int = 0
    unknown_messages: int = 0
    rejected_setpoints: int = 0
    nonfinite_setpoints: int = 0
    send_errors: int = 0
    # MAVLink signing (with a key): frames ignored before they reach any handler.
    unsigned_rejected: int = 0
    bad_signature_rejected: int = 0
    replayed_rejected: int = 0


@dataclass
class Link:
    """One UDP MAVLink link of a vehicle."""

    name: str
    sock: socket.socket
    remote: tuple[str, int]
    rates_hz: dict[str, float]
    stats: LinkStats = field(default_factory=LinkStats)
    next_due_s: dict[str, float] = field(default_factory=dict)
    partner_seen_s: float = -math.inf

    def __post_init__(self) -> None:
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True


class VehicleEndpoint:
    """MAVLink front of one ``Px4Autopilot``."""

    def __init__(
        self,
        instance: int,
        autopilot: Px4Autopilot,
        home: Home,
        *,
        bind_host: str = "0.0.0.0",
        remote_host: str = "127.0.0.1",
        offboard_local_port: int | None = None,
        offboard_remote_port: int | None = None,
        gcs_local_port: int | None = None,
        gcs_remote_port: int = 14550,
        clock: Callable[[], float] = time.time,
        signing_key: bytes | None = None,
        frames: Frames = Frames.PER_VEHICLE,
    ) -> None:
        self.instance = instance
        self.system_id = instance + 1
        self.autopilot = autopilot
        self.home = home
        self.frames = frames
        # Arena NED of where the vehicle is now (its boot point): PX4's home, and with
        # per-vehicle frames its local origin.
        self.spawn_ned_m = np.array(autopilot.vehicle.state_vector[dyn.PX : dyn.PX + 3], float)
        self.local_origin_ned_m = (
            self._on_message_grid(self.spawn_ned_m) if frames == Frames.PER_VEHICLE else np.zeros(3)
        )
        self._origin_set_usec = 0  # since boot; GPS_GLOBAL_ORIGIN's time_usec, as PX4's ref time
        self._wall_clock = clock
        self._out = _Buffer()
        self._encoder = mavlink.MAVLink(self._out, self.system_id, AUTOPILOT_COMPONENT_ID)
        self._load_encoder = mavlink.MAVLink(self._out, self.system_id, LOAD_COMPONENT_ID)
        self._signature: SignatureCheck | None = None
        if signing_key is not None:
            self._use_signing_key(signing_key)
        self.links = [
            Link(
                "offboard",
                _udp_socket(bind_host, offboard_local_port or 14580 + instance),
                (remote_host, offboard_remote_port or 14540 + instance),
                dict(ONBOARD_RATES_HZ),
            ),
            Link(
                "gcs",
                _udp_socket(bind_host, gcs_local_port or 18570 + instance),
                (remote_host, gcs_remote_port),
                dict(GCS_RATES_HZ),
            ),
        ]
        # Wall-clock arrival of every accepted offboard setpoint, for the link benchmark.
        self.setpoint_arrivals_s: deque[float] = deque(maxlen=200_000)
        self._arrival_unix_s = math.nan  # kernel receive time of the datagram being handled
        # Set by the world when this vehicle carries a share of a shared payload.
        self.shared_payload: SharedPayload | None = None
        self._battery_used_mah = 0.0
        self._last_energy_t = 0.0
        self._last_warning_s: dict[str, float] = {}

    # --- sockets --------------------------------------------------------------------------

    def sockets(self) -> list[socket.socket]:
        return [link.sock for link in self.links]

    def close(self) -> None:
        for link in self.links:
            link.sock.close()

    def receive(self, sock: socket.socket, t_s: float) -> None:
        """Drain one readable socket."""
        link = next(link for link in self.links if link.sock is sock)
        while True:
            try:
                data, ancillary, _flags, address = sock.recvmsg(65535, _ANCILLARY_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                link.stats.bad_packets += 1
                return
            self._arrival_unix_s = _kernel_arrival_unix_s(ancillary)
            self._handle_datagram(link, data, address, t_s)

    def _handle_datagram(
        self, link: Link, data: bytes, address: tuple[str, int], t_s: float
    ) -> None:
        try:
            messages = link.parser.parse_buffer(data) or []
        except Exception:
            # pymavlink can raise on pathological input; a fresh parser drops the rest.
            link.stats.bad_packets += 1
            link.parser = mavlink.MAVLink(None)
            link.parser.robust_parsing = True
            return
        if link.parser.buf_len() > 0:
            # A frame never spans UDP datagrams: drop an incomplete tail (a truncated frame or
            # noise) so it cannot swallow the start of the next, valid datagram.
            link.stats.bad_packets += 1
            link.parser = mavlink.MAVLink(None)
            link.parser.robust_parsing = True
        for message in messages:
            if isinstance(message, mavlink.MAVLink_bad_data):
                link.stats.bad_packets += 1
                continue
            if isinstance(message, mavlink.MAVLink_unknown):
                # pymavlink cannot check the CRC of an unknown message id, so this may be
                # noise: count it, but never let it redirect the link.
                link.stats.unknown_messages += 1
                continue
            if self._signature is not None and not self._signature_ok(link, message, t_s):
                continue
            link.stats.received += 1
            # Learn where the partner is (PX4 replies to whoever talks to it on a link).
            link.remote = (address[0], address[1])
            link.partner_seen_s = t_s
            try:
                self._dispatch(link, message, t_s)
            except (ValueError, TypeError, struct.error, OverflowError) as error:
                link.stats.bad_packets += 1
                self._warn(link, "bad_message", f"Rejected {message.get_type()}: {error}", t_s)

    # --- signing -------------------------------------------------------------------------------

    def _use_signing_key(self, key: bytes | None) -> None:
        """Sign everything sent and require signatures on everything received (None: off)."""
        self._signature = SignatureCheck(key) if key is not None else None
        for encoder in (self._encoder, self._load_encoder):
            encoder.signing.secret_key = key
            encoder.signing.sign_outgoing = key is not None

    def _signature_ok(self, link: Link, message: mavlink.MAVLink_message, t_s: float) -> bool:
        assert self._signature is not None
        verdict = self._signature.check(
            bytes(message.get_msgbuf()), message.get_msgId(), self._wall_clock()
        )
        if verdict == Verdict.ACCEPTED:
            return True
        if verdict == Verdict.UNSIGNED:
            link.stats.unsigned_rejected += 1
        elif verdict == Verdict.BAD_SIGNATURE:
            link.stats.bad_signature_rejected += 1
        else:
            link.stats.replayed_rejected += 1
        self._warn(link, "signing", f"Ignored {verdict.value} {message.get_type()}", t_s)
        return False

    def _setup_signing(self, link: Link, m: mavlink.MAVLink_message, t_s: float) -> None:
        if self._signature is None:
            # PX4 takes a first key only over USB; sim_link's links are UDP.
            self._warn(link, "signing", "SETUP_SIGNING ignored: start with a signing key", t_s)
            return
        key = bytes(m.secret_key).ljust(32, b"\0")
        self._use_signing_key(key if any(key) else None)

    # --- incoming ------------------------------------------------------------------------------

    def _for_us(self, message: mavlink.MAVLink_message) -> bool:
        target = getattr(message, "target_system", 0)
        return target in (0, self.system_id)

    def _dispatch(self, link: Link, message: mavlink.MAVLink_message, t_s: float) -> None:
        kind = message.get_type()
        if kind == "HEARTBEAT":
            return
        if not self._for_us(message) and kind not in ("COMMAND_LONG", "COMMAND_INT"):
            return
        if kind == "COMMAND_LONG":
            self._command(
                link,
                message,
                t_s,
                [
                    message.param1,
                    message.param2,
                    message.param3,
                    message.param4,
                    message.param5,
                    message.param6,
                    message.param7,
                ],
            )
        elif kind == "COMMAND_INT":
            self._command(
                link,
                message,
                t_s,
                [
                    message.param1,
                    message.param2,
                    message.param3,
                    message.param4,
                    float(message.x),
                    float(message.y),
                    message.z,
                ],
            )
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self._position_target(link, message, t_s)
        elif kind == "SET_ATTITUDE_TARGET":
            self._attitude_target(link, message, t_s)
        elif kind == "SET_GPS_GLOBAL_ORIGIN":
            self._set_global_origin(link, message, t_s)
        elif kind == "SETUP_SIGNING":
            self._setup_signing(link, message, t_s)
        elif kind == "PARAM_REQUEST_READ":
            self._param_read(link, message)
        elif kind == "PARAM_REQUEST_LIST":
            for index in range(len(self.autopilot.param_values)):
                self._send_param(link, index)
        elif kind == "PARAM_SET":
            self._param_set(link, message, t_s)
        elif kind == "TIMESYNC":
            if message.tc1 == 0:
                self._send(
                    link,
                    # PX4 answers with its clock in tc1 (ns since boot; in lockstep SITL the
                    # simulator's, like time_boot_ms) and the request's ts1; this dialect has
                    # no target extension fields, so the answer goes to the link (as PX4 does).
                    # Never 0: that would read as a request.
                    mavlink.MAVLink_timesync_message(tc1=max(1, int(t_s * 1e9)), ts1=message.ts1),
                )
        elif kind == "PING":
            if message.target_system == 0:
                self._send(
                    link,
                    mavlink.MAVLink_ping_message(
                        message.time_usec,
                        message.seq,
                        message.get_srcSystem(),
                        message.get_srcComponent(),
                    ),
                )
        elif kind in ("SYSTEM_TIME", "MISSION_REQUEST_LIST", "MISSION_ACK"):
            if kind == "MISSION_REQUEST_LIST":
                self._send(
                    link,
                    mavlink.MAVLink_mission_count_message(
                        message.get_srcSystem(),
                        message.get_srcComponent(),
                        0,
                        getattr(message, "mission_type", 0),
                    ),
                )
        else:
            link.stats.unknown_messages += 1

    def _command(
        self, link: Link, message: mavlink.MAVLink_message, t_s: float, params: list[float]
    ) -> None:
        command = int(message.command)
        if message.target_system not in (0, self.system_id):
            # PX4 answers commands for other systems with FAILED rather than staying silent.
            outcome = CommandOutcome(Result.FAILED, f"system {message.target_system} unknown")
        elif message.target_component not in (0, AUTOPILOT_COMPONENT_ID):
            outcome = CommandOutcome(Result.FAILED, f"component {message.target_component} unknown")
        else:
            outcome = self._run_command(link, command, params, t_s)
        self._send(
            link,
            mavlink.MAVLink_command_ack_message(
                command=command,
                result=int(outcome.result),
                progress=0,
                result_param2=0,
                target_system=message.get_srcSystem(),
                target_component=message.get_srcComponent(),
            ),
        )
        if outcome.reason and outcome.result != Result.ACCEPTED:
            self.autopilot.events.append(StatusText(MAV_SEVERITY_WARNING, outcome.reason))

    def _run_command(
        self, link: Link, command: int, params: list[float], t_s: float
    ) -> CommandOutcome:
        ap = self.autopilot
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = params[1] == FORCE_DISARM_MAGIC
            if params[0] == 1.0:
                return ap.arm(t_s, force=force)
            if params[0] == 0.0:
                return ap.disarm(t_s, force=force)
            return CommandOutcome(Result.DENIED, "arm param1 must be 0 or 1")
        if command == mavlink.MAV_CMD_NAV_TAKEOFF:
            # param7 is AMSL altitude; NaN means PX4's MIS_TAKEOFF_ALT above the take-off point.
            target = params[6]
            altitude = math.nan
            if math.isfinite(target):
                ground_amsl = self.home.altitude_m - float(
                    ap.vehicle.plant.param_vector[dyn.P_GROUND_Z]
                )
                altitude = target - ground_amsl
            return ap.takeoff(t_s, altitude)
        if command == mavlink.MAV_CMD_NAV_LAND:
            return ap.land(t_s)
        if command == mavlink.MAV_CMD_NAV_LOITER_UNLIM:
            return ap.set_mode(FlightMode.HOLD, t_s)
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            base_mode = int(params[0]) if math.isfinite(params[0]) else 0
            if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return CommandOutcome(Result.DENIED, "only custom modes are supported")
            main = int(params[1]) if math.isfinite(params[1]) else -1
            sub = int(params[2]) if math.isfinite(params[2]) else 0
            mode = FlightMode.from_px4(main, sub)
            if mode is None:
                return CommandOutcome(Result.UNSUPPORTED, f"mode {main}/{sub} not supported")
            return ap.set_mode(mode, t_s)
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(link, params[0], params[1], t_s)
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(link, params[0])
        if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send_autopilot_version(link)
            return CommandOutcome(Result.ACCEPTED)
        if command == mavlink.MAV_CMD_INJECT_FAILURE:
            return self._inject_failure(params)
        return CommandOutcome(Result.UNSUPPORTED, f"command {command} not supported")

    def _inject_failure(self, params: list[float]) -> CommandOutcome:
        """MAV_CMD_INJECT_FAILURE as PX4 handles it for motors: param1 FAILURE_UNIT, param2
        FAILURE_TYPE (OK or OFF), param3 instance (0: all motors, else motor 1-4); refused
        unless SYS_FAILURE_EN is 1."""
        if self.autopilot.param("SYS_FAILURE_EN") < 0.5:
            return CommandOutcome(Result.DENIED, "Failure injection disabled (SYS_FAILURE_EN)")
        unit, kind, instance = (int(v) if math.isfinite(v) else -1 for v in params[:3])
        if unit != mavlink.FAILURE_UNIT_SYSTEM_MOTOR:
            return CommandOutcome(Result.UNSUPPORTED, f"failure unit {unit} not simulated")
        if kind not in (mavlink.FAILURE_TYPE_OK, mavlink.FAILURE_TYPE_OFF):
            return CommandOutcome(Result.UNSUPPORTED, f"failure type {kind} not simulated")
        if not 0 <= instance <= 4:
            return CommandOutcome(Result.DENIED, f"motor instance must be 0-4, got {instance}")
        failed = 1.0 if kind == mavlink.FAILURE_TYPE_OFF else 0.0
        motors = range(4) if instance == 0 else (instance - 1,)
        for index in motors:
            self.autopilot.vehicle.plant.param_vector[dyn.P_MOTOR_FAILED + index] = failed
        state = "off" if failed else "ok"
        label = "all" if instance == 0 else str(instance)
        self.autopilot.events.append(
            StatusText(MAV_SEVERITY_WARNING, f"Failure injected: motor {label} {state}")
        )
        return CommandOutcome(Result.ACCEPTED)

    def _set_interval(
        self, link: Link, message_id: float, interval_us: float, t_s: float
    ) -> CommandOutcome:
        name = NAMES_BY_ID.get(int(message_id)) if math.isfinite(message_id) else None
        if name is None:
            return CommandOutcome(Result.UNSUPPORTED, f"message {message_id} not streamed")
        if not math.isfinite(interval_us):
            return CommandOutcome(Result.DENIED, "interval must be finite")
        if interval_us == -1:
            link.rates_hz[name] = 0.0
        elif interval_us == 0:
            link.rates_hz[name] = (ONBOARD_RATES_HZ if link.name == "offboard" else GCS_RATES_HZ)[
                name
            ]
        elif interval_us > 0:
            link.rates_hz[name] = min(1e6 / interval_us, 500.0)
        else:
            return CommandOutcome(Result.DENIED, "interval must be -1, 0 or > 0 us")
        link.next_due_s[name] = t_s
        return CommandOutcome(Result.ACCEPTED)

    def _request_message(self, link: Link, message_id: float) -> CommandOutcome:
        mid = int(message_id) if math.isfinite(message_id) else -1
        if mid == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._send_autopilot_version(link)
            return CommandOutcome(Result.ACCEPTED)
        name = NAMES_BY_ID.get(mid)
        if name is None:
            return CommandOutcome(Result.UNSUPPORTED, f"message {mid} not available")
        self._send_named(link, name, self.autopilot.vehicle.t_s)
        return CommandOutcome(Result.ACCEPTED)

    def _position_target(self, link: Link, m: mavlink.MAVLink_message, t_s: float) -> None:
        mask = int(m.type_mask)
        frame = int(m.coordinate_frame)
        if frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
            return self._reject_setpoint(
                link, t_s, f"coordinate_frame {frame}: use MAV_FRAME_LOCAL_NED or BODY_NED"
            )
        # Per axis, as PX4: an ignored axis is NaN (not controlled); a used one must be finite.
        axes = (
            ("x", 1),
            ("y", 2),
            ("z", 4),
            ("vx", 8),
            ("vy", 16),
            ("vz", 32),
            ("afx", 64),
            ("afy", 128),
            ("afz", 256),
        )
        vector = np.full(9, np.nan)
        for index, (name, bit) in enumerate(axes):
            if not mask & bit:
                value = float(getattr(m, name))
                if not math.isfinite(value):
                    link.stats.nonfinite_setpoints += 1
                    return self._reject_setpoint(link, t_s, f"non-finite {name} dropped")
                vector[index] = value
        used_acc = not np.all(np.isnan(vector[6:9]))
        if mask & FORCE_SET and used_acc:
            return self._reject_setpoint(
                link, t_s, f"type_mask {mask:#x}: force setpoints unsupported"
            )
        if np.all(np.isnan(vector)):
            return self._reject_setpoint(link, t_s, f"type_mask {mask:#x}: nothing to control")
        sp = ctl.new_setpoint(ctl.SetpointMode.TRAJECTORY)
        for name, bit, index in (
            ("yaw", YAW_IGNORE, ctl.SP_YAW),
            ("yaw_rate", YAW_RATE_IGNORE, ctl.SP_YAW_RATE),
        ):
            if not mask & bit:
                value = float(getattr(m, name))
                if not math.isfinite(value):
                    link.stats.nonfinite_setpoints += 1
                    return self._reject_setpoint(link, t_s, f"non-finite {name} dropped")
                sp[index] = value
        if frame == mavlink.MAV_FRAME_BODY_NED:
            # PX4: velocity rotated by the heading only, acceleration by the attitude, no position.
            x = self.autopilot.vehicle.state_vector
            yaw = _euler(x[dyn.QW : dyn.QW + 4])[2]
            c, s = math.cos(yaw), math.sin(yaw)
            vx, vy = vector[3], vector[4]
            vector[3], vector[4] = c * vx - s * vy, s * vx + c * vy
            R = np.empty((3, 3))
            dyn.rotation_matrix(x[dyn.QW : dyn.QW + 4], R)
            vector[6:9] = R @ np.nan_to_num(vector[6:9]) if used_acc else vector[6:9]
            vector[0:3] = np.nan
            if np.all(np.isnan(vector)):
                return self._reject_setpoint(
                    link, t_s, "MAV_FRAME_BODY_NED takes no position: nothing to control"
                )
        else:
            vector[0:3] += self.local_origin_ned_m  # local to arena (NaN axes stay NaN)
        sp[ctl.SP_POS : ctl.SP_POS + 9] = vector
        self._accept_setpoint(sp, t_s)

    def _set_global_origin(self, link: Link, m: mavlink.MAVLink_message, t_s: float) -> None:
        """As PX4's EKF2 (``setEkfGlobalOrigin``): the local frame moves to the new origin, the
        vehicle stays where it is (its local position shifts); PX4 answers GPS_GLOBAL_ORIGIN."""
        lat, lon, alt = m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3
        if abs(lat) <= 90.0 and abs(lon) <= 180.0 and -12_000.0 < alt < 100_000.0:
            self.local_origin_ned_m = np.array(self.home.to_local(lat, lon, alt))
            self._origin_set_usec = int(t_s * 1e6)
        else:
            self._warn(link, "origin", f"SET_GPS_GLOBAL_ORIGIN {lat}, {lon}, {alt} invalid", t_s)
        self._send_named(link, "GPS_GLOBAL_ORIGIN", t_s)

    def _attitude_target(self, link: Link, m: mavlink.MAVLink_message, t_s: float) -> None:
        mask = int(m.type_mask)
        if mask & ATT_THRUST_BODY_SET:
            return self._reject_setpoint(link, t_s, "thrust_body unsupported on multicopters")
        values: list[tuple[str, float]] = []
        if mask & ATT_THROTTLE_IGNORE:
            return self._reject_setpoint(link, t_s, "attitude target without thrust")
        values.append(("thrust", m.thrust))
        use_attitude = not mask & ATT_ATTITUDE_IGNORE
        rates_used = [
            not mask & bit
            for bit in (ATT_ROLL_RATE_IGNORE, ATT_PITCH_RATE_IGNORE, ATT_YAW_RATE_IGNORE)
        ]
        if use_attitude:
            sp = ctl.new_setpoint(ctl.SetpointMode.ATTITUDE)
            values += [(f"q[{i}]", float(m.q[i])) for i in range(4)]
            if rates_used[2]:
                values.append(("body_yaw_rate", m.body_yaw_rate))
                sp[ctl.SP_YAW_RATE] = m.body_yaw_rate
        elif all(rates_used):
            sp = ctl.new_setpoint(ctl.SetpointMode.RATES)
            values += [
                ("body_roll_rate", m.body_roll_rate),
                ("body_pitch_rate", m.body_pitch_rate),
                ("body_yaw_rate", m.body_yaw_rate),
            ]
            sp[ctl.SP_RATES : ctl.SP_RATES + 3] = (
                m.body_roll_rate,
                m.body_pitch_rate,
                m.body_yaw_rate,
            )
        else:
            return self._reject_setpoint(
                link, t_s, f"type_mask {mask:#x}: need attitude or all rates"
            )
        for name, value in values:
            if not math.isfinite(value):
                link.stats.nonfinite_setpoints += 1
                return self._reject_setpoint(link, t_s, f"non-finite {name} dropped")
        if not 0.0 <= m.thrust <= 1.0:
            return self._reject_setpoint(link, t_s, f"thrust {m.thrust} outside [0, 1]")
        if use_attitude:
            q = np.array(m.q, dtype=float)
            norm = float(np.linalg.norm(q))
            if abs(norm - 1.0) > 0.1:
                return self._reject_setpoint(link, t_s, f"quaternion norm {norm:.3f} is not 1")
            sp[ctl.SP_QUAT : ctl.SP_QUAT + 4] = q / norm
        sp[ctl.SP_THRUST] = m.thrust
        self._accept_setpoint(sp, t_s)

    def _accept_setpoint(self, sp: np.ndarray, t_s: float) -> None:
        # The kernel's receive stamp: when the setpoint reached the plant, not when the world
        # loop got round to it after a tick (that delay is the plant's, not the sender's).
        kernel_stamp = self._arrival_unix_s if self._wall_clock is time.time else math.nan
        self.setpoint_arrivals_s.append(
            kernel_stamp if math.isfinite(kernel_stamp) else self._wall_clock()
        )
        self.autopilot.offboard_setpoint(sp, t_s)

    def setpoint_timing(self) -> dict[str, float | int]:
        """Intervals between accepted offboard setpoints (wall clock)."""
        arrivals = np.array(self.setpoint_arrivals_s)
        if arrivals.size < 2:
            return {"setpoints": int(arrivals.size)}
        intervals_ms = np.diff(arrivals) * 1000.0
        return {
            "setpoints": int(arrivals.size),
            "setpoint_period_ms_p50": round(float(np.percentile(intervals_ms, 50)), 3),
            "setpoint_period_ms_p99": round(float(np.percentile(intervals_ms, 99)), 3),
            "setpoint_period_ms_max": round(float(intervals_ms.max()), 3),
            "setpoint_gaps_over_500ms": int(np.sum(intervals_ms > 500.0)),
        }

    def _reject_setpoint(self, link: Link, t_s: float, reason: str) -> None:
        link.stats.rejected_setpoints += 1
        self.autopilot.counters["offboard_rejected"] += 1
        self._warn(link, "setpoint", f"Offboard setpoint rejected: {reason}", t_s)

    def _warn(self, link: Link, key: str, text: str, t_s: float) -> None:
        # Rate-limited so a flood of bad input cannot flood the link back.
        if t_s - self._last_warning_s.get(key, -math.inf) >= 1.0:
            self._last_warning_s[key] = t_s
            self.autopilot.events.append(StatusText(MAV_SEVERITY_WARNING, text))

    # --- parameters ----------------------------------------------------------------------

    def _param_read(self, link: Link, m: mavlink.MAVLink_message) -> None:
        names = list(self.autopilot.param_values)
        name = _param_name(m.param_id)
        if m.param_index >= 0:
            if m.param_index < len(names):
                self._send_param(link, m.param_index)
        elif name in self.autopilot.param_values:
            self._send_param(link, names.index(name))

    def _param_set(self, link: Link, m: mavlink.MAVLink_message, t_s: float) -> None:
        name = _param_name(m.param_id)
        outcome = self.autopilot.set_param(name, float(m.param_value))
        if outcome.result != Result.ACCEPTED:
            self._warn(link, "param", f"Param set rejected: {outcome.reason}", t_s)
            return
        self._send_param(link, list(self.autopilot.param_values).index(name))

    def _send_param(self, link: Link, index: int) -> None:
        names = list(self.autopilot.param_values)
        name = names[index]
        self._send(
            link,
            mavlink.MAVLink_param_value_message(
                param_id=name.encode(),
                param_value=self.autopilot.param_values[name],
                param_type=mavlink.MAV_PARAM_TYPE_REAL32,
                param_count=len(names),
                param_index=index,
            ),
        )

    # --- outgoing --------------------------------------------------------------------------

    def _send(
        self, link: Link, message: mavlink.MAVLink_message, encoder: mavlink.MAVLink | None = None
    ) -> None:
        encoder = encoder or self._encoder
        if encoder.signing.sign_outgoing:
            # One stream per link; timestamps never behind the wall clock (PX4 does the same).
            encoder.signing.link_id = self.links.index(link)
            encoder.signing.timestamp = max(
                encoder.signing.timestamp, signing_timestamp(self._wall_clock())
            )
        encoder.send(message)
        self._flush(link)

    def _flush(self, link: Link) -> None:
        for chunk in self._out.chunks:
            try:
                link.sock.sendto(chunk, link.remote)
                link.stats.sent += 1
            except OSError:
                link.stats.send_errors += 1
        self._out.chunks.clear()

    def publish(self, t_s: float) -> None:
        """Send every telemetry message that is due, and pending status texts."""
        self._integrate_battery(t_s)
        mode_changed = self.autopilot.take_mode_change()
        events = list(self.autopilot.events)
        self.autopilot.events.clear()
        for link in self.links:
            if mode_changed:
                self._send_named(link, "HEARTBEAT", t_s)
                link.next_due_s["HEARTBEAT"] = t_s + 1.0
            for event in events:
                self._send(
                    link,
                    mavlink.MAVLink_statustext_message(
                        severity=event.severity, text=event.text.encode()[:50], id=0, chunk_seq=0
                    ),
                )
            for name, rate in link.rates_hz.items():
                if rate <= 0.0:
                    continue
                due = link.next_due_s.get(name, t_s)
                if t_s + 1e-9 >= due:
                    self._send_named(link, name, t_s)
                    period = 1.0 / rate
                    # Keep the phase, but never queue a burst after a stall.
                    link.next_due_s[name] = max(due + period, t_s)

    def _send_named(self, link: Link, name: str, t_s: float) -> None:
        message = self._build(name, t_s)
        if message is not None:
            self._send(link, message, self._load_encoder if name == "LOAD" else None)
        if name == "HEARTBEAT" and self.autopilot.vehicle.plant.param_vector[dyn.P_LOAD_MASS] > 0:
            self._send(link, load_source_heartbeat(), self._load_encoder)

    def _send_autopilot_version(self, link: Link) -> None:
        capabilities = (
            mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
            | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
            | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        )
        version = (1 << 24) | (15 << 16) | (0 << 8) | 255  # 1.15.0 release
        self._send(
            link,
            mavlink.MAVLink_autopilot_version_message(
                capabilities=capabilities,
                flight_sw_version=version,
                middleware_sw_version=version,
                os_sw_version=0,
                board_version=0,
                flight_custom_version=b"\0" * 8,
                middleware_custom_version=b"\0" * 8,
                os_custom_version=b"\0" * 8,
                vendor_id=0,
                product_id=0,
                uid=0x4C4F41444C494654 + self.instance,
                uid2=[0] * 18,
            ),
        )

    def _integrate_battery(self, t_s: float) -> None:
        dt = max(0.0, t_s - self._last_energy_t)
        self._last_energy_t = t_s
        self._battery_used_mah += self._battery_current_a() * dt / 3.6

    def _battery_current_a(self) -> float:
        # Hover draws about 8 A on a Hummingbird-sized vehicle; scale with the thrust command.
        hover_thrust = 9.80665 * float(self.autopilot.vehicle.controller_params[ctl.C_MASS])
        thrust = self.autopilot.vehicle.thrust_command_n if self.autopilot.armed else 0.0
        return 0.3 + 8.0 * thrust / max(hover_thrust, 1e-6)

    def battery_remaining_fraction(self) -> float:
        return max(0.0, 1.0 - self._battery_used_mah / 2100.0)

    def _on_message_grid(self, arena_ned_m: np.ndarray) -> np.ndarray:
        """The arena point nearest ``arena_ned_m`` whose geodetic position GPS_GLOBAL_ORIGIN
        carries exactly (1e-7 deg, 1 mm): EKF2 takes its origin from a GPS fix, which has that
        resolution, so the origin a vehicle reads is its frame's origin, not 5 mm off it."""
        lat, lon, alt = self.home.to_global(*(float(v) for v in arena_ned_m))
        return np.array(
            self.home.to_local(
                round(lat * 1e7) / 1e7, round(lon * 1e7) / 1e7, round(alt * 1e3) / 1e3
            )
        )

    def local_ned_m(self, arena_ned_m: Sequence[float] | np.ndarray) -> tuple[float, float, float]:
        """An arena NED position in this vehicle's local frame (frames are parallel, so
        velocities need nothing)."""
        o = self.local_origin_ned_m
        return (
            float(arena_ned_m[0] - o[0]),
            float(arena_ned_m[1] - o[1]),
            float(arena_ned_m[2] - o[2]),
        )

    def _build(self, name: str, t_s: float) -> mavlink.MAVLink_message | None:
        ap = self.autopilot
        vehicle = ap.vehicle
        x = vehicle.state_vector
        boot_ms = int(t_s * 1000) & 0xFFFFFFFF
        usec = int(t_s * 1e6)
        q = x[dyn.QW : dyn.QW + 4]
        roll, pitch, yaw = _euler(q)
        w = x[dyn.WX : dyn.WX + 3]
        if name == "HEARTBEAT":
            base = (
                mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
            )
            if ap.armed:
                base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
            if ap.mode == FlightMode.POSCTL:
                base |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            else:
                base |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
            if ap.failsafe:
                status = mavlink.MAV_STATE_CRITICAL
            else:
                status = mavlink.MAV_STATE_ACTIVE if ap.armed else mavlink.MAV_STATE_STANDBY
            return mavlink.MAVLink_heartbeat_message(
                type=mavlink.MAV_TYPE_QUADROTOR,
                autopilot=mavlink.MAV_AUTOPILOT_PX4,
                base_mode=base,
                custom_mode=ap.custom_mode,
                system_status=status,
                mavlink_version=3,
            )
        if name == "ATTITUDE":
            return mavlink.MAVLink_attitude_message(boot_ms, roll, pitch, yaw, w[0], w[1], w[2])
        if name == "ATTITUDE_QUATERNION":
            return mavlink.MAVLink_attitude_quaternion_message(
                boot_ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2], [0.0, 0.0, 0.0, 0.0]
            )
        if name == "LOCAL_POSITION_NED":
            north, east, down = self.local_ned_m(x[dyn.PX : dyn.PX + 3])
            return mavlink.MAVLink_local_position_ned_message(
                boot_ms, north, east, down, x[dyn.VX], x[dyn.VY], x[dyn.VZ]
            )
        if name == "ODOMETRY":
            R = np.empty((3, 3))
            dyn.rotation_matrix(q, R)
            v_body = R.T @ x[dyn.VX : dyn.VX + 3]
            nan21 = [math.nan] * 21
            north, east, down = self.local_ned_m(x[dyn.PX : dyn.PX + 3])
            return mavlink.MAVLink_odometry_message(
                usec,
                mavlink.MAV_FRAME_LOCAL_NED,
                mavlink.MAV_FRAME_BODY_FRD,
                north,
                east,
                down,
                list(q),
                v_body[0],
                v_body[1],
                v_body[2],
                w[0],
                w[1],
                w[2],
                nan21,
                nan21,
                0,
                mavlink.MAV_ESTIMATOR_TYPE_NAIVE,
                100,
            )
        if name == "GLOBAL_POSITION_INT":
            lat, lon, alt = self.home.to_global(x[dyn.PX], x[dyn.PY], x[dyn.PZ])
            heading = int((math.degrees(yaw) % 360.0) * 100)
            return mavlink.MAVLink_global_position_int_message(
                boot_ms,
                int(lat * 1e7),
                int(lon * 1e7),
                int(alt * 1000),
                int(-(x[dyn.PZ] - self.spawn_ned_m[2]) * 1000),  # above home
                _cm(x[dyn.VX]),
                _cm(x[dyn.VY]),
                _cm(x[dyn.VZ]),
                heading,
            )
        if name == "GPS_RAW_INT":
            lat, lon, alt = self.home.to_global(x[dyn.PX], x[dyn.PY], x[dyn.PZ])
            speed = math.hypot(x[dyn.VX], x[dyn.VY])
            course = int((math.degrees(math.atan2(x[dyn.VY], x[dyn.VX])) % 360.0) * 100)
            return mavlink.MAVLink_gps_raw_int_message(
                usec,
                mavlink.GPS_FIX_TYPE_3D_FIX,
                int(lat * 1e7),
                int(lon * 1e7),
                int(alt * 1000),
                80,
                120,
                int(speed * 100),
                course,
                14,
            )
        if name == "HOME_POSITION":
            lat, lon, alt = self.home.to_global(*(float(v) for v in self.spawn_ned_m))
            north, east, down = self.local_ned_m(self.spawn_ned_m)
            return mavlink.MAVLink_home_position_message(
                round(lat * 1e7),
                round(lon * 1e7),
                round(alt * 1000),
                north,
                east,
                down,
                [1.0, 0.0, 0.0, 0.0],
                0.0,
                0.0,
                0.0,
                usec,
            )
        if name == "GPS_GLOBAL_ORIGIN":
            lat, lon, alt = self.home.to_global(*(float(v) for v in self.local_origin_ned_m))
            return mavlink.MAVLink_gps_global_origin_message(
                round(lat * 1e7), round(lon * 1e7), round(alt * 1000), self._origin_set_usec
            )
        if name == "SYS_STATUS":
            remaining = self.battery_remaining_fraction()
            voltage_mv = int(1000 * (9.9 + 2.7 * remaining))
            return mavlink.MAVLink_sys_status_message(
                SENSORS,
                SENSORS,
                SENSORS,
                200,
                voltage_mv,
                int(self._battery_current_a() * 100),
                int(remaining * 100),
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
                0,
            )
        if name == "EXTENDED_SYS_STATE":
            landed = ap.landed_state
            if not ap.armed and landed == LandedState.UNDEFINED:
                landed = LandedState.ON_GROUND
            return mavlink.MAVLink_extended_sys_state_message(
                mavlink.MAV_VTOL_STATE_UNDEFINED, int(landed)
            )
        if name == "BATTERY_STATUS":
            remaining = self.battery_remaining_fraction()
            cell_mv = int(1000 * (3.3 + 0.9 * remaining))
            voltages = [cell_mv] * 3 + [65535] * 7
            return mavlink.MAVLink_battery_status_message(
                0,
                mavlink.MAV_BATTERY_FUNCTION_ALL,
                mavlink.MAV_BATTERY_TYPE_LIPO,
                2500,
                voltages,
                int(self._battery_current_a() * 100),
                int(self._battery_used_mah),
                -1,
                int(remaining * 100),
            )
        if name == "SYSTEM_TIME":
            return mavlink.MAVLink_system_time_message(int(self._wall_clock() * 1e6), boot_ms)
        if name == "LOAD":
            data = load_fields(vehicle.plant, vehicle.cable_sample, self.shared_payload)
            if data is None:
                return None
            data[_LOAD_NORTH : _LOAD_NORTH + 3] = self.local_ned_m(
                data[_LOAD_NORTH : _LOAD_NORTH + 3]
            )
            return mavlink.MAVLink_debug_float_array_message(
                time_usec=int(self._wall_clock() * 1e6),
                name=LOAD_ARRAY_NAME,
                array_id=LOAD_ARRAY_ID,
                data=[float(v) for v in data],
            )
        if name == "COG_EST":
            estimate = vehicle.cog_estimate_m
            if estimate is None:
                return None
            return mavlink.MAVLink_debug_vect_message(
                name=COG_ESTIMATE_NAME,
                time_usec=usec,
                x=estimate[0],
                y=estimate[1],
                z=estimate[2],
            )
        return None


def load_source_heartbeat() -> mavlink.MAVLink_heartbeat_message:
    """The load tracker's heartbeat: it is its own component and must not look like an
    autopilot."""
    return mavlink.MAVLink_heartbeat_message(
        type=mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot=mavlink.MAV_AUTOPILOT_INVALID,
        base_mode=0,
        custom_mode=0,
        system_status=mavlink.MAV_STATE_ACTIVE,
        mavlink_version=3,
    )


def load_fields(
    plant: Plant, cable: CableSample | None, shared_payload: SharedPayload | None
) -> list[float] | None:
    """``data`` of the load message (``LOAD_FIELDS``, padded to the array's 58 floats): the
    vehicle's cable to a shared payload and the payload, or its own slung load; None without
    a load."""
    p = plant.param_vector
    x = plant.state_vector
    if cable is not None and shared_payload is not None:
        data = [
            *cable.angles_rad,
            *cable.rates_rad_s,
            *cable.payload_position_ned_m,
            *cable.payload_velocity_ned_m_s,
            1.0 if cable.taut else 0.0,
            shared_payload.cable_length_m,
            shared_payload.mass_kg,
        ]
    elif p[dyn.P_LOAD_MASS] > 0.0:
        pos = np.empty(3)
        vel = np.empty(3)
        dyn.load_kinematics(x, p, pos, vel)
        data = [
            x[dyn.LOAD_PHI],
            x[dyn.LOAD_THETA],
            x[dyn.LOAD_DPHI],
            x[dyn.LOAD_DTHETA],
            *pos,
            *vel,
            x[dyn.LOAD_TAUT],
            p[dyn.P_CABLE],
            p[dyn.P_LOAD_MASS],
        ]
    else:
        return None
    return [float(v) for v in data] + [0.0] * (58 - len(data))


def _param_name(raw: bytes | str) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.split("\0", 1)[0]


def _cm(v: float) -> int:
    return int(max(-32767, min(32767, round(v * 100))))


def _euler(q: np.ndarray) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


# Linux's SO_TIMESTAMPNS (= SCM_TIMESTAMPNS): a struct timespec of the receive time per
# datagram. Python's socket module does not name it.
_SO_TIMESTAMPNS = 35
_TIMESPEC = struct.Struct("@qq")
_ANCILLARY_BYTES = socket.CMSG_SPACE(_TIMESPEC.size) if hasattr(socket, "CMSG_SPACE") else 0


def _kernel_arrival_unix_s(ancillary: list[tuple[int, int, bytes]]) -> float:
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            seconds, nanoseconds = _TIMESPEC.unpack_from(data)
            return seconds + nanoseconds * 1e-9
    return math.nan


def _udp_socket(host: str, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    # No SO_REUSEADDR: on UDP it would let a second sim_link bind the same port silently.
    try:
        sock.bind((host, port))
    except OSError as error:
        sock.close()
        raise OSError(
            f"cannot bind UDP {host}:{port} ({error.strerror}); is another sim_link or PX4 SITL "
            "instance running? Stop it or choose other ports."
        ) from error
    if sys.platform == "linux":
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    sock.setblocking(False)
    return sock

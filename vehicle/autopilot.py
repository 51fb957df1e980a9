"""The vehicle process's link to its autopilot (PX4, or ``sim_link`` behind the same MAVLink
interface), through MAVSDK's asyncio API. This is the only module of ``vehicle`` that imports
``mavsdk``; everything else sees ``AutopilotLink``, ``AutopilotState`` and ``AutopilotError``.

Conventions at this edge (docs/conventions.md): SI units and radians in, degrees only where MAVSDK
wants them; world NED, body FRD, quaternions (w, x, y, z) rotating FRD to NED.

Behaviour worth knowing:

- ``state`` is kept current by MAVSDK's streams: the sample streams (position, attitude,
  rates, load) on MAVSDK's callback thread, the low-rate ones by a task each on the event
  loop. MAVSDK streams do not replay the last value, so cached getters fill ``state`` once at
  start-up.
- MAVSDK keeps the ``System`` across a link loss and reports it through
  ``is_connected_state`` (no HEARTBEAT for 3 s -> disconnected). On a loss ``offboard_active``
  drops to False and MAVSDK's 20 Hz setpoint re-streaming is stopped; when the link comes back
  nothing is resumed: offboard must be started again explicitly.
- Every MAVSDK failure surfaces as ``AutopilotError`` naming the action and MAVSDK's result,
  and every call is bounded in time.
- Frames: this is the one place where the autopilot's local NED frame and the fleet frame
  (``vehicle.frames``) meet. ``state`` and every setpoint are in the fleet frame, through
  ``frame`` (identity until ``set_frame``); the load message is in the autopilot's local frame,
  as its LOCAL_POSITION_NED. The autopilot's GPS origin, home and fix are kept in ``state`` as
  reported (geodetic), and a change of the GPS origin (an estimator reset) moves the local
  frame under the same fleet frame.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, TypeVar

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError, System
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync, MavlinkMessage
from mavsdk.asyncio.plugins.offboard import (
    AccelerationNed,
    Attitude,
    OffboardAsync,
    OffboardError,
    PositionNedYaw,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.telemetry import FlightMode, LandedState, TelemetryAsync, TelemetryError

from vehicle.autopilot_clock import WALL_MAPPING, AutopilotClock, ClockMapping
from vehicle.frames import IDENTITY, AltitudeReference, FrameTransform, Geodetic
from vehicle.link_latency import PROBE_PERIOD_S, LinkLatency
from vehicle.mavlink_signing import SigningRelay

log = logging.getLogger(__name__)

T = TypeVar("T")
Vector3 = tuple[float, float, float]
_NAN3: Vector3 = (math.nan, math.nan, math.nan)

# --- the load message (a motion-capture system, or sim_link's load tracker) ---------------------

LOAD_MESSAGE = "DEBUG_FLOAT_ARRAY"
LOAD_ARRAY_NAME = "LOAD"
LOAD_COMPONENT_ID = 197  # MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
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
"""``data[0:13]`` of the load message, in this order (NED, Palunko's load angles); its
``time_usec`` is the Unix time of the sample. Must match ``sim_link.mavlink_endpoint``."""
_LOAD_INDEX = {name: i for i, name in enumerate(LOAD_FIELDS)}

LOAD_FRESH_S = 0.1
"""A load message younger than this (s) stamps the position sample (see ``AutopilotState``)."""

# Bounds on MAVSDK calls, s. MAVSDK's own: command 2.0 s (0.5 s x 4), param 3.0 s.
COMMAND_TIMEOUT_S = 5.0
PARAM_TIMEOUT_S = 5.0
GETTER_TIMEOUT_S = 1.0
SHUTDOWN_STEP_TIMEOUT_S = 3.0

_IN_AIR = {LandedState.IN_AIR, LandedState.TAKING_OFF, LandedState.LANDING}
_DENIED = {"COMMAND_DENIED", "COMMAND_DENIED_LANDED_STATE_UNKNOWN", "COMMAND_DENIED_NOT_LANDED"}
_NO_ANSWER = {"TIMEOUT", "NO_SYSTEM", "CONNECTION_ERROR"}
_LINK_HINT = "check the MAVLink link (URL, port, cable) and that the autopilot is running"
# HEARTBEAT rate asked of the autopilot (PX4: 1 Hz by default). MAVSDK calls the link lost
# after 3 s without one; at 1 Hz, three lost in a row do that (0.8 % per heartbeat at 20 %
# loss), at 5 Hz fifteen. Re-asked every HEARTBEAT_REQUEST_PERIOD_S: the request can be lost too.
HEARTBEAT_RATE_HZ = 5.0
HEARTBEAT_REQUEST_PERIOD_S = 5.0
_MAV_CMD_SET_MESSAGE_INTERVAL = 511
_MAV_CMD_REQUEST_MESSAGE = 512
_GPS_GLOBAL_ORIGIN_ID = 49
_HOME_POSITION_ID = 242
# PX4 sends GPS_GLOBAL_ORIGIN only when it changes (and on request): ask until one arrives.
ORIGIN_REQUEST_PERIOD_S = 1.0
# MAVSDK stops re-streaming setpoints if the autopilot does not show OFFBOARD this long after
# start() (its watchdog); so do we.
_OFFBOARD_CONFIRM_S = 3.0


@dataclass
class LoadState:
    """The load, from the plant's (or a motion-capture system's) load message."""

    angles_rad: tuple[float, float]
    """(phi_L, theta_L), rad: Palunko's load angles in the suspension frame (section 2.3)."""
    rates_rad_s: tuple[float, float]
    """(dphi_L/dt, dtheta_L/dt), rad/s."""
    position_ned_m: Vector3
    """Load position in world NED, m (absolute, not relative to the vehicle)."""
    velocity_ned_m_s: Vector3
    """Load velocity in world NED, m/s."""
    taut: bool
    """True while the cable is taut (False: slack, or the load rests on the ground)."""
    sample_unix_s: float
    """Unix time at which the sample was taken (the message's ``time_usec``), s."""
    received_monotonic_s: float
    """``time.monotonic()`` when the message arrived here, s."""


@dataclass
class AutopilotState:
    """Latest autopilot values, updated by the telemetry tasks and read by the offboard loop.

    NaN means "not received yet". ``position_sample_unix_s`` is the Unix time (s) at which the
    latest position sample was taken: the ``sample_unix_s`` of the load message if one arrived
    less than ``LOAD_FRESH_S`` before the position did (motion capture stamps it), otherwise
    the Unix time at which the position arrived here. ``position_received_monotonic_s`` is
    ``time.monotonic()`` at its arrival.
    """

    connected: bool = False
    position_ned_m: Vector3 = _NAN3
    """Vehicle position, world NED, m."""
    velocity_ned_m_s: Vector3 = _NAN3
    """Vehicle velocity, world NED, m/s."""
    quaternion_wxyz: tuple[float, float, float, float] = (math.nan,) * 4
    """Attitude quaternion (w, x, y, z), rotating body FRD to NED."""
    rates_frd_rad_s: Vector3 = _NAN3
    """Body angular velocity, FRD, rad/s."""
    armed: bool = False
    flight_mode: int = int(FlightMode.UNKNOWN)
    """MAVSDK ``FlightMode`` value (e.g. 7 = OFFBOARD)."""
    flight_mode_name: str = "UNKNOWN"
    in_air: bool = False
    landed_state_name: str = "UNKNOWN"
    battery_remaining: float = math.nan
    """Remaining charge, 0..1."""
    battery_voltage_v: float = math.nan
    """Battery voltage, V."""
    health_ok: bool = False
    """Local position ok and armable."""
    position_received_monotonic_s: float = math.nan
    position_sample_unix_s: float = math.nan
    load: LoadState | None = None
    messages_received: int = 0
    """Telemetry items received, all streams together."""
    load_messages_rejected: int = 0
    """Load messages dropped as malformed (missing or non-finite fields)."""
    setpoints_rejected: int = 0
    """Setpoints refused before reaching MAVSDK (non-finite values, thrust outside 0..1)."""
    status_fresh: set[str] = field(default_factory=set)
    """Which of "armed", "flight_mode", "landed_state" arrived since the link was last lost;
    until all three have, they describe the autopilot that was there before (which may have
    rebooted since)."""
    link_latency_s: float = math.nan
    """One-way latency of the autopilot link, s: half the median TIMESYNC round trip (NaN
    while no recent answer)."""
    autopilot_clock: ClockMapping = WALL_MAPPING
    """``time.monotonic()`` -> the autopilot's clock (time since boot, s), estimated from the
    TIMESYNC answers (``vehicle.autopilot_clock``); the local clock itself (epoch 0) until the
    first answer. Replaced whole, never mutated: read it once per use."""
    local_position_ned_m: Vector3 = _NAN3
    """Vehicle position in the autopilot's own local frame, m (``position_ned_m`` is in the
    fleet frame)."""
    local_origin: Geodetic | None = None
    """Origin of the autopilot's local frame (GPS_GLOBAL_ORIGIN); None until reported."""
    home: Geodetic | None = None
    """The autopilot's home (HOME_POSITION); None until reported."""
    gps_fix_type: int = 0
    """GPS_RAW_INT fix type (0 none, 1 no fix, 2 2D, 3 3D, 4 DGPS, 5/6 RTK)."""
    origin_changes: int = 0
    """Times the GPS origin moved after it was first reported (estimator resets)."""
    frame_messages_rejected: int = 0
    """Origin, home or global-position messages dropped as malformed or out of range."""


class AutopilotError(RuntimeError):
    """An autopilot action failed; the message says what failed and what to do."""


def _result_name(error: BaseException) -> str:
    result = getattr(error, "result", None)
    name = getattr(result, "name", None)
    return str(name) if name else type(error).__name__


def _finite(name: str, values: Iterable[float], length: int) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be {length} numbers, got {values!r}") from None
    if len(out) != length:
        raise ValueError(f"{name} must have {length} components, got {len(out)}")
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{name} must be finite, got {out}")
    return out


class AutopilotLink:
    """MAVSDK adapter for one autopilot. Use as ``async with AutopilotLink(url) as link:``.

    ``url`` is a MAVSDK connection URL, e.g. ``udpin://0.0.0.0:14540`` (PX4 SITL instance 0)
    or ``serial:///dev/ttyACM0:921600``. ``discovery_timeout_s`` bounds the wait for the
    autopilot's first HEARTBEAT; ``telemetry_rate_hz`` is requested for position/velocity and
    attitude.
    """

    def __init__(
        self,
        url: str,
        *,
        discovery_timeout_s: float = 30.0,
        telemetry_rate_hz: float = 50.0,
        signing_key: bytes | None = None,
    ) -> None:
        if not (isinstance(url, str) and url):
            raise ValueError(f"url must be a MAVSDK connection URL, got {url!r}")
        if not (math.isfinite(discovery_timeout_s) and discovery_timeout_s > 0):
            raise ValueError(f"discovery_timeout_s must be > 0, got {discovery_timeout_s}")
        if not (math.isfinite(telemetry_rate_hz) and 0 < telemetry_rate_hz <= 500):
            raise ValueError(f"telemetry_rate_hz must be in (0, 500], got {telemetry_rate_hz}")
        self.url = url
        self.discovery_timeout_s = float(discovery_timeout_s)
        self.telemetry_rate_hz = float(telemetry_rate_hz)
        self.state = AutopilotState()
        # MAVSDK cannot sign: with a key, it talks to the autopilot through a signing relay.
        self._signing_key = signing_key
        self.signing_relay: SigningRelay | None = None
        # Called after each position / load sample on MAVSDK's callback thread (the vehicle
        # publishes telemetry from them, so it is as fresh as the autopilot's stream); they
        # must be quick and thread-safe.
        self.on_position_sample: Callable[[], None] | None = None
        self.on_load_sample: Callable[[], None] | None = None
        self._sdk: Mavsdk | None = None
        self._system: System | None = None
        self._action: ActionAsync | None = None
        self._offboard: OffboardAsync | None = None
        self._telemetry: TelemetryAsync | None = None
        self._direct: MavlinkDirectAsync | None = None
        self._system_id = 0
        self._tasks: list[asyncio.Task[None]] = []
        self._sdk_subscriptions: list[tuple[Callable[[Any], None], Any]] = []
        self._count_lock = threading.Lock()
        self._aux_tasks: dict[str, asyncio.Task[None]] = {}  # at most one per purpose
        self._connected_event = asyncio.Event()
        self._offboard_active = False
        self._offboard_started_monotonic_s = math.nan
        self._offboard_confirmed = False
        self._closing = False
        self.latency = LinkLatency()
        self.clock = AutopilotClock()
        self._latency_lock = threading.Lock()
        # Replaced whole (never mutated), so a sample handler reads one consistent transform.
        self._frame: FrameTransform = IDENTITY
        self._fleet_origin: Geodetic | None = None

    # --- lifecycle -----------------------------------------------------------------------------

    async def __aenter__(self) -> AutopilotLink:
        """Connect: open ``url``, wait for the autopilot, set rates, start the telemetry tasks.

        Raises ``AutopilotError`` if the URL cannot be opened or no autopilot shows up within
        ``discovery_timeout_s``.
        """
        self._sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            if self._signing_key is not None:
                try:
                    self.signing_relay = SigningRelay(self.url, self._signing_key)
                except ValueError as error:
                    raise AutopilotError(str(error)) from None
                self.signing_relay.start()
            await self._connect()
        except BaseException:
            await self._shutdown()
            raise
        return self

    async def __aexit__(self, *exc_info: object) -> None:
        """Stop offboard (best effort), end the tasks, destroy MAVSDK. Bounded in time."""
        await self._shutdown()

    async def _connect(self) -> None:
        assert self._sdk is not None
        try:
            mavsdk_url = self.signing_relay.mavsdk_url if self.signing_relay else self.url
            await asyncio.wait_for(self._sdk.add_any_connection(mavsdk_url), COMMAND_TIMEOUT_S)
        except (MavsdkConnectionError, TimeoutError) as error:
            raise AutopilotError(
                f"cannot open the autopilot link {self.url!r}: {error}. Use a MAVSDK URL such as "
                "udpin://0.0.0.0:14540 or serial:///dev/ttyACM0:921600, and check that no other "
                "process holds the port."
            ) from error
        started = time.monotonic()
        try:
            system = await asyncio.wait_for(
                self._sdk.first_autopilot(timeout_s=self.discovery_timeout_s),
                self.discovery_timeout_s + 2.0,
            )
        except TimeoutError:
            system = None
        if system is None:
            raise AutopilotError(
                f"no autopilot found on {self.url} within {self.discovery_timeout_s:g} s "
                f"(waited {time.monotonic() - started:.1f} s). Check that PX4 or sim_link is "
                "running and sends its offboard/API link to this port (PX4 SITL instance i "
                "sends to UDP 14540+i), and the cable/baud rate for serial links."
            )
        self._system = system
        self._system_id = await system.get_system_id()
        self._action = ActionAsync(system)
        self._offboard = OffboardAsync(system)
        self._telemetry = TelemetryAsync(system)
        self._direct = MavlinkDirectAsync(system)
        self._set_connected(True)
        await self._read_cached_values()
        await self._set_rates()
        self._start_streams()
        # Let every stream make its C subscription, then take the connection state as it is
        # now (a subscription reports changes only).
        await asyncio.sleep(0)
        self._set_connected(await system.is_connected())
        log.info("autopilot system %d connected on %s", self._system_id, self.url)

    async def _shutdown(self) -> None:
        self._closing = True
        if self._offboard_active and self.state.connected:
            with contextlib.suppress(AutopilotError, ValueError):
                await asyncio.wait_for(self.stop_offboard(), SHUTDOWN_STEP_TIMEOUT_S)
        self._offboard_active = False
        self._end_sdk_subscriptions()
        tasks = [*self._tasks, *self._aux_tasks.values()]
        self._tasks.clear()
        self._aux_tasks.clear()
        for task in tasks:
            task.cancel()
        if tasks:
            _done, pending = await asyncio.wait(tasks, timeout=SHUTDOWN_STEP_TIMEOUT_S)
            if pending:
                log.warning("%d autopilot tasks did not end in time", len(pending))
        sdk, self._sdk = self._sdk, None
        self._system = self._action = self._offboard = self._telemetry = self._direct = None
        self._set_connected(False)
        if sdk is not None:
            await _destroy_bounded(sdk, SHUTDOWN_STEP_TIMEOUT_S)
        if self.signing_relay is not None:
            self.signing_relay.close()
            log.info("MAVLink signing relay: %s", self.signing_relay.stats)

    # --- queries ---------------------------------------------------------------------------

    @property
    def offboard_active(self) -> bool:
        """True from a successful ``start_offboard`` until ``stop_offboard``, a link loss, or
        the autopilot leaving OFFBOARD (or never showing it within 3 s)."""
        return self._offboard_active

    @property
    def offboard_settled(self) -> bool:
        """True once the autopilot has shown OFFBOARD since ``start_offboard`` succeeded, or the
        3 s it has to show it are over. Before that a mode other than OFFBOARD is the one the
        last HEARTBEAT (1 Hz, and lost ones on a lossy link) carried, not a mode change."""
        return self._offboard_confirmed or (
            time.monotonic() - self._offboard_started_monotonic_s > _OFFBOARD_CONFIRM_S
        )

    async def wait_connected(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` (s) for the link to be up; return whether it is."""
        if self.state.connected:
            return True
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._connected_event.wait(), max(0.0, timeout_s))
        return self.state.connected

    async def wait_healthy(self, timeout_s: float = 30.0) -> None:
        """Wait up to ``timeout_s`` (s) for: connected, local position ok, armable, position
        known. Raises ``AutopilotError`` naming what is missing."""
        self._require_open("wait_healthy", self._system)
        deadline = time.monotonic() + timeout_s
        while not self._healthy():
            if time.monotonic() >= deadline:
                s = self.state
                raise AutopilotError(
                    f"autopilot not healthy after {timeout_s:g} s (connected={s.connected}, "
                    f"health_ok={s.health_ok}, position known="
                    f"{math.isfinite(s.position_ned_m[0])}). Wait for the estimator to "
                    "converge (GPS/vision), or check the autopilot's prearm messages."
                )
            await asyncio.sleep(0.05)

    def _healthy(self) -> bool:
        s = self.state
        return s.connected and s.health_ok and math.isfinite(s.position_ned_m[0])

    # --- frames --------------------------------------------------------------------------------

    @property
    def frame(self) -> FrameTransform:
        """Local frame -> fleet frame, as used for ``state`` and the setpoints."""
        return self._frame

    def set_frame(
        self,
        fleet_origin: Geodetic | None,
        altitude: AltitudeReference = AltitudeReference.TAKE_OFF,
    ) -> FrameTransform:
        """Fly in the fleet frame around ``fleet_origin`` (None: the autopilot's local frame is
        the fleet frame). With ``TAKE_OFF`` altitudes the vehicle must be on the ground: where
        it stands is the fleet frame's down 0. Raises ``ValueError`` when the autopilot has
        reported no GPS origin or (``TAKE_OFF``) no local position."""
        if fleet_origin is None:
            self._fleet_origin = None
            self._frame = IDENTITY
            return self._frame
        origin = self.state.local_origin
        if origin is None:
            raise ValueError("the autopilot has reported no GPS origin (GPS_GLOBAL_ORIGIN)")
        ground: float | None = None
        if altitude == AltitudeReference.TAKE_OFF:
            ground = self.state.local_position_ned_m[2]
            if not math.isfinite(ground):
                raise ValueError("the autopilot has reported no local position")
        self._fleet_origin = fleet_origin
        self._frame = FrameTransform(origin, fleet_origin, ground)
        self._refresh_position()
        return self._frame

    def _refresh_position(self) -> None:
        local = self.state.local_position_ned_m
        if math.isfinite(local[0]):
            self.state.position_ned_m = self._frame.position_to_fleet(local)

    # --- actions -------------------------------------------------------------------------------

    async def arm(self) -> None:
        """Arm the motors. The autopilot refuses unless its prearm checks pass."""
        action = self._require_open("arm", self._action)
        await self._call(
            "arm", action.arm, COMMAND_TIMEOUT_S, "check wait_healthy() and that it is landed"
        )

    async def disarm(self) -> None:
        """Disarm. Refused in the air (use ``kill`` in an emergency)."""
        action = self._require_open("disarm", self._action)
        await self._call("disarm", action.disarm, COMMAND_TIMEOUT_S, "land first")
        self._offboard_active = False

    async def kill(self) -> None:
        """Stop the motors at once, also in the air (the vehicle falls)."""
        action = self._require_open("kill", self._action)
        await self._call("kill", action.kill, COMMAND_TIMEOUT_S, "use the RC kill switch")
        self._offboard_active = False

    async def takeoff(self, altitude_m: float) -> None:
        """Take off to ``altitude_m`` (m above the take-off point), then hold (PX4)."""
        altitude = _finite("altitude_m", [altitude_m], 1)[0]
        if not 0.0 < altitude <= 100.0:
            raise ValueError(f"altitude_m must be in (0, 100] m, got {altitude}")
        action = self._require_open("takeoff", self._action)
        await self._call(
            "set_takeoff_altitude",
            lambda: action.set_takeoff_altitude(altitude),
            PARAM_TIMEOUT_S,
            "the autopilot must accept the MIS_TAKEOFF_ALT parameter",
        )
        await self._call("takeoff", action.takeoff, COMMAND_TIMEOUT_S, "arm first, on the ground")

    async def land(self) -> None:
        """Land where it is; PX4 disarms after touchdown."""
        action = self._require_open("land", self._action)
        await self._call("land", action.land, COMMAND_TIMEOUT_S, "it must be armed")
        self._offboard_active = False

    async def hold(self) -> None:
        """Switch to Hold (PX4 AUTO_LOITER): hover in place."""
        action = self._require_open("hold", self._action)
        await self._call("hold", action.hold, COMMAND_TIMEOUT_S, "check its position estimate")
        self._offboard_active = False

    # --- offboard --------------------------------------------------------------------------

    async def start_offboard(self, position_ned_m: Iterable[float], yaw_rad: float) -> None:
        """Send a first setpoint (hold ``position_ned_m``, m NED, at ``yaw_rad``, rad), then
        switch to OFFBOARD. Stream setpoints (>= 2 Hz; MAVSDK re-sends the last one at 20 Hz)
        from here on."""
        offboard = self._require_open("start_offboard", self._offboard)
        self._require_connected("start_offboard")
        stopping = self._aux_tasks.get("stop_stream")
        if stopping is not None and not stopping.done():
            # The clean-up after a link loss (stop + Hold) must not overtake this start.
            await asyncio.wait([stopping], timeout=COMMAND_TIMEOUT_S)
        await self.send_trajectory_setpoint(
            position_ned_m, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), yaw_rad
        )
        await self._call(
            "start_offboard",
            offboard.start,
            COMMAND_TIMEOUT_S,
            "the autopilot needs a fresh setpoint (< 1 s) and a valid local position",
        )
        if not self.state.connected:  # lost while the mode switch was under way
            self._start_aux("stop_stream", self._stop_stream)
            raise AutopilotError(
                "start_offboard: the link was lost during the switch; offboard stopped. "
                "Wait for wait_connected() and check the vehicle's mode before retrying."
            )
        self._offboard_started_monotonic_s = time.monotonic()
        self._offboard_confirmed = self.state.flight_mode == FlightMode.OFFBOARD
        self._offboard_active = True

    async def stop_offboard(self) -> None:
        """Stop streaming setpoints and switch to Hold."""
        offboard = self._require_open("stop_offboard", self._offboard)
        self._offboard_active = False
        await self._call(
            "stop_offboard", offboard.stop, COMMAND_TIMEOUT_S, "command hold() or land()"
        )

    async def send_trajectory_setpoint(
        self,
        position_ned_m: Iterable[float],
        velocity_ned_m_s: Iterable[float],
        acceleration_ned_m_s2: Iterable[float],
        yaw_rad: float,
    ) -> None:
        """Position (m), velocity (m/s) and acceleration (m/s^2) feed-forward in the fleet
        frame's NED, and heading ``yaw_rad`` (rad). Raises ``ValueError`` for non-finite input
        (nothing is sent) and ``AutopilotError`` if the link is down."""
        offboard = self._require_open("send_trajectory_setpoint", self._offboard)
        try:
            p = _finite("position_ned_m", position_ned_m, 3)
            v = _finite("velocity_ned_m_s", velocity_ned_m_s, 3)
            a = _finite("acceleration_ned_m_s2", acceleration_ned_m_s2, 3)
            yaw_deg = math.degrees(_finite("yaw_rad", [yaw_rad], 1)[0])
        except ValueError:
            self.state.setpoints_rejected += 1
            raise
        self._require_connected("send_trajectory_setpoint")
        frame = self._frame
        if not frame.identity:
            p = frame.position_to_local((p[0], p[1], p[2]))
            v = frame.vector_to_local((v[0], v[1], v[2]))
            a = frame.vector_to_local((a[0], a[1], a[2]))
            yaw_deg = math.degrees(frame.yaw_to_local(math.radians(yaw_deg)))
        self._call_now(
            "send_trajectory_setpoint",
            lambda plugin: plugin.set_position_velocity_acceleration_ned(
                PositionNedYaw(p[0], p[1], p[2], yaw_deg),
                VelocityNedYaw(v[0], v[1], v[2], yaw_deg),
                AccelerationNed(a[0], a[1], a[2]),
            ),
            offboard,
        )

    async def send_attitude_setpoint(
        self, roll_rad: float, pitch_rad: float, yaw_rad: float, thrust: float
    ) -> None:
        """Attitude (ZYX Euler, rad; yaw in the fleet frame) and collective ``thrust`` (0..1,
        normalized)."""
        offboard = self._require_open("send_attitude_setpoint", self._offboard)
        try:
            r, p, y = (
                math.degrees(x) for x in _finite("attitude_rad", [roll_rad, pitch_rad, yaw_rad], 3)
            )
            t = _finite("thrust", [thrust], 1)[0]
            if not 0.0 <= t <= 1.0:
                raise ValueError(f"thrust must be in [0, 1], got {t}")
        except ValueError:
            self.state.setpoints_rejected += 1
            raise
        if not self._frame.identity:
            y = math.degrees(self._frame.yaw_to_local(math.radians(y)))
        self._require_connected("send_attitude_setpoint")
        self._call_now(
            "send_attitude_setpoint",
            lambda plugin: plugin.set_attitude(Attitude(r, p, y, t)),
            offboard,
        )

    # --- helpers ---------------------------------------------------------------------------

    def _require_open(self, what: str, plugin: T | None) -> T:
        if self._system is None or plugin is None:
            raise AutopilotError(
                f"{what}: the autopilot link is not open; use 'async with AutopilotLink(url)'"
            )
        return plugin

    def _require_connected(self, what: str) -> None:
        if not self.state.connected:
            raise AutopilotError(
                f"{what}: no link to the autopilot (no HEARTBEAT for 3 s); nothing sent. "
                "Wait for wait_connected(), then start offboard again."
            )

    async def _call(
        self, what: str, call: Callable[[], Awaitable[T]], timeout_s: float, hint: str
    ) -> T:
        """Run one MAVSDK call, bounded by ``timeout_s`` (s); failures become AutopilotError
        naming ``what`` and MAVSDK's result, with ``hint`` saying what to do."""
        try:
            return await asyncio.wait_for(call(), timeout_s)
        except TimeoutError:
            raise AutopilotError(
                f"{what} got no answer within {timeout_s:g} s; {_LINK_HINT}"
            ) from None
        except (ActionError, OffboardError, TelemetryError) as error:
            name = _result_name(error)
            if name in _DENIED:
                raise AutopilotError(f"{what} rejected by the autopilot: {name}; {hint}") from error
            advice = _LINK_HINT if name in _NO_ANSWER else hint
            raise AutopilotError(f"{what} failed: {name}; {advice}") from error
        except RuntimeError as error:  # plugin destroyed under us
            raise AutopilotError(f"{what} failed: the link was closed ({error})") from error

    def _call_now(self, what: str, call: Callable[[Any], Any], offboard: OffboardAsync) -> None:
        """A setpoint straight into MAVSDK's C library, on the event loop.

        Setting an offboard setpoint only stores it and queues one MAVLink message, so it takes
        microseconds; the asyncio wrapper's hop through a worker thread cost more than that, and
        under CPU load it delayed the fixed-rate stream by tens of milliseconds. The binding's
        blocking plugin sits behind the asyncio one (``_plugin``)."""
        plugin = getattr(offboard, "_plugin", None)
        if plugin is None:  # a binding without it: nothing sent is better than a guess
            raise AutopilotError(f"{what}: this mavsdk binding has no blocking offboard plugin")
        try:
            call(plugin)
        except OffboardError as error:
            name = _result_name(error)
            raise AutopilotError(f"{what} failed: {name}; check the setpoint values") from error
        except RuntimeError as error:  # plugin destroyed under us
            raise AutopilotError(f"{what} failed: the link was closed ({error})") from error

    def _set_connected(self, connected: bool) -> None:
        was = self.state.connected
        self.state.connected = connected
        if connected:
            self._connected_event.set()
        else:
            self._connected_event.clear()
        if self._closing:
            return
        if was and not connected:
            log.warning("autopilot link lost (%s)", self.url)
            # What comes back may be another autopilot (a reboot): forget its status.
            self.state.status_fresh.clear()
            self.state.flight_mode = int(FlightMode.UNKNOWN)
            self.state.flight_mode_name = "UNKNOWN"
            self.state.landed_state_name = "UNKNOWN"
            if self._offboard_active:
                self._offboard_active = False
                self._start_aux("stop_stream", self._stop_stream)
        elif connected and not was and self._sdk is not None and self._tasks:
            log.info("autopilot link back (%s); offboard stays off", self.url)
            self._start_aux("rates", self._set_rates)

    def _start_aux(self, name: str, factory: Callable[[], Awaitable[None]]) -> None:
        current = self._aux_tasks.get(name)
        if current is not None and not current.done():
            return
        self._aux_tasks[name] = asyncio.get_running_loop().create_task(
            _bounded(factory, SHUTDOWN_STEP_TIMEOUT_S * 3, name), name=f"autopilot-{name}"
        )

    async def _stop_stream(self) -> None:
        """Stop MAVSDK's setpoint re-streaming after a link loss (it also requests Hold)."""
        if self._offboard is not None:
            with contextlib.suppress(OffboardError, RuntimeError):
                await self._offboard.stop()

    async def _set_rates(self) -> None:
        tel = self._telemetry
        if tel is None:
            return
        for name, setter in (
            ("position_velocity_ned", tel.set_rate_position_velocity_ned),
            ("attitude_quaternion", tel.set_rate_attitude_quaternion),
        ):
            try:
                await asyncio.wait_for(setter(self.telemetry_rate_hz), COMMAND_TIMEOUT_S)
            except (TelemetryError, TimeoutError, RuntimeError) as error:
                log.warning(
                    "set_rate_%s(%g Hz) failed: %s; keeping the autopilot's default rate",
                    name,
                    self.telemetry_rate_hz,
                    _result_name(error),
                )

    async def _read_cached_values(self) -> None:
        """Fill ``state`` from MAVSDK's cached values (streams yield only new messages)."""
        tel = self._telemetry
        assert tel is not None
        for getter, handler in (
            (tel.armed, self._on_armed),
            (tel.flight_mode, self._on_flight_mode),
            (tel.landed_state, self._on_landed_state),
            (tel.health, self._on_health),
            (tel.battery, self._on_battery),
        ):
            with contextlib.suppress(TelemetryError, TimeoutError, RuntimeError, ValueError):
                handler(await asyncio.wait_for(getter(), GETTER_TIMEOUT_S))

    def _start_streams(self) -> None:
        tel, system, direct = self._telemetry, self._system, self._direct
        assert tel is not None and system is not None and direct is not None
        # Low-rate streams go through MAVSDK's asyncio queues: their handlers touch asyncio
        # objects (the connection event, offboard bookkeeping).
        streams: list[tuple[str, Callable[[], AsyncIterator[Any]], Callable[[Any], None]]] = [
            ("connection", system.is_connected_state, self._set_connected),
            ("armed", tel.subscribe_armed, self._on_armed),
            ("flight_mode", tel.subscribe_flight_mode, self._on_flight_mode),
            ("landed_state", tel.subscribe_landed_state, self._on_landed_state),
            ("battery", tel.subscribe_battery, self._on_battery),
            ("health", tel.subscribe_health, self._on_health),
        ]
        loop = asyncio.get_running_loop()
        for name, subscribe, handler in streams:
            self._tasks.append(
                loop.create_task(self._consume(name, subscribe, handler), name=f"autopilot-{name}")
            )
        # The sample streams (50 Hz and more) are handled on MAVSDK's callback thread: one
        # thread hop and no event-loop wake-up per message, which is most of the telemetry
        # latency on a busy machine. Their handlers only assign plain values.
        telemetry_plugin, direct_plugin = tel._plugin, direct._plugin
        for name, handler in (
            ("position_velocity_ned", self._on_position),
            ("attitude_quaternion", self._on_quaternion),
            ("attitude_angular_velocity_body", self._on_angular_velocity),
        ):
            handle = getattr(telemetry_plugin, f"subscribe_{name}")(
                self._on_sdk_thread(name, handler)
            )
            self._sdk_subscriptions.append(
                (getattr(telemetry_plugin, f"unsubscribe_{name}"), handle)
            )
        handle = direct_plugin.subscribe_message(
            LOAD_MESSAGE, self._on_sdk_thread("load", self._on_load_message)
        )
        self._sdk_subscriptions.append((direct_plugin.unsubscribe_message, handle))
        for message_name, message_handler in (
            ("TIMESYNC", self._on_timesync),
            ("GPS_GLOBAL_ORIGIN", self._on_gps_global_origin),
            ("HOME_POSITION", self._on_home_position),
            ("GPS_RAW_INT", self._on_gps_raw),
        ):
            handle = direct_plugin.subscribe_message(
                message_name, self._on_sdk_thread(message_name.lower(), message_handler)
            )
            self._sdk_subscriptions.append((direct_plugin.unsubscribe_message, handle))
        self._tasks.append(loop.create_task(self._probe_latency(), name="autopilot-latency"))

    async def _probe_latency(self) -> None:
        """TIMESYNC requests at PROBE_PERIOD_S; ``_on_timesync`` times their answers. Also asks
        for HEARTBEAT at HEARTBEAT_RATE_HZ now and then."""
        direct = self._direct
        plugin = getattr(direct, "_plugin", None)
        if plugin is None:
            return
        next_heartbeat_request = 0.0
        next_origin_request = 0.0
        while True:
            await asyncio.sleep(PROBE_PERIOD_S)
            now_ns = time.monotonic_ns()
            with self._latency_lock:
                self.state.link_latency_s = self.latency.one_way_s(now_ns)
            if not self.state.connected:
                next_heartbeat_request = 0.0  # ask again once it is back (maybe rebooted)
                continue
            if time.monotonic() >= next_heartbeat_request:
                next_heartbeat_request = time.monotonic() + HEARTBEAT_REQUEST_PERIOD_S
                self._request_heartbeat_rate(plugin)
            if time.monotonic() >= next_origin_request:
                next_origin_request = time.monotonic() + ORIGIN_REQUEST_PERIOD_S
                if self.state.local_origin is None:
                    self._send_command_long(plugin, _MAV_CMD_REQUEST_MESSAGE, _GPS_GLOBAL_ORIGIN_ID)
                if self.state.home is None:
                    self._send_command_long(plugin, _MAV_CMD_REQUEST_MESSAGE, _HOME_POSITION_ID)
            with self._latency_lock:
                ts1 = self.latency.request(now_ns)
            fields = {"tc1": 0, "ts1": ts1, "target_system": self._system_id, "target_component": 1}
            message = MavlinkMessage(
                message_name="TIMESYNC",
                target_system_id=self._system_id,
                target_component_id=1,
                fields_json=json.dumps(fields),
            )
            try:
                plugin.send_message(message)  # queues one message: microseconds, like setpoints
            except Exception as error:  # a failed probe only leaves the estimate stale
                log.debug("TIMESYNC probe not sent: %s", error)

    def _on_sdk_thread(
        self, name: str, handler: Callable[[Any], None]
    ) -> Callable[[Any, Any], None]:
        def callback(item: Any, _user_data: Any) -> None:
            if self._closing:
                return
            with self._count_lock:
                self.state.messages_received += 1
            try:
                handler(item)
            except Exception:
                log.exception("autopilot %s: bad update %r dropped", name, item)

        return callback

    def _end_sdk_subscriptions(self) -> None:
        subscriptions, self._sdk_subscriptions = self._sdk_subscriptions, []
        for unsubscribe, handle in subscriptions:
            with contextlib.suppress(Exception):
                unsubscribe(handle)

    async def _consume(
        self,
        name: str,
        subscribe: Callable[[], AsyncIterator[Any]],
        handler: Callable[[Any], None],
    ) -> None:
        stream = subscribe()
        try:
            async for item in stream:
                if name != "connection":
                    with self._count_lock:
                        self.state.messages_received += 1
                try:
                    handler(item)
                except Exception:
                    log.exception("autopilot %s: bad update %r dropped", name, item)
        except asyncio.CancelledError:
            raise
        except Exception as error:
            log.warning("autopilot stream %s ended: %s", name, error)
        finally:
            with contextlib.suppress(Exception):
                await stream.aclose()  # type: ignore[attr-defined]

    # --- stream handlers (sample streams on MAVSDK's callback thread, the rest on the loop) --

    def _on_position(self, pv: Any) -> None:
        s = self.state
        now_mono = time.monotonic()
        frame = self._frame
        local = (pv.position.north_m, pv.position.east_m, pv.position.down_m)
        s.local_position_ned_m = local
        s.position_ned_m = frame.position_to_fleet(local)
        s.velocity_ned_m_s = frame.vector_to_fleet(
            (pv.velocity.north_m_s, pv.velocity.east_m_s, pv.velocity.down_m_s)
        )
        s.position_received_monotonic_s = now_mono
        load = s.load
        if load is not None and now_mono - load.received_monotonic_s < LOAD_FRESH_S:
            s.position_sample_unix_s = load.sample_unix_s
        else:
            s.position_sample_unix_s = time.time()
        if self.on_position_sample is not None:
            self.on_position_sample()

    def _on_quaternion(self, q: Any) -> None:
        self.state.quaternion_wxyz = self._frame.quaternion_to_fleet((q.w, q.x, q.y, q.z))

    def _on_angular_velocity(self, w: Any) -> None:
        self.state.rates_frd_rad_s = (w.roll_rad_s, w.pitch_rad_s, w.yaw_rad_s)

    def _on_armed(self, armed: bool) -> None:
        self.state.armed = bool(armed)
        self.state.status_fresh.add("armed")

    def _on_flight_mode(self, mode: FlightMode) -> None:
        mode = FlightMode(int(mode))
        self.state.flight_mode = int(mode)
        self.state.flight_mode_name = mode.name
        self.state.status_fresh.add("flight_mode")
        if not self._offboard_active:
            return
        if mode == FlightMode.OFFBOARD:
            self._offboard_confirmed = True
        elif self._offboard_confirmed or (
            time.monotonic() - self._offboard_started_monotonic_s > _OFFBOARD_CONFIRM_S
        ):
            log.warning("autopilot left OFFBOARD (now %s); offboard is no longer active", mode.name)
            self._offboard_active = False

    def _on_landed_state(self, landed: LandedState) -> None:
        landed = LandedState(int(landed))
        self.state.landed_state_name = landed.name
        self.state.status_fresh.add("landed_state")
        if landed != LandedState.UNKNOWN:
            self.state.in_air = landed in _IN_AIR

    def _on_battery(self, battery: Any) -> None:
        remaining = float(battery.remaining_percent)
        # MAVSDK >= 2 reports percent (0..100).
        self.state.battery_remaining = (
            min(1.0, max(0.0, remaining / 100.0)) if math.isfinite(remaining) else math.nan
        )
        self.state.battery_voltage_v = float(battery.voltage_v)

    def _on_health(self, health: Any) -> None:
        self.state.health_ok = bool(health.is_local_position_ok and health.is_armable)

    def _request_heartbeat_rate(self, plugin: Any) -> None:
        # HEARTBEAT (message 0) every 1e6 / rate us.
        self._send_command_long(plugin, _MAV_CMD_SET_MESSAGE_INTERVAL, 0.0, 1e6 / HEARTBEAT_RATE_HZ)

    def _send_command_long(
        self, plugin: Any, command: int, param1: float, param2: float = 0.0
    ) -> None:
        """A COMMAND_LONG, fire and forget: its answer goes to MAVSDK, which did not ask (fine);
        a lost one is sent again by the caller's loop."""
        fields = {
            "target_system": self._system_id,
            "target_component": 1,
            "command": command,
            "confirmation": 0,
            "param1": float(param1),
            "param2": float(param2),
            "param3": 0.0,
            "param4": 0.0,
            "param5": 0.0,
            "param6": 0.0,
            "param7": 0.0,
        }
        message = MavlinkMessage(
            message_name="COMMAND_LONG",
            target_system_id=self._system_id,
            target_component_id=1,
            fields_json=json.dumps(fields),
        )
        try:
            plugin.send_message(message)
        except Exception as error:
            log.debug("command %d not sent: %s", command, error)

    def _on_timesync(self, message: Any) -> None:
        if message.system_id != self._system_id:
            return
        now_ns = time.monotonic_ns()
        fields = json.loads(message.fields_json)
        try:
            tc1, ts1 = int(fields["tc1"]), int(fields["ts1"])
        except (KeyError, TypeError, ValueError):
            return
        if tc1 == 0:
            return  # a request (the autopilot syncing to us), not an answer
        with self._latency_lock:
            if self.latency.reply(ts1, now_ns):
                self.state.link_latency_s = self.latency.one_way_s(now_ns)
                # The autopilot read its clock (tc1, ns since boot; in lockstep SITL the
                # simulator's) somewhere in the round trip: at its middle, give or take half.
                self.clock.observe(tc1 / 1e9, (ts1 + now_ns) / 2e9, (now_ns - ts1) / 2e9)
                self.state.autopilot_clock = self.clock.mapping

    def _on_load_message(self, message: Any) -> None:
        if message.component_id != LOAD_COMPONENT_ID or message.system_id != self._system_id:
            return
        received = time.monotonic()
        fields = json.loads(message.fields_json)
        if fields.get("name") != LOAD_ARRAY_NAME:
            return
        data = fields.get("data")
        time_usec = fields.get("time_usec")
        try:
            values = [float(data[i]) for i in range(len(LOAD_FIELDS))]  # NaN arrives as null
            sample_unix_s = float(time_usec) / 1e6
        except (TypeError, ValueError, IndexError):
            values = []
            sample_unix_s = math.nan
        if not values or not all(math.isfinite(v) for v in [*values, sample_unix_s]):
            self.state.load_messages_rejected += 1
            return

        def get(name: str) -> float:
            return values[_LOAD_INDEX[name]]

        frame = self._frame
        self.state.load = LoadState(
            angles_rad=(get("phi_rad"), get("theta_rad")),
            rates_rad_s=(get("phi_rate_rad_s"), get("theta_rate_rad_s")),
            position_ned_m=frame.position_to_fleet((get("north_m"), get("east_m"), get("down_m"))),
            velocity_ned_m_s=frame.vector_to_fleet(
                (get("v_north_m_s"), get("v_east_m_s"), get("v_down_m_s"))
            ),
            taut=get("taut") >= 0.5,
            sample_unix_s=sample_unix_s,
            received_monotonic_s=received,
        )
        if self.on_load_sample is not None:
            self.on_load_sample()

    def _geodetic(self, message: Any, lat: str, lon: str, alt: str) -> Geodetic | None:
        """A geodetic point from a message of this autopilot (degE7, degE7, mm), or None:
        another system's, unset (0, 0: how autopilots without one fill it) or invalid."""
        if message.system_id != self._system_id:
            return None
        fields = json.loads(message.fields_json)
        try:
            lat_e7, lon_e7, alt_mm = int(fields[lat]), int(fields[lon]), int(fields[alt])
        except (KeyError, TypeError, ValueError):
            self.state.frame_messages_rejected += 1
            return None
        if lat_e7 == 0 and lon_e7 == 0:
            return None
        try:
            return Geodetic(lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3)
        except ValueError:
            self.state.frame_messages_rejected += 1
            return None

    def _on_gps_global_origin(self, message: Any) -> None:
        origin = self._geodetic(message, "latitude", "longitude", "altitude")
        if origin is None:
            return
        previous = self.state.local_origin
        if previous is not None and _same_point(previous, origin):
            return
        self.state.local_origin = origin
        if previous is None:
            log.info("autopilot GPS origin %s", origin.describe())
            return
        self.state.origin_changes += 1
        fleet_origin = self._fleet_origin
        if fleet_origin is not None:
            # The estimator moved its origin: the same fleet frame over the new local frame,
            # whose down is referred to the new origin's altitude.
            ground = self._frame.ground_down_m
            if ground is not None:
                ground += origin.altitude_m - previous.altitude_m
            self._frame = FrameTransform(origin, fleet_origin, ground)
        log.warning(
            "autopilot GPS origin moved from %s to %s (an estimator reset)",
            previous.describe(),
            origin.describe(),
        )

    def _on_home_position(self, message: Any) -> None:
        home = self._geodetic(message, "latitude", "longitude", "altitude")
        if home is not None:
            self.state.home = home

    async def global_position(self, timeout_s: float = GETTER_TIMEOUT_S) -> Geodetic | None:
        """The autopilot's next global position estimate (GLOBAL_POSITION_INT), or None within
        ``timeout_s``. Asked when needed: at 50 Hz a standing subscription would cost each
        vehicle process a Python callback per message for a value read once per mission."""
        plugin = getattr(self._direct, "_plugin", None)
        if plugin is None:
            return None
        loop = asyncio.get_running_loop()
        found: asyncio.Future[Geodetic] = loop.create_future()

        def deliver(position: Geodetic) -> None:
            if not found.done():
                found.set_result(position)

        def on_message(message: Any, _user_data: Any) -> None:  # MAVSDK's callback thread
            position = self._geodetic(message, "lat", "lon", "alt")
            if position is not None:
                loop.call_soon_threadsafe(deliver, position)

        handle = plugin.subscribe_message("GLOBAL_POSITION_INT", on_message)
        try:
            return await asyncio.wait_for(found, timeout_s)
        except TimeoutError:
            return None
        finally:
            with contextlib.suppress(Exception):
                plugin.unsubscribe_message(handle)

    def _on_gps_raw(self, message: Any) -> None:
        if message.system_id != self._system_id:
            return
        fix = json.loads(message.fields_json).get("fix_type")
        if type(fix) is int and 0 <= fix <= 8:
            self.state.gps_fix_type = fix


def _same_point(a: Geodetic, b: Geodetic) -> bool:
    """Equal to the message's resolution (1e-7 deg, about 1 cm; 1 mm)."""
    return (
        abs(a.latitude_deg - b.latitude_deg) < 0.5e-7
        and abs(a.longitude_deg - b.longitude_deg) < 0.5e-7
        and abs(a.altitude_m - b.altitude_m) < 0.5e-3
    )


async def _bounded(factory: Callable[[], Awaitable[None]], timeout_s: float, name: str) -> None:
    try:
        await asyncio.wait_for(factory(), timeout_s)
    except TimeoutError:
        log.warning("autopilot %s did not finish within %g s", name, timeout_s)


async def _destroy_bounded(sdk: Mavsdk, timeout_s: float) -> None:
    """``Mavsdk.destroy()`` joins MAVSDK's threads; run it on a daemon thread so a stuck
    MAVSDK cannot hang the event loop or the interpreter's exit."""
    done = threading.Event()

    def destroy() -> None:
        try:
            sdk.destroy()
        except Exception:
            log.exception("Mavsdk.destroy() failed")
        finally:
            done.set()

    threading.Thread(target=destroy, name="mavsdk-destroy", daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while not done.is_set():
        if time.monotonic() >= deadline:
            log.warning("Mavsdk.destroy() did not return within %g s; leaving it", timeout_s)
            return
        await asyncio.sleep(0.01)


__all__ = [
    "LOAD_COMPONENT_ID",
    "LOAD_FIELDS",
    "AutopilotError",
    "AutopilotLink",
    "AutopilotState",
    "LoadState",
]

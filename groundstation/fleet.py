"""The fleet manager: finds vehicles by liveliness, shows their status, and sends commands with
acknowledgements and timeouts (the fleet frame, take-off, trajectory upload, synchronized start,
land)."""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from groundstation.link import FleetLink
from vehicle.interface import (
    MIN_GPS_FIX_TYPE,
    AltitudeReference,
    Command,
    CommandKind,
    CommandReply,
    FleetFrame,
    FrameMode,
    FrameStatus,
    FrameTransform,
    Geodetic,
    Trajectory,
    VehicleMode,
    distance_m,
)

FRAME_TIMEOUT_S = 30.0
# Two vehicles closer than this on the ground are one vehicle seen twice, or a frame error.
MIN_GROUND_SEPARATION_M = 0.5
# Shared frames: local origins further apart than this are not one frame.
MAX_SHARED_ORIGIN_SPREAD_M = 0.5
# After SET_FRAME, a vehicle on the ground must report itself where the ground station put it.
MAX_FRAME_CHECK_ERROR_M = 1.0


class FleetError(RuntimeError):
    """A vehicle did not do what the mission needs; the text says which and why."""


class Fleet:
    def __init__(
        self, link: FleetLink, vehicle_ids: Sequence[int], command_timeout_s: float = 20.0
    ) -> None:
        self.link = link
        self.ids = list(vehicle_ids)
        self.command_timeout_s = command_timeout_s

    def mode(self, vehicle_id: int) -> VehicleMode | None:
        status = self.link.status(vehicle_id)
        return status.mode if status else None

    def describe(self) -> str:
        parts = []
        for i in self.ids:
            status = self.link.status(i)
            parts.append(f"v{i}:{status.mode.name if status else '?'}")
        return " ".join(parts)

    def wait_present(self, timeout_s: float) -> None:
        missing = self._wait(
            lambda i: (
                i in self.link.alive_vehicles()
                and self.mode(i) not in (None, VehicleMode.CONNECTING)
                # A vehicle's status can come before its first telemetry sample (a real
                # autopilot's position stream starts after its heartbeat).
                and self.link.latest(i) is not None
            ),
            timeout_s,
        )
        if missing:
            raise FleetError(
                f"vehicle(s) {missing} not present (no liveliness token, still connecting to "
                f"the autopilot, or no telemetry yet) after {timeout_s:.0f} s"
            )

    def wait_mode(
        self,
        modes: Iterable[VehicleMode],
        timeout_s: float,
        what: str,
        ids: Iterable[int] | None = None,
    ) -> None:
        wanted = set(modes)
        missing = self._wait(lambda i: self.mode(i) in wanted, timeout_s, ids)
        if missing:
            details = ", ".join(f"{i}: {self._reason(i)}" for i in missing)
            raise FleetError(f"timed out after {timeout_s:.0f} s waiting for {what} ({details})")

    def _reason(self, vehicle_id: int) -> str:
        status = self.link.status(vehicle_id)
        return f"{status.mode.name} ({status.reason})" if status else "no status"

    def _wait(
        self, ok: Callable[[int], bool], timeout_s: float, ids: Iterable[int] | None = None
    ) -> list[int]:
        deadline = time.monotonic() + timeout_s
        waited_for = list(self.ids if ids is None else ids)
        while True:
            missing = [i for i in waited_for if not ok(i)]
            if not missing or time.monotonic() > deadline:
                return missing
            time.sleep(0.05)

    def establish_frame(
        self,
        mode: FrameMode,
        origin: Geodetic | None = None,
        altitude: AltitudeReference = AltitudeReference.TAKE_OFF,
        timeout_s: float = FRAME_TIMEOUT_S,
    ) -> dict[str, Any]:
        """Check every vehicle's frame and give it the fleet frame, before anything flies.

        ``gps``: every vehicle needs a GPS origin and a 3D fix; the fleet origin is ``origin``
        or the first vehicle's home. ``shared``: the vehicles' local frames must be one frame
        (their GPS origins, where reported, agree). Either way no two vehicles may stand
        closer than ``MIN_GROUND_SEPARATION_M`` in the fleet frame, and afterwards each must
        report itself where the fleet frame puts it. Raises ``FleetError`` saying which vehicle
        is missing what; returns the summary's ``frame`` entry.
        """
        first = self.ids[0]

        def missing(i: int) -> str:
            status = self.link.status(i)
            if status is None or self.link.latest(i) is None:
                return "no status or telemetry"
            frame = status.frame
            if mode != FrameMode.GPS:
                return ""
            if frame.local_origin is None:
                return "no GPS origin (GPS_GLOBAL_ORIGIN) from its autopilot"
            if frame.gps_fix_type < MIN_GPS_FIX_TYPE:
                return f"GPS fix type {frame.gps_fix_type} (needs {MIN_GPS_FIX_TYPE}, a 3D fix)"
            if origin is None and i == first and frame.home is None:
                return "no home position (HOME_POSITION), which is the fleet origin"
            return ""

        late = self._wait(lambda i: not missing(i), timeout_s)
        if late:
            details = "; ".join(f"vehicle {i}: {missing(i)}" for i in late)
            hint = (
                ' (for motion capture, declare [fleet] frame = "shared")'
                if mode == FrameMode.GPS
                else ""
            )
            raise FleetError(
                f"the fleet frame cannot be set after {timeout_s:.0f} s: {details}{hint}"
            )
        frames = {i: self._frame_status(i) for i in self.ids}
        summary: dict[str, Any] = {"mode": mode.value}
        if mode == FrameMode.GPS:
            home = frames[first].home
            fleet_origin = origin if origin is not None else home
            assert fleet_origin is not None
            summary["origin"] = fleet_origin.as_list()
            summary["origin_from"] = "mission" if origin is not None else f"vehicle {first} home"
            summary["altitude"] = altitude.value
            frame = FleetFrame(mode, fleet_origin, altitude)
            predicted = {i: self._predicted(i, frames[i], fleet_origin) for i in self.ids}
            summary["local_origins_ned_m"] = {
                str(i): [
                    round(v, 3)
                    for v in FrameTransform(frames[i].local_origin, fleet_origin).position_to_fleet(
                        (0.0, 0.0, 0.0)
                    )
                ]
                for i in self.ids
            }
        else:
            reported = [(i, f.local_origin) for i, f in frames.items() if f.local_origin]
            for (i, a), (j, b) in itertools.combinations(reported, 2):
                spread = distance_m(a, b)
                if spread > MAX_SHARED_ORIGIN_SPREAD_M:
                    raise FleetError(
                        f'the mission declares one shared frame ([fleet] frame = "shared", as '
                        f"motion capture), but vehicle {j}'s local frame starts {spread:.2f} m "
                        f"from vehicle {i}'s (GPS origins {b.describe()}, {a.describe()}): "
                        'declare [fleet] frame = "gps" for vehicles with their own frames'
                    )
            frame = FleetFrame(mode)
            predicted = {i: self._position(i) for i in self.ids}
        for i, j in itertools.combinations(self.ids, 2):
            apart = math.dist(predicted[i][:2], predicted[j][:2])
            if apart < MIN_GROUND_SEPARATION_M:
                raise FleetError(
                    f"vehicles {i} and {j} would stand {apart:.2f} m apart in the fleet frame "
                    f"(less than {MIN_GROUND_SEPARATION_M} m): one of them reports a frame it "
                    "cannot justify; check their GPS origins and the mission's [fleet] frame"
                )
        sent = time.time()
        self.command_all(lambda _: Command(CommandKind.SET_FRAME, frame=frame))

        def placed(i: int) -> bool:
            status = self.link.status(i)
            record = self.link.latest(i)
            return (
                status is not None
                and status.frame.mode == mode.value
                and status.frame.fleet_origin == frame.origin
                and record is not None
                and record.arrival_unix_s > sent
            )

        unplaced = self._wait(placed, 5.0)
        if unplaced:
            raise FleetError(f"vehicle(s) {unplaced} accepted the fleet frame but do not report it")

        def error_m(i: int) -> float:
            # North and east: down depends on the altitude reference, and they are on the ground.
            return math.dist(self._position(i)[:2], predicted[i][:2])

        # A sample the vehicle took before it switched can still arrive after its status
        # reports the switch (they travel on two keys): wait for one in the new frame. A vehicle
        # whose conversion is wrong never agrees.
        misplaced = self._wait(lambda i: error_m(i) <= MAX_FRAME_CHECK_ERROR_M, 2.0)
        if misplaced:
            i = misplaced[0]
            raise FleetError(
                f"vehicle {i} reports itself {error_m(i):.2f} m from where its frame puts it "
                f"(more than {MAX_FRAME_CHECK_ERROR_M} m): its frame conversion is wrong"
            )
        return summary

    def _frame_status(self, vehicle_id: int) -> FrameStatus:
        status = self.link.status(vehicle_id)
        return status.frame if status is not None else FrameStatus()

    def _position(self, vehicle_id: int) -> tuple[float, float, float]:
        record = self.link.latest(vehicle_id)
        if record is None:
            raise FleetError(f"vehicle {vehicle_id}: no telemetry")
        return record.telemetry.position_ned_m

    def _predicted(
        self, vehicle_id: int, frame: FrameStatus, fleet_origin: Geodetic
    ) -> tuple[float, float, float]:
        """Where the vehicle stands in the new fleet frame, from its telemetry in the frame it
        reports now (its own local frame, or an earlier gps fleet frame)."""
        gps = frame.mode == FrameMode.GPS.value and frame.fleet_origin is not None
        current = frame.fleet_origin if gps else frame.local_origin
        assert current is not None  # establish_frame waited for it
        return FrameTransform(current, fleet_origin).position_to_fleet(self._position(vehicle_id))

    def command_all(self, make: Callable[[int], Command]) -> dict[int, CommandReply]:
        replies = {}
        for i in self.ids:
            command = make(i)
            reply = self.link.send(i, command, self.command_timeout_s)
            if not reply.accepted:
                raise FleetError(f"vehicle {i} rejected {command.kind.value}: {reply.reason}")
            replies[i] = reply
        return replies

    def take_off(self, altitude_m: float, timeout_s: float = 60.0) -> None:
        self.command_all(lambda _: Command(CommandKind.ARM))
        self.command_all(lambda _: Command(CommandKind.TAKEOFF, altitude_m=altitude_m))
        self.wait_mode([VehicleMode.HOVER], timeout_s, "take-off and offboard hover")

    def upload(self, trajectories: dict[int, Trajectory]) -> None:
        self.command_all(lambda i: Command(CommandKind.LOAD_TRAJECTORY, trajectory=trajectories[i]))

    def start_together(self, trajectory_ids: dict[int, str], lead_s: float = 1.0) -> float:
        """Start every vehicle's trajectory at one Unix time, ``lead_s`` plus 0.5 s per vehicle
        from now (the starts are sent one by one); returns it."""
        start = time.time() + lead_s + 0.5 * len(self.ids)
        self.command_all(
            lambda i: Command(
                CommandKind.START_TRAJECTORY, trajectory_id=trajectory_ids[i], start_unix_s=start
            )
        )
        return start

    def land(self, timeout_s: float = 60.0) -> None:
        """Land every vehicle heard from (one never heard from has nothing to land)."""
        errors = []
        heard = [i for i in self.ids if self.mode(i) is not None or self.link.latest(i) is not None]
        for i in heard:
            if self.mode(i) in (VehicleMode.IDLE, VehicleMode.LANDING):
                continue
            reply = self.link.send(i, Command(CommandKind.LAND), self.command_timeout_s)
            if not reply.accepted:
                errors.append(f"vehicle {i}: {reply.reason}")
        if errors:
            raise FleetError("land rejected: " + "; ".join(errors))
        self.wait_mode([VehicleMode.IDLE], timeout_s, "landing and disarm", heard)

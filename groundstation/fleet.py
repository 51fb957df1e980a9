"""The fleet manager: finds vehicles by liveliness, shows their status, and sends commands with
acknowledgements and timeouts (take-off, trajectory upload, synchronized start, land)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Sequence

from groundstation.link import FleetLink
from vehicle.interface import Command, CommandKind, CommandReply, Trajectory, VehicleMode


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
            ),
            timeout_s,
        )
        if missing:
            raise FleetError(
                f"vehicle(s) {missing} not present (no liveliness token or still "
                f"connecting to the autopilot) after {timeout_s:.0f} s"
            )

    def wait_telemetry(self, timeout_s: float) -> None:
        """Wait for a telemetry sample of every vehicle (its status can come first; with a
        slow autopilot clock its samples come later)."""
        missing = self._wait(lambda i: self.link.latest(i) is not None, timeout_s)
        if missing:
            raise FleetError(f"vehicle(s) {missing}: no telemetry within {timeout_s:.0f} s")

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

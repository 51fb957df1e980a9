"""The PX4 stand-in's commander and navigator: arming, modes, take-off, hold, land, offboard and
its loss failsafe. Pure: time comes in as an argument, MAVLink lives in ``mavlink_endpoint``.

Mode numbers are PX4's (px4_custom_mode.h): custom_mode = main_mode << 16 | sub_mode << 24.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, fields
from enum import Enum, IntEnum

import numpy as np

from sim_link.autopilot import controller as ctl
from sim_link.autopilot.vehicle_sim import SimulatedVehicle
from sim_link.physics import dynamics as dyn


class MainMode(IntEnum):
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class AutoSubMode(IntEnum):
    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


class FlightMode(Enum):
    """The navigation states this stand-in flies, with their PX4 (main, sub) mode."""

    POSCTL = (MainMode.POSCTL, 0)
    TAKEOFF = (MainMode.AUTO, AutoSubMode.TAKEOFF)
    HOLD = (MainMode.AUTO, AutoSubMode.LOITER)
    LAND = (MainMode.AUTO, AutoSubMode.LAND)
    OFFBOARD = (MainMode.OFFBOARD, 0)

    @property
    def custom_mode(self) -> int:
        main, sub = self.value
        return (int(main) << 16) | (int(sub) << 24)

    @classmethod
    def from_px4(cls, main: int, sub: int) -> FlightMode | None:
        for mode in cls:
            m, s = mode.value
            if int(m) == main and (int(s) == sub or (s == 0 and main != MainMode.AUTO)):
                return mode
        # PX4 treats AUTO with no sub mode as loiter.
        if main == MainMode.AUTO and sub == 0:
            return cls.HOLD
        return None

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> FlightMode | None:
        return cls.from_px4((custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF)


class LandedState(IntEnum):
    """MAV_LANDED_STATE."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Result(IntEnum):
    """MAV_RESULT values used in COMMAND_ACK."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


@dataclass(frozen=True)
class CommandOutcome:
    result: Result
    reason: str = ""


@dataclass(frozen=True)
class AutopilotParams:
    """Commander/navigator parameters, named after the PX4 parameters they stand in for."""

    COM_OF_LOSS_T: float = 1.0  # s without offboard setpoints before the failsafe
    COM_OBL_LAND_T: float = 5.0  # s of hold after offboard loss, then land
    MIS_TAKEOFF_ALT: float = 2.5  # m above the take-off point
    RTL_RETURN_ALT: float = 30.0  # m (read by MAVSDK; return-to-launch is not flown here)
    MPC_TKO_SPEED: float = 1.5  # m/s climb in take-off
    MPC_LAND_SPEED: float = 0.7  # m/s descent in land
    COM_DISARM_LAND: float = 2.0  # s on the ground after landing before auto-disarm
    COM_DISARM_PRFLT: float = 10.0  # s armed on the ground without taking off before disarm
    # Setpoint stream [Hz] needed to enter offboard. Not a PX4 parameter (PX4 checks the age
    # against COM_OF_LOSS_T); the name fits MAVLink's 16-character param_id.
    COM_OF_MIN_RATE: float = 2.0
    SYS_FAILURE_EN: float = 0.0  # 1: accept MAV_CMD_INJECT_FAILURE (as PX4)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not math.isfinite(value) or value < 0.0:
                raise ValueError(f"autopilot param {f.name} must be finite and >= 0, got {value!r}")

    def as_dict(self) -> dict[str, float]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}


@dataclass
class StatusText:
    severity: int  # MAV_SEVERITY
    text: str


MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_NOTICE = 5
MAV_SEVERITY_INFO = 6


class Px4Autopilot:
    """Commander + navigator for one simulated vehicle."""

    def __init__(self, vehicle: SimulatedVehicle, params: AutopilotParams | None = None) -> None:
        self.vehicle = vehicle
        self.params = params or AutopilotParams()
        self.param_values: dict[str, float] = self.params.as_dict()
        self.armed = False
        self.mode = FlightMode.HOLD
        self.landed_state = LandedState.ON_GROUND
        self.failsafe = False
        self.events: deque[StatusText] = deque(maxlen=64)
        self.counters = {"offboard_setpoints": 0, "offboard_rejected": 0, "failsafe_events": 0}
        self._offboard_sp = ctl.new_setpoint(ctl.SetpointMode.TRAJECTORY)
        self._offboard_times: deque[float] = deque(maxlen=16)
        self._hold_position = np.zeros(3)
        self._hold_yaw = 0.0
        self._takeoff_target_z = 0.0
        self._failsafe_since = math.inf
        self._on_ground_since = 0.0
        self._armed_at = 0.0
        self._has_flown = False
        self._mode_changed = True

    # --- queries -----------------------------------------------------------------------------

    def param(self, name: str) -> float:
        return self.param_values[name]

    def set_param(self, name: str, value: float) -> CommandOutcome:
        if name not in self.param_values:
            return CommandOutcome(Result.DENIED, f"unknown parameter {name}")
        if not math.isfinite(value) or value < 0.0:
            return CommandOutcome(Result.DENIED, f"{name} must be finite and >= 0")
        self.param_values[name] = float(value)
        return CommandOutcome(Result.ACCEPTED)

    def offboard_stream_ok(self, t_s: float) -> bool:
        """Offboard is available while setpoints arrive faster than COM_OF_MIN_RATE (2 Hz):
        the newest one is younger than one period. (PX4 checks age < COM_OF_LOSS_T; MAVSDK sends
        DO_SET_MODE in the same millisecond as its first setpoint, so no count is required.)"""
        period = 1.0 / max(self.param("COM_OF_MIN_RATE"), 1e-3)
        return bool(self._offboard_times) and t_s - self._offboard_times[-1] < period

    @property
    def custom_mode(self) -> int:
        return self.mode.custom_mode

    def take_mode_change(self) -> bool:
        """True once after each mode or arming change (the endpoint sends a heartbeat)."""
        changed = self._mode_changed
        self._mode_changed = False
        return changed

    # --- commands ------------------------------------------------------------------------------

    def arm(self, t_s: float, force: bool = False) -> CommandOutcome:
        if self.armed:
            return CommandOutcome(Result.ACCEPTED)
        if not force and self.landed_state != LandedState.ON_GROUND:
            return CommandOutcome(Result.TEMPORARILY_REJECTED, "Arming denied: not landed")
        if self.mode == FlightMode.OFFBOARD and not self.offboard_stream_ok(t_s):
            return CommandOutcome(
                Result.TEMPORARILY_REJECTED, "Arming denied: no offboard setpoints"
            )
        self.armed = True
        self._mode_changed = True
        self._armed_at = t_s
        self._has_flown = False
        self._hold_here()
        self._note(MAV_SEVERITY_INFO, "Armed by external command")
        return CommandOutcome(Result.ACCEPTED)

    def disarm(self, t_s: float, force: bool = False) -> CommandOutcome:
        if not self.armed:
            return CommandOutcome(Result.ACCEPTED)
        if not force and self.landed_state not in (LandedState.ON_GROUND, LandedState.UNDEFINED):
            return CommandOutcome(Result.TEMPORARILY_REJECTED, "Disarming denied: not landed")
        self._disarm("Disarmed by external command" + (" (forced)" if force else ""))
        return CommandOutcome(Result.ACCEPTED)

    def takeoff(self, t_s: float, altitude_above_ground_m: float = math.nan) -> CommandOutcome:
        if not self.armed:
            return CommandOutcome(Result.DENIED, "Takeoff denied: disarmed")
        altitude = altitude_above_ground_m
        if not math.isfinite(altitude) or altitude <= 0.0:
            altitude = self.param("MIS_TAKEOFF_ALT")
        if altitude > 100.0:
            return CommandOutcome(Result.DENIED, "Takeoff denied: altitude above 100 m")
        x = self.vehicle.state_vector
        self._takeoff_target_z = float(x[dyn.PZ]) - altitude
        self._hold_position[:] = x[dyn.PX : dyn.PX + 3]
        self._hold_position[2] = self._takeoff_target_z
        self._hold_yaw = _yaw(x)
        self._set_mode(FlightMode.TAKEOFF, t_s)
        return CommandOutcome(Result.ACCEPTED)

    def land(self, t_s: float) -> CommandOutcome:
        if not self.armed:
            return CommandOutcome(Result.DENIED, "Land denied: disarmed")
        self._hold_here()
        self._set_mode(FlightMode.LAND, t_s)
        return CommandOutcome(Result.ACCEPTED)

    def set_mode(self, mode: FlightMode, t_s: float) -> CommandOutcome:
        if mode == FlightMode.OFFBOARD and not self.offboard_stream_ok(t_s):
            self._note(MAV_SEVERITY_WARNING, "Switching to Offboard is currently not available")
            return CommandOutcome(
                Result.TEMPORARILY_REJECTED, "no offboard setpoints streaming at > 2 Hz"
            )
        if mode == FlightMode.TAKEOFF:
            return self.takeoff(t_s)
        if mode == FlightMode.LAND:
            return self.land(t_s)
        if mode in (FlightMode.HOLD, FlightMode.POSCTL):
            self._hold_here()
        self._set_mode(mode, t_s)
        return CommandOutcome(Result.ACCEPTED)

    def offboard_setpoint(self, setpoint: np.ndarray, t_s: float) -> None:
        """A validated offboard setpoint (controller layout) arrived."""
        self._offboard_sp[:] = setpoint
        self._offboard_times.append(t_s)
        self.counters["offboard_setpoints"] += 1

    # --- the periodic update ------------------------------------------------------------------

    def update(self, t_s: float) -> None:
        """Run the commander logic and hand the controller its setpoint for the next chunk."""
        x = self.vehicle.state_vector
        on_ground = self._touching_ground(x)
        self._update_landed_state(on_ground, t_s)

        if self.armed and self.mode == FlightMode.OFFBOARD:
            last = self._offboard_times[-1] if self._offboard_times else -math.inf
            if t_s - last > self.param("COM_OF_LOSS_T"):
                self.failsafe = True
                self.counters["failsafe_events"] += 1
                self._failsafe_since = t_s
                self._hold_here()
                self._set_mode(FlightMode.HOLD, t_s)
                self._note(MAV_SEVERITY_CRITICAL, "Failsafe: offboard control lost, holding")
        if (
            self.failsafe
            and self.mode == FlightMode.HOLD
            and t_s - self._failsafe_since > self.param("COM_OBL_LAND_T")
        ):
            self._set_mode(FlightMode.LAND, t_s)
            self._note(MAV_SEVERITY_CRITICAL, "Failsafe: landing")

        if self.armed and on_ground and self.landed_state == LandedState.ON_GROUND:
            # PX4 counts from arming (or touchdown), not from power-on on the ground.
            idle_for = t_s - max(self._on_ground_since, self._armed_at)
            limit = (
                self.param("COM_DISARM_LAND") if self._has_flown else self.param("COM_DISARM_PRFLT")
            )
            waiting_for_takeoff = self.mode in (FlightMode.TAKEOFF, FlightMode.OFFBOARD)
            if (self.mode == FlightMode.LAND or not waiting_for_takeoff) and idle_for > limit > 0:
                self._disarm(
                    "Disarmed by auto disarm on land" if self._has_flown else "Disarmed: idle"
                )

        if self.mode == FlightMode.TAKEOFF and x[dyn.PZ] <= self._takeoff_target_z + 0.1:
            self._hold_position[:] = x[dyn.PX : dyn.PX + 3]
            self._hold_position[2] = self._takeoff_target_z
            self._set_mode(FlightMode.HOLD, t_s)
            self._note(MAV_SEVERITY_INFO, "Takeoff complete, holding")

        self.vehicle.set_setpoint(self._current_setpoint(x, on_ground))

    # --- internals -------------------------------------------------------------------------

    def _current_setpoint(self, x: np.ndarray, on_ground: bool) -> np.ndarray:
        if not self.armed:
            return ctl.new_setpoint(ctl.SetpointMode.MOTORS_OFF)
        if self.mode == FlightMode.OFFBOARD:
            return self._offboard_sp
        sp = ctl.new_setpoint(ctl.SetpointMode.TRAJECTORY)
        sp[ctl.SP_YAW] = self._hold_yaw
        if self.mode == FlightMode.LAND:
            if on_ground and self.landed_state == LandedState.ON_GROUND:
                return ctl.new_setpoint(ctl.SetpointMode.IDLE)
            sp[ctl.SP_POS : ctl.SP_POS + 2] = self._hold_position[:2]
            sp[ctl.SP_VEL + 2] = self.param("MPC_LAND_SPEED")
            return sp
        if self.mode == FlightMode.TAKEOFF:
            sp[ctl.SP_POS : ctl.SP_POS + 2] = self._hold_position[:2]
            climb = self.param("MPC_TKO_SPEED")
            remaining = float(x[dyn.PZ]) - self._takeoff_target_z
            sp[ctl.SP_VEL + 2] = -min(climb, max(0.3, remaining))
            return sp
        if on_ground and not self._has_flown:
            # Hold or position mode on the ground before any take-off: spin at idle.
            return ctl.new_setpoint(ctl.SetpointMode.IDLE)
        sp[ctl.SP_POS : ctl.SP_POS + 3] = self._hold_position
        return sp

    def _touching_ground(self, x: np.ndarray) -> bool:
        p = self.vehicle.plant.param_vector
        if p[dyn.P_GROUND_ON] < 0.5:
            return False
        return bool(x[dyn.PZ] >= p[dyn.P_GROUND_Z] - 0.02 and abs(x[dyn.VZ]) < 0.3)

    def _update_landed_state(self, on_ground: bool, t_s: float) -> None:
        previous = self.landed_state
        if on_ground:
            if previous != LandedState.ON_GROUND:
                self._on_ground_since = t_s
            if self.armed and self.mode == FlightMode.TAKEOFF:
                self.landed_state = LandedState.TAKEOFF
                self._on_ground_since = t_s
            else:
                self.landed_state = LandedState.ON_GROUND
        else:
            self._has_flown = self._has_flown or self.armed
            if self.mode == FlightMode.TAKEOFF:
                self.landed_state = LandedState.TAKEOFF
            elif self.mode == FlightMode.LAND:
                self.landed_state = LandedState.LANDING
            else:
                self.landed_state = LandedState.IN_AIR
        if self.landed_state == LandedState.ON_GROUND and previous != LandedState.ON_GROUND:
            self._on_ground_since = t_s

    def _hold_here(self) -> None:
        x = self.vehicle.state_vector
        self._hold_position[:] = x[dyn.PX : dyn.PX + 3]
        self._hold_yaw = _yaw(x)

    def _set_mode(self, mode: FlightMode, t_s: float) -> None:
        if mode != self.mode:
            self.mode = mode
            self._mode_changed = True
            if mode != FlightMode.HOLD:
                self.failsafe = self.failsafe and mode == FlightMode.LAND
            self._note(MAV_SEVERITY_INFO, f"Mode: {mode.name}")

    def _disarm(self, text: str) -> None:
        self.armed = False
        self.failsafe = False
        self._mode_changed = True
        if self.mode in (FlightMode.LAND, FlightMode.TAKEOFF, FlightMode.OFFBOARD):
            self.mode = FlightMode.HOLD
        self._note(MAV_SEVERITY_INFO, text)

    def _note(self, severity: int, text: str) -> None:
        self.events.append(StatusText(severity, text))


def _yaw(x: np.ndarray) -> float:
    return math.atan2(
        2.0 * (x[dyn.QW] * x[dyn.QZ] + x[dyn.QX] * x[dyn.QY]),
        1.0 - 2.0 * (x[dyn.QY] ** 2 + x[dyn.QZ] ** 2),
    )

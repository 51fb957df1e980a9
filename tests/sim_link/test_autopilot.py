"""The PX4 stand-in's commander logic, driven in-process with simulated time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_link.autopilot import controller as ctl
from sim_link.autopilot.px4 import (
    AutopilotParams,
    FlightMode,
    LandedState,
    MainMode,
    Px4Autopilot,
    Result,
)
from sim_link.autopilot.vehicle_sim import SimulatedVehicle
from sim_link.physics import REFERENCE_SLUNG_LOAD, hummingbird

pytestmark = pytest.mark.untimed

TICK_S = 0.004


class Clock:
    """Steps autopilot and vehicle together the way the world does."""

    def __init__(self, params: AutopilotParams | None = None) -> None:
        self.vehicle = SimulatedVehicle(hummingbird, REFERENCE_SLUNG_LOAD)
        self.vehicle.reset((0.0, 0.0, 0.0))
        self.autopilot = Px4Autopilot(self.vehicle, params)
        self.t_s = 0.0

    def run(self, duration_s: float, setpoint: np.ndarray | None = None) -> None:
        for _ in range(round(duration_s / TICK_S)):
            if setpoint is not None:
                self.autopilot.offboard_setpoint(setpoint, self.t_s)
            self.autopilot.update(self.t_s)
            self.vehicle.advance(round(TICK_S / self.vehicle.dt_s))
            self.t_s += TICK_S

    @property
    def position(self) -> np.ndarray:
        return np.array(self.vehicle.state.position_ned_m)


def hover_setpoint(north: float = 0.0, down: float = -1.5) -> np.ndarray:
    sp = ctl.new_setpoint(ctl.SetpointMode.TRAJECTORY)
    sp[ctl.SP_POS : ctl.SP_POS + 3] = (north, 0.0, down)
    sp[ctl.SP_YAW] = 0.0
    return sp


def test_custom_mode_encoding_matches_px4() -> None:
    assert FlightMode.OFFBOARD.custom_mode == 6 << 16 == 393216
    assert FlightMode.HOLD.custom_mode == (4 << 16) | (3 << 24) == 50593792
    assert FlightMode.TAKEOFF.custom_mode == 33816576
    assert FlightMode.LAND.custom_mode == 100925440
    assert FlightMode.POSCTL.custom_mode == 196608
    for mode in FlightMode:
        assert FlightMode.from_custom_mode(mode.custom_mode) is mode
    assert FlightMode.from_px4(MainMode.AUTO, 0) is FlightMode.HOLD
    assert FlightMode.from_px4(MainMode.ACRO, 0) is None


def test_arm_takeoff_hold_land_and_auto_disarm() -> None:
    sim = Clock(AutopilotParams(MIS_TAKEOFF_ALT=1.5))
    assert sim.autopilot.landed_state == LandedState.ON_GROUND
    assert sim.autopilot.arm(sim.t_s).result == Result.ACCEPTED
    assert sim.autopilot.takeoff(sim.t_s).result == Result.ACCEPTED
    sim.run(0.5)
    assert sim.autopilot.landed_state == LandedState.TAKEOFF
    sim.run(4.5)
    assert sim.autopilot.mode == FlightMode.HOLD
    assert sim.position[2] == pytest.approx(-1.5, abs=0.1)
    assert sim.autopilot.landed_state == LandedState.IN_AIR
    assert sim.autopilot.disarm(sim.t_s).result == Result.TEMPORARILY_REJECTED
    assert sim.autopilot.land(sim.t_s).result == Result.ACCEPTED
    sim.run(1.0)
    assert sim.autopilot.landed_state == LandedState.LANDING
    sim.run(4.0)
    assert sim.position[2] == 0.0
    assert sim.autopilot.landed_state == LandedState.ON_GROUND
    sim.run(2.5)  # COM_DISARM_LAND = 2 s
    assert not sim.autopilot.armed
    assert any("auto disarm" in event.text for event in sim.autopilot.events)


def test_offboard_needs_a_live_setpoint_stream() -> None:
    sim = Clock()
    sim.autopilot.arm(sim.t_s)
    refused = sim.autopilot.set_mode(FlightMode.OFFBOARD, sim.t_s)
    assert refused.result == Result.TEMPORARILY_REJECTED
    assert "2 Hz" in refused.reason
    sim.run(0.2, hover_setpoint())
    assert sim.autopilot.set_mode(FlightMode.OFFBOARD, sim.t_s).result == Result.ACCEPTED
    sim.run(6.0, hover_setpoint())
    assert sim.position == pytest.approx((0.0, 0.0, -1.5), abs=0.1)
    # A stale stream (older than 1/2 Hz) is not enough to enter offboard again.
    sim.autopilot.set_mode(FlightMode.HOLD, sim.t_s)
    sim.run(0.6)
    assert sim.autopilot.set_mode(FlightMode.OFFBOARD, sim.t_s).result != Result.ACCEPTED


def test_offboard_loss_holds_then_lands() -> None:
    sim = Clock(AutopilotParams(COM_OF_LOSS_T=1.0, COM_OBL_LAND_T=2.0))
    sim.autopilot.arm(sim.t_s)
    sim.run(0.1, hover_setpoint())
    sim.autopilot.set_mode(FlightMode.OFFBOARD, sim.t_s)
    sim.run(6.0, hover_setpoint(north=1.0))
    last_setpoint_t = sim.t_s
    where = sim.position
    while sim.autopilot.mode == FlightMode.OFFBOARD:
        sim.run(TICK_S)
    latency = sim.t_s - last_setpoint_t
    assert 1.0 <= latency <= 1.0 + 2 * TICK_S
    assert sim.autopilot.mode == FlightMode.HOLD and sim.autopilot.failsafe
    sim.run(1.5)
    assert np.linalg.norm(sim.position - where) < 0.1
    sim.run(0.6)
    assert sim.autopilot.mode == FlightMode.LAND
    sim.run(6.0)
    assert not sim.autopilot.armed and sim.position[2] == 0.0
    assert sim.autopilot.counters["failsafe_events"] == 1


def test_forced_disarm_in_the_air_cuts_the_motors() -> None:
    sim = Clock()
    sim.autopilot.arm(sim.t_s)
    sim.autopilot.takeoff(sim.t_s, 2.0)
    sim.run(3.0)
    assert sim.autopilot.disarm(sim.t_s, force=True).result == Result.ACCEPTED
    sim.run(0.3)
    assert max(sim.vehicle.state.rotor_speeds_rad_s) < 50.0
    assert sim.vehicle.state.velocity_ned_m_s[2] > 1.0  # falling


def test_params_are_validated() -> None:
    sim = Clock()
    assert sim.autopilot.set_param("MIS_TAKEOFF_ALT", 3.0).result == Result.ACCEPTED
    assert sim.autopilot.param("MIS_TAKEOFF_ALT") == 3.0
    assert sim.autopilot.set_param("NOPE", 1.0).result == Result.DENIED
    assert sim.autopilot.set_param("COM_OF_LOSS_T", math.nan).result == Result.DENIED
    with pytest.raises(ValueError, match="COM_OF_LOSS_T"):
        AutopilotParams(COM_OF_LOSS_T=-1.0)


def test_idle_prearm_disarms_after_com_disarm_prflt() -> None:
    sim = Clock(AutopilotParams(COM_DISARM_PRFLT=1.0))
    sim.autopilot.arm(sim.t_s)
    sim.run(0.5)
    assert sim.autopilot.armed
    sim.run(1.0)
    assert not sim.autopilot.armed


def test_prearm_idle_time_counts_from_arming_not_from_power_on() -> None:
    # A vehicle that waits on the ground longer than COM_DISARM_PRFLT before arming (a slow
    # start, planning on the ground) must still get the full time after arming.
    sim = Clock(AutopilotParams(COM_DISARM_PRFLT=1.0))
    sim.run(3.0)
    sim.autopilot.arm(sim.t_s)
    sim.run(0.5)
    assert sim.autopilot.armed
    sim.run(1.0)
    assert not sim.autopilot.armed

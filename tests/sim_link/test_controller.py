"""The PX4-like cascade flying the plant in-process (no sockets): hover, steps, modes, limits."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pytest

from sim_link.autopilot import controller as ctl
from sim_link.autopilot.vehicle_sim import BatchRollout, SimulatedVehicle, trajectory_setpoints
from sim_link.physics import REFERENCE_SLUNG_LOAD, FixedLoad, hummingbird
from sim_link.physics import dynamics as dyn
from sim_link.physics.params import Load

pytestmark = pytest.mark.untimed


def hovering(load: Load | None = REFERENCE_SLUNG_LOAD) -> SimulatedVehicle:
    vehicle = SimulatedVehicle(hummingbird, load)
    vehicle.reset((0.0, 0.0, -1.5))
    vehicle.state_vector[dyn.ROTOR0 : dyn.ROTOR0 + 4] = vehicle.plant.hover_rotor_speed_rad_s()
    return vehicle


def position_setpoint(north: float, east: float, down: float, yaw: float = 0.0) -> np.ndarray:
    sp = ctl.new_setpoint(ctl.SetpointMode.TRAJECTORY)
    sp[ctl.SP_POS : ctl.SP_POS + 3] = (north, east, down)
    sp[ctl.SP_YAW] = yaw
    return sp


@pytest.mark.parametrize("load", [None, REFERENCE_SLUNG_LOAD, FixedLoad(0.1, (0.0, 0.0, 0.05))])
def test_holds_hover_with_any_load(load: Load | None) -> None:
    vehicle = hovering(load)
    vehicle.set_setpoint(position_setpoint(0.0, 0.0, -1.5))
    vehicle.advance(5000)
    state = vehicle.state
    assert np.allclose(state.position_ned_m, (0.0, 0.0, -1.5), atol=0.01)
    assert np.linalg.norm(state.velocity_ned_m_s) < 0.01


def test_position_step_settles_within_px4_offboard_tolerance() -> None:
    vehicle = hovering()
    vehicle.set_setpoint(position_setpoint(2.0, -1.0, -2.5, yaw=math.radians(45)))
    vehicle.advance(10_000)
    state = vehicle.state
    assert np.allclose(state.position_ned_m, (2.0, -1.0, -2.5), atol=0.1)
    assert state.euler_rad[2] == pytest.approx(math.radians(45), abs=math.radians(2))


def test_yaw_step_at_hover_turns_with_the_yaw_that_fits() -> None:
    # Issue 16: at hover (12 % thrust) a 90 deg step saturates the rotors; the allocation turns
    # with what fits instead of not turning at all.
    vehicle = hovering()
    vehicle.set_setpoint(position_setpoint(0.0, 0.0, -1.5, yaw=math.radians(90)))
    errors_deg = []
    for _ in range(300):
        vehicle.advance(10)
        errors_deg.append(abs(math.degrees(vehicle.state.euler_rad[2]) - 90.0))
    reached_s = 0.01 * (1 + next(k for k, error in enumerate(errors_deg) if error < 5.0))
    assert reached_s < 1.5, reached_s
    assert max(errors_deg[int(reached_s / 0.01) :]) < 5.0
    assert errors_deg[-1] < 0.5
    assert np.allclose(vehicle.state.position_ned_m, (0.0, 0.0, -1.5), atol=0.02)


def test_velocity_setpoint_tracks_and_acceleration_feedforward_accelerates() -> None:
    sp = ctl.new_setpoint(ctl.SetpointMode.TRAJECTORY)
    sp[ctl.SP_VEL : ctl.SP_VEL + 3] = (1.0, 0.5, 0.0)
    sp[ctl.SP_YAW] = 0.0
    vehicle = hovering(None)
    vehicle.set_setpoint(sp)
    vehicle.advance(10_000)  # the velocity PI's slow tail (PX4 gains) takes this long
    assert np.allclose(vehicle.state.velocity_ned_m_s, (1.0, 0.5, 0.0), atol=0.02)
    # With the slung load the vehicle swings about the commanded velocity: average one period.
    vehicle = hovering()
    vehicle.set_setpoint(sp)
    vehicle.advance(10_000)
    samples = []
    for _ in range(155):
        vehicle.advance(10)
        samples.append(vehicle.state.velocity_ned_m_s)
    assert np.allclose(np.mean(samples, axis=0), (1.0, 0.5, 0.0), atol=0.03)

    vehicle = hovering()
    sp = ctl.new_setpoint(ctl.SetpointMode.TRAJECTORY)
    sp[ctl.SP_ACC : ctl.SP_ACC + 3] = (1.0, 0.0, 0.0)
    sp[ctl.SP_POS + 2] = -1.5
    vehicle.set_setpoint(sp)
    vehicle.advance(2000)
    # About 1 m/s^2 for 2 s (the load and the attitude loop take a little).
    assert 1.5 < vehicle.state.velocity_ned_m_s[0] < 2.3


def test_attitude_mode_tilts_and_rates_mode_yaws() -> None:
    vehicle = hovering(None)
    pitch = math.radians(-5.0)  # nose down accelerates north
    sp = ctl.new_setpoint(ctl.SetpointMode.ATTITUDE)
    sp[ctl.SP_QUAT : ctl.SP_QUAT + 4] = (math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0)
    hover_fraction = hummingbird.mass_kg * 9.80665 / hummingbird.max_total_thrust_n
    sp[ctl.SP_THRUST] = hover_fraction / math.cos(pitch)
    vehicle.set_setpoint(sp)
    vehicle.advance(1500)
    state = vehicle.state
    assert state.euler_rad[1] == pytest.approx(pitch, abs=math.radians(0.5))
    assert state.velocity_ned_m_s[0] > 0.8  # g tan(5 deg) ~ 0.86 m/s^2 for ~1.4 s

    vehicle = hovering(None)
    sp = ctl.new_setpoint(ctl.SetpointMode.RATES)
    sp[ctl.SP_RATES : ctl.SP_RATES + 3] = (0.0, 0.0, 0.5)
    sp[ctl.SP_THRUST] = hover_fraction
    vehicle.set_setpoint(sp)
    vehicle.advance(2000)
    assert vehicle.state.rates_frd_rad_s[2] == pytest.approx(0.5, abs=0.02)


def test_motors_off_and_idle_modes() -> None:
    vehicle = SimulatedVehicle(hummingbird, REFERENCE_SLUNG_LOAD)
    vehicle.reset((0.0, 0.0, 0.0))
    vehicle.set_setpoint(ctl.new_setpoint(ctl.SetpointMode.IDLE))
    vehicle.advance(500)
    idle = 0.1 * hummingbird.rotor_speed_max_rad_s
    assert np.allclose(vehicle.state.rotor_speeds_rad_s, idle, rtol=1e-3)
    assert vehicle.state.position_ned_m[2] == 0.0  # idle does not lift off
    vehicle.set_setpoint(ctl.new_setpoint(ctl.SetpointMode.MOTORS_OFF))
    vehicle.advance(500)
    assert max(vehicle.state.rotor_speeds_rad_s) < 1.0


def test_tilt_limit_holds_on_a_huge_step() -> None:
    vehicle = hovering(None)
    vehicle.set_setpoint(position_setpoint(100.0, 0.0, -1.5))
    worst_tilt = 0.0
    top_speed = 0.0
    for _ in range(250):
        vehicle.advance(20)
        roll, pitch, _ = vehicle.state.euler_rad
        worst_tilt = max(worst_tilt, abs(roll), abs(pitch))
        top_speed = max(top_speed, math.hypot(*vehicle.state.velocity_ned_m_s[:2]))
    assert worst_tilt < math.radians(45.0) + math.radians(5.0)
    # The position loop alone would ask for 95 m/s; PX4's limit caps it (PID overshoot aside).
    limit = ctl.ControllerGains().velocity_max_xy_m_s
    assert 0.9 * limit < top_speed < 1.1 * limit
    assert abs(vehicle.state.position_ned_m[2] + 1.5) < 0.5


def test_mixer_saturates_gracefully() -> None:
    c = ctl.pack_controller(hummingbird, ctl.ControllerGains())
    wcmd = np.empty(4)
    ctl._mix(c, 1000.0, np.array([1.0, -1.0, 1.0]), wcmd)
    assert np.all(wcmd <= hummingbird.rotor_speed_max_rad_s + 1e-9)
    assert np.all(wcmd >= hummingbird.rotor_speed_min_rad_s)
    # Inside limits the mixer reproduces the requested wrench exactly.
    ctl._mix(c, 6.0, np.array([0.01, -0.02, 0.003]), wcmd)
    kt, km = hummingbird.thrust_coefficient_n_s2, hummingbird.yaw_moment_coefficient_n_m_s2
    thrusts = kt * wcmd**2
    positions = hummingbird.rotor_positions_frd_m()
    assert thrusts.sum() == pytest.approx(6.0)
    assert (-positions[:, 1] * thrusts).sum() == pytest.approx(0.01)
    assert (positions[:, 0] * thrusts).sum() == pytest.approx(-0.02)
    assert (hummingbird.rotor_spin_directions() * km * wcmd**2).sum() == pytest.approx(0.003)


def _wrench(thrusts: np.ndarray) -> np.ndarray:
    """[T, tx, ty, tz] the hummingbird's rotors make with these thrusts [N]."""
    positions = hummingbird.rotor_positions_frd_m()
    ratio = hummingbird.yaw_moment_coefficient_n_m_s2 / hummingbird.thrust_coefficient_n_s2
    return np.array(
        [
            thrusts.sum(),
            (-positions[:, 1] * thrusts).sum(),
            (positions[:, 0] * thrusts).sum(),
            (hummingbird.rotor_spin_directions() * ratio * thrusts).sum(),
        ]
    )


ROTOR_THRUST_MAX_N = hummingbird.thrust_coefficient_n_s2 * hummingbird.rotor_speed_max_rad_s**2


def _allocated(
    thrust_n: float, torque_n_m: Sequence[float], airmode: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    c = ctl.pack_controller(hummingbird, ctl.ControllerGains(airmode=airmode))
    thrusts = np.empty(4)
    ctl.allocate(c, thrust_n, np.asarray(torque_n_m, dtype=float), thrusts)
    return thrusts, _wrench(thrusts)


def test_allocation_reduces_yaw_to_what_fits_instead_of_dropping_it() -> None:
    # Hover thrust (0.6 kg) with a full-rate yaw demand (12/s^2 x 200 deg/s x Iz ~ 0.3 N m):
    # the slow pair would need negative thrust. Roll, pitch and collective are kept exactly;
    # yaw gets what the slow pair can give down to zero thrust (about 0.144 N m).
    hover_n = 0.6 * 9.80665
    thrusts, wrench = _allocated(hover_n, (0.02, -0.01, 0.3))
    assert np.all(thrusts >= 0.0) and np.all(thrusts <= ROTOR_THRUST_MAX_N)
    assert wrench[:3] == pytest.approx((hover_n, 0.02, -0.01), abs=1e-9)
    assert 0.1 < wrench[3] < 0.3
    assert thrusts.min() == pytest.approx(0.0, abs=1e-9)  # as much yaw as fits
    # Pure yaw, either sign: the slow pair at zero thrust, the fast pair at twice hover.
    for sign in (1.0, -1.0):
        thrusts, wrench = _allocated(hover_n, (0.0, 0.0, sign * 0.3))
        assert wrench[:3] == pytest.approx((hover_n, 0.0, 0.0), abs=1e-9)
        assert sorted(thrusts) == pytest.approx([0.0, 0.0, hover_n / 2, hover_n / 2], abs=1e-9)
        assert sign * wrench[3] > 0.14


def test_allocation_at_full_thrust_keeps_roll_pitch_then_yaw_from_the_collective() -> None:
    # 45 N of 50 N with a roll and pitch demand that pushes a rotor past its maximum, plus yaw:
    # the collective comes down so roll and pitch are met exactly, and yaw is reduced (PX4 lets
    # yaw use 15 % of the rotor range over the top, then takes that off the collective).
    demand_n = 45.0
    _, no_yaw = _allocated(demand_n, (0.6, 0.5, 0.0))
    assert no_yaw[1:] == pytest.approx((0.6, 0.5, 0.0), abs=1e-9)
    assert no_yaw[0] < demand_n
    for yaw_n_m in (0.6, -0.6):
        thrusts, wrench = _allocated(demand_n, (0.6, 0.5, yaw_n_m))
        assert np.all(thrusts >= 0.0) and np.all(thrusts <= ROTOR_THRUST_MAX_N + 1e-9)
        assert wrench[1:3] == pytest.approx((0.6, 0.5), abs=1e-9)
        assert wrench[0] < no_yaw[0]
        assert 0.15 < wrench[3] / yaw_n_m < 0.9
        assert thrusts.max() == pytest.approx(ROTOR_THRUST_MAX_N, abs=1e-9)


def test_allocation_without_airmode_never_raises_the_collective() -> None:
    # Near-zero thrust and a roll demand the rotors cannot make without more collective:
    # airmode off (PX4's default) gives up roll, MC_AIRMODE=1 raises the collective instead.
    thrusts, wrench = _allocated(1.0, (0.5, 0.0, 0.0))
    assert np.all(thrusts >= 0.0)
    assert wrench[0] == pytest.approx(1.0, abs=1e-9)
    assert 0.0 < wrench[1] < 0.5
    assert wrench[2] == pytest.approx(0.0, abs=1e-9)
    thrusts, wrench = _allocated(1.0, (0.5, 0.0, 0.0), airmode=1.0)
    assert np.all(thrusts >= 0.0)
    assert wrench[0] > 1.0
    assert wrench[1] == pytest.approx(0.5, abs=1e-9)


def test_allocation_leaves_demands_that_fit_unchanged() -> None:
    demand = (6.0, 0.05, -0.04, 0.03)
    for airmode in (0.0, 1.0, 2.0):
        _, wrench = _allocated(demand[0], demand[1:], airmode)
        assert wrench == pytest.approx(demand, abs=1e-12)


def test_batch_rollouts_match_the_single_vehicle_loop() -> None:
    rollout = BatchRollout(hummingbird, REFERENCE_SLUNG_LOAD, sample_period_s=0.02)
    t = np.arange(0.0, 3.0, 0.02)
    positions = np.column_stack([np.minimum(t, 2.0), np.zeros_like(t), np.full_like(t, -1.5)])
    references = np.stack([trajectory_setpoints(positions), trajectory_setpoints(positions * 0.5)])
    log = rollout.fly(references)

    vehicle = hovering()
    for k in range(len(t)):
        vehicle.set_setpoint(references[0, k])
        vehicle.advance(20)
    assert np.allclose(
        log[0, -1, ctl.LOG_POS : ctl.LOG_POS + 3], vehicle.state.position_ned_m, atol=1e-9
    )
    assert not np.allclose(log[1, -1, :3], log[0, -1, :3])


def test_gains_and_rollout_arguments_are_validated() -> None:
    with pytest.raises(ValueError, match="velocity_p_xy"):
        ctl.ControllerGains(velocity_p_xy=math.nan)
    with pytest.raises(ValueError, match="tilt_max_rad"):
        ctl.ControllerGains(tilt_max_rad=2.0)
    with pytest.raises(ValueError, match="airmode"):
        ctl.ControllerGains(airmode=0.5)
    with pytest.raises(ValueError, match="sample_period_s"):
        BatchRollout(hummingbird, sample_period_s=0.0105)

"""The selectable flight-control laws (cascade, lead-lag, fl, adaptive-fl) flying the plant in
process: hover, steps, attitude mode, the adaptive CoG estimate and its bounds, COG_EST over
MAVLink, and the configuration edges (WorldConfig, ``python -m sim_link --controller``)."""

from __future__ import annotations

import json
import math
import socket
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim_link.__main__ import config_from_args
from sim_link.autopilot import controller as ctl
from sim_link.autopilot import feedback_linearization as fl
from sim_link.autopilot.laws import ControllerKind, gains_from_dict, pack_law
from sim_link.autopilot.lead_lag import LeadLag, LeadLagGains
from sim_link.autopilot.px4 import Px4Autopilot
from sim_link.autopilot.vehicle_sim import BatchRollout, SimulatedVehicle, trajectory_setpoints
from sim_link.mavlink_endpoint import COG_ESTIMATE_NAME, Home, VehicleEndpoint
from sim_link.physics import REFERENCE_SLUNG_LOAD, hummingbird
from sim_link.physics import dynamics as dyn
from sim_link.physics.params import Load
from sim_link.world import WorldConfig
from tests.helpers import free_udp_port_block

pytestmark = pytest.mark.untimed

KINDS = [k.value for k in ControllerKind]


def hovering(
    controller: str,
    load: Load | None = None,
    cog_offset_m: Sequence[float] = (0.0, 0.0, 0.0),
    **kwargs: Any,
) -> SimulatedVehicle:
    vehicle = SimulatedVehicle(
        hummingbird, load, cog_offset_m, controller=controller, ground_z_ned_m=None, **kwargs
    )
    vehicle.reset((0.0, 0.0, -1.5))
    vehicle.state_vector[dyn.ROTOR0 : dyn.ROTOR0 + 4] = vehicle.plant.hover_rotor_speed_rad_s()
    return vehicle


def position_setpoint(north: float, east: float, down: float, yaw: float = 0.0) -> np.ndarray:
    sp = ctl.new_setpoint(ctl.SetpointMode.TRAJECTORY)
    sp[ctl.SP_POS : ctl.SP_POS + 3] = (north, east, down)
    sp[ctl.SP_YAW] = yaw
    return sp


@pytest.mark.parametrize("load", [None, REFERENCE_SLUNG_LOAD], ids=["no-load", "slung"])
@pytest.mark.parametrize("controller", KINDS)
def test_every_controller_holds_hover_and_tracks_a_step(controller: str, load: Load | None) -> None:
    vehicle = hovering(controller, load)
    vehicle.set_setpoint(position_setpoint(0.0, 0.0, -1.5))
    vehicle.advance(5000)
    state = vehicle.state
    assert np.allclose(state.position_ned_m, (0.0, 0.0, -1.5), atol=0.005)
    assert np.linalg.norm(state.velocity_ned_m_s) < 0.01
    vehicle.set_setpoint(position_setpoint(1.0, -0.5, -2.0, yaw=0.5))
    worst_tilt = 0.0
    for _ in range(100):
        vehicle.advance(100)
        roll, pitch, _ = vehicle.state.euler_rad
        worst_tilt = max(worst_tilt, abs(roll), abs(pitch))
    state = vehicle.state
    assert np.allclose(state.position_ned_m, (1.0, -0.5, -2.0), atol=0.05)
    assert state.euler_rad[2] == pytest.approx(0.5, abs=math.radians(2))
    assert worst_tilt < math.radians(45.0 + 5.0)  # the tilt limit, overshoot aside
    if controller != "adaptive-fl":
        assert vehicle.cog_estimate_m is None


@pytest.mark.parametrize("controller", ["lead-lag", "fl", "adaptive-fl"])
def test_attitude_setpoints_are_flown_by_the_law(controller: str) -> None:
    vehicle = hovering(controller)
    pitch = math.radians(-5.0)  # nose down accelerates north
    sp = ctl.new_setpoint(ctl.SetpointMode.ATTITUDE)
    sp[ctl.SP_QUAT : ctl.SP_QUAT + 4] = (math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0)
    hover_fraction = hummingbird.mass_kg * 9.80665 / hummingbird.max_total_thrust_n
    sp[ctl.SP_THRUST] = hover_fraction / math.cos(pitch)
    vehicle.set_setpoint(sp)
    vehicle.advance(1500)
    state = vehicle.state
    assert state.euler_rad[1] == pytest.approx(pitch, abs=math.radians(1.0))
    assert state.velocity_ned_m_s[0] > 0.7  # g tan(5 deg) ~ 0.86 m/s^2 for ~1.4 s


def run_cog_step(
    controller: str,
    load: Load | None = None,
    cog_after: Sequence[float] = (0.02, 0.02, 0.0),
    **kwargs: Any,
) -> tuple[np.ndarray, list[tuple[float, float, float] | None], SimulatedVehicle]:
    """Hover 5 s, move the CoG, hover 10 s more; returns (errors after the step, estimates)."""
    vehicle = hovering(controller, load, **kwargs)
    vehicle.set_setpoint(position_setpoint(0.0, 0.0, -1.5))
    vehicle.advance(5000)
    vehicle.set_cog_offset(cog_after)
    errors: list[float] = []
    estimates: list[tuple[float, float, float] | None] = []  # None: the law estimates none
    for _ in range(1000):
        vehicle.advance(10)
        errors.append(
            float(np.linalg.norm(np.array(vehicle.state.position_ned_m) - (0.0, 0.0, -1.5)))
        )
        estimates.append(vehicle.cog_estimate_m)
    return np.array(errors), estimates, vehicle


@pytest.mark.parametrize("load", [None, REFERENCE_SLUNG_LOAD], ids=["no-load", "slung"])
def test_adaptive_estimate_converges_on_a_cog_step_and_stays_in_its_box(load: Load | None) -> None:
    errors, estimates, vehicle = run_cog_step("adaptive-fl", load)
    true = np.array([0.02, 0.02, 0.0])
    final = np.array(estimates[-1])
    assert np.linalg.norm(final - true) / np.linalg.norm(true) <= 0.2
    assert np.sqrt(np.mean(errors[-500:] ** 2)) <= 0.05
    assert np.max(np.abs(np.array(estimates))) <= 0.05 + 1e-12
    # The estimate is what the plant-side API and the truth agree on.
    assert vehicle.cog_offset_m == pytest.approx(tuple(true))


def test_adaptive_estimate_is_projected_onto_its_bounds() -> None:
    gains = fl.AdaptiveFlGains(cog_bound_m=(0.01, 0.01, 0.01))
    _, estimates, _ = run_cog_step("adaptive-fl", law_gains=gains)
    history = np.array(estimates)
    assert np.max(np.abs(history)) <= 0.01 + 1e-12
    assert history[-1][0] == pytest.approx(0.01) and history[-1][1] == pytest.approx(0.01)
    # Beyond the default 5 cm box the estimate stops at the box, and the flight stays bounded.
    errors, estimates, _ = run_cog_step("adaptive-fl", cog_after=(0.07, 0.0, 0.0))
    assert np.max(np.abs(np.array(estimates))) <= 0.05 + 1e-12
    last = estimates[-1]
    assert last is not None and last[0] == pytest.approx(0.05)
    assert np.all(np.isfinite(errors)) and np.max(errors) < 1.0


def test_fl_and_lead_lag_degrade_on_a_cog_step_as_palunko_reports() -> None:
    """Palunko figures 4.4, 4.5: without adaptation the unbalanced vehicle is not held."""
    adaptive, _, _ = run_cog_step("adaptive-fl")
    adaptive_rms = np.sqrt(np.mean(adaptive[-500:] ** 2))
    for controller in ("fl", "lead-lag"):
        errors, _, _ = run_cog_step(controller)
        rms = np.sqrt(np.mean(errors[-500:] ** 2))
        assert rms >= 10 * adaptive_rms, controller
        assert rms > 0.1, controller  # a steady offset: no integrator takes the torque up
        assert abs(errors[-1] - errors[-200]) < 0.01, controller  # it stays, it does not recover
    # The cascade's integrators do take it up, slowly.
    errors, _, _ = run_cog_step("cascade")
    assert errors[-1] < 0.5 * np.max(errors)


def test_batch_rollouts_fly_the_selected_law() -> None:
    t = np.arange(0.0, 3.0, 0.02)
    positions = np.column_stack([np.minimum(t, 2.0), np.zeros_like(t), np.full_like(t, -1.5)])
    references = trajectory_setpoints(positions)[None]
    for controller in ("lead-lag", "adaptive-fl"):
        rollout = BatchRollout(hummingbird, None, sample_period_s=0.02, controller=controller)
        assert rollout.controller == ControllerKind(controller)
        log = rollout.fly(references)
        single = SimulatedVehicle(hummingbird, None, controller=controller)
        single.reset((0.0, 0.0, -1.5))
        single.state_vector[dyn.ROTOR0 : dyn.ROTOR0 + 4] = single.plant.hover_rotor_speed_rad_s()
        for k in range(references.shape[1]):
            single.set_setpoint(references[0, k])
            single.advance(20)
        assert np.allclose(log[0, -1, ctl.LOG_POS : ctl.LOG_POS + 3], single.state.position_ned_m)


def test_gains_are_validated_and_must_fit_the_controller() -> None:
    with pytest.raises(ValueError, match="pole_rad_s"):
        LeadLag(1.0, 5.0, 2.0)
    with pytest.raises(ValueError, match="kp_z"):
        fl.FeedbackLinearizationGains(kp_z=-1.0)
    two_values: Any = (0.05, 0.05)  # the wrong length on purpose: the runtime check is tested
    with pytest.raises(ValueError, match="cog_bound_m"):
        fl.AdaptiveFlGains(cog_bound_m=two_values)
    with pytest.raises(ValueError, match="takes LeadLagGains"):
        pack_law(ControllerKind.LEAD_LAG, hummingbird, ctl.ControllerGains(), fl.AdaptiveFlGains())
    with pytest.raises(ValueError, match="controller must be one of"):
        SimulatedVehicle(hummingbird, controller="pid")
    kind, gains = gains_from_dict({"controller": "lead-lag", "gains": LeadLagGains().as_dict()})
    assert kind == ControllerKind.LEAD_LAG and gains == LeadLagGains()
    with pytest.raises(ValueError, match="unknown cascade gain"):
        gains_from_dict({"controller": "cascade", "gains": {"position_p": 1.0}})


def test_lyapunov_weights_match_the_closed_form() -> None:
    kp, kd, q = 400.0, 40.0, (1.0, 0.01)
    p12, p22 = fl.lyapunov_weights(kp, kd, q)
    assert p12 == pytest.approx(q[0] / (2 * kp))
    assert p22 == pytest.approx((q[0] / kp + q[1]) / (2 * kd))


def test_world_config_and_cli_select_the_controller(tmp_path: Path) -> None:
    assert WorldConfig().controller == ControllerKind.CASCADE
    config = config_from_args(["--controller", "adaptive-fl"])
    assert config.controller == ControllerKind.ADAPTIVE_FL
    with pytest.raises(ValueError, match="law_gains"):
        WorldConfig(controller=ControllerKind.FL, law_gains=LeadLagGains())
    gains_file = tmp_path / "gains.json"
    tuned = LeadLagGains(roll=LeadLag(150.0, 7.0, 70.0))
    gains_file.write_text(json.dumps({"controller": "lead-lag", "gains": tuned.as_dict()}))
    config = config_from_args(["--gains", str(gains_file)])
    assert config.controller == ControllerKind.LEAD_LAG and config.law_gains == tuned
    with pytest.raises(ValueError, match="holds lead-lag gains but --controller is fl"):
        config_from_args(["--gains", str(gains_file), "--controller", "fl"])
    cascade_file = tmp_path / "cascade.json"
    cascade_file.write_text(json.dumps({"controller": "cascade", "gains": {"position_p_xy": 1.5}}))
    config = config_from_args(["--gains", str(cascade_file)])
    assert config.controller == ControllerKind.CASCADE and config.gains.position_p_xy == 1.5


def _udp_socket(port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.settimeout(0.0)
    return sock


@pytest.mark.parametrize("controller", ["adaptive-fl", "cascade"])
def test_cog_estimate_is_published_over_mavlink(controller: str) -> None:
    """DEBUG_VECT "COG_EST" from the autopilot component at 10 Hz, adaptive-fl only."""
    vehicle = hovering(controller, cog_offset_m=(0.02, 0.0, 0.0))
    vehicle.set_setpoint(position_setpoint(0.0, 0.0, -1.5))
    base = free_udp_port_block(4)
    ports = [base, base + 1, base + 2, base + 3]  # offboard, gcs (ours); the endpoint's two
    offboard, gcs = _udp_socket(ports[0]), _udp_socket(ports[1])
    endpoint = VehicleEndpoint(
        0,
        Px4Autopilot(vehicle),
        Home(),
        bind_host="127.0.0.1",
        offboard_local_port=ports[2],
        offboard_remote_port=ports[0],
        gcs_local_port=ports[3],
        gcs_remote_port=ports[1],
    )
    parser = mavlink.MAVLink(None)
    parser.robust_parsing = True
    received = []
    try:
        t = 0.0
        for _ in range(500):  # 2 s of 4 ms ticks
            vehicle.advance(4)
            t += 0.004
            endpoint.publish(t)
            while True:
                try:
                    data = offboard.recv(65536)
                except BlockingIOError:
                    break
                for message in parser.parse_buffer(data) or []:
                    if message.get_type() == "DEBUG_VECT":
                        received.append((t, message))
    finally:
        endpoint.close()
        offboard.close()
        gcs.close()
    if controller == "cascade":
        assert received == []
        return
    assert 18 <= len(received) <= 22  # 10 Hz for 2 s
    last_t, last = received[-1]
    assert last.name == COG_ESTIMATE_NAME.decode()
    assert last.get_srcSystem() == 1 and last.get_srcComponent() == mavlink.MAV_COMP_ID_AUTOPILOT1
    assert last.time_usec == pytest.approx(last_t * 1e6, abs=5000)
    assert last.x > 0.005  # adapting towards the 2 cm offset
    assert (last.x, last.y, last.z) == pytest.approx(vehicle.cog_estimate_m, abs=0.002)

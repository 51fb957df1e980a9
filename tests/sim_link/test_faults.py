"""Fault injection in the plant: the SPEC grammar, the link-fault model, motor failures, CoG
jumps and gusts, checked against the physics they should produce."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_link.autopilot import controller as ctl
from sim_link.autopilot.px4 import FlightMode, Px4Autopilot
from sim_link.autopilot.vehicle_sim import SimulatedVehicle
from sim_link.faults import FaultError, FaultKind, LinkFaultModel, parse_fault
from sim_link.physics import REFERENCE_SLUNG_LOAD, hummingbird
from sim_link.physics import dynamics as dyn
from sim_link.physics.plant import Plant

pytestmark = pytest.mark.untimed


def test_spec_grammar_parses_every_kind() -> None:
    link = parse_fault("link:vehicle=1,loss=20,latency_ms=50,jitter_ms=10@t=2")
    assert link.kind == FaultKind.LINK and link.vehicle_id == 1 and link.at_s == 2.0
    assert link.values["loss"] == 20 and link.values["latency_ms"] == 50
    assert link.without_time() == "link:vehicle=1,loss=20,latency_ms=50,jitter_ms=10"
    kill = parse_fault("kill:groundstation@t=5")
    assert kill.kind == FaultKind.KILL and kill.target == "groundstation" and kill.at_s == 5
    assert not kill.kind.in_plant
    assert parse_fault("kill:vehicle=2").vehicle_id == 2
    motor = parse_fault("motor:vehicle=1,index=0@t=6")
    assert motor.values["index"] == 0 and motor.kind.in_plant
    assert parse_fault("gust:vehicle=1,north_n=2,duration_s=0.5").values["north_n"] == 2
    assert parse_fault("cog:vehicle=1,x_m=0.02").at_s is None
    assert parse_fault("restart:vehicle=1@t=9").kind == FaultKind.RESTART
    plant = parse_fault("restart:plant@t=6")
    assert (plant.kind, plant.target, plant.vehicle_id, plant.at_s) == (
        FaultKind.RESTART,
        "plant",
        None,
        6,
    )
    assert parse_fault("kill:plant").target == "plant"
    assert parse_fault("restart:plant,down_s=5").values == {"down_s": 5.0}


@pytest.mark.parametrize(
    ("text", "names"),
    [
        ("wobble:vehicle=1", "kind must be one of"),
        ("link:vehicle=1,loss=120", "loss must be in [0, 100]"),
        ("link:vehicle=1,los=20", "unknown key 'los'"),
        ("link:loss=20", "needs vehicle="),
        ("motor:vehicle=1,index=4", "index must be in [0, 3]"),
        ("motor:vehicle=1,index=1.5", "index must be a whole number"),
        ("link:vehicle=1,latency_ms=nan", "latency_ms must be finite"),
        ("link:vehicle=1,latency_ms=fast", "latency_ms must be a number"),
        ("link:vehicle=1@5", "@t=SECONDS"),
        ("kill:groundstation,vehicle=1", "takes no other keys"),
        ("kill", "needs groundstation or plant or vehicle=N"),
        ("restart", "needs plant or vehicle=N"),
        ("restart:vehicle=1,down_s=2", "down_s is for restart:plant only"),
        ("restart:plant,down_s=-1", "down_s must be in [0, 600]"),
        ("link:vehicle=1,loss=1,loss=2", "loss given twice"),
    ],
)
def test_bad_specs_name_the_field_and_the_limit(text: str, names: str) -> None:
    with pytest.raises(FaultError) as error:
        parse_fault(text)
    assert names in str(error.value)


def test_link_model_rates_match_the_spec() -> None:
    model = LinkFaultModel.from_spec(
        parse_fault("link:vehicle=1,loss=20,duplicate=10,corrupt=5,latency_ms=50,jitter_ms=10")
    )
    data = bytes(range(40))
    copies = [model.deliveries(data) for _ in range(20_000)]
    n = 20_000
    stats = model.stats
    # Binomial counts: 4 standard deviations.
    assert abs(stats.dropped - 0.2 * n) < 4 * math.sqrt(n * 0.2 * 0.8)
    kept = n - stats.dropped
    assert abs(stats.duplicated - 0.1 * kept) < 4 * math.sqrt(kept * 0.1 * 0.9)
    delivered = [item for batch in copies for item in batch]
    assert len(delivered) == kept + stats.duplicated
    delays = np.array([delay for delay, _ in delivered])
    assert delays.min() >= 0.040 - 1e-12 and delays.max() <= 0.060 + 1e-12
    assert abs(delays.mean() - 0.050) < 0.001
    changed = [payload for _, payload in delivered if payload != data]
    assert len(changed) == stats.corrupted
    assert abs(stats.corrupted - 0.05 * len(delivered)) < 4 * math.sqrt(len(delivered) * 0.05)
    for payload in changed:  # exactly one bit flipped
        diff = int.from_bytes(payload, "big") ^ int.from_bytes(data, "big")
        assert bin(diff).count("1") == 1


def test_a_clean_link_model_is_inactive() -> None:
    assert not LinkFaultModel.from_spec(parse_fault("link:vehicle=1")).active


def test_external_force_accelerates_the_body_as_newton_says() -> None:
    plant = Plant(hummingbird, None, ground_z_ned_m=None)
    plant.reset(position_ned_m=(0.0, 0.0, -5.0))
    weight = float(plant.param_vector[dyn.P_MASS]) * 9.80665
    plant.param_vector[dyn.P_EXT_FORCE : dyn.P_EXT_FORCE + 3] = (0.3, -0.2, 0.0)
    for _ in range(200):  # 0.2 s, thrust balancing gravity
        plant.step_wrench(weight, (0.0, 0.0, 0.0))
    mass = float(plant.param_vector[dyn.P_MASS])
    velocity = np.array(plant.state.velocity_ned_m_s)
    # Linear damping (0.05 N s/m) takes < 1 % off at these speeds.
    assert velocity[:2] == pytest.approx(np.array([0.3, -0.2]) / mass * 0.2, rel=0.01)
    assert abs(velocity[2]) < 1e-6
    assert plant.state.rates_frd_rad_s == pytest.approx((0.0, 0.0, 0.0), abs=1e-9)


def test_a_failed_motor_spins_down_and_gives_no_thrust() -> None:
    plant = Plant(hummingbird, None, ground_z_ned_m=None)
    hover = plant.hover_rotor_speed_rad_s()
    plant.reset(position_ned_m=(0.0, 0.0, -5.0), rotor_speeds_rad_s=(hover,) * 4)
    plant.param_vector[dyn.P_MOTOR_FAILED + 0] = 1.0
    for _ in range(50):  # ten motor time constants
        plant.step_motors((hover,) * 4)
    speeds = plant.state.rotor_speeds_rad_s
    assert speeds[0] < hover * math.exp(-9)
    assert speeds[1:] == pytest.approx((hover,) * 3, rel=1e-9)
    wrench = np.empty(4)
    dyn.rotor_wrench(plant.state_vector, plant.param_vector, wrench)
    assert wrench[0] == pytest.approx(3 * hummingbird.thrust_coefficient_n_s2 * hover**2, rel=1e-6)
    # Three rotors: an unbalanced roll/pitch torque appears.
    assert math.hypot(wrench[1], wrench[2]) > 0.1 * wrench[0] * 0.1


def test_cog_jump_keeps_injected_faults() -> None:
    vehicle = SimulatedVehicle(hummingbird, REFERENCE_SLUNG_LOAD)
    vehicle.plant.param_vector[dyn.P_MOTOR_FAILED + 2] = 1.0
    vehicle.plant.param_vector[dyn.P_EXT_FORCE] = 0.5
    vehicle.set_cog_offset((0.02, 0.0, 0.0))
    assert vehicle.cog_offset_m[0] == pytest.approx(0.02, abs=1e-3)
    assert vehicle.plant.param_vector[dyn.P_MOTOR_FAILED + 2] == 1.0
    assert vehicle.plant.param_vector[dyn.P_EXT_FORCE] == 0.5


def test_gust_pushes_a_hovering_vehicle_and_the_controller_recovers() -> None:
    vehicle = SimulatedVehicle(hummingbird, REFERENCE_SLUNG_LOAD)
    vehicle.reset((0.0, 0.0, 0.0))
    autopilot = Px4Autopilot(vehicle)
    sp = ctl.new_setpoint(ctl.SetpointMode.TRAJECTORY)
    sp[ctl.SP_POS : ctl.SP_POS + 3] = (0.0, 0.0, -1.5)
    sp[ctl.SP_YAW] = 0.0
    t = 0.0

    def run(duration_s: float) -> float:
        nonlocal t
        peak = 0.0
        for _ in range(round(duration_s / 0.004)):
            autopilot.offboard_setpoint(sp, t)
            autopilot.update(t)
            vehicle.advance(4)
            t += 0.004
            peak = max(peak, float(vehicle.state_vector[dyn.PX]))
        return peak

    autopilot.arm(t)
    run(0.1)
    assert autopilot.set_mode(FlightMode.OFFBOARD, t).result == 0
    run(6.0)
    assert abs(vehicle.state_vector[dyn.PX]) < 0.02
    vehicle.plant.param_vector[dyn.P_EXT_FORCE] = 1.0  # 1 N north for 1 s
    peak = run(1.0)
    vehicle.plant.param_vector[dyn.P_EXT_FORCE] = 0.0
    peak = max(peak, run(10.0))
    # Uncontrolled, 1 N on 0.6 kg for 1 s would carry it 0.83 m; the position loop halves that.
    assert 0.3 < peak < 0.83
    assert abs(vehicle.state_vector[dyn.PX]) < 0.1 * peak  # and it came back

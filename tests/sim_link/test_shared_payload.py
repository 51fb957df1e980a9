"""The shared payload: cables as unilateral stiff springs, coupled to the vehicles' plants.

Checked against closed-form answers: static tensions from the cable geometry, free fall while
every cable is slack, the pendulum period under one held vehicle, and a four-vehicle lift in
closed loop.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim_link.autopilot.payload_fleet import PayloadFleet
from sim_link.autopilot.vehicle_sim import SimulatedVehicle, trajectory_setpoints
from sim_link.physics import dynamics as dyn
from sim_link.physics.params import GRAVITY_M_S2, SlungLoad, hummingbird
from sim_link.physics.shared_payload import SharedPayload, ring_positions_ned_m
from sim_link.world import WorldConfig

pytestmark = pytest.mark.untimed

PAYLOAD = SharedPayload(mass_kg=0.2, cable_length_m=1.2)


def held_fleet(
    positions_ned_m: np.ndarray,
    payload_start: tuple[float, float, float],
    payload: SharedPayload = PAYLOAD,
) -> PayloadFleet:
    """Vehicles bolted in place (test stand), so only the payload moves."""
    vehicles = []
    for position in positions_ned_m:
        vehicle = SimulatedVehicle(hummingbird, None, ground_z_ned_m=None)
        vehicle.plant.param_vector[dyn.P_HOLD_VEHICLE] = 1.0
        vehicle.reset(position)
        vehicles.append(vehicle)
    return PayloadFleet(vehicles, payload, payload_start)


def test_static_tensions_match_the_cable_geometry() -> None:
    radius, height = 0.8, -3.0
    ring = ring_positions_ned_m(4, radius, (0.0, 0.0, height))
    depth = math.sqrt(PAYLOAD.cable_length_m**2 - radius**2)
    fleet = held_fleet(ring, (0.0, 0.0, height + depth))
    fleet.advance(3000)  # the cable damping settles the bounce
    cos_angle = depth / PAYLOAD.cable_length_m
    expected = PAYLOAD.mass_kg * GRAVITY_M_S2 / (4 * cos_angle)
    np.testing.assert_allclose(fleet.body.tensions_n, expected, rtol=0.01)
    stretch = expected / PAYLOAD.cable_stiffness_n_m
    assert fleet.body.position_ned_m[2] == pytest.approx(
        height + depth + stretch / cos_angle, abs=2e-4
    )
    np.testing.assert_allclose(fleet.body.position_ned_m[:2], 0.0, atol=1e-9)
    # Each vehicle feels its cable: inward and down, the payload's weight in all.
    forces = np.array(
        [v.plant.param_vector[dyn.P_EXT_FORCE : dyn.P_EXT_FORCE + 3] for v in fleet.vehicles]
    )
    assert forces[:, 2].sum() == pytest.approx(PAYLOAD.mass_kg * GRAVITY_M_S2, rel=0.01)
    np.testing.assert_allclose(forces[:, :2].sum(axis=0), 0.0, atol=1e-6)
    for force, vehicle_position in zip(forces, ring, strict=True):
        inward = -vehicle_position[:2] / radius
        assert force[:2] @ inward > 0.0


def test_slack_cables_do_not_push() -> None:
    # Payload 0.5 m below the vehicle on a 1.2 m cable: slack, so it falls freely.
    fleet = held_fleet(np.array([[0.0, 0.0, -5.0]]), (0.0, 0.0, -4.5))
    fleet.advance(300)
    fallen = fleet.body.position_ned_m[2] - (-4.5)
    t = 0.3
    assert fallen == pytest.approx(0.5 * GRAVITY_M_S2 * t * t, rel=0.01)
    assert fleet.body.tensions_n[0] == 0.0
    np.testing.assert_allclose(
        fleet.vehicles[0].plant.param_vector[dyn.P_EXT_FORCE : dyn.P_EXT_FORCE + 3], 0.0
    )


def test_one_cable_swings_like_a_pendulum() -> None:
    length = PAYLOAD.cable_length_m
    angle = math.radians(3.0)
    top = np.array([[0.0, 0.0, -5.0]])
    fleet = held_fleet(top, (length * math.sin(angle), 0.0, -5.0 + length * math.cos(angle)))
    north = []
    for _ in range(8000):
        fleet.advance(1)
        north.append(fleet.body.position_ned_m[0])
    north_arr = np.array(north)
    crossings = np.where((north_arr[:-1] > 0) & (north_arr[1:] <= 0))[0]
    period = float(np.mean(np.diff(crossings))) * 1e-3
    expected = 2 * math.pi * math.sqrt(length / GRAVITY_M_S2) * (1 + angle**2 / 16)
    assert period == pytest.approx(expected, rel=0.005)


def test_four_vehicles_lift_the_payload_in_closed_loop() -> None:
    ring = ring_positions_ned_m(4, 0.85)
    fleet = PayloadFleet.create(hummingbird, PAYLOAD, ring)
    assert fleet.body.position_ned_m[2] == 0.0  # on the ground below the ring
    altitude = 2.0
    for _ in range(int(15.0 / 0.02)):
        for i, vehicle in enumerate(fleet.vehicles):
            target = (ring[i] + (0.0, 0.0, -altitude))[None, :]
            vehicle.set_setpoint(trajectory_setpoints(target)[0])
        fleet.advance(20)
    tensions = fleet.body.tensions_n
    assert np.all(tensions > 0.0)
    np.testing.assert_allclose(tensions, tensions.mean(), rtol=0.02)  # symmetric
    assert fleet.body.position_ned_m[2] < -0.8  # lifted clear of the ground
    np.testing.assert_allclose(fleet.body.position_ned_m[:2], 0.0, atol=0.01)
    for vehicle in fleet.vehicles:
        assert vehicle.plant.state_vector[dyn.PZ] == pytest.approx(-altitude, abs=0.05)
    assert math.degrees(fleet.swing_angle_rad()) < 0.5
    # Each vehicle's load sensor sees its cable taut, pointing down and inward.
    samples = fleet.cable_samples()
    for sample, vehicle in zip(samples, fleet.vehicles, strict=True):
        assert sample.taut
        assert sample.payload_position_ned_m == pytest.approx(tuple(fleet.body.position_ned_m))
        assert vehicle.cable_sample is sample


def test_fleet_refuses_vehicles_with_their_own_slung_load() -> None:
    vehicle = SimulatedVehicle(hummingbird, SlungLoad(0.1, 0.6))
    with pytest.raises(ValueError, match="slung load"):
        PayloadFleet([vehicle], PAYLOAD)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"mass_kg": 0.0}, "mass_kg"),
        ({"cable_length_m": math.nan}, "cable_length_m"),
        ({"cable_stiffness_n_m": 1.0}, "cable_stiffness_n_m"),
    ],
)
def test_bad_payload_parameters_name_the_field(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        SharedPayload(**kwargs)


def test_world_config_checks_the_payload_geometry() -> None:
    from sim_link.physics.params import LoadKind

    with pytest.raises(ValueError, match="load none"):
        WorldConfig(vehicles=4, shared_payload=PAYLOAD, load=LoadKind.SLUNG)
    with pytest.raises(ValueError, match="payload_ring_radius_m"):
        WorldConfig(
            vehicles=4,
            shared_payload=SharedPayload(cable_length_m=0.6),
            load=LoadKind.NONE,
        )


def test_planning_plant_starts_from_a_settled_formation() -> None:
    from groundstation.planning.cubic import cubic_chain
    from groundstation.planning.payload_plant import SharedPayloadPlant

    plant = SharedPayloadPlant(vehicles=3)
    start = np.array([0.0, 0.0, -1.5])
    fleet = plant.settled(start.tolist())
    attach, _ = fleet.attachment_points()
    np.testing.assert_allclose(attach.mean(axis=0), start, atol=0.02)
    np.testing.assert_allclose(fleet.body.position_ned_m[:2], start[:2], atol=1e-3)
    assert math.degrees(fleet.swing_angle_rad()) < 0.05
    # Hovering in place, nothing swings; a cubic move leaves the payload swinging.
    still, moved = plant.evaluate(
        [
            cubic_chain(start, start[None, :] + 1e-9, 4.0),
            cubic_chain(start, np.array([[2.0, 0.0, -1.5]]), 4.0),
        ],
        hold_s=5.0,
    )
    assert np.degrees(np.abs(still.load_angles_rad)).max() < 0.05
    assert np.degrees(np.abs(moved.load_angles_rad)).max() > 0.5
    assert plant.rollouts == 2

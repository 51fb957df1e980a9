"""sim_link as PX4's simulator: the sensor models, the thrust curve, and the lockstep protocol
seen by a client on a real TCP socket in PX4's place (real PX4 flies it in
tests/integration/test_px4_hil.py)."""

from __future__ import annotations

import math
import os
import re
import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

from sim_link.hil import (
    MAG_INCLINATION_DEG,
    MAG_STRENGTH_GAUSS,
    HilConfig,
    HilWorld,
    SensorNoise,
    earth_field_ned_gauss,
    pressure_hpa,
    rotor_speed_command,
)
from sim_link.physics.params import REFERENCE_SLUNG_LOAD, LoadKind, hummingbird
from sim_link.px4_airframe import airframe_parameters, hover_thrust
from tests.helpers import wait_until

ROOT = Path(__file__).resolve().parents[2]


def test_the_thrust_curve_maps_outputs_to_rotor_speeds_and_stops_bad_ones() -> None:
    w_max = hummingbird.rotor_speed_max_rad_s
    speeds = rotor_speed_command([0.0, 0.5, 1.0, 0.25, 0.9, 0.9], w_max)
    np.testing.assert_allclose(speeds, [0.0, 0.5 * w_max, w_max, 0.25 * w_max])
    clipped = rotor_speed_command([-0.2, 1.7, math.nan, math.inf], w_max)
    np.testing.assert_allclose(clipped, [0.0, w_max, 0.0, 0.0])


def test_hover_output_carries_vehicle_and_load() -> None:
    """PX4's hover thrust (thrust fraction) commands the rotor speed that carries the mass."""
    fraction = hover_thrust(hummingbird, REFERENCE_SLUNG_LOAD)
    u = math.sqrt(fraction)  # THR_MDL_FAC = 1: thrust fraction = u^2
    (w, *_) = rotor_speed_command([u] * 4, hummingbird.rotor_speed_max_rad_s)
    thrust = 4 * hummingbird.thrust_coefficient_n_s2 * w**2
    assert thrust == pytest.approx((0.5 + 0.1) * 9.80665, rel=1e-3)


def test_atmosphere_and_field_match_their_references() -> None:
    pressure, temperature = pressure_hpa(0.0)
    assert pressure == pytest.approx(1013.25) and temperature == pytest.approx(15.0)
    # ISA at 1000 m: 898.75 hPa, 8.5 C.
    pressure, temperature = pressure_hpa(1000.0)
    assert pressure == pytest.approx(898.75, abs=0.05) and temperature == pytest.approx(8.5)
    field = earth_field_ned_gauss()
    assert np.linalg.norm(field) == pytest.approx(MAG_STRENGTH_GAUSS)
    dip = math.degrees(math.atan2(field[2], math.hypot(field[0], field[1])))
    assert dip == pytest.approx(MAG_INCLINATION_DEG)


def test_bad_settings_name_the_field() -> None:
    with pytest.raises(ValueError, match="gyro_rad_s"):
        SensorNoise(gyro_rad_s=-1.0)
    with pytest.raises(ValueError, match="sensor noise scale"):
        SensorNoise().scaled(math.nan)
    with pytest.raises(ValueError, match=r"vehicles must be 1\.\.10"):
        HilConfig(vehicles=11)
    with pytest.raises(ValueError, match="hil_port_base"):
        HilConfig(hil_port_base=0)


def test_every_airframe_parameter_is_documented_with_its_value() -> None:
    page = (ROOT / "docs" / "px4-hil.md").read_text()
    rows = dict(re.findall(r"^\| `([A-Z0-9_]+)` \| ([^|]+) \|", page, re.MULTILINE))
    for parameter in airframe_parameters(hummingbird, REFERENCE_SLUNG_LOAD):
        name = re.sub(r"CA_ROTOR[123]_", "CA_ROTOR0_", parameter.name)
        assert name in rows, parameter.name
        if name == parameter.name:
            assert rows[name].strip() == parameter.env_value(), parameter.name


@contextmanager
def _world(**overrides: Any) -> Iterator[tuple[HilWorld, socket.socket, socket.socket]]:
    """A HIL world on free ports with a client in PX4's place and a UDP socket in the vehicle
    process's place (where the load goes)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        tcp_port = probe.getsockname()[1]
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    config = HilConfig(
        hil_port_base=tcp_port,
        load_port_base=vehicle.getsockname()[1],
        **overrides,
    )
    stop = threading.Event()
    with HilWorld(config) as world:
        thread = threading.Thread(target=world.run, args=(stop,), daemon=True)
        thread.start()
        client = socket.create_connection(("127.0.0.1", tcp_port), timeout=5.0)
        try:
            yield world, client, vehicle
        finally:
            stop.set()
            thread.join(timeout=10.0)
            client.close()
            vehicle.close()


def _read(client: socket.socket, parser: mavlink.MAVLink, seconds: float) -> list[Any]:
    messages: list[Any] = []  # pymavlink messages
    client.settimeout(0.05)
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            data = client.recv(65536)
        except TimeoutError:
            continue
        messages += parser.parse_buffer(data) or []
    return messages


def _answer(client: socket.socket, usec: int, controls: list[float]) -> None:
    encoder = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    message = mavlink.MAVLink_hil_actuator_controls_message(
        usec, controls + [0.0] * (16 - len(controls)), mavlink.MAV_MODE_FLAG_SAFETY_ARMED, 1
    )
    client.sendall(message.pack(encoder))


def test_sensors_stream_at_250_hz_until_px4_answers_then_time_waits_for_it() -> None:
    with _world(lockstep_timeout_s=5.0) as (world, client, _vehicle):
        parser = mavlink.MAVLink(None)
        before = _read(client, parser, 1.0)
        sensors = [m for m in before if m.get_type() == "HIL_SENSOR"]
        # Free-running before PX4 answers: one sample per 4 ms of simulated time, never
        # faster than real time (slower only if this machine cannot keep up).
        assert 50 <= len(sensors) <= 275, len(sensors)
        assert {m.get_type() for m in before} >= {"HIL_SENSOR", "HIL_GPS", "HIL_STATE_QUATERNION"}
        stamps = np.diff([m.time_usec for m in sensors])
        assert np.all(stamps == 4000), set(stamps.tolist())
        # At rest on the ground: the accelerometer reads -g along body z, the gyro ~0.
        last = sensors[-1]
        assert last.zacc == pytest.approx(-9.80665, abs=0.15)
        assert abs(last.xgyro) < 0.02 and abs(last.zgyro) < 0.02
        # One answer: from now on each sample waits for the next answer.
        _answer(client, last.time_usec, [0.0] * 4)
        _read(client, parser, 0.2)
        held = world.t_s
        stalled = _read(client, parser, 1.0)
        assert world.t_s - held <= 0.0041, (held, world.t_s)  # at most the sample answered
        assert len([m for m in stalled if m.get_type() == "HIL_SENSOR"]) <= 1
        # Answering every sample moves time again, one tick per answer.
        for _ in range(50):
            _answer(client, 0, [0.0] * 4)
            _read(client, parser, 0.01)
        assert world.t_s - held == pytest.approx(50 * 0.004, abs=0.0081)
        assert world.instances[0].stats.actuator_messages == 51


def test_motor_outputs_lift_the_plant_and_the_load_goes_to_the_vehicle_port() -> None:
    with _world(lockstep_timeout_s=5.0) as (world, client, vehicle):
        parser = mavlink.MAVLink(None)
        full = [0.6] * 4  # thrust 0.36 of 50 N: about 3x the weight
        deadline = time.monotonic() + 5.0
        while world.t_s < 1.0 and time.monotonic() < deadline:
            _answer(client, 0, full)
            _read(client, parser, 0.004)
        assert world.instances[0].plant.state.position_ned_m[2] < -0.5  # it climbed
        vehicle.settimeout(1.0)
        load_parser = mavlink.MAVLink(None)
        (message, *_) = load_parser.parse_buffer(vehicle.recv(65536))
        assert message.get_type() == "DEBUG_FLOAT_ARRAY" and message.name == "LOAD"
        assert message.get_srcSystem() == 1 and message.get_srcComponent() == 197
        assert message.data[11] == pytest.approx(0.6) and message.data[12] == pytest.approx(0.1)
        # A non-finite output is counted and stops that motor; nothing crashes.
        _answer(client, 0, [math.nan, 0.5, 0.5, 0.5])
        client.sendall(b"\xfd\x09" + bytes(range(40)))  # a frame with a wrong checksum
        _read(client, parser, 0.3)
        stats = world.instances[0].stats
        assert stats.nonfinite_controls == 1 and stats.bad_packets >= 1
        w_half = 0.5 * hummingbird.rotor_speed_max_rad_s
        np.testing.assert_allclose(world.instances[0].rotor_command_rad_s, [0.0] + [w_half] * 3)


def test_a_px4_that_restarts_connects_again_and_gets_samples() -> None:
    with _world(lockstep_timeout_s=5.0) as (world, client, _vehicle):
        _answer(client, 0, [0.0] * 4)  # in lockstep
        _read(client, mavlink.MAVLink(None), 0.2)
        client.close()  # PX4 stopped
        assert wait_until(lambda: world.instances[0].stats.disconnects == 1, 5.0)
        port = world.instances[0].server.getsockname()[1]
        again = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        try:
            messages = _read(again, mavlink.MAVLink(None), 0.5)
            assert len([m for m in messages if m.get_type() == "HIL_SENSOR"]) >= 25
            assert world.instances[0].stats.connects == 2
        finally:
            again.close()


def test_a_vehicle_without_load_sends_no_load_message() -> None:
    with _world(load=LoadKind.NONE) as (_, client, vehicle):
        _read(client, mavlink.MAVLink(None), 0.5)
        vehicle.settimeout(0.3)
        with pytest.raises(TimeoutError):
            vehicle.recv(65536)


def test_a_shared_payload_fleet_flies_on_outside_rotor_commands() -> None:
    """With PX4 flying (``advance_motors``), the vehicles' own laws never touch the rotors:
    four vehicles at 1.5x their hover thrust lift off the ring, and the payload, on its
    cables, leaves the ground after them."""
    from sim_link.hil import make_vehicles
    from sim_link.physics.shared_payload import SharedPayload

    config = HilConfig(vehicles=4, load=LoadKind.NONE, shared_payload=SharedPayload(0.2, 1.2))
    vehicles = make_vehicles(config)
    from sim_link.autopilot.payload_fleet import PayloadFleet

    assert config.shared_payload is not None
    fleet = PayloadFleet(vehicles, config.shared_payload)
    share_kg = 0.5 + 0.2 / 4
    hover = math.sqrt(share_kg * 9.80665 / (4 * hummingbird.thrust_coefficient_n_s2))
    commands = np.full((4, 4), 1.5 * hover)
    for _ in range(500):  # 2 s
        fleet.advance_motors(commands, 4)
    for vehicle in vehicles:
        np.testing.assert_allclose(vehicle.plant.state.rotor_speeds_rad_s, commands[0], rtol=1e-3)
        assert vehicle.plant.state.position_ned_m[2] < -1.0
    assert fleet.body.position_ned_m[2] < -0.05  # lifted by the cables
    with pytest.raises(ValueError, match=r"\(4, 4\) finite"):
        fleet.advance_motors(np.full((4, 4), math.nan), 1)

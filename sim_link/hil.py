"""sim_link as PX4's simulator: the plant behind PX4's simulator_mavlink (HIL) interface.

This is the interface jMAVSim and Gazebo Classic use (``PX4_SIM_MODEL=none_iris``): PX4
instance i connects as a TCP client to 127.0.0.1:4560+i. For every plant tick of
``sensor_period_s`` (4 ms, PX4's IMU_INTEG_RATE 250 Hz) the simulator sends

- HIL_SENSOR: accelerometer, gyroscope (every tick), magnetometer (every other tick) and
  barometer (every fifth), each with the noise and bias model of ``SensorNoise``;
- HIL_GPS at 10 Hz and HIL_STATE_QUATERNION (ground truth, for PX4's logs) at 50 Hz;

and steps the plant on the HIL_ACTUATOR_CONTROLS PX4 answers with (``controls[0:4]``, the
four motor outputs in [0, 1]; ``rotor_speed_command`` is the thrust curve). Lockstep: once
PX4 has answered a first time, simulated time advances only when every connected instance has
answered the latest sensor sample, so a slow machine slows the flight but does not change it.
PX4's clock is the simulator's (HIL_SENSOR ``time_usec`` sets it).

The load reaches the vehicle process as it would on hardware: a motion-capture-like source
(component ``LOAD_COMPONENT_ID`` of the vehicle's system id) sends the LOAD message
(DEBUG_FLOAT_ARRAY, ``mavlink_endpoint.LOAD_FIELDS``) at 50 Hz straight to the vehicle
process's MAVLink port (UDP 14540+i, where the vehicle listens for PX4 too), not through PX4.
"""

from __future__ import annotations

import contextlib
import math
import os
import selectors
import signal
import socket
import sys
import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink

from sim_link.autopilot.payload_fleet import PayloadFleet
from sim_link.autopilot.vehicle_sim import SimulatedVehicle
from sim_link.mavlink_endpoint import (
    LOAD_ARRAY_ID,
    LOAD_ARRAY_NAME,
    LOAD_COMPONENT_ID,
    Home,
    load_fields,
    load_source_heartbeat,
)
from sim_link.physics import dynamics as dyn
from sim_link.physics.params import FixedLoad, Load, LoadKind, SlungLoad, preset
from sim_link.physics.shared_payload import SharedPayload, ring_positions_ned_m

MAX_INSTANCES = 10  # PX4 SITL's -i 0..9 keep distinct offboard ports (14540+i)

# Earth's field where the default home is (47.3977 N, 8.5456 E), from the World Magnetic
# Model table PX4 ships (src/lib/world_magnetic_model): declination 3.41 deg east,
# inclination 63.16 deg down, 0.4824 gauss. The airframe sets EKF2_MAG_DECL to the same
# declination (and EKF2_DECL_TYPE 0), so the heading is right at any home.
MAG_DECLINATION_DEG = 3.41
MAG_INCLINATION_DEG = 63.16
MAG_STRENGTH_GAUSS = 0.4824

# HIL_SENSOR fields_updated bits, as PX4's simulator_mavlink reads them.
_ACCEL_BITS = 0b111
_GYRO_BITS = 0b111 << 3
_MAG_BITS = 0b111 << 6
_BARO_BITS = (1 << 9) | (1 << 11) | (1 << 12)  # abs pressure, pressure altitude, temperature

_GPS_PERIOD_TICKS = 25  # 10 Hz at 250 Hz
_STATE_PERIOD_TICKS = 5  # 50 Hz
_LOAD_PERIOD_TICKS = 5  # 50 Hz
_MAG_PERIOD_TICKS = 2  # 125 Hz
_HEARTBEAT_PERIOD_TICKS = 250  # 1 Hz, the load source's
_BARO_PERIOD_TICKS = 5  # 50 Hz


@dataclass(frozen=True)
class SensorNoise:
    """Noise (standard deviation per sample) and bias (standard deviation of a constant drawn
    once per run) of the simulated sensors. The defaults are those of a good small-drone IMU,
    barometer and GNSS receiver sampled at the rates above; ``scaled(0)`` gives ideal sensors.
    """

    accel_m_s2: float = 0.02  # white noise per 4 ms sample (~0.0013 m/s^2/sqrt(Hz))
    accel_bias_m_s2: float = 0.02
    gyro_rad_s: float = 0.002  # ~0.11 deg/s per sample
    gyro_bias_rad_s: float = 0.001
    mag_gauss: float = 0.002
    baro_hpa: float = 0.012  # ~0.1 m of altitude
    gps_horizontal_m: float = 0.02
    gps_vertical_m: float = 0.04
    gps_velocity_m_s: float = 0.02

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"sensor noise {name} must be finite and >= 0, got {value!r}")

    def scaled(self, factor: float) -> SensorNoise:
        if not (math.isfinite(factor) and 0.0 <= factor <= 100.0):
            raise ValueError(f"sensor noise scale must be in [0, 100], got {factor!r}")
        return SensorNoise(**{name: value * factor for name, value in vars(self).items()})


def rotor_speed_command(controls: Sequence[float], rotor_speed_max_rad_s: float) -> np.ndarray:
    """The thrust curve: motor output u in [0, 1] commands rotor speed u * w_max (the motor's
    first-order lag is in the plant). Thrust k_T w^2 then grows with u^2, which is what PX4's
    THR_MDL_FAC = 1 linearizes. Non-finite outputs command zero (the motor stops)."""
    u = np.asarray(controls[:4], dtype=float)
    u = np.where(np.isfinite(u), np.clip(u, 0.0, 1.0), 0.0)
    return u * rotor_speed_max_rad_s


def earth_field_ned_gauss() -> np.ndarray:
    declination = math.radians(MAG_DECLINATION_DEG)
    inclination = math.radians(MAG_INCLINATION_DEG)
    horizontal = MAG_STRENGTH_GAUSS * math.cos(inclination)
    return np.array(
        [
            horizontal * math.cos(declination),
            horizontal * math.sin(declination),
            MAG_STRENGTH_GAUSS * math.sin(inclination),
        ]
    )


def pressure_hpa(altitude_amsl_m: float) -> tuple[float, float]:
    """International Standard Atmosphere (troposphere): (static pressure hPa, temperature C)."""
    temperature_k = 288.15 - 0.0065 * altitude_amsl_m
    pressure = 1013.25 * (temperature_k / 288.15) ** 5.2559
    return pressure, temperature_k - 273.15


@dataclass(frozen=True)
class HilConfig:
    """Everything ``python -m sim_link --hil`` can be told."""

    vehicles: int = 1
    speed: float = 1.0  # at most this many simulated seconds per wall second
    preset: str = "hummingbird"
    load: LoadKind = LoadKind.SLUNG
    load_mass_kg: float = 0.1
    cable_length_m: float = 0.6
    fixed_load_position_frd_m: tuple[float, float, float] = (0.0, 0.0, 0.05)
    home: Home = field(default_factory=Home)
    spacing_m: float = 2.0
    dt_s: float = 0.001
    sensor_period_s: float = 0.004
    hil_host: str = "127.0.0.1"
    hil_port_base: int = 4560
    system_id_base: int = 1  # MAVLink system id of the first PX4 (PX4 SITL: instance + 1)
    load_host: str = "127.0.0.1"
    load_port_base: int = 14540  # the vehicle process's MAVLink port for instance 0
    noise: SensorNoise = field(default_factory=SensorNoise)
    seed: int = 0
    duration_s: float | None = None
    lockstep_timeout_s: float = 2.0  # wall time to wait for an answer before going on
    # One payload carried by every vehicle on its own cable (load must then be NONE); the
    # vehicles start on a ring of this radius around home, the payload on the ground below.
    shared_payload: SharedPayload | None = None
    payload_ring_radius_m: float = 0.85

    def __post_init__(self) -> None:
        if not 1 <= self.vehicles <= MAX_INSTANCES:
            raise ValueError(f"vehicles must be 1..{MAX_INSTANCES} with --hil, got {self.vehicles}")
        if not (math.isfinite(self.speed) and 0.05 <= self.speed <= 50.0):
            raise ValueError(f"speed must be in [0.05, 50], got {self.speed}")
        preset(self.preset)
        if not isinstance(self.load, LoadKind):
            raise ValueError(f"load must be one of none, fixed, slung; got {self.load!r}")
        steps = self.sensor_period_s / self.dt_s
        if abs(steps - round(steps)) > 1e-9 or round(steps) < 1:
            raise ValueError(
                f"sensor_period_s ({self.sensor_period_s}) must be a whole multiple of dt_s "
                f"({self.dt_s})"
            )
        if not 0 <= self.seed < 2**63:
            raise ValueError(f"seed must be a whole number >= 0, got {self.seed}")
        if not 1 <= self.system_id_base <= 255 - self.vehicles:
            raise ValueError(
                f"system_id_base must be in 1..{255 - self.vehicles}, got {self.system_id_base}"
            )
        for name in ("hil_port_base", "load_port_base"):
            base = getattr(self, name)
            if not 1 <= base <= 65535 - self.vehicles:
                raise ValueError(f"{name} must be in 1..{65535 - self.vehicles}, got {base}")
        if not (math.isfinite(self.spacing_m) and self.spacing_m >= 0.0):
            raise ValueError(f"spacing_m must be >= 0, got {self.spacing_m}")
        if self.duration_s is not None and not (
            math.isfinite(self.duration_s) and self.duration_s > 0
        ):
            raise ValueError(f"duration_s must be > 0, got {self.duration_s}")
        if not (math.isfinite(self.lockstep_timeout_s) and self.lockstep_timeout_s > 0):
            raise ValueError(f"lockstep_timeout_s must be > 0, got {self.lockstep_timeout_s}")
        self.make_load()
        if self.shared_payload is not None and self.load != LoadKind.NONE:
            raise ValueError("a shared payload replaces the vehicles' own loads: use load none")
        radius = self.payload_ring_radius_m
        if not (math.isfinite(radius) and 0.3 <= radius <= 10.0):
            raise ValueError(f"payload_ring_radius_m must be in [0.3, 10], got {radius}")

    def start_positions_ned_m(self) -> np.ndarray:
        """Where each vehicle starts: on the payload's ring, or ``spacing_m`` apart east."""
        if self.shared_payload is not None:
            return ring_positions_ned_m(self.vehicles, self.payload_ring_radius_m)
        return np.array([(0.0, self.spacing_m * i, 0.0) for i in range(self.vehicles)])

    def make_load(self) -> Load | None:
        if self.load == LoadKind.SLUNG:
            return SlungLoad(self.load_mass_kg, self.cable_length_m)
        if self.load == LoadKind.FIXED:
            return FixedLoad(self.load_mass_kg, self.fixed_load_position_frd_m)
        return None


@dataclass
class HilStats:
    sensor_messages: int = 0
    gps_messages: int = 0
    actuator_messages: int = 0
    load_messages: int = 0
    bad_packets: int = 0
    nonfinite_controls: int = 0
    lockstep_timeouts: int = 0
    connects: int = 0
    disconnects: int = 0


class HilInstance:
    """One PX4 instance's simulator link and the vehicle it flies."""

    def __init__(self, index: int, config: HilConfig, vehicle: SimulatedVehicle) -> None:
        self.index = index
        self.system_id = config.system_id_base + index  # the PX4 it serves (the load's too)
        self.config = config
        self.vehicle = vehicle  # its law never runs: PX4 flies it
        self.plant = vehicle.plant
        self.rotor_speed_max_rad_s = self.plant.params.rotor_speed_max_rad_s
        self.rotor_command_rad_s = np.zeros(4)
        self.rng = np.random.default_rng([config.seed, index])
        noise = config.noise
        self.accel_bias = self.rng.normal(0.0, noise.accel_bias_m_s2, 3)
        self.gyro_bias = self.rng.normal(0.0, noise.gyro_bias_rad_s, 3)
        self.stats = HilStats()
        self.server = socket.create_server((config.hil_host, config.hil_port_base + index))
        self.server.setblocking(False)
        self.conn: socket.socket | None = None
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.encoder = mavlink.MAVLink(None, srcSystem=1, srcComponent=51)  # the simulator
        self.load_encoder = mavlink.MAVLink(
            None, srcSystem=self.system_id, srcComponent=LOAD_COMPONENT_ID
        )
        self.load_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.load_sock.bind((config.load_host, 0))
        self.load_sock.setblocking(False)
        self.load_remote = (config.load_host, config.load_port_base + index)
        self.lockstep = False  # True once PX4 has answered a sensor sample
        self.answered = True
        self._sent_perf_s = math.nan  # when the latest sensor sample went out
        # Lockstep round trips: sensor sample out to PX4's motor outputs back, s.
        self.round_trips_s: deque[float] = deque(maxlen=100_000)
        self.armed = False
        self.previous_velocity = np.array(self.plant.state_vector[dyn.VX : dyn.VX + 3])
        self._field_ned = earth_field_ned_gauss()

    def close(self) -> None:
        for sock in (self.conn, self.server, self.load_sock):
            if sock is not None:
                sock.close()
        self.conn = None

    # --- the TCP link --------------------------------------------------------------------------

    def accept(self) -> None:
        try:
            conn, _ = self.server.accept()
        except BlockingIOError:
            return
        if self.conn is not None:
            conn.close()  # one PX4 per port
            return
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.setblocking(False)
        self.conn = conn
        self.lockstep = False
        self.answered = True
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.stats.connects += 1

    def receive(self) -> None:
        """Read what PX4 sent; an actuator message sets the rotor commands."""
        assert self.conn is not None
        try:
            data = self.conn.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._disconnect()
            return
        for message in self.parser.parse_buffer(data) or []:
            if message.get_type() == "BAD_DATA":
                self.stats.bad_packets += 1
            elif message.get_type() == "HIL_ACTUATOR_CONTROLS":
                self._on_actuators(message)

    def _on_actuators(self, message: mavlink.MAVLink_hil_actuator_controls_message) -> None:
        controls = list(message.controls)
        if not all(math.isfinite(v) for v in controls[:4]):
            self.stats.nonfinite_controls += 1
        self.armed = bool(message.mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        self.rotor_command_rad_s = rotor_speed_command(controls, self.rotor_speed_max_rad_s)
        self.stats.actuator_messages += 1
        if not self.answered and math.isfinite(self._sent_perf_s):
            self.round_trips_s.append(time.perf_counter() - self._sent_perf_s)
        self.lockstep = True
        self.answered = True

    def _disconnect(self) -> None:
        if self.conn is not None:
            self.conn.close()
        self.conn = None
        self.lockstep = False
        self.answered = True
        self.rotor_command_rad_s[:] = 0.0
        self.stats.disconnects += 1

    def _send(self, message: mavlink.MAVLink_message) -> None:
        if self.conn is None:
            return
        try:
            self.conn.sendall(message.pack(self.encoder))
        except OSError:
            self._disconnect()

    # --- the plant -----------------------------------------------------------------------------

    def advance(self, steps: int) -> None:
        for _ in range(steps):
            self.plant.step_motors(self.rotor_command_rad_s)

    def send_sensors(self, tick: int, t_s: float) -> None:
        """The sensor messages due at this tick (sampled from the plant state at ``t_s``)."""
        if self.conn is None:
            return
        x = self.plant.state_vector
        noise = self.config.noise
        velocity = x[dyn.VX : dyn.VX + 3]
        acceleration = (velocity - self.previous_velocity) / self.config.sensor_period_s
        self.previous_velocity = velocity.copy()
        rotation = np.empty((3, 3))
        dyn.rotation_matrix(x[dyn.QW : dyn.QW + 4], rotation)
        gravity = np.array([0.0, 0.0, float(self.plant.param_vector[dyn.P_GRAVITY])])
        specific_force = rotation.T @ (acceleration - gravity)
        accel = specific_force + self.accel_bias + self.rng.normal(0.0, noise.accel_m_s2, 3)
        gyro = x[dyn.WX : dyn.WX + 3] + self.gyro_bias + self.rng.normal(0.0, noise.gyro_rad_s, 3)
        mag = rotation.T @ self._field_ned + self.rng.normal(0.0, noise.mag_gauss, 3)
        home = self.config.home
        altitude = home.altitude_m - float(x[dyn.PZ])
        pressure, temperature = pressure_hpa(altitude)
        pressure += float(self.rng.normal(0.0, noise.baro_hpa))
        fields = _ACCEL_BITS | _GYRO_BITS
        if tick % _MAG_PERIOD_TICKS == 0:
            fields |= _MAG_BITS
        if tick % _BARO_PERIOD_TICKS == 0:
            fields |= _BARO_BITS
        usec = round(t_s * 1e6)
        self._send(
            mavlink.MAVLink_hil_sensor_message(
                usec,
                *(float(v) for v in accel),
                *(float(v) for v in gyro),
                *(float(v) for v in mag),
                pressure,
                0.0,
                altitude,
                temperature,
                fields,
                0,
            )
        )
        self.stats.sensor_messages += 1
        if tick % _GPS_PERIOD_TICKS == 0:
            self._send_gps(usec, x)
        if tick % _STATE_PERIOD_TICKS == 0:
            self._send_state(usec, x, rotation, acceleration)
        self.answered = not self.lockstep
        self._sent_perf_s = time.perf_counter()

    def _send_gps(self, usec: int, x: np.ndarray) -> None:
        noise = self.config.noise
        position = x[dyn.PX : dyn.PX + 3] + self.rng.normal(
            0.0, [noise.gps_horizontal_m, noise.gps_horizontal_m, noise.gps_vertical_m]
        )
        velocity = x[dyn.VX : dyn.VX + 3] + self.rng.normal(0.0, noise.gps_velocity_m_s, 3)
        lat, lon, alt = self.config.home.to_global(*(float(v) for v in position))
        ground_speed = math.hypot(velocity[0], velocity[1])
        course = math.degrees(math.atan2(velocity[1], velocity[0])) % 360.0
        self._send(
            mavlink.MAVLink_hil_gps_message(
                usec,
                3,  # 3D fix
                round(lat * 1e7),
                round(lon * 1e7),
                round(alt * 1e3),
                max(1, round(100 * max(0.3, 3 * noise.gps_horizontal_m))),  # eph, cm
                max(1, round(100 * max(0.4, 3 * noise.gps_vertical_m))),  # epv, cm
                round(ground_speed * 100),
                round(velocity[0] * 100),
                round(velocity[1] * 100),
                round(velocity[2] * 100),
                round(course * 100) % 36000,
                12,
                0,
                0,
            )
        )
        self.stats.gps_messages += 1

    def _send_state(
        self, usec: int, x: np.ndarray, rotation: np.ndarray, acceleration: np.ndarray
    ) -> None:
        lat, lon, alt = self.config.home.to_global(*(float(v) for v in x[dyn.PX : dyn.PX + 3]))
        accel_body_mg = rotation.T @ acceleration / 9.80665 * 1000.0
        self._send(
            mavlink.MAVLink_hil_state_quaternion_message(
                usec,
                [float(v) for v in x[dyn.QW : dyn.QW + 4]],
                float(x[dyn.WX]),
                float(x[dyn.WY]),
                float(x[dyn.WZ]),
                round(lat * 1e7),
                round(lon * 1e7),
                round(alt * 1e3),
                *(round(float(v) * 100) for v in x[dyn.VX : dyn.VX + 3]),
                0,
                0,
                *(int(max(-32768, min(32767, round(float(v))))) for v in accel_body_mg),
            )
        )

    def plant_has_load(self) -> bool:
        return self.config.shared_payload is not None or (
            self.plant.param_vector[dyn.P_LOAD_MASS] > 0.0
        )

    def send_load(self, t_wall_s: float) -> None:
        """The load, as a motion-capture system reports it to the vehicle process."""
        data = load_fields(self.plant, self.vehicle.cable_sample, self.config.shared_payload)
        if data is None:
            return
        message = mavlink.MAVLink_debug_float_array_message(
            time_usec=int(t_wall_s * 1e6),
            name=LOAD_ARRAY_NAME,
            array_id=LOAD_ARRAY_ID,
            data=data,
        )
        self._send_load_link(message)
        self.stats.load_messages += 1

    def send_load_heartbeat(self) -> None:
        self._send_load_link(load_source_heartbeat())

    def _send_load_link(self, message: mavlink.MAVLink_message) -> None:
        # Nobody listening yet is fine: a motion-capture stream is not acknowledged either.
        with contextlib.suppress(OSError):
            self.load_sock.sendto(message.pack(self.load_encoder), self.load_remote)

    def drain_load_socket(self) -> None:
        """The vehicle process answers every remote it hears from; what it sends here is
        not for the plant."""
        while True:
            try:
                self.load_sock.recv(65536)
            except (BlockingIOError, InterruptedError, ConnectionRefusedError):
                return
            except OSError:
                return


def make_vehicles(config: HilConfig) -> list[SimulatedVehicle]:
    """The plants, placed; a ``SimulatedVehicle`` each so a shared payload can couple them
    (``PayloadFleet``), though PX4, not their law, commands their rotors."""
    payload = config.shared_payload
    vehicles = []
    for start in config.start_positions_ned_m():
        vehicle = SimulatedVehicle(
            preset(config.preset),
            config.make_load(),
            dt_s=config.dt_s,
            carried_mass_kg=0.0 if payload is None else payload.mass_kg / config.vehicles,
        )
        vehicle.reset([float(v) for v in start])
        vehicles.append(vehicle)
    return vehicles


class HilWorld:
    """N plants, each flown by its own PX4 over the HIL interface, on one lockstep clock."""

    def __init__(self, config: HilConfig) -> None:
        self.config = config
        self.t_s = 0.0
        self.tick = 0
        self.instances: list[HilInstance] = []
        self._steps = round(config.sensor_period_s / config.dt_s)
        self.fleet: PayloadFleet | None = None
        try:
            vehicles = make_vehicles(config)
            if config.shared_payload is not None:
                self.fleet = PayloadFleet(vehicles, config.shared_payload)
            for i, vehicle in enumerate(vehicles):
                self.instances.append(HilInstance(i, config, vehicle))
        except BaseException:
            self.close()
            raise
        self._selector = selectors.DefaultSelector()
        for instance in self.instances:
            self._selector.register(instance.server, selectors.EVENT_READ, (instance, "accept"))
            self._selector.register(instance.load_sock, selectors.EVENT_READ, (instance, "load"))
        self._links: dict[int, socket.socket | None] = {}  # the PX4 link each index watches
        self.wall_elapsed_s = 0.0

    def __enter__(self) -> HilWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        selector = getattr(self, "_selector", None)
        if selector is not None:
            selector.close()
        for instance in self.instances:
            instance.close()

    def _watch_link(self, instance: HilInstance) -> None:
        """Keep the selector on the instance's current PX4 connection: a link closes on a
        failed send as well as on a read, and a PX4 that restarts connects anew."""
        previous = self._links.get(instance.index)
        if previous is instance.conn:
            return
        if previous is not None:
            with contextlib.suppress(KeyError, ValueError):
                self._selector.unregister(previous)
        if instance.conn is not None:
            self._selector.register(instance.conn, selectors.EVENT_READ, (instance, "px4"))
        self._links[instance.index] = instance.conn

    def _service(self, timeout_s: float) -> None:
        for key, _ in self._selector.select(max(0.0, timeout_s)):
            instance, role = key.data
            if role == "accept":
                instance.accept()
            elif role == "load":
                instance.drain_load_socket()
            else:
                instance.receive()
            self._watch_link(instance)

    def step(self, wall_start_s: float, stop: threading.Event) -> None:
        """One sensor tick: advance every plant on the motor outputs PX4 answered with, send
        the samples at the new time, then wait for every lockstepped PX4 to answer (and for
        the real-time pace, so the flight never runs faster than ``speed``)."""
        if self.fleet is not None:
            commands = np.stack([i.rotor_command_rad_s for i in self.instances])
            self.fleet.advance_motors(commands, self._steps)
            self.fleet.cable_samples()
        else:
            for instance in self.instances:
                instance.advance(self._steps)
        self.t_s += self.config.sensor_period_s
        self.tick += 1
        for instance in self.instances:
            instance.send_sensors(self.tick, self.t_s)
            self._watch_link(instance)
            if self.tick % _LOAD_PERIOD_TICKS == 0:
                instance.send_load(time.time())
            if self.tick % _HEARTBEAT_PERIOD_TICKS == 0 and instance.plant_has_load():
                instance.send_load_heartbeat()
        deadline = time.monotonic() + self.config.lockstep_timeout_s
        pace = wall_start_s + self.t_s / self.config.speed
        while not stop.is_set():
            now = time.monotonic()
            waiting = [i for i in self.instances if i.conn is not None and not i.answered]
            if not waiting and now >= pace:
                break
            if waiting and now >= deadline:
                for instance in waiting:
                    instance.stats.lockstep_timeouts += 1
                    instance.answered = True
                break
            self._service(min((deadline if waiting else pace) - now, 0.05))

    def run(self, stop: threading.Event) -> None:
        started = wall_start = time.monotonic()
        while not stop.is_set():
            if self.config.duration_s is not None and self.t_s >= self.config.duration_s:
                break
            self.step(wall_start, stop)
            self.wall_elapsed_s = time.monotonic() - started
            # Never sprint to catch up after waiting for PX4: the pace restarts from here.
            behind = time.monotonic() - (wall_start + self.t_s / self.config.speed)
            if behind > 0.02:
                wall_start += behind

    def stats(self) -> dict[str, object]:
        elapsed = self.t_s
        return {
            "t_s": round(self.t_s, 3),
            "real_time_factor": round(self.t_s / self.wall_elapsed_s, 3)
            if self.wall_elapsed_s > 0
            else 0.0,
            "vehicles": [
                {
                    "id": i.system_id,
                    "connected": i.conn is not None,
                    "armed": i.armed,
                    **vars(i.stats),
                    "sensor_rate_hz": round(i.stats.sensor_messages / elapsed, 1)
                    if elapsed > 0
                    else 0.0,
                }
                for i in self.instances
            ],
        }


def main(config: HilConfig) -> None:
    """Serve PX4's simulator links until SIGINT/SIGTERM (or ``config.duration_s``)."""
    stop = threading.Event()

    def request_stop(signum: int, _frame: object) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        print(
            "sim_link: preparing the plant (the first run compiles it)", file=sys.stderr, flush=True
        )
        started = time.monotonic()
        scratch = make_vehicles(config)  # compile before PX4 waits on the link
        if config.shared_payload is not None:
            fleet = PayloadFleet(scratch, config.shared_payload)
            fleet.advance_motors(np.zeros((config.vehicles, 4)), 1)
            fleet.cable_samples()
        else:
            scratch[0].plant.step_motors((0.0, 0.0, 0.0, 0.0))
        prepared_s = time.monotonic() - started
        with HilWorld(config) as world:
            ports = ", ".join(
                f"vehicle {i.system_id}: tcp {i.server.getsockname()[1]}, load to udp "
                f"{i.load_remote[1]}"
                for i in world.instances
            )
            print(
                f"sim_link: HIL for {config.vehicles} PX4 instance(s), load "
                f"{'shared payload' if config.shared_payload else config.load.value}, "
                f"speed at most x{config.speed}; {ports}; ready after {prepared_s:.1f} s",
                file=sys.stderr,
                flush=True,
            )
            world.run(stop)
            print(
                f"sim_link: stopped at t={world.t_s:.2f} s; {world.stats()}",
                file=sys.stderr,
                flush=True,
            )
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)

"""The vehicle process with real parts: python -m sim_link and python -m vehicle as separate
processes, real UDP MAVLink through MAVSDK, and a real Zenoh session on the ground side."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from groundstation.link import FleetLink, GroundZenohSettings
from tests.helpers import (
    SimLinkProcess,
    VehicleProcess,
    free_tcp_port,
    telemetry_at_rest,
    wait_until,
)
from vehicle.interface import (
    MAGIC,
    SCHEMA_VERSION,
    Command,
    CommandKind,
    CommandReply,
    Keys,
    MessageType,
    SampledTrajectory,
    VehicleMode,
)

pytestmark = [pytest.mark.integration]


class Stack:
    def __init__(self, sim: SimLinkProcess, vehicle: VehicleProcess, link: FleetLink) -> None:
        self.sim = sim
        self.vehicle = vehicle
        self.link = link

    def mode(self) -> VehicleMode | None:
        status = self.link.status(1)
        return status.mode if status else None

    def position(self) -> np.ndarray:
        record = self.link.latest(1)
        assert record is not None, "no telemetry"
        return np.array(record.telemetry.position_ned_m)

    def at_rest(self, timeout_s: float = 10.0) -> bool:
        return telemetry_at_rest(self.link, 1, timeout_s)

    def command(self, command: Command, timeout_s: float = 10.0) -> CommandReply:
        return self.link.send(1, command, timeout_s)

    def hover(self, altitude_m: float = 1.5) -> None:
        assert wait_until(lambda: self.mode() == VehicleMode.IDLE, 90), self.vehicle.output
        assert self.command(Command(CommandKind.ARM)).accepted
        reply = self.command(Command(CommandKind.TAKEOFF, altitude_m=altitude_m))
        assert reply.accepted, reply.reason
        assert wait_until(lambda: self.mode() == VehicleMode.HOVER, 30), self.link.status(1)
        assert self.at_rest(), "not at rest after the take-off"


@pytest.fixture
def stack_factory(
    sim_factory: Callable[..., SimLinkProcess],
) -> Iterator[Callable[..., Stack]]:
    started: list[tuple[VehicleProcess, FleetLink]] = []

    def start(*vehicle_args: str) -> Stack:
        sim = sim_factory()
        sim.wait_for_start()
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        link = FleetLink(Keys(), GroundZenohSettings(listen=(endpoint,)))
        vehicle = VehicleProcess(1, sim.ports.offboard_remote(0), endpoint, vehicle_args)
        started.append((vehicle, link))
        assert wait_until(lambda: 1 in link.alive_vehicles(), 30), vehicle.output
        return Stack(sim, vehicle, link)

    yield start
    for vehicle, link in started:
        code = vehicle.stop()
        link.close()
        assert code == 0, f"vehicle exited with {code}:\n{vehicle.output}"


def cubic_trajectory(
    start: np.ndarray,
    distance_m: float = 2.0,
    duration_s: float = 4.0,
    trajectory_id: str = "cubic",
) -> SampledTrajectory:
    t = np.linspace(0.0, duration_s, int(duration_s * 50) + 1)
    s = t / duration_s
    along = distance_m * (3 * s**2 - 2 * s**3)
    speed = distance_m * (6 * s - 6 * s**2) / duration_s
    accel = distance_m * (6 - 12 * s) / duration_s**2
    position = np.tile(start, (len(t), 1))
    position[:, 0] += along
    velocity = np.zeros_like(position)
    velocity[:, 0] = speed
    acceleration = np.zeros_like(position)
    acceleration[:, 0] = accel
    return SampledTrajectory(trajectory_id, t, position, velocity, acceleration)


@pytest.mark.timeout(180)
def test_flies_a_trajectory_within_px4_offboard_tolerance(
    stack_factory: Callable[..., Stack],
) -> None:
    stack = stack_factory()
    stack.hover(1.5)
    start = stack.position()
    assert abs(start[2] + 1.5) < 0.3
    trajectory = cubic_trajectory(start)
    reply = stack.command(Command(CommandKind.LOAD_TRAJECTORY, trajectory=trajectory))
    assert reply.accepted, reply.reason
    go = time.time() + 0.5
    reply = stack.command(
        Command(CommandKind.START_TRAJECTORY, trajectory_id="cubic", start_unix_s=go)
    )
    assert reply.accepted, reply.reason
    assert wait_until(lambda: stack.mode() == VehicleMode.TRACKING, 2)
    assert wait_until(lambda: stack.mode() == VehicleMode.HOVER, 10)
    end = trajectory.sample(trajectory.duration_s).position_ned_m
    # PX4's own offboard tests use 0.3 m at the end of a trajectory.
    assert np.linalg.norm(stack.position() - end) < 0.3
    records = [r for r in stack.link.history(1) if r.telemetry.sample_unix_s >= go]
    assert len(records) > 4 * 40  # ~50 Hz telemetry during the move
    swing = max(max(abs(a) for a in r.telemetry.load_angles_rad) for r in records)
    assert 0.005 < swing < math.radians(30)  # the load swings, and is reported
    assert all(r.telemetry.load_valid for r in records)
    assert stack.command(Command(CommandKind.LAND)).accepted
    assert wait_until(lambda: stack.mode() == VehicleMode.IDLE, 30)


def _raw_command(body: object) -> bytes:
    return MAGIC + bytes((SCHEMA_VERSION, int(MessageType.COMMAND))) + json.dumps(body).encode()


@pytest.mark.timeout(180)
def test_rejects_malformed_and_out_of_range_input_with_reasons(
    stack_factory: Callable[..., Stack],
) -> None:
    stack = stack_factory("--max-speed-m-s", "2.0")
    stack.hover(1.5)
    before = stack.position()
    t = [0.0, 1.0, 2.0]
    cases: list[tuple[bytes, str]] = [
        (b"garbage", "malformed command"),
        (MAGIC + bytes((99, 3)) + b"{}", "schema 99 unsupported"),
        (_raw_command({"kind": "fly_to_the_moon"}), "command.kind"),
        (_raw_command({"kind": "takeoff", "altitude_m": 500}), "altitude_m"),
        (
            MAGIC + bytes((SCHEMA_VERSION, 3)) + b'{"kind": "load_trajectory", "trajectory": '
            b'{"kind": "sampled", "id": "n", "t_s": [0, 1], "position_ned_m": [[0,0,-1.5],'
            b"[NaN,0,-1.5]]}}",
            "non-finite",
        ),
        (
            _raw_command(
                {
                    "kind": "load_trajectory",
                    "trajectory": {
                        "kind": "sampled",
                        "id": "back",
                        "t_s": [0.0, 2.0, 1.0],
                        "position_ned_m": [list(before)] * 3,
                    },
                }
            ),
            "time must increase",
        ),
        (
            _raw_command(
                {
                    "kind": "load_trajectory",
                    "trajectory": {
                        "kind": "sampled",
                        "id": "fast",
                        "t_s": t,
                        "position_ned_m": [
                            list(before),
                            list(before + [3.0, 0, 0]),
                            list(before + [6.0, 0, 0]),
                        ],
                    },
                }
            ),
            "max_speed_m_s 2.0",
        ),
        (
            _raw_command(
                {
                    "kind": "load_trajectory",
                    "trajectory": {
                        "kind": "sampled",
                        "id": "fence",
                        "t_s": [0.0, 30.0],
                        "position_ned_m": [list(before + [0.0, 40.0, 0])] * 2,
                    },
                }
            ),
            "outside the geofence",
        ),
        (
            _raw_command(
                {"kind": "start_trajectory", "trajectory_id": "nope", "start_unix_s": time.time()}
            ),
            "unknown trajectory_id",
        ),
        (_raw_command({"kind": "arm"}), "arm needs mode IDLE"),
    ]
    for payload, expected in cases:
        reply = stack.link.send_raw(1, payload)
        assert not reply.accepted, payload
        assert expected in reply.reason, (expected, reply.reason)
    far = cubic_trajectory(before + np.array([3.0, 0.0, 0.0]), trajectory_id="far")
    assert stack.command(Command(CommandKind.LOAD_TRAJECTORY, trajectory=far)).accepted
    reply = stack.command(
        Command(CommandKind.START_TRAJECTORY, trajectory_id="far", start_unix_s=time.time())
    )
    assert not reply.accepted and "max_start_distance_m" in reply.reason
    # Nothing moves for 0.5 s: an absence over a window of time, nothing to await.
    time.sleep(0.5)
    assert np.linalg.norm(stack.position() - before) < 0.1  # nothing of it reached the autopilot
    status = stack.link.status(1)
    assert status is not None and status.mode == VehicleMode.HOVER
    assert status.counters["rejected_inputs"] >= len(cases) + 1


@pytest.mark.timeout(180)
def test_ground_station_loss_holds_within_a_second_then_lands(
    stack_factory: Callable[..., Stack],
) -> None:
    stack = stack_factory("--groundstation-timeout-s", "1.0", "--land-delay-s", "3")
    stack.hover(1.5)
    start = stack.position()
    trajectory = cubic_trajectory(start, distance_m=4.0, duration_s=8.0, trajectory_id="long")
    assert stack.command(Command(CommandKind.LOAD_TRAJECTORY, trajectory=trajectory)).accepted
    assert stack.command(
        Command(CommandKind.START_TRAJECTORY, trajectory_id="long", start_unix_s=time.time())
    ).accepted
    # Cut the link mid-move, where the cubic is 3 s in (near its top speed).
    three_s_in = trajectory.sample(3.0).position_ned_m
    assert wait_until(lambda: stack.position()[0] >= three_s_in[0], 8.0), stack.position()
    stack.link.pause_heartbeat(True)
    cut = time.monotonic()
    assert wait_until(lambda: stack.mode() == VehicleMode.HOLD, 3.0)
    reaction_s = time.monotonic() - cut
    hold_position = stack.position()
    status = stack.link.status(1)
    assert status is not None and status.failsafe == "groundstation_lost"
    # Silence is counted from the last heartbeat (5 Hz, so up to 0.2 s before the pause): the
    # 1 s timeout, then the hold at once (a control tick plus a status message).
    assert 0.75 < reaction_s < 1.3
    # The hold is watched for 2 s (the land delay is 3 s): a window of time, nothing to await.
    time.sleep(2.0)
    drift = float(np.linalg.norm(stack.position() - hold_position))
    assert drift <= 0.5
    assert wait_until(lambda: stack.mode() in (VehicleMode.LANDING, VehicleMode.IDLE), 5.0)
    assert wait_until(lambda: stack.mode() == VehicleMode.IDLE, 20.0)
    assert stack.position()[2] > -0.05  # on the ground


@pytest.mark.timeout(180)
def test_attitude_mode_flies_the_trajectory_from_the_vehicles_outer_loop(
    stack_factory: Callable[..., Stack],
) -> None:
    stack = stack_factory("--attitude-mode")
    stack.hover(1.5)
    start = stack.position()
    trajectory = cubic_trajectory(start, trajectory_id="attitude")
    assert stack.command(Command(CommandKind.LOAD_TRAJECTORY, trajectory=trajectory)).accepted
    assert stack.command(
        Command(
            CommandKind.START_TRAJECTORY, trajectory_id="attitude", start_unix_s=time.time() + 0.3
        )
    ).accepted
    assert wait_until(lambda: stack.mode() == VehicleMode.TRACKING, 2)
    assert wait_until(lambda: stack.mode() == VehicleMode.HOVER, 10)
    # The outer loop has no integrator: it settles slowly, so wait until it is at rest.
    assert stack.at_rest(10.0), "not at rest after the move"
    end = trajectory.sample(trajectory.duration_s).position_ned_m
    assert np.linalg.norm(stack.position() - end) < 0.3
    status = stack.link.status(1)
    assert status is not None and status.counters["setpoints_sent"] > 200

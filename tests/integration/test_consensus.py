"""Decentralized consensus with real parts: python -m sim_link (2 vehicles) and two python -m
vehicle processes, real UDP MAVLink through MAVSDK, real Zenoh. The test is the ground station:
it sends the consensus commands and publishes a virtual leader; the followers synchronize from
each other's telemetry by themselves (follower 1 listens to the leader, follower 2 to
follower 1)."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from groundstation.consensus.leader import VirtualLeader
from groundstation.consensus.metrics import min_separation, sync_errors
from groundstation.consensus.runner import with_hold
from groundstation.fleet import Fleet as GroundFleet
from groundstation.link import FleetLink, GroundZenohSettings
from tests.helpers import (
    SimLinkProcess,
    VehicleProcess,
    free_tcp_port,
    telemetry_at_rest,
    wait_until,
)
from vehicle.interface import (
    Command,
    CommandKind,
    ConsensusNeighbour,
    ConsensusPlan,
    FrameMode,
    Keys,
    SampledTrajectory,
    VehicleMode,
)

# The followers hold when a neighbour's telemetry is 0.4 s old: another worker's flights on
# the same two cores made it so (tests/conftest.py, alone).
pytestmark = [pytest.mark.integration, pytest.mark.alone]

LEADER = 200  # the virtual leader's telemetry key id
OFFSETS = {1: np.array([0.0, 2.0, 0.0]), 2: np.array([0.0, 4.0, 0.0])}  # sim spawns 2 m apart


class Fleet:
    def __init__(self) -> None:
        self.sim = SimLinkProcess(vehicles=2)
        self.vehicles: list[VehicleProcess] = []
        self.link: FleetLink | None = None
        self.sim.wait_for_start()
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.link = FleetLink(Keys(), GroundZenohSettings(listen=(endpoint,)))
        for i in (1, 2):
            self.vehicles.append(VehicleProcess(i, self.sim.ports.offboard_remote(i - 1), endpoint))
        self.publish = self.link.telemetry_publisher(LEADER)

    def mode(self, i: int) -> VehicleMode | None:
        status = self.link.status(i) if self.link else None
        return status.mode if status else None

    def consensus_state(self, i: int) -> str:
        status = self.link.status(i) if self.link else None
        return status.consensus if status else ""

    def position(self, i: int) -> np.ndarray:
        assert self.link is not None
        record = self.link.latest(i)
        assert record is not None
        return np.array(record.telemetry.position_ned_m)

    def track(self, i: int, since: float) -> tuple[np.ndarray, np.ndarray]:
        assert self.link is not None
        records = [r for r in self.link.history(i) if r.telemetry.sample_unix_s >= since]
        return (
            np.array([r.telemetry.sample_unix_s for r in records]),
            np.array([r.telemetry.position_ned_m for r in records]).reshape(-1, 3),
        )

    def send(self, i: int, command: Command) -> None:
        assert self.link is not None
        reply = self.link.send(i, command, 10.0)
        assert reply.accepted, f"vehicle {i}: {reply.reason}"

    def output(self) -> str:
        return "\n".join(v.output for v in self.vehicles)

    def close(self) -> None:
        codes = [v.stop() for v in self.vehicles]
        if self.link is not None:
            self.link.close()
        self.sim.assert_clean_exit()
        assert codes == [0, 0], self.output()


@pytest.fixture(scope="module")
def hovering() -> Iterator[Fleet]:
    fleet = Fleet()
    try:
        assert fleet.link is not None
        assert wait_until(lambda: all(fleet.mode(i) == VehicleMode.IDLE for i in (1, 2)), 90), (
            fleet.output()
        )
        # sim_link gives each vehicle its own local frame, as PX4 does: place both in one
        # fleet frame, as the ground station does before any mission.
        frame = GroundFleet(fleet.link, [1, 2]).establish_frame(FrameMode.GPS)
        # To GPS_GLOBAL_ORIGIN's resolution (1e-7 deg: 8 mm of longitude here).
        assert frame["local_origins_ned_m"]["2"] == pytest.approx([0.0, 2.0, 0.0], abs=0.01)
        for i in (1, 2):
            fleet.send(i, Command(CommandKind.ARM))
            fleet.send(i, Command(CommandKind.TAKEOFF, altitude_m=1.5))
        assert wait_until(lambda: all(fleet.mode(i) == VehicleMode.HOVER for i in (1, 2)), 30)
        assert fleet.link is not None
        for i in (1, 2):
            assert telemetry_at_rest(fleet.link, i), f"vehicle {i} not at rest after take-off"
        yield fleet
    finally:
        fleet.close()


def leader_plan(
    start: np.ndarray, north_m: float, duration_s: float = 3.0, hold_s: float = 1.5
) -> SampledTrajectory:
    """A cubic rest-to-rest move of the leader, then ``hold_s`` at rest."""
    t = np.linspace(0.0, duration_s, int(duration_s * 50) + 1)
    s = t / duration_s
    position = np.tile(start, (len(t), 1))
    position[:, 0] += north_m * (3 * s**2 - 2 * s**3)
    velocity = np.zeros_like(position)
    velocity[:, 0] = north_m * (6 * s - 6 * s**2) / duration_s
    acceleration = np.zeros_like(position)
    acceleration[:, 0] = north_m * (6 - 12 * s) / duration_s**2
    plan = SampledTrajectory("leader", t, position, velocity, acceleration)
    trajectory = with_hold(plan, hold_s)
    assert isinstance(trajectory, SampledTrajectory)
    return trajectory


def plans(trajectory: SampledTrajectory, start_unix_s: float) -> dict[int, ConsensusPlan]:
    common: dict[str, Any] = dict(
        consensus_id="pair",
        leader_id=LEADER,
        s1_m_s2=2.4,
        s2_m_s2=1.2,
        leader_max_acceleration_m_s2=1.0,
        boundary_position_m=0.5,
        boundary_velocity_m_s=1.0,
        leader_trajectory=trajectory,
        start_unix_s=start_unix_s,
        stale_after_s=0.4,
    )
    return {
        1: ConsensusPlan(
            vehicle_id=1,
            offset_ned_m=tuple(OFFSETS[1]),
            leader_weight=1.0,
            neighbours=(),
            **common,
        ),
        2: ConsensusPlan(
            vehicle_id=2,
            offset_ned_m=tuple(OFFSETS[2]),
            leader_weight=0.0,
            neighbours=(ConsensusNeighbour(1, 1.0, tuple(OFFSETS[1])),),
            **common,
        ),
    }


@pytest.mark.timeout(150)
def test_followers_synchronize_with_the_leader_they_see_not_the_plan(hovering: Fleet) -> None:
    """The virtual leader flies 0.4 s behind the plan the followers were given: flying the plan
    alone would leave them up to 0.3 m off the leader; the consensus term, computed in each
    vehicle from its neighbour's telemetry, pulls them toward the leader they actually see."""
    fleet = hovering
    lag_s = 0.4
    trajectory = leader_plan(fleet.position(1) - OFFSETS[1], north_m=1.5, hold_s=3.0)
    start = time.time() + 1.0
    leader = VirtualLeader(LEADER, trajectory, start + lag_s, fleet.publish)
    try:
        for i, plan in plans(trajectory, start).items():
            fleet.send(i, Command(CommandKind.START_CONSENSUS, consensus=plan))
        assert wait_until(lambda: all(fleet.mode(i) == VehicleMode.TRACKING for i in (1, 2)), 1)
        end = start + trajectory.duration_s
        while time.time() < end + 1.0:
            assert all(fleet.mode(i) in (VehicleMode.TRACKING, VehicleMode.HOVER) for i in (1, 2))
            time.sleep(0.05)
        assert wait_until(lambda: all(fleet.consensus_state(i) == "done" for i in (1, 2)), 2)
    finally:
        leader.stop()
    leader_t = np.arange(start - 1.0, end + 1.0, 0.01)
    leader_p = np.array([trajectory.sample(t - start - lag_s).position_ned_m for t in leader_t])
    plan_mismatch = max(
        float(np.linalg.norm(trajectory.sample(t).position_ned_m - leader_p[k]))
        for k, t in enumerate(leader_t - start)
    )
    assert plan_mismatch > 0.25  # what flying the plan without the consensus would leave
    moving = (start, start + 3.0 + lag_s)
    for i in (1, 2):
        t, p = fleet.track(i, start)
        times, errors = sync_errors(t, p, leader_t, leader_p, OFFSETS[i])
        during = errors[(times >= moving[0]) & (times <= moving[1])]
        at_rest = errors[times > moving[1]]
        print(f"follower {i}: {during.max():.3f} m during the move, {at_rest.max():.3f} m at rest")
        # Follower 1 sees the leader; follower 2 sees follower 1 (one more hop of lag).
        assert during.max() < (0.5 if i == 1 else 0.7) * plan_mismatch, (i, during.max())
        # At rest a slow mode (the cascade's integrators against kappa_i) rings; it must stay
        # bounded by what the plan alone would have left at the worst moment.
        assert at_rest.max() < plan_mismatch, (i, at_rest.max())
    tracks = {i: fleet.track(i, start - 1.0) for i in (1, 2)}
    separation, _, _ = min_separation(tracks, start - 1.0, end)
    assert separation > 1.5


@pytest.mark.timeout(120)
def test_stale_leader_stops_its_follower_and_the_subtree_holds_with_it(hovering: Fleet) -> None:
    fleet = hovering
    trajectory = leader_plan(fleet.position(1) - OFFSETS[1], north_m=-1.5)
    start = time.time() + 1.0
    leader = VirtualLeader(LEADER, trajectory, start, fleet.publish)
    try:
        for i, plan in plans(trajectory, start).items():
            fleet.send(i, Command(CommandKind.START_CONSENSUS, consensus=plan))
        while time.time() < start + 1.2:  # mid-move
            time.sleep(0.05)
        leader.pause()  # the leader's link is lost
        assert wait_until(lambda: fleet.mode(1) == VehicleMode.HOVER, 1.5)
        assert wait_until(lambda: fleet.mode(2) == VehicleMode.HOVER, 1.5)
        assert fleet.consensus_state(1).startswith("holding: neighbour telemetry stale: 200")
        assert fleet.consensus_state(2).startswith("holding: neighbour 1 stopped tracking")
        # Past the plan's end, a ghost-follower would have flown on to it.
        end_of_plan = start + trajectory.duration_s
        assert wait_until(lambda: time.time() > end_of_plan, end_of_plan - time.time() + 1.0)
        assert all(fleet.mode(i) == VehicleMode.HOVER for i in (1, 2))
        here = {i: fleet.position(i) for i in (1, 2)}
        end_slot = trajectory.sample(trajectory.duration_s).position_ned_m + OFFSETS[1]
        assert np.linalg.norm(here[1] - end_slot) > 0.4, "follower 1 flew on to the plan's end"
        slot_2 = here[1] - OFFSETS[1] + OFFSETS[2]
        assert np.linalg.norm(here[2] - slot_2) < 0.25, (here, "follower 2 is not with 1")
        assert fleet.link is not None
        status = fleet.link.status(1)
        assert status is not None and status.counters.get("consensus_holds") == 1
    finally:
        leader.stop()
    for i in (1, 2):
        fleet.send(i, Command(CommandKind.LAND))

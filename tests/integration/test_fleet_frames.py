"""The fleet frame through real parts: sim_link giving each vehicle its own local frame (as
PX4's EKF2 does), vehicle processes converting through their autopilot's GPS origin, and the
ground station's checks and SET_FRAME over a real Zenoh session."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from groundstation.fleet import Fleet, FleetError
from groundstation.link import FleetLink, GroundZenohSettings
from tests.helpers import SimLinkProcess, VehicleProcess, free_tcp_port, wait_until
from vehicle.interface import (
    Command,
    CommandKind,
    FleetFrame,
    FrameMode,
    Geodetic,
    Keys,
    VehicleMode,
)

pytestmark = [pytest.mark.integration]

SPACING_M = 2.0  # sim_link's default --spacing-m
ROOT = Path(__file__).resolve().parents[2]


@dataclass
class Pair:
    sim: SimLinkProcess
    link: FleetLink
    fleet: Fleet

    def mode(self, vehicle_id: int) -> VehicleMode | None:
        status = self.link.status(vehicle_id)
        return status.mode if status else None

    def position(self, vehicle_id: int) -> np.ndarray:
        record = self.link.latest(vehicle_id)
        assert record is not None, f"vehicle {vehicle_id}: no telemetry"
        return np.array(record.telemetry.position_ned_m)

    def frames_reported(self) -> bool:
        """Both vehicles report their GPS origin and home (each requested until it comes)."""
        return all(
            (s := self.link.status(i)) is not None and s.frame.local_origin and s.frame.home
            for i in (1, 2)
        )


@pytest.fixture
def pair_factory(
    sim_factory: Callable[..., SimLinkProcess],
) -> Iterator[Callable[[str], Pair]]:
    started: list[tuple[list[VehicleProcess], FleetLink]] = []

    def start(frames: str) -> Pair:
        sim = sim_factory("--frames", frames, vehicles=2)
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        link = FleetLink(Keys(), GroundZenohSettings(listen=(endpoint,)))
        vehicles = [VehicleProcess(i, sim.ports.offboard_remote(i - 1), endpoint) for i in (1, 2)]
        started.append((vehicles, link))
        fleet = Fleet(link, [1, 2])
        fleet.wait_present(60.0)
        fleet.wait_mode([VehicleMode.IDLE], 30.0, "IDLE")
        return Pair(sim, link, fleet)

    yield start
    for vehicles, link in started:
        codes = [v.stop() for v in vehicles]
        link.close()
        assert codes == [0, 0], "\n".join(v.output for v in vehicles)


@pytest.mark.timeout(180)
def test_per_vehicle_frames_are_placed_in_the_fleet_frame_and_flown_there(
    pair_factory: Callable[[str], Pair],
) -> None:
    pair = pair_factory("per-vehicle")
    link = pair.link
    # Before the fleet frame: each vehicle reports its own local frame (both about (0, 0)),
    # with the GPS origin, home and fix it will be placed by.
    assert wait_until(pair.frames_reported, 15.0)
    for i in (1, 2):
        assert np.linalg.norm(pair.position(i)[:2]) < 0.05
        status = link.status(i)
        assert status is not None and status.frame.mode == "own"
        assert status.frame.gps_fix_type >= 3
    frames = {i: s.frame for i in (1, 2) if (s := link.status(i)) is not None}
    origin_1, origin_2 = frames[1].local_origin, frames[2].local_origin
    assert origin_1 is not None and origin_2 is not None

    summary = pair.fleet.establish_frame(FrameMode.GPS)

    assert summary["origin_from"] == "vehicle 1 home"
    assert summary["local_origins_ned_m"]["2"] == pytest.approx([0.0, SPACING_M, 0.0], abs=0.01)
    # Now both report in the fleet frame: vehicle 2 stands 2 m east of vehicle 1's home.
    assert wait_until(lambda: abs(pair.position(2)[1] - SPACING_M) < 0.05, 5.0), pair.position(2)
    assert np.linalg.norm(pair.position(1)[:2]) < 0.05
    status = link.status(2)
    assert status is not None and status.frame.mode == "gps"
    assert status.frame.fleet_origin == frames[1].home

    # A trajectory in the fleet frame flies vehicle 2 where the fleet frame says, not where
    # its own local frame would put those coordinates.
    for command in (Command(CommandKind.ARM), Command(CommandKind.TAKEOFF, altitude_m=1.5)):
        reply = link.send(2, command, 10.0)
        assert reply.accepted, reply.reason
    assert wait_until(lambda: pair.mode(2) == VehicleMode.HOVER, 30.0), link.status(2)
    # HOVER starts when the autopilot calls the climb done (within 0.1 m, still closing), and
    # the telemetry seen then may be older still: the hover point is where it comes to rest.
    assert wait_until(
        lambda: abs(pair.position(2)[1] - SPACING_M) < 0.1 and abs(pair.position(2)[2] + 1.5) < 0.1,
        5.0,
    ), pair.position(2)
    # Refused in the air: the positions would jump under the hold point.
    reply = link.send(2, Command(CommandKind.SET_FRAME, frame=FleetFrame(FrameMode.SHARED)), 10.0)
    assert not reply.accepted and "IDLE" in reply.reason
    assert link.send(2, Command(CommandKind.LAND), 10.0).accepted
    assert wait_until(lambda: pair.mode(2) == VehicleMode.IDLE, 40.0), link.status(2)
    # It landed where it took off, 2 m east of the fleet origin (in its own frame, at 0).
    assert pair.position(2)[1] == pytest.approx(SPACING_M, abs=0.15)


@pytest.mark.timeout(120)
def test_frames_a_vehicle_cannot_justify_are_refused_with_the_reason(
    pair_factory: Callable[[str], Pair],
) -> None:
    pair = pair_factory("per-vehicle")
    link = pair.link
    # A shared frame checks the origins it has: without vehicle 1's it refused on the two
    # vehicles' spacing instead.
    assert wait_until(pair.frames_reported, 15.0)
    # A fleet origin 10 km away puts the vehicle outside its geofence.
    status = link.status(2)
    assert status is not None and status.frame.home is not None
    # 0.09 deg of latitude north: about 10 km.
    far = Geodetic(status.frame.home.latitude_deg + 0.09, status.frame.home.longitude_deg, 488.0)
    reply = link.send(2, Command(CommandKind.SET_FRAME, frame=FleetFrame(FrameMode.GPS, far)), 10.0)
    assert not reply.accepted
    assert "outside the geofence" in reply.reason and "north -10" in reply.reason, reply.reason
    # A mission declaring one shared (motion-capture) frame over vehicles with their own frames:
    # the ground station names both vehicles and what to declare instead.
    with pytest.raises(
        FleetError, match=r"vehicle 2's local frame starts 2\.00 m from vehicle 1's"
    ):
        pair.fleet.establish_frame(FrameMode.SHARED)
    # Nothing was changed by the refusals.
    assert all((s := link.status(i)) is not None and s.frame.mode == "own" for i in (1, 2))


@pytest.mark.timeout(120)
def test_a_shared_motion_capture_frame_keeps_the_arena_positions(
    pair_factory: Callable[[str], Pair],
) -> None:
    pair = pair_factory("shared")
    summary = pair.fleet.establish_frame(FrameMode.SHARED)
    assert summary == {"mode": "shared"}
    assert pair.position(2)[1] == pytest.approx(SPACING_M, abs=0.05)
    assert all((s := pair.link.status(i)) is not None and s.frame.mode == "shared" for i in (1, 2))
    # A gps fleet frame over the same arena gives the same positions (one GPS origin for all).
    pair.fleet.establish_frame(FrameMode.GPS)
    assert pair.position(2)[1] == pytest.approx(SPACING_M, abs=0.05)
    assert math.hypot(*pair.position(1)[:2]) < 0.05


@pytest.mark.alone  # four vehicles on their 0.5 s staleness limit, as test_consensus.py
@pytest.mark.timeout(300)
def test_the_consensus_mission_meets_its_targets_with_every_vehicle_in_its_own_frame(
    tmp_path: Path,
) -> None:
    """``loadlift sitl --mission consensus --vehicles 4``: sim_link gives each vehicle its own
    local frame (the default); issue 8's targets hold in the fleet frame."""
    result = subprocess.run(
        [sys.executable, "-m", "groundstation", "sitl", "--mission", "consensus"]
        + ["--vehicles", "4", "--json", "--logs", str(tmp_path / "logs")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=280,
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["ok"] is True, summary
    targets = summary["targets"]
    assert targets["sync_error_max_after_3s_m<=0.05"] and targets["min_separation_m>=1"], summary
    origins = summary["frame"]["local_origins_ned_m"]
    for i in range(4):
        assert origins[str(i + 1)] == pytest.approx([0.0, SPACING_M * i, 0.0], abs=0.01)
    # Already in formation: the frames put each vehicle at its spawn point, 2 m apart, so no
    # vehicle moves more than its take-off drifted (up to 0.103 m seen on a loaded machine,
    # over the form-up's 0.1 m threshold); a frame off by its offset would move it 2-6 m.
    assert all(d <= 0.2 for d in summary["frame"]["formed_up_m"].values()), summary["frame"]

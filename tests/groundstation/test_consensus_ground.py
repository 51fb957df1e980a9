"""The ground side of consensus: the mission's graph and gains, the metrics, the consensus
commands it builds, and the sync-error series in the Rerun recording."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from numpy.testing import assert_allclose

from groundstation.consensus.leader import VirtualLeader
from groundstation.consensus.metrics import min_separation, sync_errors
from groundstation.consensus.runner import consensus_plan, with_hold
from groundstation.mission import MissionError, load_mission
from groundstation.viz.rerun_sink import RerunSink, ViewerMode, read_recording
from vehicle.interface import (
    Command,
    CommandKind,
    PolynomialTrajectory,
    SampledTrajectory,
    Telemetry,
    VehicleMode,
)

pytestmark = pytest.mark.untimed

BASE = """name = "c"
[trajectory]
waypoints_ned_m = [[1.0, 0.0, 0.0]]
[consensus]
{consensus}
[[vehicles]]
id = 1
{v1}
[[vehicles]]
id = 2
{v2}
[[vehicles]]
id = 3
{v3}
"""


def write(tmp_path: Path, consensus: str = "leader = 1", v1: str = "", v2: str = "parent = 1",
          v3: str = "parent = 2") -> str:  # fmt: skip
    path = tmp_path / "c.toml"
    path.write_text(BASE.format(consensus=consensus, v1=v1, v2=v2, v3=v3))
    return str(path)


def test_shipped_consensus_mission_is_a_tree_of_four_with_spaced_slots() -> None:
    mission = load_mission("consensus", vehicles=4)
    spec = mission.consensus
    assert spec is not None and spec.leader_id == 1 and not spec.virtual
    assert spec.parents == {2: 1, 3: 2, 4: 2}
    assert spec.followers == [2, 3, 4]
    slots = np.array([spec.offsets_ned_m[i] for i in (1, 2, 3, 4)])
    gaps = [np.linalg.norm(a - b) for k, a in enumerate(slots) for b in slots[k + 1 :]]
    assert min(gaps) >= 1.0
    assert spec.s1_m_s2 > spec.s2_m_s2 + spec.leader_max_acceleration_m_s2
    assert spec.s2_m_s2 > spec.leader_max_acceleration_m_s2
    assert [v.id for v in load_mission("consensus", vehicles=2).vehicles] == [1, 2]


@pytest.mark.parametrize(
    ("kwargs", "field", "rule"),
    [
        (dict(v3="parent = 3"), "vehicles[2].parent", "own parent"),
        (dict(v3=""), "vehicles[2].parent", "missing"),
        (dict(v2="parent = 3"), "vehicles", "cycle"),
        (dict(v3="parent = 9"), "vehicles[2].parent", "must be the leader 1"),
        (dict(v1="parent = 2"), "vehicles[0].parent", "the leader has no parent"),
        (dict(v1="offset_ned_m = [0, 1, 0]"), "vehicles[0].offset_ned_m", "must be 0"),
        (dict(consensus="leader = 7"), "consensus.leader", "vehicle ids"),
        (dict(consensus="leader = 1\ns1_m_s2 = 2.0"), "consensus.s1_m_s2", "must be > s2_m_s2"),
        (dict(consensus="leader = 1\ns2_m_s2 = 0.5"), "consensus.s2_m_s2", "must be > leader"),
        (dict(consensus="leader = 1\nspeed = 1"), "consensus.speed", "unknown key"),
        (dict(consensus="leader = 1\nstale_after_s = 0"), "consensus.stale_after_s", "[0.05"),
        (
            dict(consensus='leader = "virtual"\nvirtual_leader_id = 2'),
            "consensus.virtual_leader_id",
            "no mission vehicle uses",
        ),
    ],
)
def test_bad_graphs_and_gains_name_the_field(
    tmp_path: Path, kwargs: dict, field: str, rule: str
) -> None:
    path = write(tmp_path, **kwargs)
    with pytest.raises(MissionError) as caught:
        load_mission(path)
    assert f"{path}: {field}: " in str(caught.value) and rule in str(caught.value)


def test_virtual_leader_mission_and_the_commands_it_builds(tmp_path: Path) -> None:
    path = write(
        tmp_path, consensus='leader = "virtual"', v1="parent = 200\noffset_ned_m = [0, 2, 0]"
    )
    spec = load_mission(path).consensus
    assert spec is not None and spec.virtual and spec.leader_id == 200
    assert spec.followers == [1, 2, 3]
    trajectory = SampledTrajectory(
        "l", np.array([0.0, 1.0]), np.array([[0, 0, -1.5], [0.5, 0, -1.5]])
    )
    first = consensus_plan(spec, 1, trajectory, 1.7e9, "c")
    assert first.leader_weight == 1.0 and first.neighbours == ()
    second = consensus_plan(spec, 3, trajectory, 1.7e9, "c")
    assert second.leader_weight == 0.0 and [n.vehicle_id for n in second.neighbours] == [2]
    decoded = Command.decode(Command(CommandKind.START_CONSENSUS, consensus=second).encode())
    assert decoded.consensus is not None and decoded.consensus.to_json() == second.to_json()


def test_virtual_leader_speaks_like_a_vehicle() -> None:
    trajectory = SampledTrajectory(
        "l", np.array([0.0, 2.0]), np.array([[0, 0, -1.5], [1.0, 0, -1.5]])
    )
    sent: list[bytes] = []
    leader = VirtualLeader(200, trajectory, 1000.0, sent.append, rate_hz=50.0)
    leader.stop()
    moving = Telemetry.decode(leader.telemetry(1001.0).encode())
    assert moving.vehicle_id == 200 and moving.mode == VehicleMode.TRACKING
    assert_allclose(moving.position_ned_m, [0.5, 0.0, -1.5])
    assert Telemetry.decode(leader.telemetry(1003.0).encode()).mode == VehicleMode.HOVER
    assert sent and all(Telemetry.decode(p).vehicle_id == 200 for p in sent)


def test_virtual_leader_flies_on_the_followers_clock_from_the_start() -> None:
    """Followers fly their trajectories on their autopilots' clock (a lockstep simulator may
    run at half speed): the leader's trajectory time advances at their rate too."""
    trajectory = SampledTrajectory(
        "l", np.array([0.0, 2.0]), np.array([[0, 0, -1.5], [1.0, 0, -1.5]])
    )
    rates = [0.5]
    leader = VirtualLeader(200, trajectory, 1000.0, lambda _: None, clock_rate=lambda: rates[0])
    leader.stop()
    assert leader.trajectory_time(999.0, 50.0) == pytest.approx(-1.0)  # wall before the start
    assert leader.trajectory_time(1000.0, 51.0) == pytest.approx(0.0)
    assert leader.trajectory_time(1002.0, 53.0) == pytest.approx(1.0)  # 2 wall s at 0.5
    rates[0] = math.nan  # unreported: counts as 1
    assert leader.trajectory_time(1003.0, 54.0) == pytest.approx(2.0)
    assert Telemetry.decode(leader.telemetry(1003.0, 1.0).encode()).mode == VehicleMode.TRACKING


def test_sync_errors_interpolate_the_leader_and_subtract_the_offset() -> None:
    leader_t = np.array([0.0, 1.0, 2.0])
    leader_p = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]])
    follower_t = np.array([-1.0, 0.5, 1.5, 3.0])  # the first and last are not covered
    follower_p = np.array([[0.0, 2, 0], [0.5, 2.0, 0], [1.5, 2.0, 0.03], [0, 0, 0]])
    times, errors = sync_errors(follower_t, follower_p, leader_t, leader_p, np.array([0, 2.0, 0]))
    assert_allclose(times, [0.5, 1.5])
    assert_allclose(errors, [0.0, 0.03], atol=1e-12)


def test_min_separation_finds_the_closest_pair_and_time() -> None:
    t = np.linspace(0.0, 2.0, 201)
    tracks = {
        1: (t, np.column_stack([t, np.zeros_like(t), np.zeros_like(t)])),
        2: (t, np.column_stack([2.0 - t, np.full_like(t, 0.5), np.zeros_like(t)])),
        3: (t, np.column_stack([t, np.full_like(t, 5.0), np.zeros_like(t)])),
    }
    distance, pair, when = min_separation(tracks, 0.0, 2.0, step_s=0.01)
    assert pair == (1, 2)
    assert distance == pytest.approx(0.5, abs=1e-6) and when == pytest.approx(1.0, abs=0.01)


def test_with_hold_appends_a_rest_of_the_given_length() -> None:
    sampled = SampledTrajectory(
        "s",
        np.array([0.0, 1.0]),
        np.array([[0, 0, -1], [1, 0, -1]]),
        np.array([[0, 0, 0], [0, 0, 0]]),
        np.array([[1, 0, 0], [-1, 0, 0]]),
    )
    held = with_hold(sampled, 2.0)
    assert held.duration_s == 3.0
    assert_allclose(held.sample(2.2).position_ned_m, [1, 0, -1])
    assert_allclose(held.sample(2.2).velocity_ned_m_s, [0, 0, 0])
    polynomial = PolynomialTrajectory(
        "p", np.array([0.0, 1.0]), np.array([[[0, 1], [0, 0], [-1, 0]]])
    )
    held_p = with_hold(polynomial, 1.5)
    assert held_p.duration_s == 2.5
    assert_allclose(held_p.sample(2.0).position_ned_m, [1, 0, -1])


def test_sync_error_series_lands_in_the_recording(tmp_path: Path) -> None:
    path = tmp_path / "sync.rrd"
    times = 1.7e9 + np.arange(50) * 0.02
    with RerunSink(
        recording_path=path, viewer=ViewerMode.NONE, vehicle_ids=[1, 2], consensus=True
    ) as sink:
        sink.log_sync_error(2, times, np.linspace(0.1, 0.0, 50))
        with pytest.raises(ValueError, match="must be equal 1-D"):
            sink.log_sync_error(2, times, np.zeros(3))
    contents = read_recording(path)
    component = contents.components[("/plots/vehicle2/sync_error_m", "Scalars:scalars")]
    assert component.times_ns is not None  # temporal, not static
    assert len(component.times_ns) == 50
    assert component.times_ns[0] == pytest.approx(times[0] * 1e9, abs=1e3)
    views = {view.name: view for view in contents.views}
    assert (
        "+ /plots/vehicle2/sync_error_m"
        in views["Consensus: sync error to leader + offset [m]"].contents
    )


def test_payload_swing_is_the_angle_below_the_formation_centroid() -> None:
    import math

    import numpy as np

    from groundstation.consensus.metrics import payload_swing_rad

    t = np.array([0.0, 1.0, 2.0])
    ring = {
        1: (t, np.array([[1.0, 0.0, -2.0]] * 3)),
        2: (t, np.array([[-1.0, 0.0, -2.0]] * 3)),
    }
    # Straight below the centroid, then 0.1 m north of it 1 m down: atan(0.1).
    payload = np.array([[0.0, 0.0, -1.0], [0.1, 0.0, -1.0], [0.0, 0.1, -1.0]])
    times, angles = payload_swing_rad(t, payload, ring)
    np.testing.assert_allclose(times, t)
    np.testing.assert_allclose(angles, [0.0, math.atan(0.1), math.atan(0.1)], atol=1e-12)


def test_shared_payload_mission_offsets_must_be_the_ring() -> None:
    import pytest

    from groundstation.mission import MissionError, load_mission, parse_mission

    mission = load_mission("consensus-payload")
    assert mission.plant.load == "shared"
    assert mission.plant.shared_payload() is not None
    import tomllib
    from importlib import resources

    text = (resources.files("groundstation") / "config/missions/consensus-payload.toml").read_text()
    data = tomllib.loads(text)
    data["vehicles"][2]["offset_ned_m"] = [-1.9, 0.0, 0.0]
    with pytest.raises(MissionError, match=r"vehicles\[2\]\.offset_ned_m: .*ring position"):
        parse_mission(data, "bad.toml")
    data = tomllib.loads(text)
    data["trajectory"]["method"] = "dp"
    with pytest.raises(MissionError, match=r"trajectory\.method: with plant\.load shared"):
        parse_mission(data, "bad.toml")


def test_the_leaders_peak_acceleration_is_measured_along_its_trajectory() -> None:
    from groundstation.consensus.runner import peak_acceleration_m_s2
    from groundstation.planning.cubic import cubic_chain

    # The cubic's acceleration is largest at its ends: 6 d / T^2 = 0.75 m/s^2 for 2 m in 4 s.
    trajectory = cubic_chain((0.0, 0.0, -1.5), [(2.0, 0.0, -1.5)], 4.0)
    assert peak_acceleration_m_s2(trajectory) == pytest.approx(0.75, rel=0.01)


def test_a_shared_payload_ring_is_flown_with_all_its_vehicles() -> None:
    import pytest

    from groundstation.mission import MissionError, load_mission

    assert len(load_mission("consensus-payload", vehicles=4).vehicles) == 4
    with pytest.raises(MissionError, match=r"laid out for 4 vehicles; fly it with --vehicles 4"):
        load_mission("consensus-payload", vehicles=3)

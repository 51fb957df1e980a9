"""Mission files: shipped ones load, bad ones fail naming the file, the field and the rule."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from groundstation.mission import MissionError, load_mission, shipped_missions
from groundstation.planning.cubic import cubic_chain

pytestmark = pytest.mark.untimed


def test_shipped_missions_load() -> None:
    assert {"default", "square"} <= set(shipped_missions())
    mission = load_mission("default")
    assert mission.trajectory.altitude_m == 1.5
    assert mission.trajectory.waypoints_ned_m == ((2.0, 0.0, 0.0),)
    assert mission.trajectory.segment_duration_s == 4.0
    assert [v.id for v in load_mission("default", vehicles=3).vehicles] == [1, 2, 3]


@pytest.mark.parametrize(
    ("text", "field", "rule"),
    [
        (
            "name = 'x'\n[trajectory]\nwaypoints_ned_m = [[1,0,0]]\naltitude_m = 0.01\n",
            "trajectory.altitude_m",
            "must be in [0.3, 100.0]",
        ),
        (
            "name = 'x'\n[trajectory]\nwaypoints_ned_m = []\n",
            "trajectory.waypoints_ned_m",
            "non-empty list",
        ),
        (
            "name = 'x'\n[trajectory]\nwaypoints_ned_m = [[1,0]]\n",
            "trajectory.waypoints_ned_m[0]",
            "[north, east, down]",
        ),
        (
            "name = 'x'\n[trajectory]\nmethod = 'warp'\nwaypoints_ned_m = [[1,0,0]]\n",
            "trajectory.method",
            "must be one of cubic",
        ),
        (
            "name = 'x'\nspeed = 3\n[trajectory]\nwaypoints_ned_m = [[1,0,0]]\n",
            "speed",
            "unknown key",
        ),
        (
            "name = 'x'\n[trajectory]\nwaypoints_ned_m = [[1,0,0]]\n[[vehicles]]\nid = 0\n",
            "vehicles[0].id",
            "1..255",
        ),
        (
            "name = 'x'\n[trajectory]\nwaypoints_ned_m = [[1,0,0]]\n[[vehicles]]\nid = 1\n"
            "[[vehicles]]\nid = 1\n",
            "vehicles",
            "unique",
        ),
        (
            "name = 'x'\n[trajectory]\nwaypoints_ned_m = [[1,0,0]]\n[plant]\nload = 'rope'\n",
            "plant.load",
            "none, fixed, slung",
        ),
        (
            "name = 'x'\n[trajectory]\nwaypoints_ned_m = [[1,0,0]]\n[limits]\nmax_speed_m_s = -1\n",
            "max_speed_m_s",
            "> 0",
        ),
        (
            "name = 'x'\n[trajectory]\nwaypoints_ned_m = [[1,0,0]]\n[[obstacles]]\n"
            "min_ned_m = [0,0,0]\nmax_ned_m = [1,-1,1]\n",
            "obstacles[0]",
            "min_ned_m must be <",
        ),
        (
            "name = 'x'\n[trajectory]\naltitude_m = 20.0\nwaypoints_ned_m = [[1,0,0]]\n",
            "trajectory.altitude_m",
            "outside the vehicles' [limits] min_altitude_m 0.3 .. max_altitude_m 10.0",
        ),
        ("name = 'x'\n[trajectory\n", "", "not valid TOML"),
        (
            "name = 'x'\n[trajectory]\nwaypoints_ned_m = [[1,0,0]]\n[plant]\ncontroller = 'pid'\n",
            "plant.controller",
            "cascade, lead-lag, fl, adaptive-fl",
        ),
        (
            "name = 'x'\n[trajectory]\nwaypoints_ned_m = [[1,0,0]]\n[fleet]\nframe = 'mocap'\n",
            "fleet.frame",
            "must be one of gps, shared",
        ),
        (
            "name = 'x'\n[trajectory]\nwaypoints_ned_m = [[1,0,0]]\n[fleet]\nframe = 'shared'\n"
            "origin = [47.0, 8.0, 400.0]\n",
            "fleet.origin",
            "only a gps fleet frame has an origin",
        ),
        (
            "name = 'x'\n[trajectory]\nwaypoints_ned_m = [[1,0,0]]\n[fleet]\n"
            "origin = [47.0, 8.0]\n",
            "fleet.origin",
            "[latitude_deg, longitude_deg, altitude_m AMSL]",
        ),
        (
            "name = 'x'\n[trajectory]\nwaypoints_ned_m = [[1,0,0]]\n[fleet]\n"
            "origin = [47.0, 190.0, 400.0]\n",
            "fleet.origin",
            "longitude_deg must be in [-180, 180]",
        ),
        (
            "name = 'x'\n[trajectory]\nwaypoints_ned_m = [[1,0,0]]\n[fleet]\nspacing = 2\n",
            "fleet.spacing",
            "unknown key",
        ),
    ],
)
def test_bad_missions_name_file_field_and_rule(
    tmp_path: Path, text: str, field: str, rule: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(MissionError) as error:
        load_mission(str(path))
    message = str(error.value)
    assert message.startswith(str(path))
    assert field in message and rule in message, message


def test_the_fleet_frame_defaults_to_gps_around_the_first_vehicles_home(tmp_path: Path) -> None:
    from vehicle.interface import FrameMode, Geodetic

    assert load_mission("consensus").fleet.frame == FrameMode.GPS
    assert load_mission("consensus").fleet.origin is None
    path = tmp_path / "field.toml"
    path.write_text(
        "name = 'x'\n[trajectory]\nwaypoints_ned_m = [[1,0,0]]\n[fleet]\n"
        "origin = [47.3977, 8.5456, 488.5]\n"
    )
    assert load_mission(str(path)).fleet.origin == Geodetic(47.3977, 8.5456, 488.5)
    path.write_text(
        "name = 'x'\n[trajectory]\nwaypoints_ned_m = [[1,0,0]]\n[fleet]\nframe = 'shared'\n"
    )
    assert load_mission(str(path)).fleet.frame == FrameMode.SHARED


def test_bad_command_line_overrides_are_named_as_options(tmp_path: Path) -> None:
    with pytest.raises(MissionError, match=r"^--vehicles must be 1..16, got 0$"):
        load_mission("default", vehicles=0)
    with pytest.raises(MissionError, match=r"^--trajectory: .*missing.json: cannot read"):
        load_mission("default", trajectory_file=str(tmp_path / "missing.json"))


def test_unknown_mission_lists_the_shipped_ones() -> None:
    with pytest.raises(MissionError, match="default"):
        load_mission("no-such-mission")


def test_cubic_chain_is_rest_to_rest_through_every_waypoint() -> None:
    start = np.array([0.0, 0.0, -1.5])
    waypoints = [start + [2.0, 0, 0], start + [2.0, 2.0, 0]]
    trajectory = cubic_chain(start, waypoints, 4.0, hold_s=5.0)
    assert trajectory.duration_s == 13.0
    for t, point in ((0.0, start), (4.0, waypoints[0]), (8.0, waypoints[1]), (12.0, waypoints[1])):
        sample = trajectory.sample(t)
        np.testing.assert_allclose(sample.position_ned_m, point, atol=1e-12)
        np.testing.assert_allclose(sample.velocity_ned_m_s, 0.0, atol=1e-12)
    middle = trajectory.sample(2.0)
    np.testing.assert_allclose(middle.position_ned_m, start + [1.0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(middle.velocity_ned_m_s, [0.75, 0, 0], atol=1e-12)  # 1.5 d / T

"""The mid-level planner (Palunko 7.1): geometry with known answers, the swing prediction, the
four cases on the shipped maze flown on the full plant, and the mission's obstacle checks."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from groundstation.mission import MissionError, load_mission
from groundstation.planning.navigation import (
    VEHICLE_MARGIN_M,
    Bodies,
    Box,
    FlownPath,
    NavigationProblem,
    SwingPredictor,
    allowed_load_angle_rad,
    analyse_segments,
    check_collisions,
    contact_episodes,
    fly_cases,
    fly_on_plant,
    minimum_duration_s,
    mission_hover_point,
    plan_navigation,
    point_box_distance,
    problem_from_mission,
    quintic_chain,
    segment_box_distance,
    segment_clearance_m,
)
from sim_link.physics.params import REFERENCE_SLUNG_LOAD, hummingbird

pytestmark = pytest.mark.untimed

UNIT = Box((0.0, 0.0, 0.0), (1.0, 1.0, 1.0))


@pytest.mark.parametrize(
    ("point", "distance"),
    [
        ((0.5, 0.5, 0.5), 0.0),  # inside
        ((2.0, 0.5, 0.5), 1.0),  # in front of a face
        ((2.0, 2.0, 0.5), math.sqrt(2.0)),  # off an edge
        ((-1.0, -2.0, 3.0), 3.0),  # off a corner: sqrt(1 + 4 + 4)
    ],
)
def test_point_box_distance(point: tuple[float, float, float], distance: float) -> None:
    assert float(point_box_distance(np.array(point), UNIT)) == pytest.approx(distance, abs=1e-12)


@pytest.mark.parametrize(
    ("a", "b", "distance"),
    [
        ((-1.0, 2.0, 0.5), (2.0, 2.0, 0.5), 1.0),  # parallel to a face, 1 m off
        ((-1.0, -1.0, 0.5), (2.0, 2.0, 0.5), 0.0),  # through the box
        ((2.0, -1.0, 0.5), (3.0, 2.0, 0.5), math.sqrt(1.6)),  # closest inside, off an edge
        ((-1.0, 3.0, 3.0), (3.0, 3.0, 3.0), math.sqrt(8.0)),  # past an edge: 2 and 2
        ((2.0, 2.0, 2.0), (3.0, 3.0, 3.0), math.sqrt(3.0)),  # closest at its start, a corner
        ((0.0, 3.0, 0.0), (3.0, 0.0, 0.0), math.sqrt(2.0) / 2),  # diagonal past the (1,1) edge
    ],
)
def test_segment_box_distance(
    a: tuple[float, float, float], b: tuple[float, float, float], distance: float
) -> None:
    assert segment_box_distance(a, b, UNIT) == pytest.approx(distance, abs=1e-9)
    assert segment_box_distance(b, a, UNIT) == pytest.approx(distance, abs=1e-9)


def test_segment_clearance_is_the_nearest_box_and_inf_without_boxes() -> None:
    far = Box((10.0, 10.0, 10.0), (11.0, 11.0, 11.0))
    assert segment_clearance_m((-1, 2, 0.5), (2, 2, 0.5), [far, UNIT]) == pytest.approx(1.0)
    assert segment_clearance_m((0, 0, 0), (1, 0, 0), []) == math.inf


def test_allowed_angle_known_answers() -> None:
    # chord 2 l sin(eta / 2) = clearance - delta - radius
    l = 0.6
    assert allowed_load_angle_rad(0.75, l, 0.1, 0.05) == pytest.approx(math.radians(60.0))
    assert allowed_load_angle_rad(0.45, l, 0.1, 0.05) == pytest.approx(2 * math.asin(0.25))
    assert allowed_load_angle_rad(0.6, l, 0.1, 0.05) == pytest.approx(2 * math.asin(0.375))
    assert allowed_load_angle_rad(0.15, l, 0.1, 0.05) == 0.0  # no room even at rest
    assert allowed_load_angle_rad(5.0, l, 0.1, 0.05) == pytest.approx(math.radians(60.0))  # cap
    # A longer cable swings further for the same angle: it is allowed less.
    assert allowed_load_angle_rad(0.45, 1.2, 0.1, 0.05) < allowed_load_angle_rad(0.45, l, 0.1, 0.05)
    with pytest.raises(ValueError, match="cable_length_m"):
        allowed_load_angle_rad(0.5, 0.0, 0.1)


def test_the_allowed_angle_keeps_the_swung_load_out_of_a_wall() -> None:
    # A wall 0.45 m beside the hanging load: swung by the allowed angle in any direction, the
    # load (radius 0.05) keeps at least delta_safe = 0.1 from it, and touches that margin.
    wall = Box((-5.0, 0.45, -3.0), (5.0, 1.0, 0.0))
    l, delta, radius = 0.6, 0.1, 0.05
    eta = allowed_load_angle_rad(0.45, l, delta, radius)
    suspension = np.array([0.0, 0.0, -1.5])
    azimuth = np.linspace(0.0, 2.0 * math.pi, 721)
    swing = l * np.stack(
        [np.sin(eta) * np.cos(azimuth), np.sin(eta) * np.sin(azimuth), np.full(721, np.cos(eta))],
        axis=1,
    )
    clearance = point_box_distance(suspension + swing, wall) - radius
    assert clearance.min() >= delta - 1e-9
    # Sideways the load moves l sin(eta), a little less than the chord: 0.1095 m is left.
    assert clearance.min() == pytest.approx(0.45 - l * math.sin(eta) - radius, abs=1e-6)
    assert clearance.min() == pytest.approx(delta, abs=0.01)


def test_minimum_duration_meets_the_limits() -> None:
    T = minimum_duration_s(3.0, 3.0, 5.0)
    trajectory = quintic_chain(np.array([[0.0, 0, -1.5], [3.0, 0, -1.5]]), [T], "q")
    t = np.linspace(0.0, T, 2001)
    speed = max(np.linalg.norm(trajectory.sample(x).velocity_ned_m_s) for x in t)
    accel = max(np.linalg.norm(trajectory.sample(x).acceleration_ned_m_s2) for x in t)
    assert speed <= 0.95 * 3.0 + 1e-9 and accel <= 0.95 * 5.0 + 1e-9
    # ... and is the shortest on the sample grid: one sample less breaks a limit (here speed).
    shorter = T - 0.02
    assert 1.875 * 3.0 / shorter > 0.95 * 3.0 or 5.7735 * 3.0 / shorter**2 > 0.95 * 5.0


@pytest.mark.parametrize(("duration_s", "tolerance_deg"), [(3.0, 0.5), (2.5, 2.0)])
def test_swing_predictor_matches_the_full_plant(duration_s: float, tolerance_deg: float) -> None:
    """The planner's prediction (TrackingModel, linear) against the flown load angle from the
    world vertical on the full plant, for a 3 m quintic: close at moderate swing, and on the
    safe side (larger) where the swing reaches 30 degrees and the linear model overestimates."""
    predictor = SwingPredictor(hummingbird, REFERENCE_SLUNG_LOAD)
    start, goal = np.array([0.0, 0.0, -1.5]), np.array([3.0, 0.0, -1.5])
    steps = np.array([round(duration_s / 0.02)])
    prediction = predictor.candidates(predictor.rest_state(start[:2]), start[:2], goal[:2], steps)
    (path,) = fly_on_plant(
        [quintic_chain(np.array([start, goal]), [duration_s], "q")],
        hummingbird,
        REFERENCE_SLUNG_LOAD,
        0.0,
    )
    offset = path.load_ned_m - path.vehicle_ned_m
    flown = math.degrees(np.arctan2(np.hypot(offset[:, 0], offset[:, 1]), offset[:, 2]).max())
    predicted = math.degrees(prediction.peak_angle_rad[0])
    assert predicted == pytest.approx(flown, abs=tolerance_deg)
    assert predicted >= flown - 0.5
    assert flown > 15.0  # a real swing, not a trivial agreement


def test_contact_episodes_and_collision_report() -> None:
    assert contact_episodes(np.array([1.0, -0.1, -0.2, 0.3, -0.1, 0.2])) == 2
    assert contact_episodes(np.array([-1.0, 1.0])) == 1
    assert contact_episodes(np.array([0.5, 0.0, 0.5])) == 0  # touching is not a collision
    t = np.arange(3) * 0.02
    vehicle = np.array([[-1.0, 0.5, 0.5], [-0.2, 0.5, 0.5], [-1.0, 0.5, 0.5]])
    load = vehicle + [0.25, 0.0, 0.3]  # inside the box at the middle sample
    report = check_collisions(FlownPath(t, vehicle, load, vehicle), [UNIT], Bodies(0.27, 0.05))
    assert report.vehicle_collisions == 1 and report.load_collisions == 1
    assert report.vehicle_min_clearance_m == pytest.approx(0.2 - 0.27)
    assert report.load_min_clearance_m == pytest.approx(-0.05)
    assert report.min_clearance_m == pytest.approx(-0.07)


def test_a_segment_through_an_obstacle_is_refused() -> None:
    problem = NavigationProblem((-1.0, 0.5, 0.5), ((2.0, 0.5, 0.5),), (UNIT,), 0.1, 4.0, 3.0, 5.0)
    with pytest.raises(ValueError, match=r"segment 0 .* closer than the vehicle's radius"):
        analyse_segments(problem, 0.6)


def test_planner_next_limits_a_segment_by_the_next_one() -> None:
    mission = load_mission("maze")
    problem = problem_from_mission(mission, mission_hover_point(mission))
    load = REFERENCE_SLUNG_LOAD
    current = plan_navigation(problem, "planner-current", hummingbird, load)
    following = plan_navigation(problem, "planner-next", hummingbird, load)
    allowed = [s.allowed_angle_rad for s in current.segments]
    assert allowed[0] > allowed[1]  # a lane, then a narrow gap
    for i, segment in enumerate(following.segments):
        expected = min(allowed[i : i + 2])
        assert segment.limit_angle_rad == pytest.approx(expected)
        assert segment.feasible
        assert segment.predicted_peak_angle_rad <= expected + 1e-12
        assert segment.predicted_end_amplitude_rad <= expected + 1e-12
        assert segment.predicted_vehicle_clearance_m >= VEHICLE_MARGIN_M
    for segment in current.segments:
        assert segment.limit_angle_rad == pytest.approx(segment.allowed_angle_rad)
    # planner-current's first lane arrives swinging more than the next gap allows
    assert current.segments[0].predicted_end_amplitude_rad > allowed[1]
    # The trajectory passes every waypoint at rest, at the planned times.
    breaks = np.cumsum([0.0] + [s.duration_s for s in following.segments])
    for t, point in zip(breaks, problem.points(), strict=True):
        sample = following.trajectory.sample(float(t))
        np.testing.assert_allclose(sample.position_ned_m, point, atol=1e-9)
        np.testing.assert_allclose(sample.velocity_ned_m_s, 0.0, atol=1e-9)


def test_four_cases_on_the_maze_flown_on_the_full_plant() -> None:
    """The issue's targets: planner-next flies the maze without a collision in at most 0.75 of
    the swing-free time; the fastest trajectory collides."""
    mission = load_mission("maze")
    problem = problem_from_mission(mission, mission_hover_point(mission))
    assert len(problem.obstacles) == 6 and len(problem.points()) == 8
    results = {r.plan.case.value: r for r in fly_cases(problem, hummingbird, REFERENCE_SLUNG_LOAD)}
    swing_free = results["swing-free"]
    nxt = results["planner-next"]
    fastest = results["fastest"]
    assert swing_free.plan.total_time_s == pytest.approx(7 * 4.0)
    assert swing_free.collisions.vehicle_collisions == swing_free.collisions.load_collisions == 0
    assert nxt.collisions.vehicle_collisions == 0 and nxt.collisions.load_collisions == 0
    assert nxt.collisions.min_clearance_m > 0.0
    # The load keeps (close to) the planned margin delta_safe: the prediction is linear.
    assert nxt.collisions.load_min_clearance_m > 0.5 * problem.delta_safe_m
    assert nxt.plan.total_time_s <= 0.75 * swing_free.plan.total_time_s
    assert fastest.collisions.vehicle_collisions + fastest.collisions.load_collisions > 0
    assert fastest.plan.total_time_s < nxt.plan.total_time_s
    # The vehicle's predicted clearance (its position from the same linear model) is what
    # it flew, within 2 cm.
    predicted = min(s.predicted_vehicle_clearance_m for s in nxt.plan.segments)
    assert nxt.collisions.vehicle_min_clearance_m == pytest.approx(predicted, abs=0.02)
    # Flown, not just planned: the flight reached the last waypoint and settled.
    end = nxt.path.vehicle_ned_m[-1]
    assert np.linalg.norm(end - problem.points()[-1]) < 0.1


def _mission(tmp_path: Path, obstacles: str) -> Path:
    path = tmp_path / "bad.toml"
    head = "name = 'x'\n"
    if obstacles.startswith("obstacles ="):  # a top-level key, before any table
        head, obstacles = head + obstacles, ""
    path.write_text(head + "[trajectory]\nwaypoints_ned_m = [[1,0,0]]\n" + obstacles)
    return path


@pytest.mark.parametrize(
    ("obstacles", "field", "rule"),
    [
        ("[[obstacles]]\nmax_ned_m = [1,1,1]\n", "obstacles[0].min_ned_m", "[north, east, down]"),
        (
            "[[obstacles]]\nmin_ned_m = [0,0]\nmax_ned_m = [1,1,1]\n",
            "obstacles[0].min_ned_m",
            "[north, east, down]",
        ),
        (
            "[[obstacles]]\nmin_ned_m = [0,0,'a']\nmax_ned_m = [1,1,1]\n",
            "obstacles[0].min_ned_m.down",
            "finite number",
        ),
        (
            "[[obstacles]]\nmin_ned_m = [0,0,0]\nmax_ned_m = [1,nan,1]\n",
            "obstacles[0].max_ned_m.east",
            "finite number",
        ),
        (
            "[[obstacles]]\nmin_ned_m = [0,0,0]\nmax_ned_m = [1,1,1]\n"
            "[[obstacles]]\nmin_ned_m = [0,0,2]\nmax_ned_m = [1,1,1]\n",
            "obstacles[1]",
            "min_ned_m must be < max_ned_m on every axis (down: 2.0 >= 1.0)",
        ),
        (
            "[[obstacles]]\nmin_ned_m = [0,0,0]\nmax_ned_m = [1,1,1]\nshape = 'ball'\n",
            "obstacles[0].shape",
            "unknown key",
        ),
        ("obstacles = [1]\n", "obstacles[0]", "must be a table"),
        ("[obstacles]\nmin_ned_m = [0,0,0]\n", "obstacles", "array of tables"),
        ("[navigation]\ncase = 'reckless'\n", "navigation.case", "planner-next"),
        ("[navigation]\ndelta_safe_m = -0.1\n", "navigation.delta_safe_m", "[0.0, 5.0]"),
        ("[navigation]\nradius = 1\n", "navigation.radius", "unknown key"),
    ],
)
def test_bad_obstacles_and_navigation_entries(
    tmp_path: Path, obstacles: str, field: str, rule: str
) -> None:
    path = _mission(tmp_path, obstacles)
    with pytest.raises(MissionError) as error:
        load_mission(str(path))
    message = str(error.value)
    assert message.startswith(str(path)), message
    assert field in message and rule in message, message


def test_navigate_needs_a_slung_load(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(
        "name = 'x'\n[plant]\nload = 'fixed'\n[trajectory]\nmethod = 'navigate'\n"
        "waypoints_ned_m = [[1,0,0]]\n"
    )
    with pytest.raises(MissionError, match=r"trajectory\.method: navigate carries a slung load"):
        load_mission(str(path))


def test_maze_mission_parses() -> None:
    mission = load_mission("maze")
    assert mission.trajectory.method == "navigate"
    assert mission.navigation.case == "planner-next"
    assert len(mission.obstacles) == 6 and len(mission.trajectory.waypoints_ned_m) == 7


@pytest.mark.integration  # the CLI as a process
def test_plan_mission_cli_json_and_plot(tmp_path: Path) -> None:
    import json
    import subprocess
    import sys

    plot = tmp_path / "maze.png"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "groundstation",
            "plan",
            "mission",
            "maze",
            "--case",
            "planner-next",
            "--json",
            "--plot",
            str(plot),
        ],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert result.returncode == 0, result.stderr
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    (case,) = summary["cases"]
    assert case["case"] == "planner-next"
    for key in ("total_time_s", "vehicle_collisions", "load_collisions", "min_clearance_m"):
        assert key in case
    assert case["vehicle_collisions"] == case["load_collisions"] == 0
    assert plot.stat().st_size > 10_000


@pytest.mark.integration  # the CLI as a process
def test_plan_mission_cli_names_a_blocked_segment(tmp_path: Path) -> None:
    import subprocess
    import sys

    path = tmp_path / "blocked.toml"
    path.write_text(
        "name = 'blocked'\n[trajectory]\nmethod = 'navigate'\nwaypoints_ned_m = [[3,0,0]]\n"
        "[[obstacles]]\nmin_ned_m = [1,-0.5,-3]\nmax_ned_m = [2,0.5,0]\n"
    )
    result = subprocess.run(
        [sys.executable, "-m", "groundstation", "plan", "mission", str(path)],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert result.returncode == 2
    assert "segment 0" in result.stderr and "vehicle's radius" in result.stderr, result.stderr

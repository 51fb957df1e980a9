"""Contract tests of the vehicle's safety layer: limits, trajectory validation, setpoint clamping
and the attitude-mode outer loop."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose, assert_array_equal

from vehicle.interface import MessageError, PolynomialTrajectory, SampledTrajectory
from vehicle.safety import (
    GRAVITY_M_S2,
    AttitudeGains,
    Limits,
    Setpoint,
    attitude_setpoint,
    clamp_setpoint,
    validate_trajectory,
)

pytestmark = pytest.mark.untimed

PROPERTY = settings(
    max_examples=200, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow]
)
LIMITS = Limits()
GAINS = AttitudeGains()
HOVER_NED_M = np.array([0.0, 0.0, -1.5])


# --- helpers ------------------------------------------------------------------------------------


def setpoint(
    position: Any = HOVER_NED_M,
    velocity: Any = (0.0, 0.0, 0.0),
    acceleration: Any = (0.0, 0.0, 0.0),
    yaw: float = 0.0,
) -> Setpoint:
    return Setpoint(
        np.array(position, dtype=float),
        np.array(velocity, dtype=float),
        np.array(acceleration, dtype=float),
        yaw,
    )


def rotation_zyx(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body FRD to NED, R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr, cp, sp, cy, sy = (
        math.cos(roll),
        math.sin(roll),
        math.cos(pitch),
        math.sin(pitch),
        math.cos(yaw),
        math.sin(yaw),
    )
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def demanded_force(
    sp: Setpoint, position: np.ndarray, velocity: np.ndarray, gains: AttitudeGains = GAINS
) -> np.ndarray:
    """Specific force the outer loop asks for (NED), computed independently of safety.py."""
    acceleration = (
        sp.acceleration_ned_m_s2
        + gains.position_p * (sp.position_ned_m - position)
        + gains.velocity_p * (sp.velocity_ned_m_s - velocity)
    )
    return acceleration - np.array([0.0, 0.0, GRAVITY_M_S2])


def tilt_of(roll: float, pitch: float) -> float:
    return math.acos(min(1.0, math.cos(roll) * math.cos(pitch)))


def cubic_reference_polynomial() -> PolynomialTrajectory:
    """Hover 1.5 m up, a cubic 2 m north in 4 s, then hold for 5 s."""
    move = [[0.0, 0.0, 0.375, -0.0625], [0.0] * 4, [-1.5, 0.0, 0.0, 0.0]]
    hold = [[2.0, 0.0, 0.0, 0.0], [0.0] * 4, [-1.5, 0.0, 0.0, 0.0]]
    return PolynomialTrajectory("reference", np.array([0.0, 4.0, 9.0]), np.array([move, hold]))


def cubic_reference_sampled(n: int, *, derivatives: bool = True) -> SampledTrajectory:
    t = np.linspace(0.0, 4.0, n)
    s = t / 4.0
    zero = np.zeros_like(t)
    position = np.c_[2.0 * (3 * s**2 - 2 * s**3), zero, zero - 1.5]
    if not derivatives:
        return SampledTrajectory("reference_positions", t, position)
    velocity = np.c_[2.0 * (6 * s - 6 * s**2) / 4.0, zero, zero]
    acceleration = np.c_[2.0 * (6 - 12 * s) / 16.0, zero, zero]
    return SampledTrajectory("reference_sampled", t, position, velocity, acceleration)


def rejection(trajectory: Any, limits: Limits = LIMITS) -> MessageError:
    with pytest.raises(MessageError) as info:
        validate_trajectory(trajectory, limits)
    return info.value


# --- limits -------------------------------------------------------------------------------------


def test_default_limits_are_valid() -> None:
    assert LIMITS.max_speed_m_s > 0 and LIMITS.min_altitude_m < LIMITS.max_altitude_m


@pytest.mark.parametrize("name", [f.name for f in dataclasses.fields(Limits)])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_limits_must_be_finite(name: str, value: float) -> None:
    with pytest.raises(ValueError, match=name):
        Limits(**{name: value})


@pytest.mark.parametrize(
    "name", ["max_speed_m_s", "max_acceleration_m_s2", "max_tilt_rad", "max_start_distance_m"]
)
@pytest.mark.parametrize("value", [0.0, -1.0])
def test_limits_must_be_positive(name: str, value: float) -> None:
    with pytest.raises(ValueError, match=name):
        Limits(**{name: value})


@pytest.mark.parametrize("value", [math.pi / 2, 2.0, 10.0])
def test_tilt_below_ninety_degrees(value: float) -> None:
    with pytest.raises(ValueError, match="max_tilt_rad"):
        Limits(max_tilt_rad=value)


@pytest.mark.parametrize(
    ("low", "high"),
    [
        ("north_min_m", "north_max_m"),
        ("east_min_m", "east_max_m"),
        ("min_altitude_m", "max_altitude_m"),
    ],
)
def test_limit_bounds_must_be_ordered(low: str, high: str) -> None:
    for low_value in (getattr(LIMITS, high), getattr(LIMITS, high) + 1.0):
        with pytest.raises(ValueError) as info:
            Limits(**{low: low_value})
        assert low in str(info.value) and high in str(info.value)


# --- geofence -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("position", "bound"),
    [
        ((-20.5, 0.0, -1.5), "north_min_m"),
        ((20.5, 0.0, -1.5), "north_max_m"),
        ((0.0, -20.5, -1.5), "east_min_m"),
        ((0.0, 20.5, -1.5), "east_max_m"),
        ((0.0, 0.0, -0.2), "min_altitude_m"),
        ((0.0, 0.0, 0.5), "min_altitude_m"),  # below ground
        ((0.0, 0.0, -10.5), "max_altitude_m"),
    ],
)
def test_outside_geofence_names_the_bound(position: tuple[float, ...], bound: str) -> None:
    text = LIMITS.outside_geofence(np.array(position))
    assert text is not None and bound in text
    assert str(getattr(LIMITS, bound)) in text


@pytest.mark.parametrize(
    "position",
    [(0.0, 0.0, -1.5), (-20.0, -20.0, -0.3), (20.0, 20.0, -10.0), (19.99, -19.99, -5.0)],
)
def test_inside_geofence(position: tuple[float, ...]) -> None:
    assert LIMITS.outside_geofence(np.array(position)) is None
    as_tuple: Any = position  # typed as an array, but a plain tuple is checked the same
    assert LIMITS.outside_geofence(as_tuple) is None


@pytest.mark.parametrize("index", [0, 1, 2])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_position_is_outside_geofence(index: int, value: float) -> None:
    position = np.array([0.0, 0.0, -1.5])
    position[index] = value
    assert LIMITS.outside_geofence(position) is not None


def test_custom_geofence() -> None:
    limits = Limits(north_min_m=-1.0, north_max_m=1.0, min_altitude_m=1.0, max_altitude_m=2.0)
    assert limits.outside_geofence(np.array([0.0, 0.0, -1.5])) is None
    assert "north_max_m" in (limits.outside_geofence(np.array([1.5, 0.0, -1.5])) or "")
    assert "max_altitude_m" in (limits.outside_geofence(np.array([0.0, 0.0, -2.5])) or "")


# --- trajectory validation ----------------------------------------------------------------------


def test_reference_maneuver_is_accepted() -> None:
    validate_trajectory(cubic_reference_polynomial(), LIMITS)
    validate_trajectory(cubic_reference_sampled(51), LIMITS)
    validate_trajectory(cubic_reference_sampled(401, derivatives=False), LIMITS)


@pytest.mark.parametrize("n", [100, 114, 128, 333, 1000])
def test_reference_maneuver_as_positions_only_is_accepted(n: int) -> None:
    # Linear interpolation steps the velocity by about a * h at each sample point; the implied
    # acceleration is that step over one check step, not over the gap between a sample point
    # and the grid point just before it (which once rejected most sample counts).
    validate_trajectory(cubic_reference_sampled(n, derivatives=False), LIMITS)
    validate_trajectory(cubic_reference_sampled(n), LIMITS)


def test_coarse_positions_only_steps_the_velocity() -> None:
    # With samples 0.2 s apart, the first linear segment starts at 0.0725 m/s from rest: a
    # velocity step of 7.25 m/s^2 over one 10 ms check step.
    error = rejection(cubic_reference_sampled(21, derivatives=False))
    assert error.field == "trajectory 'reference_positions' acceleration at t=0.01 s"
    assert "7.25 m/s^2" in error.rule


class _NonFiniteTrajectory:
    """A duck-typed trajectory whose samples go non-finite after 0.5 s."""

    trajectory_id = "nan"
    duration_s = 1.0

    def __init__(self, part: str) -> None:
        self.part = part

    def sample(self, t_s: float) -> Any:
        from vehicle.interface import TrajectorySample

        values = {
            "position": HOVER_NED_M.copy(),
            "velocity": np.zeros(3),
            "acceleration": np.zeros(3),
        }
        if t_s > 0.5:
            values[self.part][0] = math.nan
        return TrajectorySample(values["position"], values["velocity"], values["acceleration"], 0.0)


@pytest.mark.parametrize(
    ("part", "what"),
    [("position", "position"), ("velocity", "velocity"), ("acceleration", "acceleration")],
)
def test_non_finite_samples_are_rejected(part: str, what: str) -> None:
    error = rejection(_NonFiniteTrajectory(part))
    assert error.field == f"trajectory 'nan' {what} at t=0.51 s"


def test_reference_maneuver_breaks_tight_limits() -> None:
    # The cubic peaks at 0.75 m/s and 0.75 m/s^2.
    error = rejection(cubic_reference_polynomial(), Limits(max_speed_m_s=0.5))
    assert "velocity at t=" in error.field and "max_speed_m_s 0.5" in error.rule
    error = rejection(cubic_reference_polynomial(), Limits(max_acceleration_m_s2=0.5))
    assert "acceleration at t=0.01 s" in error.field and "max_acceleration_m_s2 0.5" in error.rule


def test_speed_limit_names_the_time() -> None:
    # At rest for 1 s, then 4 m/s north (linear, no velocities given).
    trajectory = SampledTrajectory(
        "fast",
        np.array([0.0, 1.0, 2.0]),
        np.array([[0.0, 0.0, -1.5], [0.0, 0.0, -1.5], [4.0, 0.0, -1.5]]),
    )
    error = rejection(trajectory)
    assert error.field == "trajectory 'fast' velocity at t=1.00 s"
    assert "speed 4.00 m/s" in error.rule and "max_speed_m_s 3.0" in error.rule


def test_explicit_acceleration_limit_names_the_time() -> None:
    # Standing still, with an explicit acceleration ramp to 8 m/s^2 at t = 2 s: linear
    # interpolation crosses 5 * 1.02 between 1.63 s (5.04) and 1.64 s (5.12).
    acceleration = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 8.0, 0.0], [0.0, 0.0, 0.0]])
    trajectory = SampledTrajectory(
        "push",
        np.array([0.0, 1.0, 2.0, 3.0]),
        np.array([[0.0, 0.0, -1.5]] * 4),
        np.zeros((4, 3)),
        acceleration,
    )
    error = rejection(trajectory)
    assert error.field == "trajectory 'push' acceleration at t=1.64 s"
    assert "5.12 m/s^2" in error.rule and "max_acceleration_m_s2 5.0" in error.rule


def test_implied_acceleration_from_a_velocity_jump() -> None:
    # 1 m/s is a legal speed, but reached in one step of the 100 Hz check: about 100 m/s^2.
    trajectory = SampledTrajectory(
        "jump",
        np.array([0.0, 1.0, 2.0]),
        np.array([[0.0, 0.0, -1.5], [0.0, 0.0, -1.5], [1.0, 0.0, -1.5]]),
    )
    error = rejection(trajectory)
    assert error.field == "trajectory 'jump' acceleration at t=1.00 s"
    assert "max_acceleration_m_s2" in error.rule


@pytest.mark.parametrize("max_acceleration", [5.0, 7.0])
def test_implied_acceleration_when_acceleration_is_omitted(max_acceleration: float) -> None:
    # x = A (1 - cos w t) for one period (starts and ends at rest): speed <= A w = 1.25 m/s,
    # acceleration up to A w^2 = 6.25 m/s^2; velocities given, accelerations omitted, so only
    # the acceleration implied by the velocities can see it.
    amplitude, omega = 0.25, 5.0
    t = np.linspace(0.0, 2 * math.pi / omega, 201)
    zero = np.zeros_like(t)
    position = np.c_[amplitude * (1 - np.cos(omega * t)), zero, zero - 1.5]
    velocity = np.c_[amplitude * omega * np.sin(omega * t), zero, zero]
    trajectory = SampledTrajectory("wiggle", t, position, velocity)
    assert trajectory.acceleration_ned_m_s2 is None
    limits = Limits(max_acceleration_m_s2=max_acceleration)
    if max_acceleration > 6.25 * 1.02:
        validate_trajectory(trajectory, limits)
    else:
        error = rejection(trajectory, limits)
        assert error.field == "trajectory 'wiggle' acceleration at t=0.01 s"
        assert f"max_acceleration_m_s2 {max_acceleration}" in error.rule


def test_geofence_breach_names_the_bound_and_time() -> None:
    # A cubic 4 m north in 4 s from 18 m: exactly on north_max_m = 20 at t = 2 s, beyond after.
    axes = [[18.0, 0.0, 0.75, -0.125], [0.0] * 4, [-1.5, 0.0, 0.0, 0.0]]
    error = rejection(PolynomialTrajectory("out", np.array([0.0, 4.0]), np.array([axes])))
    assert error.field == "trajectory 'out' position at t=2.01 s"
    assert "north 20.01 m > north_max_m 20.0" in error.rule
    wider = Limits(north_max_m=22.5)
    validate_trajectory(PolynomialTrajectory("in", np.array([0.0, 4.0]), np.array([axes])), wider)


def test_geofence_breach_in_altitude() -> None:
    # A cubic 2 m descent in 4 s from 1.5 m: below min_altitude_m = 0.3 after t = 2.268 s.
    axes = [[0.0] * 4, [0.0] * 4, [-1.5, 0.0, 0.375, -0.0625]]
    error = rejection(PolynomialTrajectory("down", np.array([0.0, 4.0]), np.array([axes])))
    assert error.field == "trajectory 'down' position at t=2.27 s"
    assert "altitude 0.30 m < min_altitude_m 0.3" in error.rule


def test_geofence_breach_at_a_sample_point_only() -> None:
    # The sample points are checked even when the 100 Hz grid would step over them.
    t = np.array([0.0, 0.005, 0.01])
    position = np.array([[0.0, 0.0, -1.5], [0.0, 0.0, -12.0], [0.0, 0.0, -1.5]])
    error = rejection(
        SampledTrajectory("spike", t, position),
        Limits(max_speed_m_s=5000.0, max_acceleration_m_s2=1e9),
    )
    assert error.field == "trajectory 'spike' position at t=0.01 s"  # t = 0.005 s, 2 decimals
    assert "max_altitude_m 10.0" in error.rule


def test_start_outside_geofence() -> None:
    error = rejection(
        SampledTrajectory("low", np.array([0.0, 1.0]), np.array([[0.0, 0.0, -0.1]] * 2))
    )
    assert error.field == "trajectory 'low' position at t=0.00 s"


# --- setpoint clamping --------------------------------------------------------------------------


def test_clamp_inside_limits_changes_nothing() -> None:
    original = setpoint((1.0, -2.0, -1.5), (1.0, 1.0, 0.5), (1.0, -2.0, 0.0), yaw=0.3)
    clamped, changed = clamp_setpoint(original, LIMITS)
    assert not changed
    assert_array_equal(clamped.position_ned_m, original.position_ned_m)
    assert_array_equal(clamped.velocity_ned_m_s, original.velocity_ned_m_s)
    assert_array_equal(clamped.acceleration_ned_m_s2, original.acceleration_ned_m_s2)
    assert clamped.yaw_rad == 0.3


def test_clamp_on_the_limits_changes_nothing() -> None:
    on = setpoint((20.0, -20.0, -10.0), (3.0, 0.0, 0.0), (0.0, 0.0, 5.0))
    _, changed = clamp_setpoint(on, LIMITS)
    assert not changed
    _, changed = clamp_setpoint(setpoint((-20.0, 20.0, -0.3)), LIMITS)
    assert not changed


@pytest.mark.parametrize(
    ("position", "expected"),
    [
        ((30.0, 0.0, -1.5), (20.0, 0.0, -1.5)),
        ((-30.0, 0.0, -1.5), (-20.0, 0.0, -1.5)),
        ((0.0, 25.0, -1.5), (0.0, 20.0, -1.5)),
        ((0.0, -25.0, -1.5), (0.0, -20.0, -1.5)),
        ((0.0, 0.0, -0.1), (0.0, 0.0, -0.3)),
        ((0.0, 0.0, 2.0), (0.0, 0.0, -0.3)),
        ((0.0, 0.0, -12.0), (0.0, 0.0, -10.0)),
        ((50.0, -50.0, -50.0), (20.0, -20.0, -10.0)),
    ],
)
def test_clamp_position(position: tuple[float, ...], expected: tuple[float, ...]) -> None:
    clamped, changed = clamp_setpoint(setpoint(position), LIMITS)
    assert changed
    assert_array_equal(clamped.position_ned_m, expected)
    assert LIMITS.outside_geofence(clamped.position_ned_m) is None


def test_clamp_speed_and_acceleration_norms_keep_direction() -> None:
    original = setpoint(velocity=(3.0, 4.0, 0.0), acceleration=(0.0, -6.0, 8.0))
    clamped, changed = clamp_setpoint(original, LIMITS)
    assert changed
    assert_allclose(clamped.velocity_ned_m_s, [1.8, 2.4, 0.0], rtol=1e-15)
    assert_allclose(clamped.acceleration_ned_m_s2, [0.0, -3.0, 4.0], rtol=1e-15)
    assert_array_equal(clamped.position_ned_m, HOVER_NED_M)
    # The input is not modified.
    assert_array_equal(original.velocity_ned_m_s, [3.0, 4.0, 0.0])
    assert_array_equal(original.acceleration_ned_m_s2, [0.0, -6.0, 8.0])


@pytest.mark.parametrize("part", ["position", "velocity", "acceleration", "yaw"])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_clamp_rejects_non_finite(part: str, value: float) -> None:
    arguments: dict[str, Any] = {
        "position": [0.0, 0.0, -1.5],
        "velocity": [0.0, 0.0, 0.0],
        "acceleration": [0.0, 0.0, 0.0],
        "yaw": 0.0,
    }
    if part == "yaw":
        arguments["yaw"] = value
    else:
        arguments[part][1] = value
    with pytest.raises(ValueError, match="non-finite"):
        clamp_setpoint(setpoint(**arguments), LIMITS)


VECTORS = st.lists(st.floats(-100.0, 100.0), min_size=3, max_size=3)


@PROPERTY
@given(position=VECTORS, velocity=VECTORS, acceleration=VECTORS, yaw=st.floats(-10.0, 10.0))
def test_clamp_properties(
    position: list[float], velocity: list[float], acceleration: list[float], yaw: float
) -> None:
    original = setpoint(position, velocity, acceleration, yaw)
    clamped, changed = clamp_setpoint(original, LIMITS)
    assert LIMITS.outside_geofence(clamped.position_ned_m) is None
    assert np.linalg.norm(clamped.velocity_ned_m_s) <= LIMITS.max_speed_m_s * (1 + 1e-12)
    assert np.linalg.norm(clamped.acceleration_ned_m_s2) <= LIMITS.max_acceleration_m_s2 * (
        1 + 1e-12
    )
    assert clamped.yaw_rad == yaw
    differs = not (
        np.array_equal(clamped.position_ned_m, original.position_ned_m)
        and np.array_equal(clamped.velocity_ned_m_s, original.velocity_ned_m_s)
        and np.array_equal(clamped.acceleration_ned_m_s2, original.acceleration_ned_m_s2)
    )
    assert changed == differs
    # Clamping a clamped setpoint moves it no further (within rounding of the norms).
    again, _ = clamp_setpoint(clamped, LIMITS)
    assert_array_equal(again.position_ned_m, clamped.position_ned_m)
    assert_allclose(again.velocity_ned_m_s, clamped.velocity_ned_m_s, rtol=1e-15, atol=0)
    assert_allclose(again.acceleration_ned_m_s2, clamped.acceleration_ned_m_s2, rtol=1e-15, atol=0)


# --- attitude outer loop ------------------------------------------------------------------------


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.0, math.pi])
def test_hover_is_level_at_hover_thrust(yaw: float) -> None:
    roll, pitch, out_yaw, thrust = attitude_setpoint(
        setpoint(yaw=yaw), HOVER_NED_M, np.zeros(3), GAINS, LIMITS
    )
    assert roll == pytest.approx(0.0, abs=1e-15) and pitch == pytest.approx(0.0, abs=1e-15)
    assert out_yaw == yaw
    assert thrust == pytest.approx(GAINS.hover_thrust, rel=1e-12)


@pytest.mark.parametrize(
    ("error_ned_m", "yaw", "sign_roll", "sign_pitch"),
    [
        ((1.0, 0.0, 0.0), 0.0, 0, -1),  # north: nose down
        ((-1.0, 0.0, 0.0), 0.0, 0, +1),  # south: nose up
        ((0.0, 1.0, 0.0), 0.0, +1, 0),  # east: right wing down
        ((0.0, -1.0, 0.0), 0.0, -1, 0),  # west
        # Heading east (yaw 90 deg) the body's right points south, so a northward error is a
        # roll to the LEFT (negative), and an eastward error is nose down.
        ((1.0, 0.0, 0.0), math.pi / 2, -1, 0),
        ((0.0, 1.0, 0.0), math.pi / 2, 0, -1),
        ((1.0, 0.0, 0.0), math.pi, 0, +1),  # heading south, north is behind: nose up
    ],
)
def test_tilt_direction(
    error_ned_m: tuple[float, ...], yaw: float, sign_roll: int, sign_pitch: int
) -> None:
    target = HOVER_NED_M + np.array(error_ned_m)
    roll, pitch, _, thrust = attitude_setpoint(
        setpoint(target, yaw=yaw), HOVER_NED_M, np.zeros(3), GAINS, LIMITS
    )
    for value, sign in ((roll, sign_roll), (pitch, sign_pitch)):
        if sign == 0:
            assert value == pytest.approx(0.0, abs=1e-12)
        else:
            assert np.sign(value) == sign and abs(value) > 0.1
    assert thrust > GAINS.hover_thrust  # tilting needs more than hover thrust


def test_northward_error_geometry_at_yaw_90() -> None:
    roll, pitch, yaw, _ = attitude_setpoint(
        setpoint(HOVER_NED_M + np.array([1.0, 0.0, 0.0]), yaw=math.pi / 2),
        HOVER_NED_M,
        np.zeros(3),
        GAINS,
        LIMITS,
    )
    z_body = rotation_zyx(roll, pitch, yaw)[:, 2]
    force = np.array([GAINS.position_p, 0.0, -GRAVITY_M_S2])
    assert_allclose(z_body, -force / np.linalg.norm(force), atol=1e-12)
    assert z_body[0] < 0  # the thrust (along -z body) leans north


@PROPERTY
@given(
    error=st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
    velocity_error=st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3),
    feed_forward=st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3),
    yaw=st.floats(-math.pi, math.pi),
)
def test_body_z_axis_follows_demanded_force(
    error: list[float], velocity_error: list[float], feed_forward: list[float], yaw: float
) -> None:
    target = setpoint(HOVER_NED_M + np.array(error), velocity_error, feed_forward, yaw)
    force = demanded_force(target, HOVER_NED_M, np.zeros(3))
    tilt = math.atan2(math.hypot(force[0], force[1]), -force[2])
    assume(force[2] < -0.2 * GRAVITY_M_S2 and tilt < LIMITS.max_tilt_rad - 1e-9)
    roll, pitch, out_yaw, thrust = attitude_setpoint(
        target, HOVER_NED_M, np.zeros(3), GAINS, LIMITS
    )
    assert out_yaw == yaw
    z_body = rotation_zyx(roll, pitch, out_yaw)[:, 2]
    assert_allclose(z_body, -force / np.linalg.norm(force), rtol=0, atol=1e-9)
    assert thrust == pytest.approx(
        min(1.0, GAINS.hover_thrust * np.linalg.norm(force) / GRAVITY_M_S2), rel=1e-12
    )


@PROPERTY
@given(
    direction=st.floats(-math.pi, math.pi),
    distance=st.floats(50.0, 1e6),
    vertical=st.floats(-10.0, 1e3),
    yaw=st.floats(-math.pi, math.pi),
    max_tilt_deg=st.floats(5.0, 60.0),
)
def test_huge_errors_respect_max_tilt(
    direction: float, distance: float, vertical: float, yaw: float, max_tilt_deg: float
) -> None:
    limits = Limits(max_tilt_rad=math.radians(max_tilt_deg))
    error = np.array([distance * math.cos(direction), distance * math.sin(direction), vertical])
    roll, pitch, out_yaw, thrust = attitude_setpoint(
        setpoint(HOVER_NED_M + error, yaw=yaw), HOVER_NED_M, np.zeros(3), GAINS, limits
    )
    assert all(math.isfinite(v) for v in (roll, pitch, out_yaw, thrust))
    assert tilt_of(roll, pitch) <= limits.max_tilt_rad + 1e-9
    assert 0.0 <= thrust <= 1.0
    # Still leaning towards the error: the thrust's horizontal part points along it.
    z_body = rotation_zyx(roll, pitch, out_yaw)[:, 2]
    lean = -z_body[:2]
    assert np.dot(lean, error[:2]) > 0
    assert abs(lean[0] * error[1] - lean[1] * error[0]) <= 1e-9 * np.linalg.norm(error[:2])
    # Well beyond the limit, the tilt sits on it.
    assert tilt_of(roll, pitch) == pytest.approx(limits.max_tilt_rad, abs=1e-9)


def test_strong_downward_demand_keeps_positive_thrust() -> None:
    # Setpoint 100 m below: the demanded force would point up; it is held at 0.2 g of thrust.
    roll, pitch, _, thrust = attitude_setpoint(
        setpoint(HOVER_NED_M + np.array([0.0, 0.0, 100.0])), HOVER_NED_M, np.zeros(3), GAINS, LIMITS
    )
    assert roll == pytest.approx(0.0, abs=1e-12) and pitch == pytest.approx(0.0, abs=1e-12)
    assert thrust == pytest.approx(0.2 * GAINS.hover_thrust, rel=1e-12)


def test_thrust_saturates_at_one() -> None:
    _, _, _, thrust = attitude_setpoint(
        setpoint(HOVER_NED_M + np.array([0.0, 0.0, -1e4])), HOVER_NED_M, np.zeros(3), GAINS, LIMITS
    )
    assert thrust == 1.0

"""The fleet frame's conversions (vehicle.frames): PX4's projection, round trips, vehicles near
and far, the altitude reference, and the refusals."""

from __future__ import annotations

import math

import pytest

from vehicle.frames import (
    EARTH_RADIUS_M,
    IDENTITY,
    FrameTransform,
    Geodetic,
    distance_m,
    geodetic_from_ned,
    ned_from_geodetic,
)

pytestmark = pytest.mark.untimed

ZURICH = Geodetic(47.397742, 8.545594, 488.0)  # PX4's default home


def haversine_m(a: Geodetic, b: Geodetic) -> float:
    """Great-circle distance on PX4's sphere: an independent check of the projection, which
    keeps distances from its origin exact."""
    lat1, lat2 = math.radians(a.latitude_deg), math.radians(b.latitude_deg)
    d_lat = lat2 - lat1
    d_lon = math.radians(b.longitude_deg - a.longitude_deg)
    h = math.sin(d_lat / 2) ** 2 + math.cos(lat1) * math.cos(lat2) * math.sin(d_lon / 2) ** 2
    return 2 * EARTH_RADIUS_M * math.asin(math.sqrt(h))


@pytest.mark.parametrize(
    "ned",
    [
        (0.0, 0.0, 0.0),
        (3.0, -4.0, -1.5),
        (100.0, 0.0, 0.0),
        (0.0, 100.0, 2.0),
        (-7071.0, 7071.0, 0.0),
    ],
)
def test_projection_round_trips_and_keeps_the_distance_from_the_origin(
    ned: tuple[float, float, float],
) -> None:
    point = geodetic_from_ned(ZURICH, ned)
    back = ned_from_geodetic(ZURICH, point)
    assert back == pytest.approx(ned, abs=1e-6)
    # Azimuthal equidistant: the horizontal distance from the origin is the great-circle one.
    assert haversine_m(ZURICH, point) == pytest.approx(math.hypot(ned[0], ned[1]), abs=1e-6)
    assert point.altitude_m == pytest.approx(ZURICH.altitude_m - ned[2], abs=1e-9)


def test_north_and_east_match_the_sphere() -> None:
    # 100 m north is 100 / R rad of latitude; 100 m east at the origin's latitude is
    # 100 / (R cos(lat)) rad of longitude (to the curvature's 1e-6 relative part).
    north = geodetic_from_ned(ZURICH, (100.0, 0.0, 0.0))
    assert north.latitude_deg - ZURICH.latitude_deg == pytest.approx(
        math.degrees(100.0 / EARTH_RADIUS_M), rel=1e-9
    )
    assert north.longitude_deg == pytest.approx(ZURICH.longitude_deg, abs=1e-12)
    east = geodetic_from_ned(ZURICH, (0.0, 100.0, 0.0))
    expected = math.degrees(100.0 / (EARTH_RADIUS_M * math.cos(math.radians(ZURICH.latitude_deg))))
    assert east.longitude_deg - ZURICH.longitude_deg == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("offset_m", [(0.0, 2.0), (60.0, 80.0), (0.0, 10_000.0), (-8000.0, 6000.0)])
def test_a_vehicle_100_m_or_10_km_away_round_trips_between_its_frame_and_the_fleet_frame(
    offset_m: tuple[float, float],
) -> None:
    local_origin = geodetic_from_ned(ZURICH, (offset_m[0], offset_m[1], -3.0))
    frame = FrameTransform(local_origin, ZURICH)
    # Its own origin sits at the offset in the fleet frame, 3 m higher ground = 3 m up.
    assert frame.position_to_fleet((0.0, 0.0, 0.0)) == pytest.approx(
        (offset_m[0], offset_m[1], -3.0), abs=1e-6
    )
    for local in [(1.0, 2.0, -1.5), (-20.0, 15.0, -10.0)]:
        fleet = frame.position_to_fleet(local)
        assert frame.position_to_local(fleet) == pytest.approx(local, abs=1e-6)
    # A vector keeps its length, and turns by the frames' north difference.
    v = (1.0, 2.0, -0.5)
    turned = frame.vector_to_fleet(v)
    assert math.hypot(*turned) == pytest.approx(math.hypot(*v), rel=1e-12)
    assert frame.vector_to_local(turned) == pytest.approx(v, abs=1e-12)


def test_frames_10_km_apart_turn_by_the_meridians_convergence() -> None:
    # 10 km east at 47.4 deg: meridians converge by d_lon * sin(lat), about 0.1 deg.
    local_origin = geodetic_from_ned(ZURICH, (0.0, 10_000.0, 0.0))
    frame = FrameTransform(local_origin, ZURICH)
    d_lon = math.radians(local_origin.longitude_deg - ZURICH.longitude_deg)
    convergence = d_lon * math.sin(math.radians(ZURICH.latitude_deg))
    assert frame.yaw_rad == pytest.approx(-convergence, rel=1e-3)
    # A step north in the local frame, seen in the fleet frame (exact, through the points).
    a = frame.position_to_fleet((0.0, 0.0, 0.0))
    b = frame.position_to_fleet((10.0, 0.0, 0.0))
    assert math.atan2(b[1] - a[1], b[0] - a[0]) == pytest.approx(frame.yaw_rad, abs=1e-6)
    assert frame.yaw_to_local(frame.yaw_to_fleet(3.0)) == pytest.approx(3.0, abs=1e-12)
    # The attitude turns by the same angle about down.
    q = frame.quaternion_to_fleet((1.0, 0.0, 0.0, 0.0))
    assert 2 * math.atan2(q[3], q[0]) == pytest.approx(frame.yaw_rad, abs=1e-12)


def test_same_origin_and_identity_change_nothing() -> None:
    assert IDENTITY.identity
    assert IDENTITY.position_to_fleet((1.0, 2.0, 3.0)) == (1.0, 2.0, 3.0)
    same = FrameTransform(ZURICH, ZURICH)
    assert same.position_to_fleet((1.0, 2.0, 3.0)) == pytest.approx((1.0, 2.0, 3.0), abs=1e-9)
    assert same.yaw_rad == pytest.approx(0.0, abs=1e-12)


def test_the_altitude_reference_is_each_origins_own() -> None:
    # A vehicle whose frame starts on a hill 12 m above the fleet origin: its ground (down 0)
    # is 12 m up in the fleet frame, and a fleet setpoint 1.5 m above the fleet origin is
    # 10.5 m below its own origin.
    hill = Geodetic(ZURICH.latitude_deg, ZURICH.longitude_deg, ZURICH.altitude_m + 12.0)
    frame = FrameTransform(hill, ZURICH)
    assert frame.position_to_fleet((0.0, 0.0, 0.0))[2] == pytest.approx(-12.0, abs=1e-9)
    assert frame.position_to_local((0.0, 0.0, -1.5))[2] == pytest.approx(10.5, abs=1e-9)


def test_distance_between_points() -> None:
    b = geodetic_from_ned(ZURICH, (30.0, 40.0, 0.0))
    assert distance_m(ZURICH, b) == pytest.approx(50.0, abs=1e-6)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((91.0, 0.0, 0.0), "latitude_deg must be in"),
        ((89.5, 0.0, 0.0), "within 89 deg of the equator"),
        ((0.0, 181.0, 0.0), "longitude_deg must be in"),
        ((0.0, 0.0, 30_000.0), "altitude_m must be in"),
        ((math.nan, 0.0, 0.0), "latitude_deg must be a finite number"),
        ((0.0, math.inf, 0.0), "longitude_deg must be a finite number"),
    ],
)
def test_bad_points_are_refused_naming_the_field(
    args: tuple[float, float, float], message: str
) -> None:
    with pytest.raises(ValueError, match=message):
        Geodetic(*args)


def test_a_transform_needs_both_origins() -> None:
    with pytest.raises(ValueError, match="both origins"):
        FrameTransform(ZURICH, None)

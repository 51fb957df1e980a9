"""``Home``'s projection against independent formulas: PX4's MapProjection (azimuthal
equidistant on a 6371 km sphere), written here as the great-circle destination and PX4's
``project``, so the plant, PX4's EKF and the vehicle agree to well under a millimetre."""

from __future__ import annotations

import math

import pytest

from sim_link.mavlink_endpoint import Home

pytestmark = pytest.mark.untimed

R = 6_371_000.0  # PX4's CONSTANTS_RADIUS_OF_EARTH
HOME = Home(47.397742, 8.545594, 488.0)


def _destination(home: Home, north_m: float, east_m: float) -> tuple[float, float]:
    """The point ``hypot(north, east)`` along the great circle of bearing ``atan2(east,
    north)``: what the azimuthal-equidistant projection means, in its textbook form."""
    lat1 = math.radians(home.latitude_deg)
    lon1 = math.radians(home.longitude_deg)
    delta = math.hypot(north_m, east_m) / R
    bearing = math.atan2(east_m, north_m)
    lat2 = math.asin(
        math.sin(lat1) * math.cos(delta) + math.cos(lat1) * math.sin(delta) * math.cos(bearing)
    )
    lon2 = lon1 + math.atan2(
        math.sin(bearing) * math.sin(delta) * math.cos(lat1),
        math.cos(delta) - math.sin(lat1) * math.sin(lat2),
    )
    return math.degrees(lat2), math.degrees(lon2)


def _px4_project(home: Home, lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """PX4's ``MapProjection::project``: (north_m, east_m) of a point from the reference."""
    lat0 = math.radians(home.latitude_deg)
    lat = math.radians(lat_deg)
    d_lon = math.radians(lon_deg) - math.radians(home.longitude_deg)
    cos_c = math.sin(lat0) * math.sin(lat) + math.cos(lat0) * math.cos(lat) * math.cos(d_lon)
    c = math.acos(min(1.0, max(-1.0, cos_c)))
    k = 1.0 if c == 0.0 else c / math.sin(c)
    north = k * (math.cos(lat0) * math.sin(lat) - math.sin(lat0) * math.cos(lat) * math.cos(d_lon))
    east = k * math.cos(lat) * math.sin(d_lon)
    return north * R, east * R


POINTS = [
    (0.0, 0.0),
    (0.0, 2.0),
    (100.0, 0.0),
    (0.0, 100.0),
    (-70.0, 70.0),
    (10_000.0, 0.0),
    (0.0, -10_000.0),
    (6_000.0, 8_000.0),
]


@pytest.mark.parametrize(("north_m", "east_m"), POINTS)
def test_to_global_is_the_great_circle_destination(north_m: float, east_m: float) -> None:
    lat, lon, _ = HOME.to_global(north_m, east_m, 0.0)
    expected_lat, expected_lon = _destination(HOME, north_m, east_m)
    # 1e-10 deg is 1.1 cm of latitude at the most; for these points the forms agree far closer.
    assert lat == pytest.approx(expected_lat, abs=1e-11)
    assert lon == pytest.approx(expected_lon, abs=1e-11)


@pytest.mark.parametrize(("north_m", "east_m"), POINTS)
def test_round_trip_through_px4s_project_is_sub_millimetre(north_m: float, east_m: float) -> None:
    lat, lon, _ = HOME.to_global(north_m, east_m, 0.0)
    north, east = _px4_project(HOME, lat, lon)
    assert (north, east) == pytest.approx((north_m, east_m), abs=1e-6)
    # sim_link's own inverse (SET_GPS_GLOBAL_ORIGIN) agrees with PX4's.
    assert HOME.to_local(lat, lon, 488.0)[:2] == pytest.approx((north, east), abs=1e-9)


def test_100_m_east_matches_px4s_formula() -> None:
    lat, lon, _ = HOME.to_global(0.0, 100.0, 0.0)
    lat0 = math.radians(47.397742)
    y_rad = 100.0 / R
    # PX4's reproject with x_rad = 0: c = y_rad.
    expected = 8.545594 + math.degrees(
        math.atan2(y_rad * math.sin(y_rad), y_rad * math.cos(lat0) * math.cos(y_rad))
    )
    assert lon - 8.545594 == pytest.approx(expected - 8.545594, abs=1e-9)
    # On a sphere of PX4's radius (not WGS-84's 6378137 m, which is 1.3e-6 deg off here).
    assert lon - 8.545594 == pytest.approx(math.degrees(100.0 / (R * math.cos(lat0))), abs=1e-9)
    # Due east is a great circle, which leaves the parallel toward the equator by
    # d^2 tan(lat) / 2R (0.85 mm here); PX4's project puts it back at north 0.
    north, _ = _px4_project(HOME, lat, lon)
    assert north == pytest.approx(0.0, abs=1e-6)
    assert math.radians(lat - 47.397742) * R == pytest.approx(
        -(100.0**2) * math.tan(lat0) / (2 * R), rel=1e-3
    )


def test_altitude_is_home_altitude_minus_down() -> None:
    assert HOME.to_global(3.0, 4.0, -1.5)[2] == pytest.approx(489.5)
    assert HOME.to_global(0.0, 0.0, 2.0)[2] == pytest.approx(486.0)
    assert HOME.to_local(*HOME.to_global(30.0, -40.0, -12.0)) == pytest.approx(
        (30.0, -40.0, -12.0), abs=1e-6
    )
    assert HOME.to_global(0.0, 0.0, 0.0) == (47.397742, 8.545594, 488.0)

"""The fleet frame: one local NED frame for every vehicle of a mission, over each autopilot's
own local frame.

A PX4 vehicle's local NED frame starts where its estimator (EKF2) took its GPS origin, usually
where it booted; its LOCAL_POSITION_NED says nothing of where the other vehicles are. A
mission flies in the *fleet frame*: local NED around the fleet origin (a geodetic point the
mission names, or the first vehicle's home). Each vehicle process converts between its
autopilot's local frame and the fleet frame at one place (``vehicle.autopilot``), with the
``FrameTransform`` built here from the two origins; everything on Zenoh is in the fleet frame.

Both frames are PX4's: the azimuthal equidistant projection of a sphere of radius
``EARTH_RADIUS_M`` around the origin (PX4's ``MapProjection``). North and east convert exactly
(through the geodetic position); vectors (velocities, accelerations, headings) turn by the
angle between the two frames' north axes, which is 0.1 degree for vehicles 10 km apart at mid
latitudes.

Altitude has two references (``AltitudeReference``): ``TAKE_OFF`` (the default) puts every
vehicle's take-off ground at the fleet frame's down 0, so heights are above each vehicle's own
take-off point, as PX4's take-off altitude is; ``GPS`` takes them from the origins' GPS
altitudes (down = origin altitude - altitude), which counts real terrain differences but also
the receivers' vertical error (metres on real GPS, about 0.5 m in PX4's SIH).

Pure: no I/O and no clocks; the ground station may import it (the fleet frame is part of
the wire contract of ``vehicle.interface``).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

EARTH_RADIUS_M = 6_371_000.0
"""PX4's CONSTANTS_RADIUS_OF_EARTH: its local frames project on this sphere."""

MAX_ALTITUDE_AMSL_M = 20_000.0
MIN_ALTITUDE_AMSL_M = -1_000.0

Vector3 = tuple[float, float, float]
Quaternion = tuple[float, float, float, float]


class AltitudeReference(enum.Enum):
    """What down 0 of the fleet frame is, for each vehicle (module docstring)."""

    TAKE_OFF = "take-off"
    GPS = "gps"


class FrameMode(enum.Enum):
    """How a mission's vehicles relate their local frames (declared, never guessed)."""

    GPS = "gps"
    """Each autopilot has its own local frame (PX4 with GPS); each is placed in the fleet frame
    through its GPS origin."""
    SHARED = "shared"
    """Every autopilot's local frame is already the fleet frame (motion capture): no
    conversion."""


@dataclass(frozen=True)
class Geodetic:
    """A point on the WGS-84 globe: latitude and longitude in degrees, altitude in m AMSL."""

    latitude_deg: float
    longitude_deg: float
    altitude_m: float

    def __post_init__(self) -> None:
        for name, value, low, high in (
            ("latitude_deg", self.latitude_deg, -90.0, 90.0),
            ("longitude_deg", self.longitude_deg, -180.0, 180.0),
            ("altitude_m", self.altitude_m, MIN_ALTITUDE_AMSL_M, MAX_ALTITUDE_AMSL_M),
        ):
            if not (isinstance(value, int | float) and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
            if not low <= value <= high:
                raise ValueError(f"{name} must be in [{low:g}, {high:g}], got {value}")
        if abs(self.latitude_deg) > 89.0:
            # The projection's north axis is undefined at the poles.
            raise ValueError(f"latitude_deg must be within 89 deg of the equator, got {self}")

    def as_list(self) -> list[float]:
        return [self.latitude_deg, self.longitude_deg, self.altitude_m]

    def describe(self) -> str:
        return f"({self.latitude_deg:.7f}, {self.longitude_deg:.7f}, {self.altitude_m:.2f} m)"


def ned_from_geodetic(origin: Geodetic, point: Geodetic) -> Vector3:
    """``point`` in the local NED frame around ``origin`` (m), as PX4 projects GPS."""
    lat0, lon0 = math.radians(origin.latitude_deg), math.radians(origin.longitude_deg)
    lat, lon = math.radians(point.latitude_deg), math.radians(point.longitude_deg)
    sin_lat0, cos_lat0 = math.sin(lat0), math.cos(lat0)
    sin_lat, cos_lat = math.sin(lat), math.cos(lat)
    d_lon = lon - lon0
    cos_d_lon = math.cos(d_lon)
    c = math.acos(max(-1.0, min(1.0, sin_lat0 * sin_lat + cos_lat0 * cos_lat * cos_d_lon)))
    k = c / math.sin(c) if c > 0.0 else 1.0
    north = k * (cos_lat0 * sin_lat - sin_lat0 * cos_lat * cos_d_lon) * EARTH_RADIUS_M
    east = k * cos_lat * math.sin(d_lon) * EARTH_RADIUS_M
    return north, east, origin.altitude_m - point.altitude_m


def geodetic_from_ned(origin: Geodetic, ned_m: Vector3) -> Geodetic:
    """The point at ``ned_m`` (m) in the local NED frame around ``origin``."""
    north, east, down = ned_m
    x, y = north / EARTH_RADIUS_M, east / EARTH_RADIUS_M
    c = math.hypot(x, y)
    lat0, lon0 = math.radians(origin.latitude_deg), math.radians(origin.longitude_deg)
    if c > 0.0:
        sin_c, cos_c = math.sin(c), math.cos(c)
        sin_lat0, cos_lat0 = math.sin(lat0), math.cos(lat0)
        lat = math.asin(cos_c * sin_lat0 + x * sin_c * cos_lat0 / c)
        lon = lon0 + math.atan2(y * sin_c, c * cos_lat0 * cos_c - x * sin_lat0 * sin_c)
    else:
        lat, lon = lat0, lon0
    lon_deg = (math.degrees(lon) + 180.0) % 360.0 - 180.0
    return Geodetic(math.degrees(lat), lon_deg, origin.altitude_m - down)


def distance_m(a: Geodetic, b: Geodetic) -> float:
    """Straight-line distance between two points in a local frame around ``a``, m."""
    return math.hypot(*ned_from_geodetic(a, b))


@dataclass(frozen=True)
class FrameTransform:
    """One autopilot's local NED frame <-> the fleet frame.

    ``local_origin`` is the geodetic origin of the autopilot's local frame (its
    GPS_GLOBAL_ORIGIN), ``fleet_origin`` the fleet frame's. ``IDENTITY`` (both None) is for a
    vehicle whose local frame is the fleet frame: motion capture, or a vehicle flown alone
    before any fleet frame is set. ``ground_down_m``: the local down of the vehicle's take-off
    ground, which is the fleet frame's down 0 (``AltitudeReference.TAKE_OFF``); None takes
    altitudes from the origins (``GPS``).
    """

    local_origin: Geodetic | None = None
    fleet_origin: Geodetic | None = None
    ground_down_m: float | None = None
    yaw_rad: float = field(init=False, default=0.0)
    """Heading of the local frame's north axis in the fleet frame, rad."""
    _cos: float = field(init=False, default=1.0, repr=False, compare=False)
    _sin: float = field(init=False, default=0.0, repr=False, compare=False)

    def __post_init__(self) -> None:
        if (self.local_origin is None) != (self.fleet_origin is None):
            raise ValueError("a frame transform needs both origins, or neither (identity)")
        if self.ground_down_m is not None and not math.isfinite(self.ground_down_m):
            raise ValueError(f"ground_down_m must be finite, got {self.ground_down_m}")
        yaw = 0.0
        if self.local_origin is not None and self.fleet_origin is not None:
            # The local north axis seen from the fleet frame, 1 km long (the projection is
            # smooth: its turn over that length is far below a microradian).
            north = geodetic_from_ned(self.local_origin, (1000.0, 0.0, 0.0))
            a = ned_from_geodetic(self.fleet_origin, self.local_origin)
            b = ned_from_geodetic(self.fleet_origin, north)
            yaw = math.atan2(b[1] - a[1], b[0] - a[0])
        object.__setattr__(self, "yaw_rad", yaw)
        object.__setattr__(self, "_cos", math.cos(yaw))
        object.__setattr__(self, "_sin", math.sin(yaw))

    @property
    def identity(self) -> bool:
        return self.local_origin is None

    def position_to_fleet(self, local_ned_m: Vector3) -> Vector3:
        if self.local_origin is None or self.fleet_origin is None:
            return local_ned_m
        north, east, down = ned_from_geodetic(
            self.fleet_origin, geodetic_from_ned(self.local_origin, local_ned_m)
        )
        if self.ground_down_m is not None:
            down = local_ned_m[2] - self.ground_down_m
        return north, east, down

    def position_to_local(self, fleet_ned_m: Vector3) -> Vector3:
        if self.local_origin is None or self.fleet_origin is None:
            return fleet_ned_m
        north, east, down = ned_from_geodetic(
            self.local_origin, geodetic_from_ned(self.fleet_origin, fleet_ned_m)
        )
        if self.ground_down_m is not None:
            down = fleet_ned_m[2] + self.ground_down_m
        return north, east, down

    def vector_to_fleet(self, local: Vector3) -> Vector3:
        return self._turn(local, 1.0)

    def vector_to_local(self, fleet: Vector3) -> Vector3:
        return self._turn(fleet, -1.0)

    def yaw_to_fleet(self, yaw_rad: float) -> float:
        return _wrap_pi(yaw_rad + self.yaw_rad) if self.yaw_rad else yaw_rad

    def yaw_to_local(self, yaw_rad: float) -> float:
        return _wrap_pi(yaw_rad - self.yaw_rad) if self.yaw_rad else yaw_rad

    def quaternion_to_fleet(self, q_wxyz: Quaternion) -> Quaternion:
        """An attitude (body FRD -> local NED) as body FRD -> fleet NED."""
        if not self.yaw_rad:
            return q_wxyz
        half = 0.5 * self.yaw_rad
        cz, sz = math.cos(half), math.sin(half)
        w, x, y, z = q_wxyz
        # (cz, 0, 0, sz) * q: a turn about the down axis, applied in the world frame.
        return (cz * w - sz * z, cz * x - sz * y, cz * y + sz * x, cz * z + sz * w)

    def _turn(self, v: Vector3, sign: float) -> Vector3:
        if not self.yaw_rad:
            return v
        c, s = self._cos, sign * self._sin
        return (c * v[0] - s * v[1], s * v[0] + c * v[1], v[2])


IDENTITY = FrameTransform()


def _wrap_pi(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


__all__ = [
    "EARTH_RADIUS_M",
    "IDENTITY",
    "AltitudeReference",
    "FrameMode",
    "FrameTransform",
    "Geodetic",
    "distance_m",
    "geodetic_from_ned",
    "ned_from_geodetic",
]

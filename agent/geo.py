"""Shared-frame geodesy: WGS84 geodetic <-> a local NED frame at a fixed origin.

Used by the mock autopilot (truth NED -> GLOBAL_POSITION_INT) and by the agent
(GLOBAL_POSITION_INT -> the swarm's shared NED frame), so both sides must use
exactly these functions.

Definition of the frame (why not a plain flat-earth formula): north/east are the
coordinates in the WGS84 tangent plane at the origin of the point *taken at the
origin's altitude* (exact, via ECEF); down is minus the altitude difference.
Consequences:
  * north/east are accurate to well under a centimetre within tens of km
    (orthographic foreshortening is s^3 / (6 R^2): 0.1 mm at 3 km), whereas
    the equirectangular shortcut ``east = N(lat0) cos(lat0) dlon`` is off by
    about ``east * tan(lat) * dlat`` (1.4 m at 3 km N / 3 km E at 45 deg);
  * two vehicles at the same AMSL altitude have the same ``down`` however far
    apart they are (the tangent plane itself would put a point 3 km away 0.7 m
    lower), which is what altitude floors and vertical separation need.
  * the price: horizontal coordinates are scaled for the origin's altitude, so
    at dh above it true horizontal distances are longer by a factor 1 + dh/R
    (1.6 cm per km at 100 m), a deliberate trade for "climbing changes only down".
The inverse is solved by a short fixed-point iteration and round-trips to
below a micrometre. Cost: ~1 us (to_ned) / ~5 us (to_geodetic) per point.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_B_M = WGS84_A_M * (1.0 - WGS84_F)
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)
WGS84_EP2 = WGS84_E2 / (1.0 - WGS84_E2)


@dataclass(frozen=True, slots=True)
class GeoPoint:
    """A WGS84 position: latitude/longitude in degrees, altitude AMSL in metres.

    (AMSL vs ellipsoid height does not matter for the local frame as long as
    both points use the same datum; MAVLink GLOBAL_POSITION_INT.alt is AMSL.)
    """

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m"):
            value = getattr(self, name)
            if not math.isfinite(value):
                raise ValueError(f"GeoPoint.{name} must be finite, got {value!r}")
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ValueError(f"GeoPoint.lat_deg must be in [-90, 90], got {self.lat_deg}")
        if not -180.0 <= self.lon_deg <= 360.0:
            raise ValueError(f"GeoPoint.lon_deg must be in [-180, 360], got {self.lon_deg}")


def prime_vertical_radius_m(lat_rad: float) -> float:
    """N(lat): radius of curvature in the prime vertical (east-west)."""
    s = math.sin(lat_rad)
    return WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s * s)


def meridian_radius_m(lat_rad: float) -> float:
    """M(lat): radius of curvature in the meridian (north-south)."""
    s = math.sin(lat_rad)
    return WGS84_A_M * (1.0 - WGS84_E2) / (1.0 - WGS84_E2 * s * s) ** 1.5


def _ecef(lat_rad: float, lon_rad: float, h_m: float) -> tuple[float, float, float]:
    sl = math.sin(lat_rad)
    cl = math.cos(lat_rad)
    n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * sl * sl)
    r = (n + h_m) * cl
    return r * math.cos(lon_rad), r * math.sin(lon_rad), (n * (1.0 - WGS84_E2) + h_m) * sl


def _geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    """ECEF -> (lat_rad, lon_rad, h_m): Bowring's formula with one refinement."""
    p = math.hypot(x, y)
    lon = math.atan2(y, x)
    beta = math.atan2(z * WGS84_A_M, p * WGS84_B_M)
    lat = 0.0
    for _ in range(2):
        sb = math.sin(beta)
        cb = math.cos(beta)
        lat = math.atan2(z + WGS84_EP2 * WGS84_B_M * sb * sb * sb, p - WGS84_E2 * WGS84_A_M * cb * cb * cb)
        beta = math.atan((1.0 - WGS84_F) * math.tan(lat))
    sl = math.sin(lat)
    cl = math.cos(lat)
    n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * sl * sl)
    if cl > 1e-9:
        h = p / cl - n
    else:  # at a pole
        h = abs(z) - n * (1.0 - WGS84_E2)
    return lat, lon, h


class LocalFrame:
    """Precomputed NED frame at one origin (the functions below cache these)."""

    __slots__ = ("origin", "_lat0", "_lon0", "_alt0", "_o", "_sl", "_cl", "_so", "_co")

    def __init__(self, origin: GeoPoint) -> None:
        self.origin = origin
        self._lat0 = math.radians(origin.lat_deg)
        self._lon0 = math.radians(origin.lon_deg)
        self._alt0 = origin.alt_m
        self._o = _ecef(self._lat0, self._lon0, self._alt0)
        self._sl = math.sin(self._lat0)
        self._cl = math.cos(self._lat0)
        self._so = math.sin(self._lon0)
        self._co = math.cos(self._lon0)

    def to_ned(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        x, y, z = _ecef(math.radians(lat_deg), math.radians(lon_deg), self._alt0)
        dx = x - self._o[0]
        dy = y - self._o[1]
        dz = z - self._o[2]
        east = -self._so * dx + self._co * dy
        north = -self._sl * self._co * dx - self._sl * self._so * dy + self._cl * dz
        return north, east, self._alt0 - alt_m

    def to_geodetic(self, north_m: float, east_m: float, down_m: float) -> tuple[float, float, float]:
        sl, cl, so, co = self._sl, self._cl, self._so, self._co
        # Start below the tangent plane by the curvature drop, then correct.
        up = -(north_m * north_m + east_m * east_m) / (2.0 * WGS84_A_M)
        bx = -so * east_m - sl * co * north_m
        by = co * east_m - sl * so * north_m
        bz = cl * north_m
        ux, uy, uz = cl * co, cl * so, sl
        lat = lon = 0.0
        for _ in range(4):
            x = self._o[0] + bx + up * ux
            y = self._o[1] + by + up * uy
            z = self._o[2] + bz + up * uz
            lat, lon, h = _geodetic(x, y, z)
            err = h - self._alt0
            if abs(err) < 1e-7:
                break
            up -= err
        lon_deg = math.degrees(lon)
        return math.degrees(lat), lon_deg, self._alt0 - down_m

    # -- vectorised ---------------------------------------------------------
    def to_ned_many(self, lat_deg: np.ndarray, lon_deg: np.ndarray, alt_m: np.ndarray) -> np.ndarray:
        lat = np.radians(np.asarray(lat_deg, dtype=float))
        lon = np.radians(np.asarray(lon_deg, dtype=float))
        alt = np.asarray(alt_m, dtype=float)
        sl = np.sin(lat)
        n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * sl * sl)
        r = (n + self._alt0) * np.cos(lat)
        dx = r * np.cos(lon) - self._o[0]
        dy = r * np.sin(lon) - self._o[1]
        dz = (n * (1.0 - WGS84_E2) + self._alt0) * sl - self._o[2]
        east = -self._so * dx + self._co * dy
        north = -self._sl * self._co * dx - self._sl * self._so * dy + self._cl * dz
        return np.stack(np.broadcast_arrays(north, east, self._alt0 - alt), axis=-1)

    def to_geodetic_many(self, ned_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ned = np.asarray(ned_m, dtype=float)
        north, east, down = ned[..., 0], ned[..., 1], ned[..., 2]
        sl, cl, so, co = self._sl, self._cl, self._so, self._co
        up = -(north * north + east * east) / (2.0 * WGS84_A_M)
        bx = self._o[0] - so * east - sl * co * north
        by = self._o[1] + co * east - sl * so * north
        bz = self._o[2] + cl * north
        lat = lon = np.zeros_like(north)
        for _ in range(4):
            x = bx + up * (cl * co)
            y = by + up * (cl * so)
            z = bz + up * sl
            p = np.hypot(x, y)
            lon = np.arctan2(y, x)
            beta = np.arctan2(z * WGS84_A_M, p * WGS84_B_M)
            for _ in range(2):
                sb = np.sin(beta)
                cb = np.cos(beta)
                lat = np.arctan2(z + WGS84_EP2 * WGS84_B_M * sb**3, p - WGS84_E2 * WGS84_A_M * cb**3)
                beta = np.arctan((1.0 - WGS84_F) * np.tan(lat))
            s = np.sin(lat)
            nn = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * s * s)
            h = p / np.cos(lat) - nn
            up = up - (h - self._alt0)
        return np.degrees(lat), np.degrees(lon), self._alt0 - down


@functools.lru_cache(maxsize=64)
def local_frame(origin: GeoPoint) -> LocalFrame:
    """The (cached) frame for an origin; GeoPoint is frozen, so it is a safe key."""
    return LocalFrame(origin)


def geodetic_to_ned(origin: GeoPoint, point: GeoPoint) -> np.ndarray:
    """``point`` in the NED frame at ``origin``, metres, shape (3,)."""
    return np.array(local_frame(origin).to_ned(point.lat_deg, point.lon_deg, point.alt_m))


def ned_to_geodetic(origin: GeoPoint, ned_m: np.ndarray | tuple[float, float, float]) -> GeoPoint:
    """Inverse of :func:`geodetic_to_ned`."""
    n, e, d = (float(v) for v in ned_m)
    lat, lon, alt = local_frame(origin).to_geodetic(n, e, d)
    return GeoPoint(lat, lon, alt)


def geodetic_to_ned_many(
    origin: GeoPoint, lat_deg: np.ndarray, lon_deg: np.ndarray, alt_m: np.ndarray
) -> np.ndarray:
    """Vectorised :func:`geodetic_to_ned`: arrays of lat/lon/alt -> (..., 3) NED."""
    return local_frame(origin).to_ned_many(lat_deg, lon_deg, alt_m)


def ned_to_geodetic_many(origin: GeoPoint, ned_m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vectorised :func:`ned_to_geodetic`: (..., 3) NED -> (lat_deg, lon_deg, alt_m) arrays."""
    return local_frame(origin).to_geodetic_many(ned_m)

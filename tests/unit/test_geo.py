"""agent.geo: the shared NED frame. Checked against independent references (the
standard WGS84 degree-length series and Vincenty's inverse), not against itself."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.geo import (
    GeoPoint,
    geodetic_to_ned,
    geodetic_to_ned_many,
    meridian_radius_m,
    ned_to_geodetic,
    ned_to_geodetic_many,
    prime_vertical_radius_m,
)

ZURICH = GeoPoint(47.397742, 8.545594, 488.0)
#: Mean Earth radius, for error bounds only (the frame itself is exact WGS84).
EARTH_RADIUS_M = 6371e3

origins = st.builds(
    GeoPoint,
    st.floats(-80.0, 80.0),
    st.floats(-179.0, 179.0),
    st.floats(-100.0, 3000.0),
)
offsets = st.tuples(st.floats(-5000.0, 5000.0), st.floats(-5000.0, 5000.0), st.floats(-500.0, 500.0))


def vincenty_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Vincenty's inverse formula on WGS84 (independent reference for ellipsoidal distance)."""
    a, f = 6378137.0, 1 / 298.257223563
    b = (1 - f) * a
    u1 = math.atan((1 - f) * math.tan(math.radians(lat1)))
    u2 = math.atan((1 - f) * math.tan(math.radians(lat2)))
    big_l = math.radians(lon2 - lon1)
    lam = big_l
    for _ in range(200):
        sl, cl = math.sin(lam), math.cos(lam)
        sin_sigma = math.hypot(math.cos(u2) * sl, math.cos(u1) * math.sin(u2) - math.sin(u1) * math.cos(u2) * cl)
        if sin_sigma == 0:
            return 0.0
        cos_sigma = math.sin(u1) * math.sin(u2) + math.cos(u1) * math.cos(u2) * cl
        sigma = math.atan2(sin_sigma, cos_sigma)
        sin_alpha = math.cos(u1) * math.cos(u2) * sl / sin_sigma
        cos2_alpha = 1 - sin_alpha**2
        cos_2sm = cos_sigma - 2 * math.sin(u1) * math.sin(u2) / cos2_alpha if cos2_alpha else 0.0
        c = f / 16 * cos2_alpha * (4 + f * (4 - 3 * cos2_alpha))
        lam_prev = lam
        lam = big_l + (1 - c) * f * sin_alpha * (
            sigma + c * sin_sigma * (cos_2sm + c * cos_sigma * (-1 + 2 * cos_2sm**2))
        )
        if abs(lam - lam_prev) < 1e-13:
            break
    u_sq = cos2_alpha * (a * a - b * b) / (b * b)
    big_a = 1 + u_sq / 16384 * (4096 + u_sq * (-768 + u_sq * (320 - 175 * u_sq)))
    big_b = u_sq / 1024 * (256 + u_sq * (-128 + u_sq * (74 - 47 * u_sq)))
    d_sigma = big_b * sin_sigma * (
        cos_2sm
        + big_b / 4 * (cos_sigma * (-1 + 2 * cos_2sm**2) - big_b / 6 * cos_2sm * (-3 + 4 * sin_sigma**2) * (-3 + 4 * cos_2sm**2))
    )
    return b * big_a * (sigma - d_sigma)


@settings(max_examples=200, deadline=None)
@given(origins, offsets)
def test_ned_geodetic_ned_round_trip(origin: GeoPoint, ned: tuple[float, float, float]) -> None:
    back = geodetic_to_ned(origin, ned_to_geodetic(origin, ned))
    np.testing.assert_allclose(back, ned, atol=1e-6)


@settings(max_examples=200, deadline=None)
@given(origins, st.floats(-0.04, 0.04), st.floats(-0.04, 0.04), st.floats(-500.0, 500.0))
def test_geodetic_ned_geodetic_round_trip(origin: GeoPoint, dlat: float, dlon: float, dalt: float) -> None:
    p = GeoPoint(origin.lat_deg + dlat, origin.lon_deg + dlon, origin.alt_m + dalt)
    q = ned_to_geodetic(origin, geodetic_to_ned(origin, p))
    assert q.lat_deg == pytest.approx(p.lat_deg, abs=1e-10)
    assert q.lon_deg == pytest.approx(p.lon_deg, abs=1e-10)
    assert q.alt_m == pytest.approx(p.alt_m, abs=1e-9)


def test_origin_maps_to_zero_and_down_is_minus_altitude_difference() -> None:
    np.testing.assert_allclose(geodetic_to_ned(ZURICH, ZURICH), 0.0, atol=1e-9)
    far = GeoPoint(ZURICH.lat_deg + 0.02, ZURICH.lon_deg - 0.03, ZURICH.alt_m + 37.5)
    # Same AMSL altitude difference -> same down, however far away (not the tangent-plane drop).
    assert geodetic_to_ned(ZURICH, far)[2] == pytest.approx(-37.5, abs=1e-12)


@pytest.mark.parametrize("lat_deg", [0.0, 30.0, 45.0, 60.0, -33.9])
def test_degree_lengths_match_the_standard_wgs84_series(lat_deg: float) -> None:
    """Length of a degree of latitude/longitude (standard series, good to ~1 cm per degree)."""
    phi = math.radians(lat_deg)
    m_per_deg_lat = 111132.954 - 559.822 * math.cos(2 * phi) + 1.175 * math.cos(4 * phi)
    m_per_deg_lon = 111412.84 * math.cos(phi) - 93.5 * math.cos(3 * phi) + 0.118 * math.cos(5 * phi)
    origin = GeoPoint(lat_deg, 10.0, 100.0)
    step = 0.001  # ~111 m: the series is exact to far below 1 mm at this size
    north = geodetic_to_ned(origin, GeoPoint(lat_deg + step / 2, 10.0, 100.0))[0] - geodetic_to_ned(
        origin, GeoPoint(lat_deg - step / 2, 10.0, 100.0)
    )[0]
    east = geodetic_to_ned(origin, GeoPoint(lat_deg, 10.0 + step, 100.0))[1]
    assert north == pytest.approx(m_per_deg_lat * step, abs=2e-3)
    assert east == pytest.approx(m_per_deg_lon * step, abs=2e-3)
    assert math.radians(step) * meridian_radius_m(phi) == pytest.approx(m_per_deg_lat * step, abs=2e-3)
    assert math.radians(step) * prime_vertical_radius_m(phi) * math.cos(phi) == pytest.approx(m_per_deg_lon * step, abs=2e-3)


@settings(max_examples=100, deadline=None)
@given(
    st.floats(-70.0, 70.0),
    st.floats(-3000.0, 3000.0),
    st.floats(-3000.0, 3000.0),
    st.floats(-3000.0, 3000.0),
    st.floats(-3000.0, 3000.0),
)
def test_horizontal_distances_match_vincenty_to_a_centimetre(lat0: float, n1: float, e1: float, n2: float, e2: float) -> None:
    """Within a few km, Euclidean distance in the frame = ellipsoidal distance (to 1 cm).
    (Origin on the ellipsoid: Vincenty measures there; at altitude h distances are (R+h)/R longer.)"""
    origin = GeoPoint(lat0, 20.0, 0.0)
    a = ned_to_geodetic(origin, (n1, e1, 0.0))
    b = ned_to_geodetic(origin, (n2, e2, 0.0))
    d_frame = math.hypot(n1 - n2, e1 - e2)
    d_true = vincenty_m(a.lat_deg, a.lon_deg, b.lat_deg, b.lon_deg)
    assert d_frame == pytest.approx(d_true, abs=0.01)


def test_known_distance_north_east_at_zurich() -> None:
    """3 km north and 3 km east: the naive equirectangular shortcut is off by ~1.5 m here; we are not."""
    origin = GeoPoint(ZURICH.lat_deg, ZURICH.lon_deg, 0.0)
    p = ned_to_geodetic(origin, (3000.0, 3000.0, 0.0))
    assert vincenty_m(origin.lat_deg, origin.lon_deg, p.lat_deg, p.lon_deg) == pytest.approx(3000.0 * math.sqrt(2), abs=0.005)
    naive_east_m = math.radians(p.lon_deg - origin.lon_deg) * prime_vertical_radius_m(math.radians(origin.lat_deg)) * math.cos(
        math.radians(origin.lat_deg)
    )
    assert abs(naive_east_m - 3000.0) > 1.0  # the shortcut really is wrong by metres: this test can tell


def _ecef_m(p: GeoPoint) -> np.ndarray:
    """Textbook geodetic -> ECEF (independent of agent.geo)."""
    a, e2 = 6378137.0, (1 / 298.257223563) * (2 - 1 / 298.257223563)
    lat, lon = math.radians(p.lat_deg), math.radians(p.lon_deg)
    n = a / math.sqrt(1 - e2 * math.sin(lat) ** 2)
    return np.array(
        [(n + p.alt_m) * math.cos(lat) * math.cos(lon), (n + p.alt_m) * math.cos(lat) * math.sin(lon), (n * (1 - e2) + p.alt_m) * math.sin(lat)]
    )


@settings(max_examples=100, deadline=None)
@given(origins, offsets, offsets)
def test_distances_at_altitude_are_true_straight_line_distances(origin: GeoPoint, a, b) -> None:
    """Two vehicles at the origin's altitude (any, e.g. 488 m AMSL): frame distance = true chord
    in ECEF to within each point's orthographic foreshortening, rho^3 / (6 R^2) at a distance rho
    from the origin, plus 0.1 mm: 0.1 mm within 1 km, 1.1 mm for a point 7 km out (hypothesis
    found a 6.9 km pair 1.0 mm off, so a flat 1 mm did not hold on this domain). (At dh above
    the origin's altitude, true horizontal distances are longer by the factor 1 + dh/R: 1.6 cm
    per km at 100 m. The frame keeps "vertical motion changes only down" instead; see the module
    docstring.)"""
    a = (a[0], a[1], 0.0)
    b = (b[0], b[1], 0.0)
    chord = np.linalg.norm(_ecef_m(ned_to_geodetic(origin, a)) - _ecef_m(ned_to_geodetic(origin, b)))
    foreshortening_m = (math.hypot(a[0], a[1]) ** 3 + math.hypot(b[0], b[1]) ** 3) / (6 * EARTH_RADIUS_M**2)
    assert math.dist(a, b) == pytest.approx(chord, abs=1e-4 + foreshortening_m)


def test_vectorised_versions_agree_with_scalar() -> None:
    rng = np.random.default_rng(3)
    ned = rng.uniform(-4000, 4000, size=(50, 3))
    lat, lon, alt = ned_to_geodetic_many(ZURICH, ned)
    for k in range(ned.shape[0]):
        g = ned_to_geodetic(ZURICH, ned[k])
        assert lat[k] == pytest.approx(g.lat_deg, abs=1e-11)
        assert lon[k] == pytest.approx(g.lon_deg, abs=1e-11)
        assert alt[k] == pytest.approx(g.alt_m, abs=1e-9)
    np.testing.assert_allclose(geodetic_to_ned_many(ZURICH, lat, lon, alt), ned, atol=1e-6)


@pytest.mark.parametrize(
    "args",
    [(float("nan"), 0.0, 0.0), (91.0, 0.0, 0.0), (0.0, float("inf"), 0.0), (0.0, 0.0, float("nan"))],
)
def test_geopoint_rejects_bad_numbers(args: tuple[float, float, float]) -> None:
    with pytest.raises(ValueError, match="GeoPoint"):
        GeoPoint(*args)

import numpy as np
import pytest

from slicecli.geo import (EARTH_RADIUS_M, haversine_m, latlon_to_local, latlon_to_tile_pixel,
                          local_to_latlon)


def test_haversine_closed_forms():
    # One degree of latitude is R * pi / 180 on the sphere; a quarter meridian is R * pi / 2.
    assert haversine_m(10.0, 20.0, 11.0, 20.0) == pytest.approx(EARTH_RADIUS_M * np.pi / 180, rel=1e-12)
    assert haversine_m(0.0, 0.0, 90.0, 0.0) == pytest.approx(EARTH_RADIUS_M * np.pi / 2, rel=1e-12)
    # Along the equator, longitude is arc length too.
    assert haversine_m(0.0, 0.0, 0.0, 2.0) == pytest.approx(EARTH_RADIUS_M * 2 * np.pi / 180, rel=1e-12)


def test_local_projection_round_trip_and_scale():
    lat0, lon0 = 40.0, -75.0
    e = np.array([0.0, 123.4, -2000.0])
    n = np.array([0.0, -55.5, 1500.0])
    lat, lon = local_to_latlon(e, n, lat0, lon0)
    e2, n2 = latlon_to_local(lat, lon, lat0, lon0)
    np.testing.assert_allclose(e2, e, atol=1e-9)
    np.testing.assert_allclose(n2, n, atol=1e-9)
    # Over 2.5 km the local projection agrees with the great circle to 1e-4 relative.
    d = haversine_m(lat0, lon0, lat[2], lon[2])
    assert d == pytest.approx(np.hypot(2000.0, 1500.0), rel=1e-4)


def test_tile_pixel_real_vigor_example():
    # SPEC 5.1's Chicago line: offsets (23, -29) say x = 320 + 29, y = 320 + 23; the names agree
    # to the real labels' precision (integer pixels, a measured m/px): about a pixel.
    x, y = latlon_to_tile_pixel(41.877949, -87.689396, 41.877971796211014, -87.68943505304125,
                                0.111262, 640)
    assert abs(x - 349.0) < 1.0 and abs(y - 343.0) < 1.0
    # The semi-positive of the same line (same tile latitude, d0 = 20) is ~3 px off in y: in the
    # real file only the positives carry the corrected labels, so no such check for the others.
    x, y = latlon_to_tile_pixel(41.877949, -87.689396, 41.877971796211014, -87.68899446364951,
                                0.111262, 640)
    assert abs(x - 20.0) < 1.5 and abs(y - 343.0) < 1.0

import numpy as np
import pytest

from slicecli.errors import SlicecliError
from slicecli.geo import haversine_m, latlon_to_local
from slicecli.retrieval.gps import (distances_to_tiles, read_gps_csv, restricted_search, simulate_gps,
                                    within_radius)

# tiles on a line going east from (40, -75) every 100 m; one query at the origin
LAT0, LON0 = 40.0, -75.0
DLON = 100.0 / (np.pi / 180 * 6371008.8 * np.cos(np.radians(LAT0)))
TLAT = np.full(6, LAT0)
TLON = LON0 + DLON * np.arange(6)


def test_within_radius_and_distances():
    cand = within_radius([LAT0], [LON0], TLAT, TLON, 250.0)
    assert cand([0]).tolist() == [[True, True, True, False, False, False]]
    d = distances_to_tiles([LAT0], [LON0], TLAT, TLON, np.array([[3, -1]]))
    assert d[0, 0] == pytest.approx(300.0, abs=0.5) and np.isnan(d[0, 1])


def test_restricted_search_only_returns_candidates():
    t = np.eye(6, dtype=np.float32)
    q = np.array([[0.1, 0.2, 0.3, 0.9, 0.8, 0.0], [0.0] * 5 + [1.0]], np.float32)
    cand = within_radius([LAT0, LAT0], [LON0, LON0], TLAT, TLON, 250.0)
    s, i = restricted_search(q, t, 4, cand, chunk=1)
    assert i[0].tolist() == [2, 1, 0, -1]  # the best tiles 3, 4 are beyond 250 m
    assert np.isneginf(s[0, 3])
    assert i[1].tolist() == [0, 1, 2, -1]  # zero scores: ties broken by tile index


def test_simulated_noise_is_seeded_and_scaled():
    lat = np.full(4000, LAT0)
    lon = np.full(4000, LON0)
    a = simulate_gps(lat, lon, 20.0, seed=3)
    b = simulate_gps(lat, lon, 20.0, seed=3)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])
    e, n = latlon_to_local(a[0], a[1], LAT0, LON0)
    assert np.std(e) == pytest.approx(20.0, rel=0.05) and np.std(n) == pytest.approx(20.0, rel=0.05)
    z = simulate_gps(lat[:3], lon[:3], 0.0)
    assert np.allclose(haversine_m(z[0], z[1], lat[:3], lon[:3]), 0.0)
    with pytest.raises(SlicecliError):
        simulate_gps(lat, lon, -1.0)


def test_read_gps_csv(tmp_path):
    p = tmp_path / "gps.csv"
    p.write_text("query_id,lat,lon\r\nb,40.1,-75.2\r\na,40.0,-75.0\r\nextra,1,2\r\n")
    lat, lon = read_gps_csv(p, ["a", "b"])
    assert lat.tolist() == [40.0, 40.1] and lon.tolist() == [-75.0, -75.2]
    with pytest.raises(SlicecliError, match=r"gps.csv: no GPS fix for 1 of 3 queries \(first: c\)"):
        read_gps_csv(p, ["a", "b", "c"])
    p.write_text("query_id,lat,lon\na,40.0,-75.0\na,40.0,-75.0\n")
    with pytest.raises(SlicecliError, match="line 3.*duplicate"):
        read_gps_csv(p, ["a"])
    p.write_text("query_id,lat,lon\na,91,-75.0\n")
    with pytest.raises(SlicecliError, match="line 2.*out of range"):
        read_gps_csv(p, ["a"])
    p.write_text("query_id,lat\na,40\n")
    with pytest.raises(SlicecliError, match="missing column"):
        read_gps_csv(p, ["a"])

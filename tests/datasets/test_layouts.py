"""The layout door: each layout's tile centres (the Retrieval/GPS rows of the report measure
their avg_m from them)."""
import pytest

from slicecli.datasets import tile_centres


def test_tile_centres_both_layouts(tmp_path):
    """VIGOR parses the tile name, DReSS-D reads each tile's tl_pos.txt (corners 'lon lat') and
    takes pixel (S/2, S/2)."""
    names = [f"satellite_{40 + 0.001 * i:.6f}_-74.000000.png" for i in (1, 3)]
    lat, lon = tile_centres(names)
    assert lat.tolist() == pytest.approx([40.001, 40.003]) and lon.tolist() == [-74.0, -74.0]
    S = 100
    for flag, (tl, br) in {"f1": ((10.0, 50.0), (10.01, 49.99)), "f2": ((-3.0, -20.0), (-2.98, -20.02))}.items():
        d = tmp_path / "Town" / "sat_img" / flag
        d.mkdir(parents=True)
        (d / "tl_pos.txt").write_text(f"{tl[0]} {tl[1]}\n{br[0]} {br[1]}\n")
    lat, lon = tile_centres(["f2/tile.png", "f1/tile.png", "f2/tile.png"], "dress-d", root=tmp_path, city="Town",
                            tile_size=S)
    # pixel centres at integers: pixel S/2 lies (S/2 + 0.5) pixels of (br - tl) / S from the corner
    assert lon.tolist() == pytest.approx([-3.0 + 50.5 * 0.0002, 10.0 + 50.5 * 0.0001, -3.0 + 50.5 * 0.0002], abs=1e-12)
    assert lat.tolist() == pytest.approx([-20.0 - 50.5 * 0.0002, 50.0 - 50.5 * 0.0001, -20.0 - 50.5 * 0.0002],
                                         abs=1e-12)


def test_vigor_and_dress_d_tiles_and_pair_scale_are_the_shared_rule(tmp_path):
    """Both folder layouts find a tile as ``ref_id`` under the city's tile folder (VIGOR
    ``satellite/``, DReSS-D ``sat_img/``) and give a pair its query's metres per pixel."""
    from types import SimpleNamespace

    from slicecli.datasets import get_layout
    from slicecli.datasets.types import CityInfo

    for name, folder, ref in (("vigor", "satellite", "satellite_1.0_2.0.png"),
                              ("dress-d", "sat_img", "f7/satellite.jpg")):
        info = CityInfo(tmp_path, "C", 64, 0.5, "test", True, None, 1.0, layout=name)
        lay = get_layout(name)
        assert lay.tile_path(info, ref) == tmp_path / "C" / folder / ref, name
        assert lay.pair_meters_per_pixel(info, SimpleNamespace(meters_per_pixel=0.37), ref) == 0.37, name


def test_positive_square_per_layout():
    """Only VIGOR's grid has a square (its central quarter) that holds every positive's camera."""
    from slicecli.datasets import positive_half

    assert positive_half("vigor") == 0.25
    assert positive_half("dress-d") is None and positive_half("table") is None


def test_square_distance_closed_form():
    import numpy as np

    from slicecli.datasets import square_distance

    got = square_distance([320, 480, 100, 320, np.nan], [320, 300, 330, 0, 1], 640)
    assert got[:4].tolist() == [0.0, 160.0, 220.0, 320.0] and np.isnan(got[4]), "L-infinity px from the centre"


try:
    from hypothesis import given, strategies as st
except ImportError:  # pragma: no cover
    pass
else:
    @given(st.floats(-2000, 2000), st.floats(-2000, 2000), st.sampled_from([256, 512, 640, 1280]))
    def test_square_distance_symmetries(x, y, s):
        """The positive's square is centred and axis-aligned: the distance is the same under the
        tile's reflections and its diagonal swap, scales with the tile, and is >= each axis offset."""
        from slicecli.datasets import square_distance

        import numpy as np

        d = float(square_distance(x, y, s))
        # a reflection rounds s - x and then (s - x) - s/2: two roundings of numbers <= |x| + |y| + s
        tol = 2 * float(np.spacing(abs(x) + abs(y) + s))
        assert abs(d - float(square_distance(s - x, y, s))) <= tol and abs(d - float(square_distance(x, s - y, s))) <= tol
        assert d == float(square_distance(y, x, s)), "the diagonal swap is exact"
        assert float(square_distance(2 * x, 2 * y, 2 * s)) == 2 * d, "doubling is exact in binary floating point"
        assert d >= abs(x - s / 2) and d >= abs(y - s / 2)

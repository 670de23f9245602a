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

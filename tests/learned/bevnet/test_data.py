"""bev-net's training targets against closed form: a marker in the tile lands in the cell the
target says (camera and scene supervision), the heading bin of a known prior error, and the
no-match target where the camera is outside the tile."""
import numpy as np
import pytest

from slicecli.learned.bevnet.data import heading_window, targets, tile_input, to_cell, turn


class _Net:
    res_m, norm_sigma_m = 1.0, 3.0


def test_marker_in_the_tile_lands_in_the_target_cell_for_both_supervisions():
    # a 256 px tile at 0.275 m/px (70.4 m: a 70-cell grid at 1 m); a bright 6 px marker at the camera
    S, mpp = 256, 0.275
    cam_px = np.array([81.0, 170.0])
    tile = np.full((S, S, 3), 40, np.uint8)
    tile[167:173, 78:84] = 255  # centre (80.5, 169.5) px... the marker covers px 78..83, rows 167..172
    feat = tile_input(tile, mpp, _Net)
    Sc = feat.shape[-1]
    assert Sc == 70, "70.4 m at 1 m per cell"
    peak = np.unravel_index(np.argmax(feat[0]), feat[0].shape)  # L (luminance) channel
    centre = to_cell(np.array([80.5, 169.5]), S, Sc)  # the marker's centre in cells
    cam = to_cell(cam_px, S, Sc)
    _, _, anchor, cell, match = targets(cam, [0.0, 90.0], np.array([0.0, -12.0]), 0.0, 15.0, 3, Sc, "camera")
    assert abs(peak[1] - centre[0]) <= 1 and abs(peak[0] - centre[1]) <= 1, "the marker is not where to_cell says"
    assert np.array_equal(cell[0], np.round(cam).astype(int)) and match.all(), "camera target != the camera's cell"
    assert abs(cell[0, 0] - peak[1]) <= 1 and abs(cell[0, 1] - peak[0]) <= 1, "camera target off the marker"
    # scene: the footprint centroid 12 cells ahead (looking north: -y), turned to each azimuth
    _, _, anchor, cell, match = targets(cam, [0.0, 90.0], np.array([0.0, -12.0]), 0.0, 15.0, 3, Sc, "scene")
    assert np.allclose(anchor[0], cam + [0.0, -12.0]), "looking north the scene point is 12 cells up"
    assert np.allclose(anchor[1], cam + [12.0, 0.0]), "looking east (90 deg) it is 12 cells right"
    assert np.array_equal(cell, np.round(anchor).astype(int)) and match.all()


def test_turn_is_bevs_centroid_rotation():
    from slicecli.estimators.bev import BevMatcher

    mask = np.zeros((41, 41), np.float32)
    mask[5:12, 17:22] = 1.0  # a footprint ahead and a little left of the camera (cell 20, 20)
    off = BevMatcher.centroid(mask, 0.0)
    for az in (0.0, 37.0, 90.0, 200.0):
        assert np.allclose(turn(off, az), BevMatcher.centroid(mask, az), atol=1e-12), f"turn differs at {az} deg"


@pytest.mark.parametrize("u, j_expected", [(0.0, 3), (20.0, 2), (-20.0, 4), (44.0, 0), (-44.0, 6), (7.0, 3), (8.0, 2)])
def test_known_prior_error_gives_the_expected_heading_bin(u, j_expected):
    # window noise 45 + margin 5 at 15 deg: J = 3, candidates prior + 15 j, j = -3..3 (bins 0..6);
    # the prior is the truth + u, so bin j* has |u + 15 (j* - 3)| minimal
    J = heading_window(50.0, 15.0)
    assert J == 3
    cands, j_star, *_ = targets([10.0, 10.0], [100.0, 350.0], np.zeros(2), u, 15.0, J, 70, "camera")
    assert (j_star == j_expected).all(), f"prior error {u}: bin {j_star}, expected {j_expected}"
    err = (cands[np.arange(2), j_star] - np.array([100.0, 350.0]) + 180.0) % 360.0 - 180.0
    assert (np.abs(err) <= 7.5).all(), "the target bin must be within half a step of the truth"


def test_camera_outside_the_tile_is_no_match():
    # a ring neighbour: the camera 25 cells beyond the right edge of a 70-cell tile
    cam = np.array([94.0, 30.0])
    for sup in ("camera", "scene"):
        _, _, _, _, match = targets(cam, [0.0, 90.0, 180.0, 270.0], np.array([0.0, -12.0]), 0.0, 15.0, 3, 70, sup)
        assert not match.any(), f"{sup}: a camera 25 cells outside (centroid 12 cells) must be no match"
    # a camera just inside: camera supervision matches; scene supervision matches unless the scene
    # point (12 cells ahead) leaves the tile: looking east it is at x = 68 + 12 = 80 > 69
    cam = np.array([68.0, 30.0])
    _, _, _, _, m_cam = targets(cam, [0.0, 90.0, 180.0, 270.0], np.array([0.0, -12.0]), 0.0, 15.0, 3, 70, "camera")
    _, _, _, _, m_sc = targets(cam, [0.0, 90.0, 180.0, 270.0], np.array([0.0, -12.0]), 0.0, 15.0, 3, 70, "scene")
    assert m_cam.all(), "camera inside: camera supervision matches"
    assert list(m_sc) == [True, False, True, True], "scene supervision: only the slice looking out of the tile"


def test_pick_negatives_near_misses_first_then_ring():
    """``neg_near`` near misses (distinct) then ring tiles up to ``negatives``, each kind a
    permutation of ``rng`` (the same draws for the same seed); a short pool gives what it has."""
    from slicecli.errors import SlicecliError
    from slicecli.learned.bevnet.data import pick_negatives
    from slicecli.learned.bevnet.train import BevNetTrainConf
    from slicecli.learned.negatives import NegativeTile

    pool = ([NegativeTile(f"r{j}", (0, 0), "retrieval") for j in range(4)]
            + [NegativeTile(f"g{j}", (0, 0), "ring") for j in range(6)])
    rng = lambda: np.random.default_rng([0, 7])  # noqa: E731
    r = rng()
    expected = [pool[j] for j in r.permutation(4)[:1]] + [pool[4 + j] for j in r.permutation(6)[:1]]
    assert pick_negatives(pool, 2, 1, rng()) == expected
    assert pick_negatives(pool, 2, 1, rng()) == pick_negatives(pool, 2, 1, rng()), "seeded: reproducible"
    three = pick_negatives(pool, 5, 3, rng())
    assert [t.kind for t in three] == ["retrieval"] * 3 + ["ring"] * 2
    assert len({t.path for t in three}) == 5
    assert [t.kind for t in pick_negatives(pool, 3, 0, rng())] == ["ring"] * 3
    assert [t.kind for t in pick_negatives(pool[:2] + pool[4:5], 4, 3, rng())] == ["retrieval"] * 2 + ["ring"]
    # Slice-Loc's false positives come first within the near-miss budget, then the near misses;
    # the draws of a pool without them are the ones above (permutation(0) draws nothing)
    fooled = [NegativeTile(f"f{j}", (0, 0), "sliceloc") for j in range(2)]
    mixed = pick_negatives(pool + fooled, 5, 3, rng())
    assert [t.kind for t in mixed] == ["sliceloc"] * 2 + ["retrieval"] + ["ring"] * 2
    r = rng()
    assert mixed == ([fooled[j] for j in r.permutation(2)[:3]] + [pool[j] for j in r.permutation(4)[:1]]
                     + [pool[4 + j] for j in r.permutation(6)[:2]])
    assert [t.kind for t in pick_negatives(fooled + pool, 3, 1, rng())] == ["sliceloc"] + ["ring"] * 2
    with pytest.raises(SlicecliError, match="neg_near"):
        BevNetTrainConf(negatives=2, neg_near=3)

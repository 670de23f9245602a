"""``localize --estimator bev-net`` on the committed sample: one pose per slice, the scene point =
camera + footprint centroid (bev's geometry), and the no-match path: a no-match logit far above
every score draws every slice's point uniformly (score 0), one far below draws none."""
import csv
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from _helpers import run_cli  # noqa: E402
from slicecli.learned.bevnet.model import BevNet, BevNetConf  # noqa: E402
from slicecli.learned.checkpoint import save_checkpoint  # noqa: E402

ROOT = Path(__file__).resolve().parents[3] / "sample_data" / "vigor_synth"


def _weights(tmp_path, logit):
    torch.manual_seed(0)
    net = BevNet(BevNetConf(channels=4, hidden=4))
    with torch.no_grad():
        net.no_match.fill_(logit / 10.0)
    return save_checkpoint(tmp_path / f"w{logit}.pt", net, config={"model": net.conf.to_dict(), "train": {}}, epoch=0)


def _localize(capsys, tmp_path, w, name, *sets):
    out = tmp_path / f"{name}.csv"
    code, _, err = run_cli(capsys, "localize", "--root", ROOT, "--city", "SynthB", "--split", "same_area_test",
                           "--estimator", "bev-net", "--estimator-set", f"weights={w}", *sets, "--limit", "1",
                           "--rotation-noise", "45", "--seed", "0", "--no-single-shot", "--no-progress", "--out", out)
    assert code == 0, err
    return list(csv.DictReader(open(tmp_path / f"{name}.poses.csv")))


def test_bev_net_through_localize_and_its_no_match_draws(capsys, tmp_path):
    keep = _localize(capsys, tmp_path, _weights(tmp_path, -1000.0), "keep")
    assert len(keep) == 12, "one pose per slice"
    assert all(float(r["score"]) == 1.0 for r in keep), "a no-match logit of -1000: score = 1 - p(no match) = 1"
    xy = lambda rows: np.array([[float(r["x"]), float(r["y"])] for r in rows])  # noqa: E731
    S = 256  # the sample's tiles
    assert (xy(keep) > -S).all() and (xy(keep) < 2 * S).all(), "scene points within a tile side of the tile"
    drawn = _localize(capsys, tmp_path, _weights(tmp_path, 1000.0), "all")
    assert all(float(r["score"]) == 0.0 for r in drawn), "a no-match logit of 1000: p = 1 for every slice"
    p = xy(drawn)
    assert (p >= 0).all() and (p < S).all() and not np.allclose(p, xy(keep)), "drawn points: uniform in the tile"


@pytest.mark.slow
def test_bev_net_runs_on_dress_d(capsys, tmp_path):
    """The estimator does not depend on the layout: a synthetic DReSS-D city (shifted tiles, per-tile
    m/px, o_rand noise) localizes through it like a VIGOR one."""
    from slicecli import synth
    from slicecli.synth.config import make_config

    conf = make_config("sample", "medium", {"world_size_m": 200.0, "panos_per_city": 4, "pano_width": 256,
                                            "pano_height": 128, "seed": 5})
    synth.main(conf, tmp_path / "dress", progress=False, layout="dress-d")
    out = tmp_path / "LOC.csv"
    code, _, err = run_cli(capsys, "localize", "--root", tmp_path / "dress", "--city", conf.cities[0], "--split",
                           "cross_area", "--estimator", "bev-net", "--estimator-set",
                           f"weights={_weights(tmp_path, -1000.0)}", "--no-progress", "--out", out)
    assert code == 0, err
    rows = list(csv.DictReader(open(tmp_path / "LOC.poses.csv")))
    assert len(rows) == 4 * 12 and all(float(r["score"]) == 1.0 for r in rows), "12 slice poses per DReSS-D query"


@pytest.mark.parametrize("bad", ["x", "0", "1.5", "nan"])
def test_bad_match_threshold_is_one_line_naming_the_key(capsys, tmp_path, bad):
    """A match_threshold outside (0, 1] or not a number is refused before any pair: a typo like
    ``match_threshold=x`` was a ValueError traceback, and ``0`` would draw every slice's point."""
    w = _weights(tmp_path, 0.0)
    code, _, err = run_cli(capsys, "localize", "--root", ROOT, "--city", "SynthB", "--split", "same_area_test",
                           "--estimator", "bev-net", "--estimator-set", f"weights={w}",
                           "--estimator-set", f"match_threshold={bad}", "--limit", "1", "--no-progress",
                           "--out", tmp_path / "x.csv")
    assert code != 0 and "match_threshold" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err

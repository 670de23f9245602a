import csv
import json

import numpy as np
import pytest

from _helpers import run_cli
from slicecli.retrieval import RetrieveConf, main, read_retrieval
from slicecli.errors import SlicecliError


def _precomputed(tv, tmp_path, *, wrong=()):
    """Embeddings where every query equals its positive tile, except queries in ``wrong``, which
    equal tile 15 (never a positive)."""
    rng = np.random.default_rng(1)
    t = rng.normal(size=(len(tv["tiles"]), 12))
    where = {n: i for i, n in enumerate(tv["tiles"])}
    q = np.stack([t[15] if i in wrong else t[where[x["positive"]]] for i, x in enumerate(tv["queries"])])
    d = tmp_path / "emb"
    d.mkdir()
    np.save(d / "tiles.npy", t.astype(np.float32))
    np.save(d / "queries.npy", q.astype(np.float32))
    (d / "tile_ids.txt").write_text("\n".join(tv["tiles"]))
    (d / "query_ids.txt").write_text("\n".join(x["id"] for x in tv["queries"]))
    return d


def _rows(p):
    with open(p, newline="") as fh:
        return list(csv.DictReader(fh))


def test_retrieve_precomputed_end_to_end(tiny_vigor, tmp_path, capsys):
    tv = tiny_vigor
    w = _precomputed(tv, tmp_path, wrong={1})
    out = tmp_path / "out" / "RET.csv"
    code, _, err = run_cli(capsys, "retrieve", "--root", tv["root"], "--city", "Tiny", "--encoder", "precomputed",
                           "--weights", w, "--topk", "3", "--out", out, "--index", tmp_path / "t.faiss", "--no-progress")
    assert code == 0, err
    rows = _rows(out)
    assert list(rows[0]) == ["query_id", "rank", "ref_id", "score"]
    assert len(rows) == 3 * 6 and [r["rank"] for r in rows[:3]] == ["1", "2", "3"]
    assert rows[0]["ref_id"] == tv["queries"][0]["positive"] and float(rows[0]["score"]) == pytest.approx(1.0)
    m = json.loads((tmp_path / "out" / "RET.metrics.json").read_text())
    assert m["R@1"] == pytest.approx(500 / 6) and m["tiles"] == 16 and m["R@1%_k"] == 1
    q = _rows(tmp_path / "out" / "RET.queries.csv")
    assert q[1]["pos_rank"] != "0" and q[0]["pos_rank"] == "0"
    assert "R@1 83.33" in err and "built and saved" in err
    assert read_retrieval(out)["q000"][0] == (tv["queries"][0]["positive"], pytest.approx(1.0, abs=1e-5))
    # reuse the index
    code, _, err = run_cli(capsys, "retrieve", "--root", tv["root"], "--city", "Tiny", "--encoder", "precomputed",
                           "--weights", w, "--topk", "3", "--out", out, "--index", tmp_path / "t.faiss", "--no-progress")
    assert code == 0 and "reused" in err
    # another encoder against the same index: one line, nothing clobbered
    before = out.read_bytes()
    code, _, err = run_cli(capsys, "retrieve", "--root", tv["root"], "--city", "Tiny", "--encoder", "polar",
                           "--topk", "3", "--out", out, "--index", tmp_path / "t.faiss", "--no-progress")
    assert code == 2 and err.count("\n") == 1 and "t.faiss" in err and "built with encoder 'precomputed" in err
    assert out.read_bytes() == before


def test_retrieve_polar_and_gps(tiny_vigor, tmp_path, capsys):
    tv = tiny_vigor
    out = tmp_path / "RET.csv"
    code, _, err = run_cli(capsys, "retrieve", "--root", tv["root"], "--city", "Tiny", "--topk", "16",
                           "--gps-noise-m", "5", "--gps-radius-m", "40", "--out", out, "--no-progress")
    assert code == 0, err
    rows = _rows(out)
    assert {"gps_dist_m", "gps_ok"} <= set(rows[0]) and len(rows) == 16 * 6
    ok = [r for r in rows if r["gps_ok"] == "true"]
    assert ok and all(float(r["gps_dist_m"]) <= 40 for r in ok)
    m = json.loads((tmp_path / "RET.metrics.json").read_text())
    g = m["gps"]
    assert g["TP"] + g["FP"] + g["TN"] + g["FN"] == 6 and g["rejected_top1"] == g["TN"] + g["FN"]
    # restrict: only tiles within the radius
    code, _, err = run_cli(capsys, "retrieve", "--root", tv["root"], "--city", "Tiny", "--topk", "16",
                           "--gps-noise-m", "5", "--gps-radius-m", "40", "--gps-mode", "restrict", "--out", out,
                           "--no-progress")
    assert code == 0, err
    rows = _rows(out)
    assert rows and all(r["gps_ok"] == "true" for r in rows) and len(rows) < 16 * 6
    q = _rows(tmp_path / "RET.queries.csv")
    assert all(r["gps_rejected"] == "false" for r in q) and "restricted" in err


def test_gps_csv_and_bad_inputs(tiny_vigor, tmp_path, capsys):
    tv = tiny_vigor
    gps = tmp_path / "gps.csv"
    gps.write_text("query_id,lat,lon\n" + "\n".join(f"{x['id']},{x['lat']},{x['lon']}" for x in tv["queries"][:-1]))
    out = tmp_path / "RET.csv"
    code, _, err = run_cli(capsys, "retrieve", "--root", tv["root"], "--city", "Tiny", "--gps", gps, "--out", out,
                           "--no-progress")
    assert code == 2 and "gps.csv: no GPS fix for 1 of 6 queries (first: q005)" in err and not out.exists()
    code, _, err = run_cli(capsys, "retrieve", "--root", tv["root"], "--city", "Nowhere", "--out", out)
    assert code == 2 and "Nowhere" in err and err.count("\n") == 1
    with pytest.raises(SlicecliError, match="unknown retrieve setting.*topn"):
        RetrieveConf.from_dict({"topn": 3})
    with pytest.raises(SlicecliError, match="either a GPS CSV or"):
        RetrieveConf.from_dict({"gps_csv": "x", "gps_noise_m": 3})


def test_stage_main_matches_chunking(tiny_vigor, tmp_path):
    tv = tiny_vigor
    w = _precomputed(tv, tmp_path, wrong={2, 4})
    a = main({"encoder": "precomputed", "weights": str(w), "topk": 5, "chunk": 1, "progress": False},
             tv["root"], "Tiny", "same_area_test", tmp_path / "a.csv")
    b = main({"encoder": "precomputed", "weights": str(w), "topk": 5, "chunk": 100, "progress": False},
             tv["root"], "Tiny", "same_area_test", tmp_path / "b.csv")
    assert a.read_text() == b.read_text()
    assert (tmp_path / "a.queries.csv").read_text() == (tmp_path / "b.queries.csv").read_text()


SAMPLE = __import__("pathlib").Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth"


@pytest.mark.skipif(not (SAMPLE / "splits" / "SynthA" / "satellite_list.txt").exists(),
                    reason="committed synthetic sample not present")
def test_polar_on_the_committed_sample(tmp_path, capsys):
    out = tmp_path / "RET.csv"
    code, _, err = run_cli(capsys, "retrieve", "--root", SAMPLE, "--city", "SynthA", "--split", "same_area_test",
                           "--encoder", "polar", "--topk", "10", "--index", tmp_path / "a.faiss", "--out", out,
                           "--gps-noise-m", "10", "--gps-radius-m", "100", "--no-progress")
    assert code == 0, err
    m = json.loads((tmp_path / "RET.metrics.json").read_text())
    assert m["queries"] == 12 and m["tiles"] == 144
    assert m["R@1"] <= m["R@5"] <= m["R@10"] and m["R@1"] <= m["hit_rate"]
    assert m["R@10"] > 100 * 10 / 144  # better than chance
    rows = _rows(out)
    q = {r["query_id"]: r for r in _rows(tmp_path / "RET.queries.csv")}
    top1_right = sum(r["ref_id"] == q[r["query_id"]]["positive"] for r in rows if r["rank"] == "1")
    assert top1_right == round(m["R@1"] * 12 / 100)
    g = m["gps"]
    assert g["FN"] == 0 and g["TP"] == top1_right

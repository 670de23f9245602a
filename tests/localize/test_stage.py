"""`slicecli localize --root --city`: image pairs -> slice poses -> OSA-CVL, journal and resume."""

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from _helpers import run_cli
from slicecli.localize.conf import ImageLocalizeConf, output_paths, rotation_for
from slicecli.localize.journal import read_journal

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth"
CITY = "SynthB"


@pytest.fixture
def city_copy(tmp_path):
    """A private copy of one sample city (so tests may break files)."""
    root = tmp_path / "data"
    shutil.copytree(SAMPLE / CITY, root / CITY)
    shutil.copytree(SAMPLE / "splits" / CITY, root / "splits" / CITY)
    return root


def _loc(path):
    return pd.read_csv(path, dtype={"query_id": str, "ref_id": str}, keep_default_na=False)


def test_bev_end_to_end_outputs(tmp_path, capsys):
    out = tmp_path / "loc.csv"
    code, _, err = run_cli(capsys, "localize", "--root", SAMPLE, "--city", CITY, "--estimator", "bev",
                           "--limit", 2, "--out", out, "--no-progress")
    assert code == 0, err
    assert "localizing" not in err and "2 pairs localized" in err
    p = output_paths(out)
    df = _loc(out)
    assert len(df) == 2
    for c in ("query_id", "ref_id", "x", "y", "heading", "lg_nfa", "n_inliers", "inliers", "accepted",
              "lat", "lon", "gt_x", "gt_y", "gt_heading", "loc_err_m", "ori_err_deg", "positive"):
        assert c in df.columns
    meta = json.loads(p["meta"].read_text())
    mpp = meta["meters_per_pixel"]
    np.testing.assert_allclose(df.loc_err_m, np.hypot(df.x - df.gt_x, df.y - df.gt_y) * mpp, atol=1e-5)
    assert df.positive.all()
    # accuracy on the sample (measured: 2.8 and 0.6 m, 1.3 and 2.2 deg, both 1-meaningful); the
    # bounds leave room for float differences between CPUs, not for a broken matcher (its
    # errors are tens of metres, the tile is 70 m wide)
    assert (df.loc_err_m < 5.0).all() and (df.ori_err_deg < 5.0).all() and (df.lg_nfa < 0).all()
    poses = pd.read_csv(p["poses"])
    assert len(poses) == 2 * 12 and {"scene_x", "scene_y", "slice_err_m", "score"} <= set(poses.columns)
    single = pd.read_csv(p["single"])
    assert len(single) == 2 and (single.score <= 1.0).all()
    side = pd.read_csv(p["slices"])
    assert len(side) == 24
    # the slice poses rerun through OSA-CVL alone give the same localization
    out2 = tmp_path / "again.csv"
    assert run_cli(capsys, "localize", "--slice-poses", p["poses"], "--out", out2)[0] == 0
    again = _loc(out2)
    # bit for bit: the poses file is lossless, and OSA-CVL is the same computation
    np.testing.assert_array_equal(again[["x", "y", "heading", "lg_nfa"]], df[["x", "y", "heading", "lg_nfa"]])
    # the orientation noise is the seeded per-query value, and the heading truth follows it
    conf = ImageLocalizeConf()
    for _, r in df.iterrows():
        rot = rotation_for(r.query_id, conf)
        k = round(rot / 360 * 1024)
        assert r.gt_heading == pytest.approx((360 * k / 1024) % 360, abs=1e-6)


def test_resume_after_a_torn_write_neither_loses_nor_duplicates(tmp_path, capsys, monkeypatch):
    import slicecli.localize.stage as L

    done = []  # the pairs each run localized (a run that started over would redo all six)
    real = L.process_batch
    monkeypatch.setattr(L, "process_batch", lambda state, tasks: done.extend(tasks) or real(state, tasks))
    args = ["localize", "--root", SAMPLE, "--city", CITY, "--estimator", "oracle", "--limit", 6]
    full = tmp_path / "full.csv"
    assert run_cli(capsys, *args, "--out", full)[0] == 0
    part = tmp_path / "part.csv"
    assert run_cli(capsys, *args, "--out", part)[0] == 0
    j = output_paths(part)["journal"]
    lines = j.read_bytes().splitlines(keepends=True)
    assert len(lines) == 1 + 6  # the settings line, then one line per pair
    # interrupted after 3 records, in the middle of writing the 4th
    j.write_bytes(b"".join(lines[:4]) + lines[4][: len(lines[4]) // 2])
    for f in ("loc", "slices", "poses", "single", "meta"):
        output_paths(part)[f].unlink()
    del done[:]
    code, _, err = run_cli(capsys, *args, "--out", part, "--resume")
    assert code == 0, err
    assert len(done) == 3  # only the pairs after the last whole record
    recs = [json.loads(x) for x in j.read_bytes().splitlines()][1:]
    keys = [(r["query_id"], r["ref_id"]) for r in recs]
    assert len(keys) == 6 and len(set(keys)) == 6
    pd.testing.assert_frame_equal(_loc(part), _loc(full))
    # resuming a finished run does no work and changes nothing
    before = j.read_bytes()
    del done[:]
    assert run_cli(capsys, *args, "--out", part, "--resume")[0] == 0
    assert j.read_bytes() == before and not done
    assert len(read_journal(j)) == 6
    # resuming with settings that change the records is refused, and nothing is lost
    code, _, err = run_cli(capsys, *args, "--out", part, "--resume", "--slices", 8)
    assert code != 0 and "cannot resume" in err and "slices" in err and str(j) in err
    assert j.read_bytes() == before
    # settings that only change the OSA pass (tau) resume fine
    assert run_cli(capsys, *args, "--out", part, "--resume", "--tau", "-1")[0] == 0


def test_pairs_file_and_unknown_ids(tmp_path, capsys, city_copy):
    gt = tmp_path / "gt.csv"
    assert run_cli(capsys, "inspect", "--root", city_copy, "--city", CITY, "--split", "same_area_test", "--out", gt)[0] == 0
    g = pd.read_csv(gt, dtype=str)
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("query_id,rank,ref_id,score\n" + f"{g.query_id[0]},1,{g.positive[0]},0.9\n"
                     + f"{g.query_id[0]},2,{g.positive[1]},0.5\n" + f"{g.query_id[1]},1,{g.positive[1]},0.8\n")
    out = tmp_path / "loc.csv"
    code, _, err = run_cli(capsys, "localize", "--root", city_copy, "--city", CITY, "--estimator", "oracle",
                           "--retrieval", pairs, "--out", out)
    assert code == 0, err
    df = _loc(out)
    assert df[["query_id", "rank"]].values.tolist() == [[g.query_id[0], 1], [g.query_id[0], 2], [g.query_id[1], 1]]
    assert df.positive.tolist() == ["true", "false", "true"] or df.positive.tolist() == [True, False, True]
    # the truth in a non-positive tile comes from lat/lon: far outside or elsewhere, but finite
    assert np.isfinite(df.gt_x).all()
    code, _, _ = run_cli(capsys, "localize", "--root", city_copy, "--city", CITY, "--estimator", "oracle",
                         "--retrieval", pairs, "--topk", 1, "--out", out)
    assert code == 0 and len(_loc(out)) == 2
    bad = tmp_path / "bad_pairs.csv"
    bad.write_text("query_id,ref_id\nnope,x.png\n" + f"{g.query_id[0]},{g.positive[0]}\n")
    out2 = tmp_path / "loc2.csv"
    code, _, err = run_cli(capsys, "localize", "--root", city_copy, "--city", CITY, "--estimator", "oracle",
                           "--pairs", bad, "--out", out2)
    assert code != 0 and "unknown query id 'nope'" in err and str(bad) in err and "line 2" in err
    assert not out2.exists()
    code, _, err = run_cli(capsys, "localize", "--root", city_copy, "--city", CITY, "--estimator", "oracle",
                           "--pairs", bad, "--out", out2, "--skip-bad")
    assert code == 0 and len(_loc(out2)) == 1 and "1 skipped" in err


def test_corrupt_image_and_small_tile(tmp_path, capsys, city_copy):
    import cv2

    split = (city_copy / "splits" / CITY / "same_area_balanced_test.txt").read_text().split()
    pano = city_copy / CITY / "panorama" / split[0]
    tile = city_copy / CITY / "satellite" / split[13 + 1]  # the second query's positive (13 tokens a line)
    args = ["localize", "--root", city_copy, "--city", CITY, "--estimator", "bev", "--limit", 3,
            "--no-single-shot"]
    # a truncated panorama is caught by the split reader (names the split file and line)
    data = pano.read_bytes()
    pano.write_bytes(data[: len(data) // 3])
    out = tmp_path / "loc.csv"
    code, _, err = run_cli(capsys, *args, "--out", out)
    assert code != 0 and "panorama" in err and "line 1" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    pano.write_bytes(data)
    # a tile of the wrong size: the one-line error names the tile
    img = cv2.imread(str(tile))
    cv2.imwrite(str(tile), img[:100, :100])
    code, _, err = run_cli(capsys, *args, "--out", out)
    assert code != 0 and "expected 256 x 256" in err and tile.name in err
    code, _, err = run_cli(capsys, *args, "--out", out, "--skip-bad")
    assert code == 0 and len(_loc(out)) == 2 and "1 skipped" in err


def test_settings_are_recorded_and_checked(tmp_path, capsys):
    out = tmp_path / "loc.csv"
    assert run_cli(capsys, "localize", "--root", SAMPLE, "--city", CITY, "--estimator", "oracle", "--limit", 2,
                   "--slices", 8, "--rotation-noise", 10, "--out", out)[0] == 0
    meta = json.loads(output_paths(out)["meta"].read_text())
    assert meta["settings"]["slices"] == 8 and meta["settings"]["rotation_noise"] == 10
    assert len(pd.read_csv(output_paths(out)["poses"])) == 16
    code, _, err = run_cli(capsys, "localize", "--root", SAMPLE, "--city", CITY, "--estimator", "bev",
                           "--estimator-set", "rnage_m=3", "--out", out)
    assert code != 0 and "unknown bev setting(s) rnage_m" in err
    code, _, err = run_cli(capsys, "localize", "--root", SAMPLE, "--city", CITY, "--estimator", "nope", "--out", out)
    assert code != 0 and "unknown estimator 'nope'" in err


def test_rerank_writes_the_lowest_meaningful_candidate_per_query(tmp_path, capsys, city_copy):
    ret = tmp_path / "ret.csv"
    assert run_cli(capsys, "retrieve", "--root", city_copy, "--city", CITY, "--split", "same_area_test",
                   "--encoder", "polar", "--topk", 3, "--out", ret)[0] == 0
    out = tmp_path / "loc.csv"
    code, _, err = run_cli(capsys, "localize", "--root", city_copy, "--city", CITY, "--estimator", "oracle",
                           "--retrieval", ret, "--topk", 3, "--rerank", "--out", out)
    assert code == 0, err
    full = _loc(out)
    picks = _loc(output_paths(out)["rerank"])
    assert len(full) == 3 * picks.query_id.nunique() and picks.query_id.is_unique
    for _, p in picks.iterrows():
        cands = full[full.query_id == p.query_id]
        meaningful = cands[cands.lg_nfa < 0]
        if len(meaningful):  # the lowest meaningful lg NFA, ties by rank
            best = meaningful.lg_nfa.min()
            assert p.lg_nfa == best
            assert p["rank"] == meaningful[meaningful.lg_nfa == best]["rank"].min()
        else:  # nothing meaningful: the retrieval's choice stands
            assert p["rank"] == 1


def test_rerank_model_writes_the_posterior_selection_with_its_evidence(tmp_path, capsys, city_copy):
    """localize --rerank-model: LOC.rerank.csv holds, per query, the row that
    slicecli.rerank.rerank selects over LOC.csv with that model, with the evidence columns; the
    summary line names the rule. (The model is calibrated on the same run: plumbing, not skill;
    ``--resume`` re-ranks the finished run from its journal without recomputing a pair.) A
    model fitted on other features is refused before any pair runs."""
    import json

    from slicecli.rerank import RERANK_COLUMNS, RerankModel, rerank

    ret = tmp_path / "ret.csv"
    assert run_cli(capsys, "retrieve", "--root", city_copy, "--city", CITY, "--split", "same_area_train",
                   "--encoder", "polar", "--topk", 3, "--out", ret)[0] == 0
    first = tmp_path / "calib.csv"
    args = ["localize", "--root", city_copy, "--city", CITY, "--split", "same_area_train", "--estimator", "oracle",
            "--retrieval", ret, "--topk", 3, "--no-progress"]
    assert run_cli(capsys, *args, "--out", first)[0] == 0
    model = tmp_path / "rerank.json"
    code, out_, err = run_cli(capsys, "calibrate", "--rerank", "--loc", first, "--out", model)
    assert code == 0, err
    assert "support" in out_ and "out of fold" in out_
    # 12 queries, one right pick: Platt's map is flat (every selection gets the base rate); the
    # identity instead, so that a threshold on the posterior decides something (plumbing)
    d = json.loads(model.read_text())
    d["calibration"] = None
    model.write_text(json.dumps(d))
    out = first
    code, _, err = run_cli(capsys, *args, "--rerank-model", model, "--min-posterior", 0.2, "--out", out, "--resume")
    assert code == 0, err
    assert "--rerank (posterior)" in err
    from slicecli.report.tables import sidecar_evidence

    # LOC.csv plus the estimator's own evidence from its sidecars (single shot, slice scores)
    full = _loc(out).merge(sidecar_evidence(out), on=["query_id", "ref_id"], how="left")
    picks = _loc(output_paths(out)["rerank"])
    assert list(picks.columns)[-len(RERANK_COLUMNS):] == list(RERANK_COLUMNS)
    meta = json.loads(output_paths(out)["meta"].read_text())
    assert "quarter_support" in RerankModel.load(model).features, "the run's m/px must reach calibrate"
    want = rerank(full.assign(tile_size=meta["tile_size"]), mpp=meta["meters_per_pixel"],
                  mode="posterior", model=RerankModel.load(model), min_posterior=0.2).query("selected")
    assert picks["ref_id"].tolist() == want["ref_id"].tolist()
    assert (picks["rerank_accepted"].astype(str).str.lower() == "true").tolist() == want["rerank_accepted"].tolist()
    assert want["rerank_accepted"].any() and not want["rerank_accepted"].all(), "a threshold that decides nothing"
    np.testing.assert_array_equal(picks["posterior"].astype(float), want["posterior"].to_numpy())
    d = json.loads(model.read_text())
    d["features"][0] = "heading_spread"
    model.write_text(json.dumps(d))
    code, _, err = run_cli(capsys, *args, "--rerank-model", model, "--out", tmp_path / "x.csv")
    assert code != 0 and "fitted on other features" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.journal.jsonl").exists(), "the model must be checked before the pairs run"


def test_learned_estimator_batches_pairs_and_a_bad_pair_skips_alone(tmp_path, capsys, city_copy):
    """--batch N: the ccvpe estimator sees N pairs per forward pass; the records equal the
    pair-by-pair ones, and a bad pair inside a batch is skipped alone (--skip-bad).

    In float32 the CPU's convolution library picks other kernels for other batch sizes (seen:
    1.5e-3 deg apart with AVX-512), so the check runs in float64, where kernel choice moves a
    result by ~1e-12: the two runs must then agree to the CSV's written precision."""
    torch = pytest.importorskip("torch")
    import cv2

    from learned._small import small_conf
    from slicecli.learned.checkpoint import save_checkpoint
    from slicecli.learned.ccvpe.model import CCVPENet

    torch.manual_seed(0)
    w, ws = tmp_path / "slice.pt", tmp_path / "pano.pt"
    for path, conf in ((w, small_conf()), (ws, small_conf(ground="panorama", ground_cols=4))):
        save_checkpoint(path, CCVPENet(conf), config={"model": conf.to_dict()}, epoch=0)
    args = ["localize", "--root", city_copy, "--city", CITY, "--estimator", "ccvpe", "--estimator-set", f"weights={w}",
            "--estimator-set", f"single_weights={ws}", "--estimator-set", "threads=1", "--estimator-set", "precision=float64", "--limit", 5]
    runs = {}
    for b in (1, 3):
        out = tmp_path / f"b{b}.csv"
        code, _, err = run_cli(capsys, *args, "--batch", b, "--out", out)
        assert code == 0, err
        runs[b] = (pd.read_csv(output_paths(out)["poses"], dtype={"query_id": str}),
                   pd.read_csv(output_paths(out)["single"], dtype={"query_id": str}))
    for k in (0, 1):
        a, b = runs[1][k], runs[3][k]
        assert len(a) == len(b) > 0 and list(a.query_id) == list(b.query_id)
        num = [c for c in a.columns if a[c].dtype.kind == "f"]
        # float64 kernels agree to ~1e-12; the CSV's 6 decimals then differ by one unit at most
        assert np.allclose(a[num].to_numpy(), b[num].to_numpy(), rtol=0, atol=1.0001e-6, equal_nan=True)
    assert len(runs[1][1]) == 5  # a single-shot pose per pair from the whole-panorama net
    # break the second pair's tile: with batches of 3 only that pair goes
    split = (city_copy / "splits" / CITY / "same_area_balanced_test.txt").read_text().split()
    tile = city_copy / CITY / "satellite" / split[13 + 1]
    cv2.imwrite(str(tile), cv2.imread(str(tile))[:100, :100])
    out = tmp_path / "bad.csv"
    code, _, err = run_cli(capsys, *args, "--batch", 3, "--skip-bad", "--out", out)
    assert code == 0 and len(_loc(out)) == 4 and "1 skipped" in err


def test_outputs_written_in_chunks_from_the_journal_equal_one_chunk(tmp_path, capsys, city_copy, monkeypatch):
    """The outputs are written from the journal a chunk of pairs at a time (memory bounded by the
    chunk, not the run): chunks of 7 pairs (cutting queries apart) give the bytes of one chunk,
    --filter and --rerank included; the records are not kept in memory between chunks."""
    import slicecli.localize.outputs as L

    ret = tmp_path / "ret.csv"
    assert run_cli(capsys, "retrieve", "--root", city_copy, "--city", CITY, "--encoder", "polar", "--topk", 3,
                   "--out", ret)[0] == 0
    import shutil

    outs = {}
    real = L.read_records
    for chunk in (10 ** 6, 7):
        monkeypatch.setattr(L, "WRITE_CHUNK", chunk)
        seen = []
        monkeypatch.setattr(L, "read_records", lambda fh, index, keys: seen.append(len(keys)) or real(fh, index, keys))  # noqa: B023
        out = tmp_path / f"c{chunk}" / "loc.csv"
        resume = []
        if outs:  # the first run's journal, resumed: every pair is done, only the outputs are written
            out.parent.mkdir()
            shutil.copy(output_paths(outs[10 ** 6])["journal"], output_paths(out)["journal"])
            resume = ["--resume"]
        code, _, err = run_cli(capsys, "localize", "--root", city_copy, "--city", CITY, "--estimator", "oracle",
                               "--retrieval", ret, "--topk", 3, "--rerank", "--filter", "--out", out, "--no-progress",
                               *resume)
        assert code == 0, err
        assert max(seen) == min(chunk, 36) and sum(seen) == 2 * 36  # outputs, then the re-ranked picks
        outs[chunk] = out
    for key in ("loc", "slices", "poses", "single", "rerank"):
        a, b = output_paths(outs[10 ** 6])[key], output_paths(outs[7])[key]
        assert a.read_bytes() == b.read_bytes(), key


def test_estimated_lat_lon_lie_loc_err_m_from_the_truth(tmp_path, capsys):
    """The LOC.csv / LOC.single.csv lat, lon of the estimate against the panorama's lat/lon:
    their distance is loc_err_m, for the positive tile, a semi-positive (a tile of the query's
    own four) and another query's tile (hundreds of metres off: direction and scale count)."""
    from _helpers import assert_latlon_is_the_error
    from slicecli.datasets import read_split

    sp = read_split(SAMPLE, CITY, "same_area_test")
    qs = sp.queries
    pairs = tmp_path / "pairs.csv"
    rows = []
    for i, q in enumerate(qs[:6]):
        own = {t.name for t in q.tiles}
        far = next(o.positive.name for o in qs[i + 5:] + qs[:i + 5] if o.positive.name not in own)
        rows += [f"{q.query_id},{q.positive.name},1", f"{q.query_id},{q.semi_positives[0].name},2",
                 f"{q.query_id},{far},3"]
    pairs.write_text("query_id,ref_id,rank\n" + "\n".join(rows) + "\n")
    out = tmp_path / "loc.csv"
    code, _, err = run_cli(capsys, "localize", "--root", SAMPLE, "--city", CITY, "--pairs", pairs, "--estimator", "oracle",
                           "--out", out, "--no-progress")
    assert code == 0, err
    truth = {q.query_id: (q.lat, q.lon) for q in qs}
    df = _loc(out)
    assert len(df) == 3 * 6 and df.loc_err_m.max() > 100  # the far tiles are checked too
    assert_latlon_is_the_error(df, truth)
    assert_latlon_is_the_error(_loc(output_paths(out)["single"]), truth)

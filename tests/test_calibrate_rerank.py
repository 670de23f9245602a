"""calibrate --rerank: the CLI fits the posterior on a labelled top-K run and prints its
coefficients; bad inputs are one-line errors naming the file."""

import json

import numpy as np

from _helpers import run_cli
from _rerank_tables import make_table, write_run

from slicecli.rerank import MODEL_FEATURES, RerankModel
from slicecli.rerank.features import OPTIONAL_FEATURES


def test_cli_fits_and_prints_the_model(tmp_path, capsys):
    loc = write_run(make_table(120, seed=5, nfa_informative=True), tmp_path / "loc.csv")
    code, out, err = run_cli(capsys, "calibrate", "--rerank", "--loc", loc, "--out", tmp_path / "m.json",
                             "--radius-m", 3, "--target-precision", 0.8)
    assert code == 0, err
    m = RerankModel.load(tmp_path / "m.json")
    assert m.features == [f for f in MODEL_FEATURES if f not in OPTIONAL_FEATURES] and m.radius_m == 3.0 and m.summary["queries"] == 120
    assert m.coef[m.features.index("lg_nfa")] < 0, "a lower lg NFA must raise the posterior on this table"
    for f in m.features:
        assert f in out
    assert "out of fold" in out and "120 queries, 600 candidates" in out
    assert "gps_km" not in m.features, "a run without a GPS fix has no GPS feature"


def test_the_runs_meters_per_pixel_brings_quarter_support(tmp_path, capsys):
    """quarter_support needs the tiles' m/px, which calibrate reads from LOC.meta.json: with it
    the feature is fitted, without it (or with a value that is no m/px) the model leaves it out
    rather than fitting a column of NaN."""
    feats = {}
    for name, mpp in (("with", 0.1), ("without", None), ("bad", -1.0)):
        (tmp_path / name).mkdir()
        loc = write_run(make_table(120, seed=5, nfa_informative=True), tmp_path / name / "loc.csv")
        if mpp is not None:
            meta_p = loc.with_name("loc.meta.json")
            meta_p.write_text(json.dumps({**json.loads(meta_p.read_text()), "meters_per_pixel": mpp}))
        code, _, err = run_cli(capsys, "calibrate", "--rerank", "--loc", loc, "--out", tmp_path / f"{name}.json")
        assert code == 0, err
        feats[name] = RerankModel.load(tmp_path / f"{name}.json").features
    assert "quarter_support" in feats["with"]
    assert "quarter_support" not in feats["without"] and feats["bad"] == feats["without"]
    # --without: the ablation leaves a feature out of the same run's fit; a misspelt name is refused
    code, _, err = run_cli(capsys, "calibrate", "--rerank", "--loc", tmp_path / "with" / "loc.csv", "--out",
                           tmp_path / "abl.json", "--without", "quarter_support", "--without", "centrality")
    assert code == 0, err
    assert RerankModel.load(tmp_path / "abl.json").features == [f for f in feats["with"]
                                                               if f not in ("quarter_support", "centrality")]
    code, _, err = run_cli(capsys, "calibrate", "--rerank", "--loc", tmp_path / "with" / "loc.csv", "--out",
                           tmp_path / "x.json", "--without", "quarter_suport")
    assert code != 0 and "unknown feature(s) quarter_suport" in err and not (tmp_path / "x.json").exists()


def test_cli_form_chooses_the_posterior_and_says_which(tmp_path, capsys):
    """--form: the default listwise posterior, --form logistic the per-candidate one; the model
    JSON records it and the printout names it; another value is refused before anything is written."""
    loc = write_run(make_table(120, seed=5, nfa_informative=True), tmp_path / "loc.csv")
    for form in ("listwise", "logistic"):
        args = ["calibrate", "--rerank", "--loc", loc, "--out", tmp_path / f"{form}.json"]
        code, out, err = run_cli(capsys, *args, *(["--form", form] if form == "logistic" else []))
        assert code == 0, err
        assert f"{form} posterior" in out.splitlines()[0]
        m = RerankModel.load(tmp_path / f"{form}.json")
        assert m.form == form and m.summary["form"] == form
    code, _, err = run_cli(capsys, "calibrate", "--rerank", "--loc", loc, "--out", tmp_path / "x.json", "--form", "x")
    assert code != 0 and "--form" in err and not (tmp_path / "x.json").exists()


def test_cli_with_the_retrieval_fits_the_gps_distance(tmp_path, capsys):
    """--retrieval RET.csv joins gps_dist_m per (query, rank): on a table where the positive is
    the tile nearest the fix, gps_km enters the model with a negative coefficient."""
    df = make_table(120, seed=6)
    df["gps_dist_m"] = np.where(df["positive"], 40.0, 400.0) + np.random.default_rng(0).uniform(0, 300, len(df))
    loc = write_run(df.drop(columns=["gps_dist_m"]), tmp_path / "loc.csv")
    df[["query_id", "rank", "ref_id", "retrieval_score", "gps_dist_m"]].rename(
        columns={"retrieval_score": "score"}).to_csv(tmp_path / "ret.csv", index=False)
    code, out, err = run_cli(capsys, "calibrate", "--rerank", "--loc", loc, "--retrieval", tmp_path / "ret.csv",
                             "--out", tmp_path / "m.json")
    assert code == 0, err
    m = RerankModel.load(tmp_path / "m.json")
    assert m.features[-1] == "gps_km" and m.coef[-1] < 0
    df[["query_id", "rank", "ref_id"]].to_csv(tmp_path / "nogps.csv", index=False)
    code, _, err = run_cli(capsys, "calibrate", "--rerank", "--loc", loc, "--retrieval", tmp_path / "nogps.csv",
                           "--out", tmp_path / "m2.json")
    assert code != 0 and "no gps_dist_m column" in err


def test_cli_errors(tmp_path, capsys):
    df = make_table(20, seed=1)
    cases = [
        (write_run(df.drop(columns=["lat"]), tmp_path / "nolat.csv"), "missing column(s) lat"),
        (write_run(df[df["rank"] == 1], tmp_path / "top1.csv"), "needs several ranks"),
        (write_run(df.assign(lg_nfa=["x"] + [0.0] * (len(df) - 1)), tmp_path / "text.csv"),
         "column lg_nfa is not a number ('x')"),
        (write_run(df.assign(x=[""] + [0.0] * (len(df) - 1)), tmp_path / "empty.csv"), "column x is not numeric (empty"),
    ]
    for path, msg in cases:
        code, _, err = run_cli(capsys, "calibrate", "--rerank", "--loc", path, "--out", tmp_path / "m.json")
        assert code != 0 and msg in err and str(path) in err and len(err.strip().splitlines()) == 1, err
    path = write_run(df, tmp_path / "ok.csv")
    path.with_name(path.stem + ".meta.json").unlink()
    code, _, err = run_cli(capsys, "calibrate", "--rerank", "--loc", path, "--out", tmp_path / "m.json")
    assert code != 0 and "LOC.meta.json not found" in err
    path.with_name(path.stem + ".meta.json").write_text(json.dumps({"tile_size": 640}))
    code, _, err = run_cli(capsys, "calibrate", "--rerank", "--loc", path, "--out", tmp_path / "m.json")
    assert code != 0 and "settings.slices" in err
    assert not (tmp_path / "m.json").exists(), "nothing is written on an error"


def test_a_filtered_run_is_refused(tmp_path, capsys):
    """A LOC.csv written with --filter holds the accepted rows only: the re-ranker would learn
    from the candidates it is meant to tell apart minus the rejected ones. One line, no fit."""
    loc = write_run(make_table(40, seed=5), tmp_path / "loc.csv")
    meta = loc.with_name("loc.meta.json")
    d = json.loads(meta.read_text())
    d["settings"]["filter"] = True
    meta.write_text(json.dumps(d))
    code, _, err = run_cli(capsys, "calibrate", "--rerank", "--loc", loc, "--out", tmp_path / "m.json")
    assert code == 2 and "--filter" in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "m.json").exists()


def test_two_cities_with_the_same_query_ids_stay_two_sets_of_queries(tmp_path, capsys):
    """calibrate --rerank --loc A --loc B: query ids that recur in both cities are distinct
    queries (calibrate keys them by city), the folds are the two cities, and each is listed."""
    runs = []
    for name, seed in (("a", 1), ("b", 2)):
        (tmp_path / name).mkdir()
        runs.append(write_run(make_table(60, seed=seed, nfa_informative=True), tmp_path / name / "loc.csv"))
    a, b = runs
    ids_a = set(np.loadtxt(a, delimiter=",", skiprows=1, usecols=0, dtype=str))
    assert ids_a == set(np.loadtxt(b, delimiter=",", skiprows=1, usecols=0, dtype=str)), "the tables share their ids"
    code, out, err = run_cli(capsys, "calibrate", "--rerank", "--loc", a, "--loc", b, "--out", tmp_path / "m.json")
    assert code == 0, err
    s = RerankModel.load(tmp_path / "m.json").summary
    assert s["queries"] == 120 and s["folds_by"] == "city" and s["folds"] == 2
    assert sorted(s["cities"]) == ["0:a/loc", "1:b/loc"] and all(c["queries"] == 60 for c in s["cities"].values())
    assert "held-out city 0:a/loc" in out and "held-out city 1:b/loc" in out

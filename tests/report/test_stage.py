"""report stage: one-line errors for bad inputs (through the CLI), a failed report leaves the
previous one, and the whole chain on the bundled sample."""
from pathlib import Path

import pandas as pd
from _helpers import run_cli
from report.test_studies import T, make_inputs

from slicecli.report import ACCURACY_COLUMNS, RANDOM_COLUMNS, VALIDATION_COLUMNS, ReportConf, main

SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth"


def _err(capsys, tmp_path, inp, out=None):
    code, _, e = run_cli(capsys, "report", "--retrieval", inp.retrieval, "--loc", inp.loc, "--gt", inp.gt,
                         "--out", out or tmp_path / "rep")
    assert code == 2, e
    assert len(e.strip().splitlines()) == 1, e
    return e


def test_bad_inputs(tmp_path, capsys):
    inp = make_inputs(tmp_path / "in")
    gt = inp.gt.read_text().splitlines()
    inp.gt.write_text("\n".join(gt[:-1]) + "\n")  # q4 missing from the truth
    e = _err(capsys, tmp_path, inp)
    assert "query ids differ" in e and "gt.csv" in e and "RET.queries.csv" in e
    inp = make_inputs(tmp_path / "in")
    inp.loc.write_text("")
    assert "empty" in _err(capsys, tmp_path, inp) and "LOC.csv" in _err(capsys, tmp_path, inp)
    inp = make_inputs(tmp_path / "in")
    inp.retrieval.write_text(inp.retrieval.read_text().replace("ref_id", "tile", 1))
    e = _err(capsys, tmp_path, inp)
    assert "missing column(s) ref_id" in e and "RET.csv" in e
    inp = make_inputs(tmp_path / "in")
    inp.loc.write_text(inp.loc.read_text().replace(T["E"], T["C"], 1))  # a pair the retrieval never gave
    assert "is not in" in _err(capsys, tmp_path, inp)


def test_failed_report_leaves_previous_one(tmp_path, capsys):
    inp = make_inputs(tmp_path / "in")
    out = main(ReportConf(), inp, tmp_path / "rep")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    inp.gt.write_text("query_id,positive,lat,lon\n")  # header only
    e = _err(capsys, tmp_path, inp, out)
    assert "no data rows" in e
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_a_report_without_posterior_rows_drops_an_earlier_reports_optional_outputs(tmp_path):
    # an earlier report in the folder had a posterior row (and random runs): its reliability.png,
    # posterior_selections.csv and random_validation.csv describe other runs, and a user pooling
    # the folder's selections would mix them in; written now without either, they are gone
    inp = make_inputs(tmp_path / "in")
    rep = tmp_path / "rep"
    rep.mkdir()
    stale = ("reliability.png", "posterior_selections.csv", "random_validation.csv")
    for n in stale:
        (rep / n).write_text("old")
    (rep / "mine.txt").write_text("a user's file")
    main(ReportConf(), inp, rep)
    assert not any((rep / n).exists() for n in stale)
    assert (rep / "mine.txt").read_text() == "a user's file" and (rep / "validation.csv").exists()


def test_end_to_end_sample(tmp_path, capsys):
    common = ["--root", SAMPLE, "--city", "SynthB"]
    ret, loc, gt = tmp_path / "RET.csv", tmp_path / "LOC.csv", tmp_path / "gt.csv"
    steps = [["retrieve", *common, "--encoder", "polar", "--topk", "5", "--gps-noise-m", "200", "--no-progress",
              "--out", ret],
             ["localize", *common, "--retrieval", ret, "--topk", "5", "--estimator", "oracle", "--out", loc],
             ["inspect", *common, "--split", "same_area_test", "--out", gt],
             ["make-pairs", *common, "--mode", "random", "--seed", "1", "--out", tmp_path / "pairs.csv"],
             ["localize", *common, "--pairs", tmp_path / "pairs.csv", "--estimator", "oracle",
              "--out", tmp_path / "LOCR.csv"],
             ["report", "--retrieval", ret, "--loc", loc, "--gt", gt, "--random-loc", tmp_path / "LOCR.csv",
              "--out", tmp_path / "rep"]]
    for s in steps:
        code, _, e = run_cli(capsys, *s)
        assert code == 0, (s[0], e)
    rep = tmp_path / "rep"
    for f in ("validation.csv", "random_validation.csv", "accuracy.csv", "nfa_vs_error.png", "theta_hist.png",
              "recall.png", "precision_share.png", "report.md"):
        assert (rep / f).stat().st_size > 0, f
    v = pd.read_csv(rep / "validation.csv")
    assert list(v.columns) == VALIDATION_COLUMNS
    assert v["method"].tolist() == ["Retrieval", "GPS", "Slice-Loc", "GPS+Slice-Loc", "Slice-Loc+quarter",
                                    "GPS+Slice-Loc+quarter", "Slice-Loc rerank@5", "GPS+Slice-Loc rerank@5",
                                    "oracle@5", "oracle-loc@5"]
    assert (v[["TP", "FP", "TN", "FN"]].iloc[:8].sum(axis=1) == 12).all()
    assert v[["TP", "FP", "TN", "FN"]].iloc[8:].isna().all().all(), "oracle rows have no confusion counts"
    q = v.set_index("method")
    assert (q.loc["Slice-Loc+quarter", "TP"] + q.loc["Slice-Loc+quarter", "FP"]
            <= q.loc["Slice-Loc", "TP"] + q.loc["Slice-Loc", "FP"]), "+quarter accepts a subset of Slice-Loc's"
    code, _, e = run_cli(capsys, "report", "--retrieval", ret, "--loc", loc, "--gt", gt, "--no-quarter",
                         "--out", tmp_path / "repq")
    assert code == 0, e
    assert pd.read_csv(tmp_path / "repq" / "validation.csv")["method"].tolist() == [
        m for m in v["method"] if "+quarter" not in m], "--no-quarter: the rows without the check"
    assert list(pd.read_csv(rep / "accuracy.csv").columns) == ACCURACY_COLUMNS
    r = pd.read_csv(rep / "random_validation.csv")
    assert list(r.columns) == RANDOM_COLUMNS and r["split"].tolist() == ["same_area_test"]

"""Recipes: the whole chain on the sample, stage skipping on reruns, --set, bad recipes."""

import json
from pathlib import Path

import pytest

from _helpers import run_cli
from slicecli.errors import SlicecliError
from slicecli.recipe import apply_sets, load

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def test_sample_recipe_end_to_end_and_rerun_skips(tmp_path, capsys):
    out = tmp_path / "study"
    fast = ["--set", 'localize.estimator="oracle"', "--set", "localize.topk=2", "--set", "retrieve.topk=2"]
    code, stdout, err = run_cli(capsys, "run", RECIPES / "sample.toml", "--out", out, *fast)
    assert code == 0, err
    rdirs = [p for p in out.iterdir() if p.is_dir() and p.name.startswith("report-")]
    assert len(rdirs) == 1
    for f in ("validation.csv", "accuracy.csv", "random_validation.csv", "report.md", "nfa_vs_error.png",
              "theta_hist.png", "recall.png", "precision_share.png"):
        assert (rdirs[0] / f).exists(), f
    assert "Slice-Loc rerank@2" in (rdirs[0] / "validation.csv").read_text()
    assert "| method |" in stdout  # the tables are printed
    names = sorted(p.name for p in out.glob("*.csv"))
    assert any(n.startswith("retrieve-polar-k2-") for n in names)
    assert any(n.startswith("loc-oracle-n12-rot45-retrieved-top2-") for n in names)
    assert any(n.startswith("loc-oracle-n12-rot45-positives-") for n in names)
    assert any(n.startswith("loc-oracle-n12-rot45-random-s0-") for n in names)
    # a rerun with the same settings runs nothing
    code, _, err = run_cli(capsys, "run", RECIPES / "sample.toml", "--out", out, *fast, "--no-print-report")
    assert code == 0 and "run " not in err.replace("skip", "") and err.count("skip") >= 6
    # a changed localize setting recomputes localization and the report, not retrieval
    code, _, err = run_cli(capsys, "run", RECIPES / "sample.toml", "--out", out, *fast, "--set",
                           "localize.rotation_noise=10", "--no-print-report")
    assert code == 0
    assert "skip retrieve" in err and "run localize (positives)" in err and "run report" in err


def test_sets_and_validation(tmp_path):
    r = apply_sets({"synth": {"seed": 1}}, ["synth.seed=3", "synth.preset=small", "localize.slices=8",
                                            'localize.estimator="bev"', "synth.set.cities=['X']"])
    assert r["synth"] == {"seed": 3, "preset": "small", "set": {"cities": ["X"]}}
    assert r["localize"] == {"slices": 8, "estimator": "bev"}
    bad = tmp_path / "bad.toml"
    bad.write_text("[dataset]\nroot = 'x'\ncity = 'y'\n[localise]\nslices = 3\n")
    with pytest.raises(SlicecliError, match="unknown recipe section.*localise"):
        load(bad)
    bad.write_text("[dataset]\nroot = 'x'\ncty = 'y'\n")
    with pytest.raises(SlicecliError, match=r"\[dataset\]: unknown key\(s\) cty"):
        load(bad)
    bad.write_text("[dataset\n")
    with pytest.raises(SlicecliError, match="not valid TOML"):
        load(bad)
    with pytest.raises(SlicecliError, match="section.key=value"):
        apply_sets({}, ["seed"])


def test_every_shipped_recipe_loads():
    for p in RECIPES.glob("*.toml"):
        r = load(p)
        assert "dataset" in r or "synth" in r, p


def test_a_run_without_single_shot_still_reports(tmp_path, capsys):
    # estimators without a single-shot pose (csv, ccvpe) write a header-only .single.csv
    code, _, err = run_cli(capsys, "run", RECIPES / "sample.toml", "--out", tmp_path / "s",
                           "--set", 'localize.estimator="oracle"', "--set", "localize.single_shot=false",
                           "--set", "localize.topk=1", "--set", "retrieve.topk=1", "--set", "random.enabled=false",
                           "--no-print-report")
    assert code == 0, err
    acc = next((tmp_path / "s").glob("report-*/accuracy.csv")).read_text()
    assert "Slice-Loc," in acc and "single-shot," not in acc


def test_the_learned_study_runs_with_the_shipped_models(tmp_path, capsys):
    """recipes/synth-city-learned.toml's models (retrieval with the recipe's test-time looks,
    slice-pose estimator), run through the whole chain on the bundled sample (its own city takes
    10 min to generate)."""
    pytest.importorskip("torch")
    r = load(RECIPES / "synth-city-learned.toml")
    est = r["localize"]["estimator_conf"]
    # a recipe's weights: a path relative to it, or a shipped model's name
    from slicecli.models import resolve_weights
    from slicecli.retrieval.encoders.learned import tta_views

    models = [Path(resolve_weights(r["retrieve"]["weights"], RECIPES)), Path(resolve_weights(est["weights"], RECIPES))]
    assert all(p.is_file() for p in models), models
    # the recipe's own values (shipped models' names): resolved against the recipe, then by name
    quoted = [f'"{r["retrieve"]["weights"]}"', f'"{est["weights"]}"']
    # top-1 and no random references: the models' path through the chain is under test, not more pairs
    code, _, err = run_cli(capsys, "run", RECIPES / "sample.toml", "--out", tmp_path / "s", "--no-print-report",
                           "--set", 'retrieve.encoder="learned"', "--set", f"retrieve.weights={quoted[0]}",
                           "--set", f'retrieve.encoder_opts={{tta="{r["retrieve"]["encoder_opts"]["tta"]}"}}',
                           "--set", "retrieve.topk=1", "--set", "localize.topk=1", "--set", "random.enabled=false",
                           "--set", f'localize.estimator="{r["localize"]["estimator"]}"',
                           "--set", f"localize.estimator_conf={{weights={quoted[1]}, threads=1}}")
    assert code == 0, err
    acc = next((tmp_path / "s").glob("report-*/accuracy.csv")).read_text()
    assert "Slice-Loc," in acc and "single-shot," in acc  # bev-net's single shot: the whole panorama as one template
    assert next((tmp_path / "s").glob("retrieve-learned-*.csv")).exists()
    fp = json.loads(next((tmp_path / "s").glob("retrieve-learned-*.metrics.json")).read_text())["fingerprint"]
    assert fp.count(":tta-") == len(tta_views(r["retrieve"]["encoder_opts"]["tta"])) > 0, fp  # the recipe's looks
    # a name resolves to the model's file, whose digest names the stage (a replaced model reruns it)
    rec = json.loads(next((tmp_path / "s").glob("loc-bev-net-*-retrieved-*.csv.stage.json")).read_text())
    assert str(models[1]) in rec["settings"]["settings"]["files"], rec["settings"]["settings"].get("files")


@pytest.mark.parametrize("sets, fragment", [
    (["localize.slicez=12"], "[localize] unknown localize setting(s) slicez"),
    (['localize.slices="twelve"'], "[localize] localize setting slices: expected int, got 'twelve'"),
    (["localize.topk=0"], "[localize] localize setting topk: expected an int >= 1"),
    (['localize.estimator="ccvpe"', 'localize.estimator_conf.weights="nowhere.pt"'], "nowhere.pt: checkpoint not found"),
    (['localize.estimator="slice-loc"', 'localize.estimator_conf.weigths="m.pt"'], "unknown slice-loc estimator setting(s) weigths"),
    (['localize.estimator="warp"'], "[localize] unknown estimator 'warp'"),
    (['retrieve.encoder="learned"', 'retrieve.weights="none.pt"'], "[retrieve]"),
    (["retrieve.encoder_opts.bogus=1"], "[retrieve] unknown polar encoder setting(s) bogus"),
    (['retrieve.gps_radius_m="far"'], "[retrieve] retrieve setting gps_radius_m: expected float"),
    (['report.tau="low"'], "[report] report setting tau: expected float"),
    (['random.seed="zero"'], "[random] seed: expected an int"),
    (["sweep.slices=[4, 2]"], "[sweep] slices: expected a list of ints >= 3"),
    (['dataset.city="Atlantis"'], "Atlantis: city 'Atlantis': no such folder"),
])
def test_the_whole_recipe_is_checked_before_the_first_stage(tmp_path, capsys, sets, fragment):
    """A mistake anywhere fails at once, in one line naming the recipe and the section; no
    stage has run (retrieval would take minutes on a real city)."""
    out = tmp_path / "study"
    args = [a for s in sets for a in ("--set", s)]
    code, _, err = run_cli(capsys, "run", RECIPES / "sample.toml", "--out", out, *args)
    lines = err.strip().splitlines()
    assert code != 0 and len(lines) == 1, err
    assert fragment in lines[0] and "sample.toml" in lines[0] and "Traceback" not in err
    assert not out.exists() or not any(out.iterdir())


def stub_stages(monkeypatch) -> list:
    """Replace the stages' work (retrieve, localize, random pairs, the re-ranker's calibration,
    report) by stubs that write their output file: for tests of stage names and records. Returns
    the list of stages run."""
    import slicecli.calibrate as cal
    import slicecli.localize.pairs as lp
    import slicecli.localize.stage as li
    import slicecli.report as rep
    import slicecli.retrieval as retrieval

    calls = []

    def fake(kind, arg):
        def run(*args, **kw):
            out = Path(args[arg])
            out = out / "report.md" if kind == "report" else out
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(kind + "\n")
            calls.append(kind)
        return run

    monkeypatch.setattr(retrieval, "main", fake("retrieve", 4))
    monkeypatch.setattr(li, "run", fake("localize", 4))
    monkeypatch.setattr(lp, "main", fake("pairs", 3))
    monkeypatch.setattr(rep, "main", fake("report", 2))
    monkeypatch.setattr(cal, "rerank_main", fake("calibrate", 1))
    return calls


def test_stage_names_do_not_depend_on_the_output_folder(tmp_path, capsys, monkeypatch):
    """The same recipe into two folders names every stage alike (the random-references stage's
    pairs file lives inside the folder), and a moved study folder still skips finished stages.
    The stages' work is stubbed (stub_stages): names and records are under test."""
    import shutil

    calls = stub_stages(monkeypatch)
    fast = ["--set", 'localize.estimator="oracle"', "--set", "localize.topk=2", "--set", "retrieve.topk=2",
            "--no-print-report"]
    names = []
    for d in ("a", "nested/b"):
        out = tmp_path / d
        assert run_cli(capsys, "run", RECIPES / "sample.toml", "--out", out, *fast)[0] == 0
        names.append(sorted(p.name for p in out.iterdir()))
    assert names[0] == names[1] and any("-random-s0-" in n for n in names[0])
    assert sorted(set(calls)) == ["localize", "pairs", "report", "retrieve"], "every stage ran in each folder"
    shutil.move(str(tmp_path / "a"), str(tmp_path / "moved"))
    n = len(calls)
    code, _, err = run_cli(capsys, "run", RECIPES / "sample.toml", "--out", tmp_path / "moved", *fast)
    assert code == 0 and "run " not in err.replace("skip", "") and len(calls) == n


def test_rerank_stage_names_do_not_depend_on_the_output_folder(tmp_path, capsys, monkeypatch):
    """With [rerank] the calibration's fit reads files of the study folder (its localization and
    retrieval) and the study's localization reads the fitted model: their file digests are keyed
    by path, and those paths must be written relative to the folder like every other setting, or
    the re-ranker and every stage after it are named by where the study lives (and a moved study
    recomputes them). Stubbed stages (stub_stages), the whole-recipe check skipped (a real
    [rerank] needs a [synth] city for its calibration)."""
    from slicecli.recipe import Runner

    calls = stub_stages(monkeypatch)
    monkeypatch.setattr(Runner, "check", lambda self: None)
    fast = ["--set", 'localize.estimator="oracle"', "--set", "localize.topk=2", "--set", "retrieve.topk=2",
            "--set", "random.enabled=false", "--set", "rerank.seed=7", "--no-print-report"]
    names = []
    for d in ("a", "nested/b"):
        assert run_cli(capsys, "run", RECIPES / "sample.toml", "--out", tmp_path / d, *fast)[0] == 0
        names.append(sorted(p.name for p in (tmp_path / d).iterdir()))
    assert "calibrate" in calls and any(n.startswith("rerank-") for n in names[0])
    assert names[0] == names[1], "a [rerank] study's stage names depend on its folder"


def test_a_rerank_model_of_older_feature_definitions_is_another_stage(tmp_path, capsys, monkeypatch):
    """A model cached under another FEATURES_VERSION would be refused by localize ("recalibrate"):
    the calibration stage's name must change with the version, so a study refits it instead of
    stopping on its own cache. Stubbed stages, as above."""
    import slicecli.rerank.features as features
    from slicecli.recipe import Runner

    stub_stages(monkeypatch)
    monkeypatch.setattr(Runner, "check", lambda self: None)
    fast = ["--set", 'localize.estimator="oracle"', "--set", "localize.topk=2", "--set", "retrieve.topk=2",
            "--set", "random.enabled=false", "--set", "rerank.seed=7", "--no-print-report"]
    names = []
    for version in (features.FEATURES_VERSION, features.FEATURES_VERSION + 1):
        monkeypatch.setattr(features, "FEATURES_VERSION", version)
        assert run_cli(capsys, "run", RECIPES / "sample.toml", "--out", tmp_path / f"v{version}", *fast)[0] == 0
        names.append({p.name for p in (tmp_path / f"v{version}").iterdir() if p.name.startswith("rerank-")})
    assert names[0] and names[1] and not names[0] & names[1], names


def _lock_holder(lock, what):
    """Another process holding ``lock`` (flock, its pid written in), as a running slicecli would."""
    import subprocess
    import sys

    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, os, time\n"
        f"fh = open({str(lock)!r}, 'a+'); fcntl.flock(fh, fcntl.LOCK_EX)\n"
        f"fh.write(f'{{os.getpid()}} {what}'); fh.flush(); print('held', flush=True); time.sleep(60)")],
        stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    return holder


def test_two_runs_on_one_output_the_second_refuses_and_a_stale_lock_is_taken(tmp_path, capsys, monkeypatch):
    """The run lock (the stages' work stubbed, stub_stages: the lock is under test, not the chain)."""
    calls = stub_stages(monkeypatch)
    out = tmp_path / "study"
    out.mkdir()
    lock = out / ".slicecli-run.lock"
    holder = _lock_holder(lock, "run")
    try:
        fast = ["--set", 'localize.estimator="oracle"', "--no-print-report"]
        code, _, err = run_cli(capsys, "run", RECIPES / "sample.toml", "--out", out, *fast)
        lines = err.strip().splitlines()
        assert code != 0 and len(lines) == 1 and f"pid {holder.pid}" in lines[0] and ".slicecli-run.lock" in lines[0]
        assert sorted(p.name for p in out.iterdir()) == [".slicecli-run.lock"] and calls == []  # nothing ran
    finally:
        holder.kill()
        holder.wait()
    # the holder is gone (killed): its lock file is stale and the next run takes it over
    assert lock.exists()
    code, _, err = run_cli(capsys, "run", RECIPES / "sample.toml", "--out", out, *fast)
    assert code == 0, err
    assert "report" in calls, "the run after the stale lock went through every stage"
    assert not lock.exists()  # released at the end


def test_localize_resume_refuses_while_another_localize_writes(tmp_path, capsys):
    out = tmp_path / "LOC.csv"
    holder = _lock_holder(tmp_path / "LOC.lock", "localize")
    try:
        sample = RECIPES.parent / "sample_data" / "vigor_synth"
        code, _, err = run_cli(capsys, "localize", "--root", sample, "--city", "SynthB", "--estimator", "oracle",
                               "--resume", "--out", out)
        assert code != 0 and f"pid {holder.pid}" in err and len(err.strip().splitlines()) == 1
        assert not out.exists()
    finally:
        holder.kill()
        holder.wait()


@pytest.mark.slow
def test_a_model_replaced_under_the_same_name_is_a_new_stage(tmp_path, capsys):
    """Stage names and records hold the digest of the files a stage reads (here the null model):
    replacing the file in place reruns the stage instead of skipping it with stale results.
    Slow: test_every_file_a_stage_reads_is_in_its_name[localize.null] checks the same with the
    stages' work stubbed (in a fraction of the time); this one runs the real chain."""
    null = tmp_path / "null.json"
    null.write_text((Path(__file__).resolve().parents[1] / "slicecli" / "data" / "null_default.json").read_text())
    fast = ["--set", 'localize.estimator="oracle"', "--set", "localize.topk=2", "--set", "retrieve.topk=2",
            "--set", "random.enabled=false", "--no-print-report", "--set", f'localize.null="{null}"']
    out = tmp_path / "s"
    assert run_cli(capsys, "run", RECIPES / "sample.toml", "--out", out, *fast)[0] == 0
    first = sorted(p.name for p in out.glob("loc-*.csv"))
    assert run_cli(capsys, "run", RECIPES / "sample.toml", "--out", out, *fast)[0] == 0
    assert sorted(p.name for p in out.glob("loc-*.csv")) == first  # unchanged file: skipped, same names
    m = json.loads(null.read_text())
    m["description"] = "edited"
    null.write_text(json.dumps(m))
    code, _, err = run_cli(capsys, "run", RECIPES / "sample.toml", "--out", out, *fast)
    assert code == 0, err
    now = sorted(p.name for p in out.glob("loc-*.csv"))
    assert len(now) == 2 * len(first) and set(first) < set(now)


def test_printed_report_names_each_plot_file_and_keeps_the_tables(tmp_path):
    from slicecli.commands.run import terminal_report

    text = "## Plots\n\n![lg NFA vs error](nfa_vs_error.png)\n\n| a | b |\n|---|---|\n| 1 | ![x](y) |\n"
    out = terminal_report(text, tmp_path / "rep")
    assert out.splitlines() == ["## Plots", "", f"- lg NFA vs error: {tmp_path / 'rep' / 'nfa_vs_error.png'}", "",
                                "| a | b |", "|---|---|", "| 1 | ![x](y) |"]


# every file a stage reads (slicecli.recipe.file_digests' callers): (recipe section, key, whether
# the setting is a folder, the stage whose output name must change)
STAGE_FILES = [
    ("retrieve", "weights", False, "retrieve-"),  # a checkpoint (learned, sample4geo)
    ("retrieve", "weights", True, "retrieve-"),  # a folder (precomputed embeddings)
    ("retrieve", "gps_csv", False, "retrieve-"),
    ("localize.estimator_conf", "weights", False, "loc-"),
    ("localize.estimator_conf", "single_weights", False, "loc-"),
    ("localize.estimator_conf", "path", False, "loc-"),  # the csv estimator's poses
    ("localize", "null", False, "loc-"),
]


@pytest.mark.parametrize("section, key, folder, stage", STAGE_FILES,
                         ids=[f"{s}.{k}{'/' if f else ''}" for s, k, f, _ in STAGE_FILES])
def test_every_file_a_stage_reads_is_in_its_name(tmp_path, monkeypatch, section, key, folder, stage):
    """A file replaced in place under the same name (same size, other bytes) renames the stage
    that reads it (and the stages fed by it), never the others; unchanged, every stage is
    skipped. The stages' work is stubbed (each writes its output): the names are under test."""
    from slicecli.recipe import Runner

    calls = stub_stages(monkeypatch)
    monkeypatch.setattr(Runner, "check", lambda self: None)
    target = tmp_path / "inputs" / (key + ("" if folder else ".bin"))
    if folder:
        target.mkdir(parents=True)
        (target / "a_tiles.npy").write_bytes(b"tiles v1")
        edited = target / "b_queries.npy"  # not the first file in order: every file counts
    else:
        target.parent.mkdir(parents=True)
        edited = target
    edited.write_bytes(b"content v1")
    root = Path(__file__).resolve().parents[1] / "sample_data" / "vigor_synth"
    sections = {"retrieve": {"encoder": '"polar"', "topk": "2"}, "localize": {"estimator": '"bev"', "topk": "2"},
                "localize.estimator_conf": {}}
    sections[section][key] = f'"{target}"'
    text = f'[dataset]\nroot = "{root}"\ncity = "SynthB"\n' + "".join(
        f"[{s}]\n" + "".join(f"{k} = {v}\n" for k, v in kv.items()) for s, kv in sections.items())
    recipe = tmp_path / "r.toml"
    recipe.write_text(text)
    out = tmp_path / "study"

    def run():
        n = len(calls)
        Runner(load(recipe), out).run()
        return sorted(p.name for p in out.glob("*.csv") if not p.name.startswith("gt-")), calls[n:]

    first, ran = run()
    assert sorted(ran) == ["localize", "localize", "report", "retrieve"]
    assert run() == (first, [])  # the same file: every stage skipped, the same names
    edited.write_bytes(b"content v2")  # replaced in place: same name, same size
    now, ran = run()
    new = sorted(n.rsplit("-", 1)[0] for n in set(now) - set(first))  # the stage names without digests
    if stage == "retrieve-":  # retrieval renamed; the retrieved pairs' localization follows, positives do not
        assert new == ["loc-bev-n12-rot45-retrieved-top2", "retrieve-polar-k2"]
        assert sorted(ran) == ["localize", "report", "retrieve"]
    else:  # both localizations renamed, retrieval skipped
        assert new == ["loc-bev-n12-rot45-positives", "loc-bev-n12-rot45-retrieved-top2"]
        assert sorted(ran) == ["localize", "localize", "report"]


@pytest.mark.slow
def test_rerank_section_calibrates_on_another_city_and_localizes_with_the_model(tmp_path, capsys):
    """[rerank] seed = 7: the calibration city is generated beside the study's, retrieved and
    localized like it, the re-ranker is fitted on it, the study's retrieved candidates are
    re-ranked with that model (LOC.rerank.csv, the report's posterior row); a rerun skips every
    stage; calibrating on the tested city itself is refused."""
    recipe = tmp_path / "r.toml"
    recipe.write_text('[synth]\npreset = "sample"\nseed = 0\nset = { cities = ["SynthA"], panos_per_city = 40 }\n'
                      '[dataset]\nsplit = "same_area_test"\n[retrieve]\nencoder = "polar"\ntopk = 3\n'
                      '[localize]\nestimator = "oracle"\ntopk = 3\n[rerank]\nseed = 7\n')
    out = tmp_path / "study"
    code, _, err = run_cli(capsys, "run", recipe, "--out", out, "--no-print-report")
    assert code == 0, err
    for stage in ("synth (rerank calibration)", "retrieve (rerank calibration)", "localize (calib-s7-top3)",
                  "calibrate (rerank)", "localize (retrieved-top3)"):
        assert f"run {stage}" in err, stage
    assert (out / "calib-s7-data" / "SynthA" / "meta.json").exists()
    model = next(p for p in out.glob("rerank-*.json") if not p.name.endswith(".stage.json"))
    meta = json.loads(next(out.glob("loc-oracle-n12-rot45-retrieved-top3-*.meta.json")).read_text())
    assert meta["settings"]["rerank_model"] == str(model) and meta["summary"]["rerank_mode"] == "posterior"
    assert "Slice-Loc posterior@3" in next(out.glob("report-*/validation.csv")).read_text()
    import pandas as pd

    val = pd.read_csv(next(out.glob("report-*/validation.csv"))).set_index("method")
    assert 0 <= val.loc["Slice-Loc posterior@3", "Brier"] <= 1 and pd.isna(val.loc["Slice-Loc", "Brier"])
    assert next(out.glob("report-*/reliability.png")).stat().st_size > 0  # the posterior row's diagram
    # posterior_selections.csv is what the row's calibration columns come from (so cities can be
    # pooled): recomputed from the file (floats read back bit-identical) they are the row's own
    from slicecli.rerank.model import brier, ece

    ps = pd.read_csv(next(out.glob("report-*/posterior_selections.csv")))
    rowp = ps[ps["method"] == "Slice-Loc posterior@3"]
    assert rowp["query_id"].is_unique and len(rowp) > 0
    assert ece(rowp["posterior"], rowp["right"]) == val.loc["Slice-Loc posterior@3", "ECE"]
    assert brier(rowp["posterior"], rowp["right"]) == val.loc["Slice-Loc posterior@3", "Brier"]
    assert 100.0 * rowp["right"].mean() == pytest.approx(val.loc["Slice-Loc posterior@3", "SR@1"], rel=1e-12)
    # report --rerank-model recomputes a model's selection from LOC.csv and its sidecars: with the
    # model localize used, the row equals LOC.rerank.csv's row column for column
    loc = next(p for p in out.glob("loc-oracle-n12-rot45-retrieved-top3-*.csv") if p.name.count(".") == 1)
    ret = next(p for p in out.glob("retrieve-polar-k3-*.csv") if p.name.count(".") == 1)
    gt = next(out.glob("gt-*.csv"))
    code, _, err = run_cli(capsys, "report", "--retrieval", ret, "--loc", loc, "--gt", gt, "--rerank-model", model,
                           "--out", tmp_path / "rep")
    assert code == 0, err
    v = pd.read_csv(tmp_path / "rep" / "validation.csv").set_index("method")
    a, b = v.loc["Slice-Loc posterior@3"], v.loc["Slice-Loc posterior@3 without GPS"]
    pd.testing.assert_series_equal(a, b, check_names=False)
    code, _, err = run_cli(capsys, "run", recipe, "--out", out, "--no-print-report")
    assert code == 0 and "run " not in err.replace("skip", ""), err
    code, _, err = run_cli(capsys, "run", recipe, "--out", out, "--set", "rerank.seed=0")
    assert code != 0 and "[rerank] seed 0 is the tested city's" in err


def test_rerank_seeds_calibrate_on_several_cities(tmp_path, capsys, monkeypatch):
    """[rerank] seeds = [7, 8]: two calibration cities, each generated, retrieved and localized as
    its own cached stage, one fit over both (folds by city); seed and seeds together, a repeated
    seed or the tested city's seed are one-line errors. Stubbed stages: names and calls."""
    from slicecli.recipe import Runner

    import slicecli.calibrate as cal

    calls = stub_stages(monkeypatch)
    fits = []
    monkeypatch.setattr(cal, "rerank_main", lambda locs, out, **kw: fits.append(dict(locs=locs, kw=kw))
                        or Path(out).write_text("{}"))
    monkeypatch.setattr(Runner, "check", lambda self: None)
    real = Runner.dataset  # the study's own dataset; each calibration city a folder of its own (stubbed stages)
    monkeypatch.setattr(Runner, "dataset", lambda self, calibration=None: real(self) if calibration is None else (
        self.out / f"calib-s{calibration}-data", "SynthB", "same_area_test"))
    sets = ["--set", 'localize.estimator="oracle"', "--set", "localize.topk=2", "--set", "retrieve.topk=2",
            "--set", "random.enabled=false", "--set", "rerank.seeds=[7, 8]", "--set", "rerank.delta=0.05",
            "--no-print-report"]
    code, _, err = run_cli(capsys, "run", RECIPES / "sample.toml", "--out", tmp_path / "s", *sets)
    assert code == 0, err
    # two fits over both cities: with the GPS distance (the sample retrieves with a simulated fix)
    # and without it, for the report's row beside it
    assert len(fits) == 2
    got = fits[0]
    assert [Path(p).name.split("-top")[0] for p in got["locs"]] == ["loc-oracle-n12-rot45-calib-s7",
                                                                    "loc-oracle-n12-rot45-calib-s8"]
    assert got["kw"]["delta"] == 0.05 and len(got["kw"]["retrieval"]) == 2
    assert got["kw"]["form"] == "listwise", "the default form, always in the stage's settings (and so its name)"
    assert fits[1]["locs"] == got["locs"] and "retrieval" not in fits[1]["kw"] and fits[1]["kw"]["delta"] == 0.05
    assert calls.count("retrieve") == 3 and calls.count("localize") == 4  # 2 calibration cities + the study's
    assert "without" not in got["kw"], "no [rerank] without: every feature, and the stage's name as before"
    # without = [...]: the ablation reaches both fits, and it is another stage (another model file)
    code, _, err = run_cli(capsys, "run", RECIPES / "sample.toml", "--out", tmp_path / "s", *sets,
                           "--set", 'rerank.without=["quarter_support"]')
    assert code == 0, err
    assert [f["kw"].get("without") for f in fits[2:]] == [["quarter_support"]] * 2, fits[2:]
    assert len({p.name for p in (tmp_path / "s").glob("rerank-*.json") if ".stage" not in p.name}) == 4
    for rerank, words in (({"seeds": [7, 7]}, "distinct ints"), ({"seeds": [0, 7]}, "tested city's"),
                          ({"seed": 3, "seeds": [7]}, "one of them"), ({"seeds": []}, "distinct ints"),
                          ({"seeds": [7], "delta": 1.5}, "delta must be in"),
                          ({"seeds": [7], "form": "softmax"}, "form must be one of listwise, logistic"),
                          ({"seeds": [7], "without": ["quarter_suport"]}, "without: expected a list of the re-ranker"),
                          ({"seeds": [7], "without": "support"}, "without: expected a list")):
        r = load(RECIPES / "synth-city.toml")
        r["rerank"] = rerank
        with pytest.raises(SlicecliError, match=words):
            Runner(r, tmp_path / "x")._check_rerank()

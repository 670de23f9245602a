"""The Ray executor on the sample: the same rows as local processes (localize, retrieve), a
killed actor's chunk retried with nothing lost or duplicated, a bad pair inside a chunk skipped
alone, a driver killed mid-run resumed. One Ray session is shared by the in-process tests
(starting Ray costs seconds); the driver-kill test starts its own, as a user's run does."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import ray

from slicecli.errors import SlicecliError
from slicecli.execution import ExecConf
from slicecli.localize import ImageLocalizeConf, index_journal, output_paths, run

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "sample_data" / "vigor_synth"
CITY = "SynthB"
TABLES = (".csv", ".slices.csv", ".poses.csv", ".single.csv")


@pytest.fixture(scope="module")
def ray_session():
    # "local": not the cluster a ray.cluster_utils.Cluster of this machine has announced in
    # /tmp/ray/ray_current_cluster (test_ray_cluster's, another checkout's or a stale one)
    ray.init(address="local", num_cpus=2, include_dashboard=False, object_store_memory=128 << 20,
             log_to_driver=False, configure_logging=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """The reference: the 12 sample pairs with bev in this process."""
    out = tmp_path_factory.mktemp("local") / "loc.csv"
    run(ImageLocalizeConf(estimator="bev"), SAMPLE, CITY, "same_area_test", out, progress=False)
    return out


def _same_tables(a, b, ext=TABLES):
    for e in ext:
        pa, pb = Path(str(a)[:-4] + e), Path(str(b)[:-4] + e)
        assert pa.read_bytes() == pb.read_bytes(), e


def _journal_keys(out):
    lines = output_paths(out)["journal"].read_text().splitlines()[1:]
    return [(json.loads(x)["query_id"], json.loads(x)["ref_id"]) for x in lines]


def test_ray_rows_equal_local_rows(ray_session, local_run, tmp_path):
    out = tmp_path / "loc.csv"
    res = run(ImageLocalizeConf.from_dict(dict(estimator="bev", executor="ray", workers=2, batch=2)), SAMPLE, CITY, "same_area_test",
              out, progress=False)
    _same_tables(local_run, out)
    meta = json.loads(res["meta"].read_text())
    assert meta["execution"]["executor"] == "ray" and meta["execution"]["workers"] == 2
    assert meta["execution"]["nodes"] == 1 and meta["execution"]["retried_chunks"] == 0


def test_a_killed_actor_s_chunk_is_retried_nothing_lost_or_duplicated(ray_session, local_run, tmp_path, monkeypatch):
    mark = tmp_path / "died"
    monkeypatch.setenv("SLICECLI_FAULT_ACTOR_DIE", str(mark))
    out = tmp_path / "loc.csv"
    res = run(ImageLocalizeConf.from_dict(dict(estimator="bev", executor="ray", workers=2, batch=3)), SAMPLE, CITY, "same_area_test",
              out, progress=False)
    assert mark.exists()  # an actor did die, at the start of a chunk
    meta = json.loads(res["meta"].read_text())
    assert meta["execution"]["retried_chunks"] >= 1
    keys = _journal_keys(out)
    assert len(keys) == 12 and len(set(keys)) == 12
    _same_tables(local_run, out)


def test_a_bad_pair_inside_a_ray_chunk_is_skipped_alone(ray_session, local_run, tmp_path):
    root = tmp_path / "data"
    shutil.copytree(SAMPLE / CITY, root / CITY)
    shutil.copytree(SAMPLE / "splits" / CITY, root / "splits" / CITY)
    shutil.copy(SAMPLE / "README.md", root / "README.md")
    panos = sorted((root / CITY / "panorama").iterdir())
    bad = panos[len(panos) // 2]
    bad.write_bytes(b"not an image at all")
    conf = dict(estimator="bev", executor="ray", workers=2, batch=4)
    with pytest.raises(SlicecliError, match=bad.name):
        run(ImageLocalizeConf.from_dict(conf), root, CITY, "same_area_test", tmp_path / "stop.csv", progress=False)
    out = tmp_path / "loc.csv"
    res = run(ImageLocalizeConf.from_dict({**conf, "skip_bad": True}), root, CITY, "same_area_test", out, progress=False)
    assert len(res["skipped"]) == 1 and bad.name in res["skipped"][0]
    ref = local_run.read_text().splitlines()
    got = out.read_text().splitlines()
    qid = bad.name.split(",")[0]  # VIGOR: <id>,<lat>,<lon>,.jpg
    assert len(got) == len(ref) - 1 and [r for r in ref if not r.startswith(qid + ",")][1:] == got[1:]


def test_retrieve_on_ray_ranks_as_local(ray_session, tmp_path):
    from slicecli.retrieval import RetrieveConf, main as retrieve_main

    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    retrieve_main(RetrieveConf(encoder="polar", topk=5, progress=False), SAMPLE, CITY, "same_area_test", a)
    retrieve_main(RetrieveConf(encoder="polar", topk=5, progress=False, execution=ExecConf("ray", 2)), SAMPLE, CITY,
                  "same_area_test", b)
    assert a.read_bytes() == b.read_bytes()
    assert Path(str(a)[:-4] + ".queries.csv").read_bytes() == Path(str(b)[:-4] + ".queries.csv").read_bytes()
    m = json.loads(Path(str(b)[:-4] + ".metrics.json").read_text())
    assert m["execution"]["executor"] == "ray" and m["execution"]["workers"] == 2


def test_retrieve_on_ray_in_several_chunks_uses_both_actors(ray_session, tmp_path, monkeypatch):
    """Chunks of 16 images (144 tiles -> 9 chunks, 12 queries -> 1) on two actors: the rows come
    back in order (the bytes of one process) and both actors encoded tile chunks."""
    from _helpers import record_workers
    from slicecli.retrieval import RetrieveConf, main as retrieve_main
    from slicecli.retrieval import parallel

    monkeypatch.setattr(parallel, "CHUNK_IMAGES", 16)
    a, b = tmp_path / "a" / "RET.csv", tmp_path / "b" / "RET.csv"
    retrieve_main(RetrieveConf(encoder="polar", topk=5, progress=False), SAMPLE, CITY, "same_area_test", a)
    seen = record_workers(monkeypatch, tmp_path / "barrier", by_value=True)
    retrieve_main(RetrieveConf(encoder="polar", topk=5, progress=False, execution=ExecConf("ray", 2)), SAMPLE, CITY,
                  "same_area_test", b)
    assert sorted(i for i, _ in seen[:9]) == list(range(9)) and [i for i, _ in seen[9:]] == [0]
    pids = {p for _, p in seen[:9]}
    assert len(pids) == 2 and os.getpid() not in pids
    for name in ("RET.csv", "RET.queries.csv"):
        assert (a.parent / name).read_bytes() == (b.parent / name).read_bytes(), name
    ex = json.loads((b.parent / "RET.metrics.json").read_text())["execution"]
    assert ex["nodes"] == 1 and sum(ex["chunks_per_node"].values()) == 10, "the tiles' and queries' chunks, together"


def _ray_pids():
    out = subprocess.run(["ps", "-eo", "pid,cmd"], capture_output=True, text=True).stdout.splitlines()[1:]
    return {int(line.split()[0]) for line in out if "ray::" in line or "raylet" in line or "gcs_server" in line}


def test_a_killed_driver_resumes_on_ray(local_run, tmp_path):
    out = tmp_path / "loc.csv"
    journal = output_paths(out)["journal"]
    cmd = [sys.executable, "-m", "slicecli.cli", "localize", "--root", str(SAMPLE), "--city", CITY, "--out", str(out),
           "--executor", "ray", "--workers", "2", "--no-progress"]
    before = _ray_pids()
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=REPO)
    try:
        t0 = time.time()
        while p.poll() is None and time.time() - t0 < 120:
            if journal.exists() and journal.read_bytes().count(b"\n") >= 4:  # settings + 3 pairs
                p.send_signal(signal.SIGKILL)
                break
            time.sleep(0.01)
        p.wait()
        assert p.returncode == -signal.SIGKILL, "the run finished before it was killed"
    finally:
        for pid in _ray_pids() - before:  # Ray's helpers of the killed driver's local cluster
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
    done = len(index_journal(journal))
    assert 3 <= done < 12 and not out.exists()
    r = subprocess.run(cmd + ["--resume"], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    keys = _journal_keys(out)
    assert len(keys) == 12 and len(set(keys)) == 12  # the first run's pairs were not redone
    _same_tables(local_run, out)


def test_a_recipe_s_execution_table_runs_its_stages_on_ray(ray_session, tmp_path, capsys):
    from _helpers import run_cli

    # top-1: the recipe's [execution] plumbing is under test (test_ray_rows_equal_local_rows and
    # test_retrieve_on_ray_ranks_as_local compare the stages' rows on more pairs)
    fast = ["--set", 'localize.estimator="oracle"', "--set", "localize.topk=1", "--set", "retrieve.topk=1",
            "--set", "random.enabled=false", "--no-print-report"]
    recipe = REPO / "recipes" / "sample.toml"
    assert run_cli(capsys, "run", recipe, "--out", tmp_path / "local", *fast)[0] == 0
    code, _, err = run_cli(capsys, "run", recipe, "--out", tmp_path / "ray", *fast, "--set",
                           'execution.executor="ray"', "--set", "execution.workers=2")
    assert code == 0, err
    locs = sorted(p.name for p in (tmp_path / "local").glob("loc-*.csv"))
    assert locs and locs == sorted(p.name for p in (tmp_path / "ray").glob("loc-*.csv"))  # same stage names
    for name in locs + [p.name for p in (tmp_path / "local").glob("retrieve-*.csv")]:
        assert (tmp_path / "local" / name).read_bytes() == (tmp_path / "ray" / name).read_bytes(), name
    meta = json.loads(next((tmp_path / "ray").glob("loc-*positives*.meta.json")).read_text())
    assert meta["execution"]["executor"] == "ray" and meta["execution"]["workers"] == 2


def test_ray_grouped_chunks_write_the_local_pair_by_pair_rows(ray_session, tmp_path):
    """bev groups by query: whole-query chunks on two Ray actors (several candidates per query,
    one tile shared by every query) write the rows of one pair per chunk in this process."""
    from slicecli.datasets import read_split

    qs = read_split(SAMPLE, CITY, "same_area_test").queries[:4]
    rows = ["query_id,ref_id,rank"]
    for j, q in enumerate(qs):
        refs = dict.fromkeys([q.positive.name, qs[0].positive.name, qs[(j + 1) % len(qs)].positive.name])
        rows += [f"{q.query_id},{r},{k + 1}" for k, r in enumerate(refs)]
    pairs = tmp_path / "pairs.csv"
    pairs.write_text("\n".join(rows) + "\n")
    local = run(ImageLocalizeConf.from_dict(dict(estimator="bev", batch=1)), SAMPLE, CITY, "same_area_test",
                tmp_path / "local" / "loc.csv", pairs=pairs, progress=False)
    res = run(ImageLocalizeConf.from_dict(dict(estimator="bev", executor="ray", workers=2)), SAMPLE, CITY,
              "same_area_test", tmp_path / "ray" / "loc.csv", pairs=pairs, progress=False)
    _same_tables(local["loc"], res["loc"])
    assert json.loads(res["meta"].read_text())["execution"]["executor"] == "ray"

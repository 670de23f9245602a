"""slicecli.execution: the executor settings, the local executor, the [execution] recipe table
(Ray itself: test_ray_actors.py)."""

import sys

import pytest

from slicecli.errors import SlicecliError
from slicecli.execution import ExecConf, map_chunks


def _init(k):
    return {"k": k}


def _call(state, chunk):
    return [state["k"] * v for v in chunk]


class _Lazy:
    """Chunks built on demand; counts how many were built."""

    def __init__(self, n):
        self.n, self.built = n, 0

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        if not 0 <= i < self.n:
            raise IndexError(i)
        self.built += 1
        return [i, i + 1]


@pytest.mark.parametrize("workers", [1, 2])
def test_local_executor_returns_every_chunk_once(workers):
    chunks = _Lazy(9)
    stats = {}
    got = list(map_chunks(ExecConf("local", workers=workers), _init, (3,), _call, chunks, stats))
    assert sorted(i for i, _ in got) == list(range(9))
    assert dict(got) == {i: [3 * i, 3 * (i + 1)] for i in range(9)}
    assert chunks.built == 9 and stats == {"executor": "local", "workers": workers}


@pytest.mark.parametrize("bad, msg", [
    (dict(executor="dask"), "unknown executor 'dask'"),
    (dict(workers=0), "workers must be an integer >= 1"),
    (dict(workers=True), "workers must be an integer >= 1"),
    (dict(executor="ray", gpus_per_worker=-1), "gpus_per_worker must be a number >= 0"),
    (dict(address="auto"), "need the ray executor"),
    (dict(executor="ray", retries=-1), "retries must be an integer >= 0"),
])
def test_bad_settings_are_one_line_errors(bad, msg):
    with pytest.raises(SlicecliError, match=msg):
        ExecConf(**bad)
    with pytest.raises(SlicecliError, match="unknown execution setting"):
        ExecConf.from_dict({"executors": "ray"})


def test_ray_missing_is_a_one_line_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(SlicecliError, match=r"pip install 'slicecli\[ray\]'"):
        list(map_chunks(ExecConf("ray", workers=1), _init, (1,), _call, [[1]], {}))


def _runner(tmp_path, text):
    from slicecli.recipe import Runner, load

    p = tmp_path / "r.toml"
    p.write_text(text)
    return Runner(load(p), tmp_path / "out")


DS = '[dataset]\nroot = "{root}"\ncity = "SynthB"\n[retrieve]\nencoder = "polar"\n'


def test_the_execution_table_reaches_both_heavy_stages_and_not_the_stage_names(tmp_path):
    from pathlib import Path

    root = Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth"
    r = _runner(tmp_path, DS.format(root=root) + '[execution]\nexecutor = "ray"\nworkers = 3\n'
                'address = "auto"\ngpus_per_worker = 0.5\n[localize]\nestimator = "bev"\n')
    r.check()
    lc, _ = r._localize_conf()
    rc = r._retrieve_conf()
    # both stages nest an ExecConf; localize's flat settings name it as the recipe does
    assert lc.execution == ExecConf("ray", 3, "auto", 0.5) and rc.execution == ExecConf("ray", 3, "auto", 0.5)
    assert {k: lc.to_dict()[k] for k in ("executor", "workers", "ray_address", "gpus_per_worker")} == \
        {"executor": "ray", "workers": 3, "ray_address": "auto", "gpus_per_worker": 0.5}
    from slicecli.recipe import NOT_IN_NAMES

    assert {"executor", "workers", "ray_address", "gpus_per_worker"} <= set(NOT_IN_NAMES)

    both = _runner(tmp_path, DS.format(root=root) + '[execution]\nworkers = 2\n[localize]\nworkers = 2\n')
    with pytest.raises(SlicecliError, match=r"workers set in both \[execution\] and \[localize\]"):
        both.check()
    bad = _runner(tmp_path, DS.format(root=root) + '[execution]\nexecutor = "spark"\n')
    with pytest.raises(SlicecliError, match=r"\[execution\] unknown executor 'spark'"):
        bad.check()
    with pytest.raises(SlicecliError, match=r"\[execution\]: unknown key\(s\) nodes"):
        _runner(tmp_path, DS.format(root=root) + '[execution]\nnodes = 2\n')


def test_local_worker_processes_write_the_one_process_bytes(tmp_path, capsys, monkeypatch):
    """localize --workers 2 and retrieve --workers 2 (forked pools) against one process; the 8
    pairs (one chunk each: --batch 1, since bev's chunks otherwise hold whole queries) were
    localized by both workers."""
    import os
    from pathlib import Path

    from _helpers import record_workers, run_cli

    root = Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth"
    out = {}
    seen = []
    for w in (1, 2):
        d = tmp_path / f"w{w}"
        ret = d / "RET.csv"
        assert run_cli(capsys, "retrieve", "--root", root, "--city", "SynthB", "--topk", 2, "--out", ret,
                       "--workers", w, "--no-progress")[0] == 0
        if w == 2:
            seen = record_workers(monkeypatch, tmp_path / "barrier")
        code, _, err = run_cli(capsys, "localize", "--root", root, "--city", "SynthB", "--retrieval", ret, "--topk", 2,
                               "--estimator", "bev", "--limit", 8, "--workers", w, "--batch", 1,
                               "--out", d / "LOC.csv", "--no-progress")
        assert code == 0, err
        out[w] = d
    assert sorted(i for i, _ in seen) == list(range(8))
    assert len({p for _, p in seen}) == 2 and os.getpid() not in {p for _, p in seen}
    for name in ("RET.csv", "RET.queries.csv", "LOC.csv", "LOC.slices.csv", "LOC.poses.csv", "LOC.single.csv"):
        assert (out[1] / name).read_bytes() == (out[2] / name).read_bytes(), name
    import json

    assert json.loads((out[2] / "RET.metrics.json").read_text())["execution"]["workers"] == 2
    code, _, err = run_cli(capsys, "localize", "--slice-poses", out[1] / "LOC.poses.csv", "--out", tmp_path / "x.csv",
                           "--workers", 2)
    assert code != 0 and "--slice-poses runs OSA-CVL in this process" in err


def test_local_retrieval_in_several_chunks_on_two_workers_writes_the_one_process_bytes(tmp_path, monkeypatch):
    """Chunks of 16 images (the sample: 144 tiles, 12 queries -> 9 + 1 chunks) on a pool of two
    forked workers: the rows are put back in order (bytes equal to one process) and both workers
    encoded chunks."""
    import json
    import os
    from pathlib import Path

    from _helpers import record_workers
    from slicecli.retrieval import RetrieveConf, main as retrieve_main
    from slicecli.retrieval import parallel

    root = Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth"
    monkeypatch.setattr(parallel, "CHUNK_IMAGES", 16)
    a, b = tmp_path / "a" / "RET.csv", tmp_path / "b" / "RET.csv"
    retrieve_main(RetrieveConf(encoder="polar", topk=5, progress=False), root, "SynthB", "same_area_test", a)
    seen = record_workers(monkeypatch, tmp_path / "barrier")
    retrieve_main(RetrieveConf(encoder="polar", topk=5, progress=False, execution=ExecConf(workers=2)), root, "SynthB",
                  "same_area_test", b)
    assert len(seen) == 9 + 1  # tiles then queries, every chunk once
    assert sorted(i for i, _ in seen[:9]) == list(range(9)) and [i for i, _ in seen[9:]] == [0]
    pids = {p for _, p in seen[:9]}  # (each kind gets its own pool)
    assert len(pids) == 2 and os.getpid() not in pids  # two forked workers shared the tile chunks
    for name in ("RET.csv", "RET.queries.csv"):
        assert (a.parent / name).read_bytes() == (b.parent / name).read_bytes(), name
    assert json.loads((b.parent / "RET.metrics.json").read_text())["execution"]["workers"] == 2


def test_stage_settings_name_the_ray_address_ray_address_and_map_it_to_address():
    from slicecli.execution import STAGE_SETTINGS, ExecConf

    ex = ExecConf.from_stage_settings({"executor": "ray", "workers": 4, "ray_address": "auto",
                                       "gpus_per_worker": 0.25, "estimator": "bev"})
    assert ex == ExecConf(executor="ray", workers=4, address="auto", gpus_per_worker=0.25)
    assert ex.stage_settings() == {"executor": "ray", "workers": 4, "ray_address": "auto", "gpus_per_worker": 0.25}
    assert ExecConf.from_stage_settings(ex.stage_settings()) == ex
    assert ExecConf.from_stage_settings({}) == ExecConf()
    assert set(STAGE_SETTINGS.values()) <= set(ExecConf().to_dict())


_SIGTERM_HANDLER_SCRIPT = """
import signal, sys, time
from slicecli.execution import ExecConf, map_chunks
sys.path.insert(0, {here!r})
from test_executors import _init, _call


def _slow(state, chunk):
    time.sleep(0.05)
    return chunk

# what ray.init() leaves behind in the test process (its handler is sys.exit); a handler that
# returns is the worst case: a forked worker inherits it, and a SIGTERM that only runs Python code
# leaves the worker blocked on the task queue's lock
signal.signal(signal.SIGTERM, lambda signum, frame: None)
ex = ExecConf("local", workers=2)
assert sorted(i for i, _ in map_chunks(ex, _init, (3,), _call, [[v] for v in range(6)], {{}})) == list(range(6))
it = map_chunks(ex, _init, (3,), _slow, [[v] for v in range(400)], {{}})
next(it)
it.close()  # the consumer stops early: the pool is terminated while the workers wait for tasks
print("done")
"""


def test_the_pool_ends_even_when_the_parent_has_a_python_sigterm_handler(tmp_path):
    # a hang here is the CI hang of test_grouped_stage: pool.join() waiting forever for a worker
    # whose inherited SIGTERM handler swallowed Pool.terminate()'s signal
    import os
    import signal
    import subprocess
    from pathlib import Path

    script = tmp_path / "pool.py"
    script.write_text(_SIGTERM_HANDLER_SCRIPT.format(here=str(Path(__file__).parent)))
    # its own session, so that a failure kills the stuck workers too instead of leaving them behind
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        pytest.fail("the local pool did not end: a worker ignored Pool.terminate()")
    assert proc.returncode == 0 and out.strip() == "done", err[-2000:]

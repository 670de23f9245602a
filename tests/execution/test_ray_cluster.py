"""The Ray executor on a cluster and the Ray it starts itself: a two-node cluster on this
machine (``ray.cluster_utils.Cluster``, 1 CPU per node) runs ``localize --executor ray
--ray-address`` with actors on both nodes and the local run's rows; a worker node removed
mid-run has its chunks retried on the node left; a Ray started by slicecli listens on loopback
only. The cluster tests start the cluster once for the module (~15 s on 2 cores) and are slow."""

import contextlib
import functools
import json
import sys
import threading
import time
from pathlib import Path

import psutil
import pytest
import ray
from ray.cluster_utils import Cluster

import slicecli.execution as execution
from _helpers import held_on_node, run_cli
from slicecli.localize import ImageLocalizeConf, output_paths, run

REPO = Path(__file__).resolve().parents[2]
SAMPLE = REPO / "sample_data" / "vigor_synth"
CITY = "SynthB"
NODE_ARGS = dict(num_cpus=1, object_store_memory=80 << 20)
LOOPBACK = {"127.0.0.1", "::1", "::ffff:127.0.0.1"}
RUN_LIMIT_S = 180


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """The reference: the 12 sample pairs with bev in this process."""
    out = tmp_path_factory.mktemp("local") / "loc.csv"
    run(ImageLocalizeConf(estimator="bev"), SAMPLE, CITY, "same_area_test", out, progress=False)
    return out


def _listening(procs):
    """(address, port, process name) of each listening TCP socket of ``procs`` (psutil.Process)."""
    names = {}
    for p in procs:
        with contextlib.suppress(psutil.NoSuchProcess):  # a worker that just ended
            names[p.pid] = p.name()
    return {(c.laddr.ip, c.laddr.port, names[c.pid]) for c in psutil.net_connections(kind="inet")
            if c.status == psutil.CONN_LISTEN and c.pid in names}


def test_a_ray_started_by_slicecli_listens_on_loopback_only(tmp_path, monkeypatch):
    """While the run's own Ray is up (its first chunk is back), every port a process of that Ray
    (children of this driver: GCS, raylet, workers, agents) listens on is a loopback address:
    a Ray on the machine's address would take work from anyone who can reach it."""
    assert not ray.is_initialized()
    real, found = execution.map_chunks, []

    def wrapped(ex, init, init_args, call, chunks, stats=None):
        def unwrap():
            for i, result in real(ex, init, init_args, call, chunks, stats):
                if not found:
                    me = psutil.Process()
                    found.append(_listening([me, *me.children(recursive=True)]))
                yield i, result
        return unwrap()

    monkeypatch.setattr(execution, "map_chunks", wrapped)
    out = tmp_path / "loc.csv"
    run(ImageLocalizeConf.from_dict(dict(estimator="bev", executor="ray", workers=1, limit=2)), SAMPLE, CITY,
        "same_area_test", out, progress=False)
    (socks,) = found
    names = {name for _, _, name in socks}
    assert {"gcs_server", "raylet"} <= names, f"Ray's servers not found among {names}"
    assert {ip for ip, _, _ in socks} <= LOOPBACK, f"Ray listens beyond loopback: {sorted(socks)}"


@pytest.fixture(scope="module")
def cluster():
    assert not ray.is_initialized()
    c = Cluster(initialize_head=True, head_node_args=dict(NODE_ARGS, include_dashboard=False))
    yield c
    c.shutdown()


@pytest.fixture
def two_nodes(cluster):
    """The cluster with its head and exactly one worker node (a fresh one if a test removed it)."""
    if len(cluster.worker_nodes) == 0:
        cluster.add_node(**NODE_ARGS)
    cluster.wait_for_nodes()
    (worker,) = cluster.worker_nodes
    return cluster, worker


def _in_time(fn, *args):
    """``fn(*args)`` in a daemon thread, failing the test after RUN_LIMIT_S (a run that waits
    forever for a lost node must not hang the suite; SIGALRM did not stop one blocked in ray.wait)."""
    box = {}

    def target():
        try:
            box["value"] = fn(*args)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the test's thread
            box["error"] = exc

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(RUN_LIMIT_S)
    assert not t.is_alive(), f"the run did not end in {RUN_LIMIT_S} s"
    if "error" in box:
        raise box["error"]
    return box["value"]


def _journal_keys(out):
    lines = output_paths(out)["journal"].read_text().splitlines()[1:]
    return [(json.loads(x)["query_id"], json.loads(x)["ref_id"]) for x in lines]


def _localize_on(capsys, address, out):
    code, _, err = run_cli(capsys, "localize", "--root", SAMPLE, "--city", CITY, "--out", out, "--executor", "ray",
                           "--ray-address", address, "--workers", "2", "--batch", "2", "--no-progress")
    assert code == 0, err
    return json.loads(output_paths(out)["meta"].read_text())["execution"]


@pytest.mark.slow
def test_two_nodes_on_one_host_run_actors_on_both_and_the_local_rows(two_nodes, local_run, tmp_path, capsys):
    """6 chunks of 2 pairs on 2 actors of 1 CPU, one per node: both nodes' ids ran chunks (by
    node id, so the one host counts twice), the rows are the local run's bytes."""
    cluster, worker = two_nodes
    out = tmp_path / "loc.csv"
    ex = _in_time(_localize_on, capsys, cluster.address, out)
    assert not ray.is_initialized()  # the driver left the cluster, the cluster stays
    assert set(ex["chunks_per_node"]) == {cluster.head_node.node_id, worker.node_id}, "an actor ran on no node"
    assert sum(ex["chunks_per_node"].values()) == 6 and ex["nodes"] == 2 and ex["retried_chunks"] == 0
    assert ex["address"] == cluster.address
    assert out.read_bytes() == local_run.read_bytes()


def _removing_node_after_its_first_chunk(monkeypatch, cluster, node, marks):
    """Route the run's chunks through :func:`held_on_node` for ``node``; when its first chunk is
    back on the driver and another one is running there, remove the node. Returns the list of
    node ids of the chunks that came back."""
    ray.cloudpickle.register_pickle_by_value(sys.modules[held_on_node.__module__])
    marks.mkdir()
    real, seen = execution.map_chunks, []

    def wrapped(ex, init, init_args, call, chunks, stats=None):
        it = real(ex, init, init_args, functools.partial(held_on_node, call, node.node_id, str(marks)), chunks, stats)

        def unwrap():
            for i, (where, result) in it:
                seen.append(where)
                if where == node.node_id and node in cluster.worker_nodes:
                    t0 = time.time()
                    while not list(marks.glob("held-*")) and time.time() - t0 < 30:
                        time.sleep(0.02)
                    assert list(marks.glob("held-*")), "no second chunk ran on the node to remove"
                    cluster.remove_node(node, allow_graceful=False)
                yield i, result
        return unwrap()

    monkeypatch.setattr(execution, "map_chunks", wrapped)
    return seen


@pytest.mark.slow
def test_a_worker_node_removed_mid_run_has_its_chunks_retried_nothing_lost(two_nodes, local_run, tmp_path, capsys,
                                                                        monkeypatch):
    """The worker node goes away after one chunk came back from it, with a chunk running there:
    that chunk (and any sent to the dead actor meanwhile) is retried; the head's actor does it,
    as the replacement actor finds no free CPU; all 12 pairs once, the local run's bytes."""
    cluster, worker = two_nodes
    seen = _removing_node_after_its_first_chunk(monkeypatch, cluster, worker, tmp_path / "marks")
    out = tmp_path / "loc.csv"
    ex = _in_time(_localize_on, capsys, cluster.address, out)
    assert worker not in cluster.worker_nodes, "the node was never removed"
    assert seen.count(worker.node_id) == 1 and len(seen) == 6, seen
    assert ex["retried_chunks"] >= 1
    assert ex["chunks_per_node"] == {cluster.head_node.node_id: 5, worker.node_id: 1}
    keys = _journal_keys(out)
    assert len(keys) == 12 and len(set(keys)) == 12
    assert out.read_bytes() == local_run.read_bytes()

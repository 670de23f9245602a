"""Data-parallel training (slicecli.learned.distributed on the one loop): ranks started as
torchrun starts them (RANK, WORLD_SIZE, MASTER_ADDR, MASTER_PORT on 127.0.0.1), gloo on the CPU."""
import json
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

import slicecli  # noqa: E402
from slicecli.errors import SlicecliError  # noqa: E402
from learned import _ddp_worker  # noqa: E402

WORKER = Path(_ddp_worker.__file__)
TREE = Path(slicecli.__file__).resolve().parents[1]
EPS = float(torch.finfo(torch.float32).eps)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rank_env(r: int, world: int, port: int) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLICECLI_")}
    env.update(RANK=str(r), LOCAL_RANK=str(r), WORLD_SIZE=str(world), LOCAL_WORLD_SIZE=str(world),
               MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), OMP_NUM_THREADS="1", PYTHONFAULTHANDLER="1",
               PYTHONPATH=os.pathsep.join([str(TREE), str(WORKER.parents[1])]))
    return env


def launch(args, world: int, timeout: float = 240):
    """``world`` processes of ``args`` (after the python executable), one per rank; waits for all."""
    port = free_port()
    procs = [subprocess.Popen([sys.executable, *map(str, args)], env=rank_env(r, world, port), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for r in range(world)]
    outs = []
    for p in procs:
        try:
            out, err = p.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            for q in procs:  # SIGABRT: faulthandler prints where each rank waits
                q.send_signal(signal.SIGABRT)
            raise AssertionError("ranks hung:\n" + "\n".join(q.communicate()[1][-3000:] for q in procs)) from None
        outs.append((p.returncode, out, err))
    # the failing ranks' exit codes and stderr tails in full (pytest shortens a repr of ``outs``)
    assert all(rc == 0 for rc, _, _ in outs), "\n".join(f"rank {r}: exit {rc}\n{err[-4000:]}"
                                                     for r, (rc, _, err) in enumerate(outs) if rc)
    return outs


def tolerance(changes, samples: int, pixels: int) -> float:
    """How far two correct runs' weights may drift apart. With SGD each step changes a weight by
    lr * g; g is a float32 sum of at most ``samples * pixels`` terms (a convolution weight's
    gradient sums over the batch and the output positions; no map is larger than the largest
    input), here grouped differently (each rank sums its share, then the ranks' sums are added;
    kernels may block differently per batch size), so each run's rounding error is at most about
    eps * terms * (the terms' magnitude). The magnitude is the network's largest gradient, not the
    weight's own: a gradient that cancels to zero (the heatmap bias under the softmax) is a sum of
    terms as large as the others. Bound: 2 eps * terms * sum over the steps of the step's largest
    weight change (lr * max |g|, measured on the one-process run)."""
    return 2.0 * EPS * samples * pixels * sum(max(c.values()) for c in changes)


def check_close(got: dict, want: dict, tol: float, what: str) -> float:
    """Every tensor of ``got`` within ``tol`` of ``want``; returns the largest difference / tol."""
    assert got.keys() == want.keys()
    worst, name = max((float((got[k] - want[k]).abs().max()), k) for k in want)
    assert worst <= tol, f"{what}: {name} differs by {worst:.3g}, {worst / tol:.2f} x the float tolerance {tol:.3g}"
    return worst / tol


@pytest.mark.parametrize("kind,shares,samples,pixels", [
    # 3 panoramas, batch 2: step 1 one panorama per rank, step 2 one on rank 0 and none on rank 1
    # (4 slices each; the tile, 32 x 32 px, is the largest input)
    ("ccvpe", [[1, 1], [1, 0]], 8, 32 * 32),
    # 6 pairs, batch 4: steps of 4 and 2 pairs, half on each rank (the panorama is 32 x 64 px)
    pytest.param("retrieval", [[2, 2], [1, 1]], 4, 32 * 64, marks=pytest.mark.slow),
])
def test_two_ranks_two_steps_give_the_one_process_weights(tmp_path, kind, shares, samples, pixels):
    """Sharded steps with their loss shares summed over two gloo ranks = one process on the global
    batch. Fails if the ranks average (instead of summing) their shares, normalise by their own
    counts, or drop or repeat samples: then a weight's step differs by a large part of its size."""
    ref = _ddp_worker.main(kind, tmp_path / "one.pt", 1)
    launch([WORKER, kind, tmp_path / "two.pt", 1], 2)
    got = torch.load(tmp_path / "two.pt", weights_only=True)
    want = torch.load(tmp_path / "one.pt", weights_only=True)
    assert got["epoch"] == want["epoch"] == 0 and got["config"] == want["config"]
    info = [json.loads((tmp_path / f"two.pt.rank{r}.json").read_text()) for r in (0, 1)]
    ranks = [i["sizes"] for i in info]
    assert [list(s) for s in zip(*ranks, strict=True)] == shares, "each rank prepares its share of every step"
    # the epoch's terms: per step the ranks' shares summed in rank order (sum_terms), then the mean
    # over the steps (TrainingFamily.train_metrics), bit for bit
    steps = [[t for t in ts if t is not None] for ts in zip(*(i["terms"] for i in info), strict=True)]
    steps = [{k: sum(t[k] for t in ts) for k in ts[0]} for ts in steps if ts]
    mean = {k: sum(s[k] for s in steps) / len(steps) for k in steps[0]}
    assert {k: got["metrics"]["train"][k] for k in mean} == mean, "the ranks' loss terms are not summed per step"
    tol = tolerance(ref.changes, samples, pixels)
    ratio = check_close(got["state_dict"], ref.snapshots[-1], tol, kind)
    print(f"{kind}: largest weight difference {ratio:.3g} x the tolerance {tol:.3g}")
    assert any(c > 0 for c in ref.changes[-1].values())  # the steps did train
    # the loss of the epoch is the sum of the ranks' shares: the one-process mean of its steps
    lw, lg = want["metrics"]["train"]["loss"], got["metrics"]["train"]["loss"]
    assert abs(lw - lg) <= 4 * EPS * samples * pixels * abs(lw), (lw, lg)


def test_shard_interleaves_and_covers_the_step_and_the_batch_must_divide():
    """DistributedSampler's interleaving: the ranks' shares are disjoint and together the step."""
    from slicecli.errors import SlicecliError
    from slicecli.learned.distributed import check_batch, shard

    step = list(range(7))
    parts = [shard(step, r, 3) for r in range(3)]
    assert parts == [[0, 3, 6], [1, 4], [2, 5]]
    assert sorted(sum(parts, [])) == step and shard(step, 0, 1) is step
    assert check_batch(8, "F", 4) == 2 and check_batch(3, "F", 1) == 3
    with pytest.raises(SlicecliError, match="global batch 6 of F does not divide among 4 ranks"):
        check_batch(6, "F", 4)
    with pytest.raises(SlicecliError, match="does not support distributed training"):
        check_batch(None, "F", 2)


def test_collectives_are_the_identity_without_a_process_group():
    """One process: nothing is summed or copied (the one-process run stays bitwise what it was)."""
    from slicecli.learned.distributed import gather_rows, global_sum, is_main, sum_terms, world_size

    t = torch.ones(3)
    assert global_sum(t) is t and gather_rows(t, [3]) is t
    terms = {"loss": 1.0}
    assert sum_terms(terms) is terms and sum_terms(None) is None and world_size() == 1 and is_main()


def _fake_group(monkeypatch):
    """A launched process group with torch's calls recorded instead of made."""
    import torch.distributed as tdist

    from slicecli.learned import distributed

    calls = []
    monkeypatch.setattr(distributed, "launched", lambda: True)
    monkeypatch.setattr(distributed, "_dist", lambda: None)
    monkeypatch.setattr(distributed, "barrier", lambda: calls.append("barrier"))
    monkeypatch.setattr(tdist, "init_process_group", lambda *a, **kw: calls.append("init"))
    monkeypatch.setattr(tdist, "destroy_process_group", lambda *a, **kw: calls.append("destroy"))
    return distributed, calls


def test_a_lost_rank_leaves_the_group_undestroyed(monkeypatch):
    """The 2-rank flake's error path: destroying a gloo group whose peer is gone can abort the
    surviving rank (std::terminate, exit -6 after its error line), so a RankLost skips the
    teardown; the normal way out and any other error still destroy the group."""
    distributed, calls = _fake_group(monkeypatch)
    with distributed.session("cpu"):
        pass
    assert calls == ["init", "barrier", "destroy"]
    calls.clear()
    with pytest.raises(distributed.RankLost), distributed.session("cpu"):
        raise distributed.RankLost("rank 0 of 2: all-reduce failed, another rank is gone")
    assert calls == ["init"]
    calls.clear()
    with pytest.raises(SlicecliError, match="bad"), distributed.session("cpu"):
        raise SlicecliError("bad input")
    assert calls == ["init", "destroy"]


def test_a_hard_exit_error_leaves_right_after_its_line(monkeypatch, capsys):
    """RankLost's line is printed, then the process leaves with os._exit (the interpreter's
    teardown would destroy the broken group); other errors exit normally."""
    import slicecli.cli as cli
    from slicecli.learned.distributed import RankLost

    class Left(Exception):
        pass

    def fake_exit(code):
        raise Left(code)

    monkeypatch.setattr(cli.os, "_exit", fake_exit)

    def boom(**kw):
        raise RankLost("rank 0 of 2: all-reduce failed, another rank is gone")

    monkeypatch.setattr(cli.cli, "main", boom)
    with pytest.raises(Left) as left:
        cli.main([])
    assert left.value.args == (2,) and "error: rank 0 of 2: all-reduce failed" in capsys.readouterr().err

    def bad(**kw):
        raise SlicecliError("bad input")

    monkeypatch.setattr(cli.cli, "main", bad)
    with pytest.raises(SystemExit) as ex:
        cli.main([])
    assert ex.value.code == 2


ROOT = TREE / "sample_data" / "vigor_synth"
SETS = [a for k, v in _ddp_worker.SMALL.items() for a in ("--set", f"{k}={list(v) if isinstance(v, tuple) else v}")]


def slice_cli(out, epochs, *extra):
    return ["-m", "slicecli", "train", "slice", "--root", ROOT, "--city", "SynthA", "--config", "tiny", "--epochs",
            epochs, "--out", out, "--threads", 1, "--no-progress", "--val-split", "none", "--set", "limit=2",
            "--set", "batch_panos=2", "--set", "slices=4", *SETS, *extra]


@pytest.mark.slow
def test_a_killed_rank_ends_the_run_with_one_line_and_the_last_checkpoint_intact(tmp_path):
    """SIGKILL of rank 1 mid-run: rank 0's next collective fails; it stops with one error line
    (no traceback) naming the intact checkpoint, which reads back whole."""
    import time

    out = tmp_path / "w.pt"
    port = free_port()
    procs = [subprocess.Popen([sys.executable, *map(str, slice_cli(out, 1000))], env=rank_env(r, 2, port),
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for r in range(2)]
    try:
        t0 = time.monotonic()
        while not out.exists():
            if time.monotonic() - t0 >= 240 or any(p.poll() is not None for p in procs):
                # a rank gone before the first checkpoint (or none written): which, and why, in full
                for p in procs:
                    p.kill()
                tails = [p.communicate()[1][-3000:] for p in procs]
                pytest.fail(f"no checkpoint after {time.monotonic() - t0:.0f} s; exit codes "
                            f"{[p.returncode for p in procs]}; stderr tails: {tails}")
            time.sleep(0.2)
        time.sleep(1.0)
        procs[1].kill()
        _, err = procs[0].communicate(timeout=120)
    finally:
        for p in procs:
            p.kill()
    assert procs[0].returncode == 2, err
    lines = [x for x in err.splitlines() if x.strip()]
    assert "Traceback" not in err and [x for x in lines if x.startswith("error:")] == [lines[-1]], err
    assert lines[-1].startswith("error: rank 0 of 2: ") and "another rank is gone" in lines[-1], lines[-1]
    ck = torch.load(out, weights_only=True)
    assert f"the last checkpoint {out} (epoch {ck['epoch'] + 1}) is intact" in lines[-1], lines[-1]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w.pt"], "no temporary file left"


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["ccvpe", "retrieval"])
def test_resume_with_another_world_size(tmp_path, kind):
    """Checkpoints do not depend on the number of ranks: 2 ranks -> resumed by 1 process, and 1
    process -> resumed by 2 ranks, both give the 2-epoch one-process weights (4 steps' tolerance)."""
    samples, pixels = (8, 32 * 32) if kind == "ccvpe" else (4, 32 * 64)
    ref = _ddp_worker.main(kind, tmp_path / "ref.pt", 2)
    tol = tolerance(ref.changes, samples, pixels)
    launch([WORKER, kind, tmp_path / "a.pt", 1], 2)
    _ddp_worker.main(kind, tmp_path / "a.pt", 2, resume=True)
    _ddp_worker.main(kind, tmp_path / "b.pt", 1)
    launch([WORKER, kind, tmp_path / "b.pt", 2, "resume"], 2)
    for name in ("a.pt", "b.pt"):
        ck = torch.load(tmp_path / name, weights_only=True)
        assert ck["epoch"] == 1 and len(ck["metrics"]["history"]) == 2
        ratio = check_close(ck["state_dict"], ref.snapshots[-1], tol, f"{kind} {name}")
        print(f"{kind} {name}: largest weight difference {ratio:.3g} x the tolerance {tol:.3g}")


@pytest.mark.slow
def test_torchrun_starts_slicecli_as_a_module(tmp_path):
    """``python -m torch.distributed.run --nproc_per_node 2 -m slicecli train ...``: one epoch
    line (rank 0 prints), a checkpoint whose loss is the one-process run's (the step-1 loss is
    computed before any update; AdamW's sign-like first step moves rounding-level gradients by
    up to 2 lr, so only the loss is compared here), and a batch that does not divide refused."""
    run = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    env = {**rank_env(0, 1, 0)}
    for k in ("RANK", "LOCAL_RANK", "WORLD_SIZE", "LOCAL_WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(k)
    p = subprocess.run([*run, *map(str, slice_cli(tmp_path / "two.pt", 1))], env=env, capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stderr.count("epoch 1/1: loss") == 1 and p.stderr.count(f"wrote {tmp_path / 'two.pt'}") == 1, p.stderr
    one = subprocess.run([sys.executable, *map(str, slice_cli(tmp_path / "one.pt", 1))], env=env, capture_output=True,
                         text=True, timeout=300)
    assert one.returncode == 0, one.stderr
    a, b = (torch.load(tmp_path / n, weights_only=True) for n in ("one.pt", "two.pt"))
    assert a["config"] == b["config"] and a["state_dict"].keys() == b["state_dict"].keys()
    la, lb = a["metrics"]["train"]["loss"], b["metrics"]["train"]["loss"]
    assert abs(la - lb) <= 4 * EPS * 8 * 32 * 32 * abs(la), (la, lb)
    bad = subprocess.run([*run, *map(str, slice_cli(tmp_path / "bad.pt", 1, "--set", "batch_panos=3"))], env=env,
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode != 0 and "error: the global batch 3 of CCVPEFamily does not divide among 2 ranks" in bad.stderr
    assert not (tmp_path / "bad.pt").exists()

"""Byte-identity check: a code change leaves every output a user sees unchanged (issue 19, point 3).

    .venv/bin/python benchmarks/check_identity.py [--before REV] [--after REV] [--only NAME] [--keep DIR]
                                                  [--show-stdout] [--raw]

Compares two source trees of this repository: ``--before REV`` (default ``49599b4``, the last
commit before the issue-19 redesign), checked out into a temporary ``git worktree`` that is
removed at the end, and the working tree this script lives in (uncommitted edits included), or
``--after REV`` (a second temporary worktree). Each tree runs the same scenarios in subprocesses
with ``PYTHONPATH=<tree>`` and this interpreter (``sys.executable``: run it with the project's
.venv python); the script checks that ``import slicecli`` resolves to the tree (and not to the
editable install). The inputs are shared, taken from the before-tree, so only the code differs;
every command of a scenario runs in the same directory ``WORK/run`` (emptied and refilled with the
inputs before each side), because absolute paths of the inputs are part of the outputs (stage
digests in file names, ``root`` in ``.stage.json``, ``meta.json``, journals). Both trees get the
same environment: the caller's, less ``SLICECLI_*`` variables, with ``COLUMNS=120`` (the width of
printed tables). ``--keep DIR`` leaves the inputs and each side's run directory (with its
``_stdout.txt``, ``_stderr.txt``) in DIR; ``--show-stdout`` prints the after-tree's stdout; ``--raw``
turns the normalisation below off.

Scenarios (``--only NAME`` runs one):

  inputs          recipes/ and sample_data/ of the two trees, byte for byte (CLI inputs a user
                  reads; nothing run)
  demo            ``make demo``: ``slicecli run recipes/sample.toml --out demo_out``
  synth-dress-d   ``slicecli synth --layout dress-d --preset sample --seed 0 --out data``
                  (the before-tree's result is also the input of ``dress-d``)
  dress-d         ``slicecli run recipes/dress-d.toml --out study`` on that synthetic city:
                  ``--set dataset.root=<data> --set dataset.city=SynthB --set localize.estimator=bev
                  --set localize.estimator_conf={}`` (the recipe's header names the first three;
                  its ``estimator_conf`` holds slice-loc settings that bev refuses, so it is emptied)
  localize-poses  ``slicecli localize --slice-poses`` on sample_data/slice_poses: plain, ``--filter``,
                  ``calibrate --all`` then ``--null`` with ``--filter --tau -1 --heading-from inliers``,
                  and ``summary --truth --mpp`` (``--rerank`` refuses slice poses: it needs ranks)
  localize-rerank ``retrieve --topk 2`` then ``localize --retrieval --topk 2 --limit 8 --rerank
                  --filter`` (bev on images) on the sample city SynthB: the rerank outputs

For each scenario and tree: every file under ``WORK/run`` after the commands (the outputs and the
input copies, so a cache written into a dataset also counts), compared by relative path (the set
of names too) and content; the exit codes; stdout and stderr of every command.

What is normalised, and why (found by running the same revision as before and as after,
``--before 622b649 --after 622b649 --raw``: only these differed; the rest is compared byte for
byte, and no file is excluded):
  - wall-clock durations in JSON outputs: the number after a ``"seconds"`` or
    ``"seconds_per_pair_median"`` key (``*.stage.json`` ``seconds``; ``loc-*.meta.json``
    ``summary.seconds``, ``summary.seconds_per_pair_median``; ``*.journal.jsonl`` per pair
    ``seconds``), and every number of the ``"seconds": {...}`` object of
    ``retrieve-*.metrics.json`` (read, tiles, queries, search), replaced by ``<t>``;
  - the same in the CLI's stderr (``slicecli localize``'s last lines): ``200 queries localized in
    0.31 s;`` and ``8 pairs localized (2.9 s, median 291 ms per pair)``, the numbers replaced by
    ``<t>``.
They vary between two runs of the same code and are not results. Absolute paths do not vary,
because every run uses the same ``WORK/run`` (see above); the plots (PNG) are byte-identical
between runs; the progress bars (stderr) end at ``0:00:00`` remaining.

Time (49599b4 against 622b649, 2026-12-17): 3 min 8 s of CPU (user) for the whole check; 11 min
25 s wall with the machine's 2 cores shared by other jobs (load 8 to 16). Wall per tree under that
load: demo 90 s, synth-dress-d 64 s, dress-d 140 s (about 1 s of pyproj scene truth per panorama
and localize run), localize-poses 11 s, localize-rerank 20 s. On idle cores expect about the CPU
time.
Exit 0: everything identical; 1: a difference or a failing command.
"""

from __future__ import annotations

import argparse
import difflib
import hashlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DEFAULT_BEFORE = "49599b4"
CLI = "import sys; sys.argv[0] = 'slicecli'; from slicecli.cli import main; sys.exit(main())"
CMD_TIMEOUT_S = 1200

# durations (see the module docstring): a JSON number after a "seconds..." key, or all numbers of
# a "seconds": {...} object (retrieve's metrics.json), and the stderr forms
_NUM = r"-?[0-9][0-9.eE+-]*"
_JSON_SECONDS = re.compile(rf'("seconds[a-z_]*"\s*:\s*){_NUM}')
_JSON_SECONDS_OBJ = re.compile(r'("seconds"\s*:\s*\{)([^{}]*)(\})')
_OBJ_VALUE = re.compile(rf'("[^"]*"\s*:\s*){_NUM}')
_LOCALIZED_IN = re.compile(r"( queries localized in )[0-9.]+( s;)")
_PAIRS_LOCALIZED = re.compile(r"( pairs localized \()[0-9.]+( s, median )[0-9]+( ms per pair\))")


RAW = False   # --raw: no normalisation (to find what varies between two runs of the same code)


def normalise_json(data: bytes) -> bytes:
    if RAW:
        return data
    text = data.decode("utf-8")
    text = _JSON_SECONDS_OBJ.sub(lambda m: m[1] + _OBJ_VALUE.sub(r"\1<t>", m[2]) + m[3], text)
    return _JSON_SECONDS.sub(r"\1<t>", text).encode("utf-8")


def normalise_stderr(text: str) -> str:
    if RAW:
        return text
    text = _LOCALIZED_IN.sub(r"\1<t>\2", text)
    return _PAIRS_LOCALIZED.sub(r"\1<t>\2<t>\3", text)


def normalise_file(rel: str, data: bytes) -> bytes:
    if rel.endswith((".json", ".jsonl")):
        return normalise_json(data)
    return data


# ---------------------------------------------------------------------------------------------
# trees

def git(*args, cwd=REPO) -> str:
    return subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()


def add_worktree(rev: str, path: Path) -> Path:
    sha = git("rev-parse", "--verify", f"{rev}^{{commit}}")
    git("worktree", "add", "--detach", str(path), sha)
    return path


def tree_env(tree: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SLICECLI_")}
    env["PYTHONPATH"] = str(tree)
    env["PYTHONSAFEPATH"] = "1"            # -c would put the cwd first on sys.path, before the tree
    env["PYTHONDONTWRITEBYTECODE"] = "1"   # no __pycache__ in the trees
    env["COLUMNS"] = "120"                 # rich's width of printed tables, whoever runs this
    return env


def check_import(tree: Path, cwd: Path):
    """The scenarios' interpreter, environment and cwd import slicecli from ``tree``."""
    out = subprocess.run([sys.executable, "-c", "import slicecli; print(slicecli.__file__)"], env=tree_env(tree),
                         cwd=cwd, check=True, capture_output=True, text=True).stdout.strip()
    if Path(out).resolve() != (tree / "slicecli" / "__init__.py").resolve():
        sys.exit(f"error: with PYTHONPATH={tree}, slicecli is imported from {out}")


# ---------------------------------------------------------------------------------------------
# scenarios: each is (inputs, commands); inputs copies shared files into the run dir

def copy_into(run: Path, sources: dict):
    for rel, src in sources.items():
        dst = run / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        if src.is_dir():
            shutil.copytree(src, dst)
        else:
            shutil.copy2(src, dst)


def scenarios(work: Path, before: Path):
    inp = work / "inputs"
    run = work / "run"
    poses = before / "sample_data" / "slice_poses"
    data = inp / "dress-d-data"
    yield "demo", {"recipes": before / "recipes", "sample_data": before / "sample_data"}, [
        ["run", "recipes/sample.toml", "--out", "demo_out"]]
    yield "synth-dress-d", {}, [
        ["synth", "--layout", "dress-d", "--preset", "sample", "--seed", "0", "--out", "data", "--no-progress"]]
    yield "dress-d", {"recipes": before / "recipes", "data": data}, [
        ["run", "recipes/dress-d.toml", "--out", "study", "--set", f"dataset.root={run / 'data'}",
         "--set", "dataset.city=SynthB", "--set", "localize.estimator=bev", "--set", "localize.estimator_conf={}"]]
    yield "localize-poses", {"sample_poses.csv": poses / "sample_poses.csv",
                             "sample_truth.csv": poses / "sample_truth.csv"}, [
        ["localize", "--slice-poses", "sample_poses.csv", "--out", "loc.csv"],
        ["localize", "--slice-poses", "sample_poses.csv", "--out", "filtered.csv", "--filter"],
        ["calibrate", "--loc", "loc.csv", "--out", "null.json", "--all"],
        ["localize", "--slice-poses", "sample_poses.csv", "--out", "null.csv", "--null", "null.json",
         "--filter", "--tau", "-1", "--heading-from", "inliers"],
        ["summary", "--loc", "loc.csv", "--truth", "sample_truth.csv", "--mpp", "0.111262"]]
    vigor = ["--root", "sample_data/vigor_synth", "--city", "SynthB"]
    yield "localize-rerank", {"sample_data/vigor_synth": before / "sample_data" / "vigor_synth"}, [
        ["retrieve", *vigor, "--topk", "2", "--out", "ret.csv"],
        ["localize", *vigor, "--retrieval", "ret.csv", "--topk", "2", "--limit", "8", "--rerank", "--filter",
         "--no-progress", "--out", "loc.csv"]]


def run_side(tree: Path, run: Path, sources: dict, commands: list) -> dict:
    """Run the commands in a fresh ``run`` dir; returns files (rel -> bytes), streams, rcs, seconds."""
    if run.exists():
        shutil.rmtree(run)
    run.mkdir(parents=True)
    copy_into(run, sources)
    env = tree_env(tree)
    stdout, stderr, rcs = [], [], []
    t = time.perf_counter()
    for args in commands:
        head = "$ slicecli " + " ".join(args) + "\n"
        p = subprocess.run([sys.executable, "-c", CLI, *args], cwd=run, env=env, capture_output=True, text=True,
                           timeout=CMD_TIMEOUT_S)
        stdout.append(head + p.stdout)
        stderr.append(head + p.stderr)
        rcs.append(p.returncode)
        if p.returncode != 0:
            break
    seconds = time.perf_counter() - t
    files = {p.relative_to(run).as_posix(): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}
    return {"files": files, "stdout": "".join(stdout), "stderr": "".join(stderr), "rcs": rcs, "seconds": seconds}


def stash(side: dict, run: Path, dest: Path):
    """--keep: move the run dir's outputs and streams to ``dest``."""
    if dest.exists():
        shutil.rmtree(dest)
    shutil.move(str(run), str(dest))
    (dest / "_stdout.txt").write_text(side["stdout"])
    (dest / "_stderr.txt").write_text(side["stderr"])


# ---------------------------------------------------------------------------------------------
# comparison

def digest(rel: str, data: bytes) -> str:
    return hashlib.sha256(normalise_file(rel, data)).hexdigest()


def short(names, n=10) -> str:
    names = sorted(names)
    return ", ".join(names[:n]) + (f" (+{len(names) - n} more)" if len(names) > n else "")


def text_diff(a: str, b: str, label: str, n=30) -> list[str]:
    lines = list(difflib.unified_diff(a.splitlines(), b.splitlines(), f"before {label}", f"after {label}",
                                      lineterm="", n=1))
    lines = [x if len(x) <= 200 else x[:200] + " ..." for x in lines]
    return lines[:n] + ([f"... ({len(lines) - n} more diff lines)"] if len(lines) > n else [])


def compare(name: str, a: dict, b: dict) -> bool:
    fa, fb = a["files"], b["files"]
    common = sorted(set(fa) & set(fb))
    differing = [r for r in common if digest(r, fa[r]) != digest(r, fb[r])]
    only_a, only_b = sorted(set(fa) - set(fb)), sorted(set(fb) - set(fa))
    same_out = a["stdout"] == b["stdout"]
    same_err = normalise_stderr(a["stderr"]) == normalise_stderr(b["stderr"])
    failed = [c for c in a["rcs"] + b["rcs"] if c != 0]
    ok = not (differing or only_a or only_b or failed) and same_out and same_err and a["rcs"] == b["rcs"]
    line = (f"{name}: {'IDENTICAL' if ok else 'DIFFERENT'}: {len(set(fa) | set(fb))} files compared, "
            f"{len(common) - len(differing)} identical, {len(differing)} differing"
            + (f" ({short(differing)})" if differing else "")
            + (f"; only before: {short(only_a)}" if only_a else "")
            + (f"; only after: {short(only_b)}" if only_b else "")
            + f"; stdout {'identical' if same_out else 'DIFFERS'}, stderr {'identical' if same_err else 'DIFFERS'}"
            + (f"; exit codes before {a['rcs']} after {b['rcs']}" if failed or a["rcs"] != b["rcs"] else "")
            + f"; {a['seconds']:.0f} s + {b['seconds']:.0f} s")
    print(line, flush=True)
    if not same_out:
        print("\n".join("    " + s for s in text_diff(a["stdout"], b["stdout"], "stdout")))
    if not same_err:
        print("\n".join("    " + s for s in text_diff(normalise_stderr(a["stderr"]), normalise_stderr(b["stderr"]),
                                                      "stderr")))
    if failed:
        for side, s in (("before", a), ("after", b)):
            if s["rcs"] and s["rcs"][-1] != 0:
                tail = s["stderr"].splitlines()[-8:]
                print(f"    {side} stderr (last lines):\n" + "\n".join("      " + x for x in tail))
    for r in differing[:3]:
        if r.endswith((".csv", ".json", ".jsonl", ".md", ".txt")):
            ta = normalise_file(r, fa[r]).decode("utf-8", "replace")
            tb = normalise_file(r, fb[r]).decode("utf-8", "replace")
            print("\n".join("    " + s for s in text_diff(ta, tb, r, n=12)))
    return ok


def compare_inputs(before: Path, after: Path) -> bool:
    def side(tree):
        out = {}
        for top in ("recipes", "sample_data"):
            for p in sorted((tree / top).rglob("*")):
                if p.is_file() and "__pycache__" not in p.parts:
                    out[p.relative_to(tree).as_posix()] = p.read_bytes()
        return {"files": out, "stdout": "", "stderr": "", "rcs": [], "seconds": 0.0}
    return compare("inputs", side(before), side(after))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--before", default=DEFAULT_BEFORE, help=f"git revision [default: {DEFAULT_BEFORE}]")
    ap.add_argument("--after", help="git revision [default: the working tree of this script]")
    ap.add_argument("--only", choices=["inputs", "demo", "synth-dress-d", "dress-d", "localize-poses",
                                       "localize-rerank"])
    ap.add_argument("--show-stdout", action="store_true", help="print the after-tree's stdout of each scenario")
    ap.add_argument("--keep", type=Path, help="keep inputs and outputs here (before/, after/, inputs/)")
    ap.add_argument("--raw", action="store_true", help="compare without the normalisation of durations")
    a = ap.parse_args()
    global RAW
    RAW = a.raw

    t0 = time.perf_counter()
    if a.keep:
        a.keep.mkdir(parents=True, exist_ok=True)
        work = a.keep.resolve()
    else:
        work = Path(tempfile.mkdtemp(prefix="slicecli-identity-"))
    trees = Path(tempfile.mkdtemp(prefix="slicecli-identity-trees-"))
    added = []
    ok = True
    try:
        before = add_worktree(a.before, trees / "before")
        added.append(before)
        if a.after:
            after = add_worktree(a.after, trees / "after")
            added.append(after)
        else:
            after = REPO
        for tree in (before, after):
            check_import(tree, REPO)
        print(f"before: {a.before} ({git('rev-parse', '--short', 'HEAD', cwd=before)}) at {before}")
        print(f"after:  {a.after or 'working tree'} ({git('rev-parse', '--short', 'HEAD', cwd=after)}"
              f"{'' if a.after or not git('status', '--porcelain', cwd=after) else ', with uncommitted changes'})"
              f" at {after}")
        print(f"work:   {work}", flush=True)

        if a.only in (None, "inputs"):
            ok &= compare_inputs(before, after)
        run = work / "run"
        for name, sources, commands in scenarios(work, before):
            needed = a.only in (None, name) or (a.only == "dress-d" and name == "synth-dress-d")
            if not needed:
                continue
            if name == "dress-d" and not (work / "inputs" / "dress-d-data").is_dir():
                sys.exit("error: dress-d needs synth-dress-d's data")
            sides = {}
            for label, tree in (("before", before), ("after", after)):
                sides[label] = run_side(tree, run, sources, commands)
                if name == "synth-dress-d" and label == "before":
                    # the generated city is dress-d's shared input: the before-tree's
                    dst = work / "inputs" / "dress-d-data"
                    if dst.exists():
                        shutil.rmtree(dst)
                    shutil.copytree(run / "data", dst)
                if a.keep:
                    stash(sides[label], run, work / label / name)
            if a.only in (None, name):
                ok &= compare(name, sides["before"], sides["after"])
                if a.show_stdout:
                    print("\n".join("    | " + x for x in sides["after"]["stdout"].splitlines()))
        if run.exists():
            shutil.rmtree(run)
    finally:
        for tree in added:
            subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=REPO, capture_output=True)
        shutil.rmtree(trees, ignore_errors=True)
        if not a.keep:
            shutil.rmtree(work, ignore_errors=True)
    print(f"{'IDENTICAL' if ok else 'DIFFERENT'} ({time.perf_counter() - t0:.0f} s)")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()

"""Benchmark (not a test): `slicecli report` at VIGOR scale.

Run from the repository root:

    .venv/bin/python benchmarks/bench_report.py --pairs 500000

Builds report inputs of ``--pairs`` retrieved pairs (top-5) by replicating a real study of the
bundled sample (``slicecli run recipes/sample.toml``, run first into a temporary folder): every
query id ``q`` of every input (retrieval CSV and its queries file, ground truth, the retrieved,
positives and random-reference localizations with their sidecars) becomes ``q~0 .. q~R-1``.
Then runs ``slicecli report`` in fresh processes, same run, on the same inputs: this checkout's
code, and the baseline -- the report of another revision (``--baseline-rev``, default ``a90a596``:
main before the report was made to stream, issue 12), extracted with ``git archive`` into a
temporary folder -- or, with ``--baseline slow``, this code with the checking reader for every
table (``SLICECLI_REPORT_SLOW=1``). ``--html``: this checkout's run also writes the HTML page
(``report --html``) on a replica of the sample city whose panoramas ``q~r`` are links to ``q``'s
file (so the gallery's figures are drawn: the page's whole cost; a replica's rotation noise is
seeded by its own id, so its figure's slices are not the ones its poses were estimated on), and
the page's size is printed. Reports wall seconds, peak RSS (the child's ``ru_maxrss``),
their ratio, and whether the CSV tables are identical. Goals (issue 12): <= 30 s and <= 1 GiB at
500k pairs.
"""

from __future__ import annotations

import argparse
import filecmp
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def replicate(src: Path, dst: Path, reps: int):
    """Copy the CSV ``src`` with each data row repeated ``reps`` times, the first field (the query
    id) suffixed ``~r`` per copy."""
    lines = src.read_text().splitlines(keepends=True)
    head, rows = lines[0], lines[1:]
    split = [r.split(",", 1) for r in rows]
    with open(dst, "w") as fh:
        fh.write(head)
        for r in range(reps):
            fh.write("".join(f"{q}~{r},{rest}" for q, rest in split))


def replicate_city(meta_p: Path, dst: Path, reps: int):
    """A VIGOR replica of the city of LOC.meta.json ``meta_p`` under ``dst``: panorama ``q~r``
    (r < ``reps``) a link to ``q``'s file, split lines repeated, tiles and meta.json shared; the
    meta file is rewritten to point at it."""
    import os

    meta = json.loads(meta_p.read_text())
    root, city = Path(meta["root"]), meta["city"]
    from slicecli.datasets.vigor import split_path

    sp = split_path(root, city, meta["split"])
    (dst / city / "panorama").mkdir(parents=True)
    (dst / "splits" / city).mkdir(parents=True)
    for f in ("satellite", "meta.json"):
        os.symlink(root / city / f, dst / city / f)
    os.symlink(root / "splits" / city / "satellite_list.txt", dst / "splits" / city / "satellite_list.txt")
    lines = [t for t in sp.read_text().splitlines() if t.strip()]
    with open(dst / "splits" / city / sp.name, "w") as fh:
        for r in range(reps):
            for t in lines:
                pano, rest = t.split(" ", 1)
                pid, tail = pano.split(",", 1)
                os.symlink(root / city / "panorama" / pano, dst / city / "panorama" / f"{pid}~{r},{tail}")
                fh.write(f"{pid}~{r},{tail} {rest}\n")
    meta_p.write_text(json.dumps({**meta, "root": str(dst), "split": str(dst / "splits" / city / sp.name)}))


def build(tmp: Path, pairs: int, city: bool = False) -> list:
    study = tmp / "study"
    subprocess.run([str(ROOT / ".venv" / "bin" / "slicecli"), "run", str(ROOT / "recipes" / "sample.toml"),
                    "--out", str(study)], check=True, capture_output=True)
    rec = json.loads(next(study.glob("report-*/report.md.stage.json")).read_text())["settings"]["settings"]["inputs"]
    path = {k: Path(str(v).replace("<out>", str(study))) for k, v in rec.items() if v}
    n_ret = sum(1 for _ in open(path["loc_retrieved"])) - 1
    reps = max(1, -(-pairs // n_ret))
    data = tmp / "data"
    data.mkdir()
    out = {}
    for key, p in path.items():
        tails = [""]
        if key.startswith("loc"):
            tails = ["", ".slices", ".poses", ".single"]
        elif key == "retrieval":
            tails = ["", ".queries"]
        for t in tails:
            s = p.with_name(p.stem + t + p.suffix)
            replicate(s, data / s.name, reps)
        for side in (".meta.json", ".metrics.json"):
            m = p.with_name(p.stem + side)
            if m.exists():
                (data / m.name).write_text(m.read_text())
        if city and key == "loc_retrieved":
            replicate_city(data / (p.stem + ".meta.json"), tmp / "city", reps)
        out[key] = data / p.name
    print(f"inputs: {reps * n_ret} retrieved pairs ({reps} x {n_ret}), {sum(f.stat().st_size for f in data.iterdir()) / 2**20:.0f} MiB")
    return ["--retrieval", out["retrieval"], "--loc", out["loc_retrieved"], "--gt", out["gt"],
            "--accuracy-loc", out["loc_positives"], "--random-loc", out["loc_random"], "--gps-radius-m", "60"]


def run(args, out: Path, env_extra: dict, code: Path = ROOT):
    import os

    cmd = [sys.executable, "-c",
           "import resource, sys; from slicecli.cli import main\n"
           "try:\n main(sys.argv[1:])\nexcept SystemExit as e:\n pass\n"
           "print('MAXRSS', resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, file=sys.stderr)",
           "report", *map(str, args), "--out", str(out)]
    t0 = time.perf_counter()
    env = {**os.environ, **env_extra, "PYTHONPATH": str(code)}
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=code)
    wall = time.perf_counter() - t0
    rss = [int(line.split()[1]) for line in r.stderr.splitlines() if line.startswith("MAXRSS")]
    if not rss or not (out / "validation.csv").exists():
        raise SystemExit(f"report failed:\n{r.stderr[-2000:]}")
    return wall, rss[0] / 1024.0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=100000)
    ap.add_argument("--repeats", type=int, default=1, help="runs of each path (the median is printed)")
    ap.add_argument("--baseline", choices=["rev", "slow", "none"], default="rev")
    ap.add_argument("--baseline-rev", default="a90a596", help="git revision whose report is the baseline")
    ap.add_argument("--html", action="store_true", help="this checkout's run writes the HTML page too")
    ap.add_argument("--keep-html", type=Path, default=None, help="--html: copy the page's folder here")
    a = ap.parse_args()
    import statistics

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        args = build(tmp, a.pairs, city=a.html)
        fast = [run(args + (["--html"] if a.html else []), tmp / f"fast{i}", {}) for i in range(a.repeats)]
        ws, rs = statistics.median(w for w, _ in fast), max(r for _, r in fast)
        print(f"report (this checkout{', --html' if a.html else ''}): {ws:6.1f} s, peak RSS {rs:7.0f} MiB "
              f"(median of {a.repeats})")
        if a.html:
            h = tmp / "fast0" / "html"
            cards = (h / "index.html").read_text().count('<article class="card"')
            print(f"html/: {sum(f.stat().st_size for f in h.rglob('*') if f.is_file()) / 2**20:.1f} MiB, "
                  f"index.html {(h / 'index.html').stat().st_size / 2**10:.0f} KiB, "
                  f"{cards} cards")
            if a.keep_html:
                import shutil

                shutil.copytree(h, a.keep_html, dirs_exist_ok=True)
        if a.baseline == "none":
            return
        env, code, name = {}, ROOT, ""
        if a.baseline == "slow":
            env, name = {"SLICECLI_REPORT_SLOW": "1"}, "checking reader"
        else:
            code = tmp / "baseline"
            code.mkdir()
            tar = subprocess.run(["git", "-C", str(ROOT), "archive", a.baseline_rev, "slicecli"], check=True,
                                 capture_output=True).stdout
            subprocess.run(["tar", "-x", "-C", str(code)], input=tar, check=True)
            name = f"report at {a.baseline_rev}"
        slow = [run(args, tmp / f"slow{i}", env, code) for i in range(a.repeats)]
        wo, ro = statistics.median(w for w, _ in slow), max(r for _, r in slow)
        same = all(filecmp.cmp(tmp / "fast0" / f, tmp / "slow0" / f, shallow=False)
                   for f in ("validation.csv", "random_validation.csv", "accuracy.csv"))
        print(f"{name:22s}: {wo:6.1f} s, peak RSS {ro:7.0f} MiB")
        print(f"ratio: {wo / ws:.2f}x faster, {ro / rs:.2f}x less memory; tables identical: {same}")


if __name__ == "__main__":
    main()

"""Retrieval encoders on several unseen cities in one run (issue 32's robustness study).

Per city (a dataset root with one city, e.g. ``slicecli synth --out DIR``) and encoder, the
product's own command, as a user runs it:

    slicecli retrieve --root DIR --city CITY --split SPLIT --encoder learned --weights W \\
        --encoder-opt threads=T --topk 10 --no-progress --out WORK/<city>_<name>.csv

(``polar`` for the training-free encoder). Its ``.metrics.json`` gives R@1 / R@5 / R@10 / R@1%
and the hit rate (top-1 is the positive or a semi-positive), Sample4Geo's definitions as
:mod:`slicecli.retrieval.metrics` computes them, of the split's queries against ALL tiles of
the city; the wall time of the command (decode, resize, encode, search) is the encoding cost.
The runs are cached in ``--work`` (delete a file to redo it; ``--fresh`` redoes all).

Printed: one row per city and encoder (preset, difficulty and size from the city's meta.json),
then per (preset, difficulty) group and over all cities the mean and worst of each encoder, and
each encoder's time against the first ``--encoder`` (the baseline) on the same city, median
over the cities.

    python benchmarks/retrieval_cities.py --city DIR[:CITY] ... \\
        --encoder polar-tiny=retrieval_polar_tiny --encoder new=PATH.pt[,neighbour_weight=W] \\
        [--split same_area_balanced_test.txt] [--threads 2] [--work DIR] [--json out.json]

An encoder spec may add retrieve settings after its weights (``,neighbour_weight=W``,
``,neighbour_top=K``: the grid-neighbour lift, :mod:`slicecli.retrieval.neighbours`;
``,tta=flip`` or ``,tta=flip+rot180``: the learned encoder's test-time views).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling benchmark, run from any folder
from estimator_cities import SLICECLI, city_labels, parse_city  # noqa: E402

METRICS = ("R@1", "R@5", "R@10", "R@1%", "hit_rate")


#: Retrieve settings an ``--encoder`` spec may add after its weights (``,KEY=VALUE``): these
#: as ``slicecli retrieve`` flags, ENCODER_OPTS as ``--encoder-opt KEY=VALUE``.
RETRIEVE_FLAGS = {"neighbour_weight": "--neighbour-weight", "neighbour_top": "--neighbour-top"}
ENCODER_OPTS = ("tta", "feature_rolls")


def parse_encoder(spec: str):
    """``NAME=WEIGHTS[,KEY=VALUE...]`` (the learned encoder) or ``NAME=polar[,...]`` -> (name,
    weights or None, extra ``slicecli retrieve`` arguments); KEY one of :data:`RETRIEVE_FLAGS` or
    :data:`ENCODER_OPTS`,
    e.g. ``v2-lift=retrieval_polar_tiny_v2,neighbour_weight=0.25``."""
    name, _, rest = spec.partition("=")
    w, *opts = rest.split(",")
    if not name or not w:
        raise SystemExit(f"--encoder {spec!r}: expected NAME=WEIGHTS (a checkpoint or a shipped model) or NAME=polar")
    extra = []
    for o in opts:
        k, eq, v = o.partition("=")
        if k not in (*RETRIEVE_FLAGS, *ENCODER_OPTS) or not eq or not v:
            raise SystemExit(f"--encoder {spec!r}: {o!r} is not KEY=VALUE with KEY one of "
                             f"{', '.join((*RETRIEVE_FLAGS, *ENCODER_OPTS))}")
        extra += [RETRIEVE_FLAGS[k], v] if k in RETRIEVE_FLAGS else ["--encoder-opt", f"{k}={v}"]
    return name, None if w == "polar" else w, extra


def city_facts(root: Path, city: str) -> dict:
    """preset, difficulty, seed of a synthetic city (its meta.json; '-' where it has none)."""
    try:
        m = json.loads((root / city / "meta.json").read_text())
    except (OSError, ValueError):
        m = {}
    return {k: m.get(k, "-") for k in ("preset", "difficulty", "seed")}


def run_one(root, city, name, weights, a, work: Path, extra=(), label: str | None = None) -> dict:
    """The metrics of one ``slicecli retrieve`` (cached, named by ``label``: the city's distinct
    label, :func:`estimator_cities.city_labels`) plus its wall time ``seconds``."""
    out = work / f"{(label or f'{root.name}/{city}').replace('/', '_')}_{name}.csv"
    mfile = out.with_suffix(".metrics.json")
    tfile = out.with_suffix(".seconds")
    if a.fresh or not (mfile.exists() and tfile.exists()):
        cmd = [*SLICECLI, "retrieve", "--root", root, "--city", city, "--split", a.split, "--topk", 10,
               "--no-progress", "--out", out]
        cmd += ["--encoder", "polar"] if weights is None else ["--encoder", "learned", "--weights", weights,
                                                                "--encoder-opt", f"threads={a.threads}"]
        cmd += list(extra)
        t0 = time.perf_counter()
        r = subprocess.run([str(c) for c in cmd], capture_output=True, text=True)
        if r.returncode:
            raise SystemExit(f"failed (rc {r.returncode}): {' '.join(map(str, cmd))}\n{r.stderr.strip()[-2000:]}")
        tfile.write_text(repr(time.perf_counter() - t0))
    m = json.loads(mfile.read_text())
    return {**{k: float(m[k]) for k in METRICS}, "queries": int(m["queries"]), "tiles": int(m["tiles"]),
            "seconds": float(tfile.read_text())}


def summarise(rows: list, names: list) -> list:
    """Per (preset, difficulty) group and over all: mean and worst (lowest) of each metric, and
    the median time ratio against the first encoder on the same cities."""
    groups = {}
    for r in rows:
        groups.setdefault((r["preset"], r["difficulty"]), []).append(r)
    groups[("all", "all")] = rows
    out = []
    for (preset, diff), rs in groups.items():
        for name in names:
            mine = [r for r in rs if r["encoder"] == name]
            if not mine:
                continue
            base = {(r["root"], r["city"]): r["seconds"] for r in rs if r["encoder"] == names[0]}
            ratio = [r["seconds"] / base[(r["root"], r["city"])] for r in mine if (r["root"], r["city"]) in base]
            out.append({"preset": preset, "difficulty": diff, "encoder": name, "cities": len(mine),
                        **{f"mean {k}": float(np.mean([r[k] for r in mine])) for k in METRICS},
                        **{f"worst {k}": float(np.min([r[k] for r in mine])) for k in ("R@1", "R@5")},
                        "time x base": float(np.median(ratio)) if ratio else float("nan")})
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--city", action="append", required=True, help="DIR[:CITY], repeat")
    ap.add_argument("--encoder", action="append", required=True, help="NAME=WEIGHTS or NAME=polar; the first is the time baseline")
    ap.add_argument("--split", default="same_area_balanced_test.txt")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--work", default=None, help="cache folder (default: each city's root)")
    ap.add_argument("--fresh", action="store_true", help="rerun every retrieval")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    encoders = [parse_encoder(e) for e in a.encoder]
    names = [n for n, _, _ in encoders]
    rows = []
    print("| city | preset | difficulty | queries x tiles | encoder | R@1 | R@5 | R@10 | R@1% | hit rate | s |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    specs = [parse_city(spec) for spec in a.city]
    for (root, city), label in zip(specs, city_labels(specs)):
        facts = city_facts(root, city)
        work = Path(a.work) if a.work else root
        work.mkdir(parents=True, exist_ok=True)
        for name, weights, extra in encoders:
            m = run_one(root, city, name, weights, a, work, extra, label)
            rows.append({"root": str(root), "city": city, "encoder": name, **facts, **m})
            print(f"| {city} ({root.name}) | {facts['preset']} | {facts['difficulty']} | {m['queries']} x {m['tiles']} | "
                  f"{name} | " + " | ".join(f"{m[k]:.2f}" for k in METRICS) + f" | {m['seconds']:.1f} |", flush=True)
    summary = summarise(rows, names)
    print("\n| preset | difficulty | encoder | cities | mean R@1 | mean R@5 | mean R@10 | mean R@1% | mean hit rate "
          "| worst R@1 | worst R@5 | time x base (median) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for s in summary:
        print(f"| {s['preset']} | {s['difficulty']} | {s['encoder']} | {s['cities']} | "
              + " | ".join(f"{s['mean ' + k]:.2f}" for k in METRICS)
              + f" | {s['worst R@1']:.2f} | {s['worst R@5']:.2f} | {s['time x base']:.2f}x |")
    result = {"rows": rows, "summary": summary}
    if a.json:
        Path(a.json).write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main()

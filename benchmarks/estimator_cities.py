"""Slice-pose estimators on several unseen cities in one run (issue 30's honest evaluation).

Per city (a dataset root with one city, e.g. ``slicecli synth --out DIR``): polar-tiny's top K
with the recipe's simulated GPS (``slicecli retrieve --weights retrieval_polar_tiny --topk K
--gps-noise-m 30 --gps-radius-m 1000``, the same candidates for every estimator), then
``slicecli localize --retrieval --topk K --rotation-noise 45 --seed 0`` per estimator; both are
cached in the city's folder, or with ``--work W`` in ``W/<root name>_<city>/`` (roots of the same
name get their parents' names in front, see ``city_labels``; ``ret{K}.csv``,
``loc{K}_{name}.csv``; localize resumes its journal). Metrics per city and estimator (``benchmarks/nfa_evidence.py``'s definitions, the
report's own ``confusion`` and ``accuracy_row``; lg NFA < 0):

* top-1 validation (the rank-1 candidate of each query): TPR = TP / (TP + FN), RoTN = TN / (TN + FP);
  and the same of the report's ``Slice-Loc+quarter`` decision (``TPR+q``, ``RoTN+q``: accepted and the
  estimate in the central quarter widened by ``--quarter-margin-m``, default the report's 0 m;
  ``--no-quarter``: no such columns);
* top-K: positives accepted (%) and wrong-place accepted (candidates whose tile misses the camera, %);
* after filtering (the accepted rank-1 candidates): median error (m) and share > 10 m;
* the paper's per-slice table over the positive pairs' slices (LOC.poses.csv: the slice scene
  point against the depth scene point, m; the slice heading, deg; for bev and bev-net the scene
  point is the footprint centroid, ~8 m from the depth point by construction, so their heading
  columns are the accuracy measure);

then per estimator the mean and the worst over the cities (worst: the lowest TPR, RoTN and
positives, the highest wrong-place, median and share > 10 m), over all cities and per generator
difficulty (the city's meta.json ``difficulty``, where it has one and the cities have several).

    python benchmarks/estimator_cities.py --city DIR[:CITY] ... \\
        --estimator bev=bev --estimator v1=bev-net:weights=bev_net \\
        --estimator v2=bev-net:weights=bev_net_v2 [--topk 5] [--queries 100] [--workers 2] [--json out.json]

``--queries N``: localize only the first N queries of the split (``localize --limit``: pairs).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from nfa_evidence import evidence, read_rows, slice_table  # noqa: E402  (a sibling script)

from slicecli.report.conf import ReportConf  # noqa: E402

SLICECLI = [sys.executable, "-m", "slicecli"]
QUARTER_MARGIN_M = ReportConf.quarter_margin_m  # the report's +quarter rows' margin (m)
COLUMNS = (("TPR", "top1_TPR", "min"), ("RoTN", "top1_RoTN", "min"), ("TPR+q", "top1_TPR_quarter", "min"),
           ("RoTN+q", "top1_RoTN_quarter", "min"), ("pos acc", "positives_accepted", "min"),
           ("wrong acc", "wrong_accepted", "max"), ("median m", "median_err_m", "max"),
           ("> 10 m", "share_gt10m", "max"), ("slice ori med", "slice_ori_median_deg", "max"),
           ("slice < 5 deg", "slice_ori_lt5deg", "min"), ("slice loc med m", "slice_loc_median_m", "max"))


def parse_city(spec: str):
    """``DIR[:CITY]`` -> (root, city); CITY defaults to the one city folder under DIR."""
    root, _, city = spec.partition(":")
    root = Path(root)
    if not city:
        found = [p.name for p in root.iterdir() if p.is_dir() and p.name != "splits" and (root / "splits" / p.name).is_dir()]
        if len(found) != 1:
            raise SystemExit(f"{root}: {len(found)} cities; name one as DIR:CITY")
        city = found[0]
    return root, city


def parse_estimator(spec: str):
    """``NAME=ESTIMATOR[:key=value,...]`` -> (name, estimator, [key=value, ...])."""
    name, _, rest = spec.partition("=")
    est, _, sets = rest.partition(":")
    if not name or not est:
        raise SystemExit(f"--estimator {spec!r}: expected NAME=ESTIMATOR[:key=value,...]")
    return name, est, [s for s in sets.split(",") if s]


def run(cmd, log: Path):
    with open(log, "a", encoding="utf-8") as fh:
        fh.write(" ".join(map(str, cmd)) + "\n")
        fh.flush()
        r = subprocess.run([str(c) for c in cmd], stdout=fh, stderr=subprocess.STDOUT)
    if r.returncode:
        raise SystemExit(f"failed (rc {r.returncode}), see {log}: {' '.join(map(str, cmd))}")


def city_labels(specs) -> list:
    """One distinct label per ``(root, city)``: ``<root name>/<city>``, with as many of the root's
    parent folders in front as it takes to tell two roots of the same name apart (``a/data/SynthC``,
    ``b/data/SynthC``); the same city given twice is an error. The labels name the table's rows and,
    with ``--work``, the cached runs' folders, so two cities must never share one."""
    specs = [(Path(r), c) for r, c in specs]
    full = [(r.resolve(), c) for r, c in specs]
    if len(set(full)) < len(full):
        dup = next(x for x in full if full.count(x) > 1)
        raise SystemExit(f"city {dup[0]}:{dup[1]} given twice")
    depth = [1] * len(full)
    while True:
        labels = ["/".join(r.parts[-d:] + (c,)) for (r, c), d in zip(full, depth)]
        clash = [i for i, x in enumerate(labels) if labels.count(x) > 1]
        if not clash:
            return labels
        for i in clash:  # only the namesakes grow: the others keep their short labels
            depth[i] += 1


def city_runs(root: Path, city: str, estimators, a, label: str | None = None) -> dict:
    """The city's retrieval and one localization per estimator (cached; with ``--work`` in the
    folder named by ``label``, default ``<root name>/<city>``); {name: LOC.csv}."""
    split = a.split
    label = label or f"{root.name}/{city}"
    work = root if a.work is None else Path(a.work) / label.replace("/", "_")
    work.mkdir(parents=True, exist_ok=True)
    ret = work / f"ret{a.topk}.csv"
    log = work / "estimator_cities.log"
    if not ret.exists():
        run(SLICECLI + ["retrieve", "--root", root, "--city", city, "--split", split, "--weights", "retrieval_polar_tiny",
                        "--encoder-opt", "threads=1", "--topk", a.topk, "--gps-noise-m", a.gps_noise_m,
                        "--gps-radius-m", a.gps_radius_m, "--no-progress", "--out", ret], log)
    out = {}
    for name, est, sets in estimators:
        loc = work / f"loc{a.topk}_{name}.csv"
        out[name] = loc
        if loc.exists() and loc.with_name(loc.stem + ".meta.json").exists():
            continue
        cmd = SLICECLI + ["localize", "--root", root, "--city", city, "--split", split, "--retrieval", ret,
                          "--topk", a.topk, "--estimator", est,
                          "--rotation-noise", a.rotation_noise, "--seed", "0", "--workers", a.workers, "--resume",
                          "--no-progress", "--out", loc]
        for s in sets + (["threads=1"] if est != "bev" else []):  # one thread per worker process
            cmd += ["--estimator-set", s]
        if a.queries:
            cmd += ["--limit", a.queries * a.topk]
        run(cmd, log)
    return out


def metrics(loc: Path, quarter_margin_m: float = QUARTER_MARGIN_M) -> dict:
    meta = json.loads(loc.with_name(loc.stem + ".meta.json").read_text())
    rows = read_rows(loc)
    quarter = None if quarter_margin_m is None else (quarter_margin_m, float(meta["meters_per_pixel"]))
    m = evidence(rows, int(meta["tile_size"]), quarter=quarter)
    m["top1_TPR"] = 100.0 * m["TP"] / (m["TP"] + m["FN"]) if m["TP"] + m["FN"] else float("nan")
    m.update(slice_table(rows, read_rows(loc.with_name(loc.stem + ".poses.csv"))))
    return m


def table(results: dict, names, groups=None) -> str:
    """Markdown: a row per (city, estimator), then the mean and worst per estimator over all
    cities and over each of ``groups`` ({label: [city, ...]}, e.g. by difficulty); a column no
    city has (the +quarter ones with ``--no-quarter``) is left out."""
    cols = [c for c in COLUMNS if any(c[1] in per[n] for per in results.values() for n in names)]
    head = "| city | estimator | " + " | ".join(c for c, _, _ in cols) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 2)]

    def fmt(v):
        return "-" if v is None or not np.isfinite(v) else f"{v:.1f}"

    for city, per in results.items():
        for n in names:
            lines.append(f"| {city} | {n} | " + " | ".join(fmt(per[n][k]) for _, k, _ in cols) + " |")
    for glabel, cities in [("", list(results))] + sorted((groups or {}).items()):
        for n in names:
            for label, pick in (("mean", np.nanmean), ("worst", None)):
                vals = []
                for _, k, w in cols:
                    xs = np.array([results[c][n][k] for c in cities], dtype=float)
                    vals.append(float(pick(xs)) if pick is not None else float((np.nanmin if w == "min" else np.nanmax)(xs)))
                what = f"{label} {glabel} ({len(cities)})" if glabel else label
                lines.append(f"| **{what}** | {n} | " + " | ".join(fmt(v) for v in vals) + " |")
    return "\n".join(lines)


def difficulty(root: Path, city: str):
    """The generator's difficulty of a synthetic city (its meta.json), else None."""
    try:
        return json.loads((root / city / "meta.json").read_text()).get("difficulty")
    except (OSError, ValueError, AttributeError):
        return None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--city", action="append", required=True, help="DIR[:CITY]; repeatable")
    ap.add_argument("--estimator", action="append", required=True, help="NAME=ESTIMATOR[:key=value,...]; repeatable")
    ap.add_argument("--split", default="same_area_test")
    ap.add_argument("--topk", type=int, default=5)
    ap.add_argument("--queries", type=int, default=None)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rotation-noise", type=float, default=45.0)
    ap.add_argument("--gps-noise-m", type=float, default=30.0)
    ap.add_argument("--gps-radius-m", type=float, default=1000.0)
    ap.add_argument("--work", default=None, help="folder for the runs (default: each city's own folder)")
    ap.add_argument("--quarter-margin-m", type=float, default=QUARTER_MARGIN_M,
                    help="margin (m) of the +quarter columns (the report's Slice-Loc+quarter rows)")
    ap.add_argument("--no-quarter", action="store_true", help="no +quarter columns")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    estimators = [parse_estimator(s) for s in a.estimator]
    results, groups = {}, {}
    specs = [parse_city(spec) for spec in a.city]
    for (root, city), key in zip(specs, city_labels(specs)):
        locs = city_runs(root, city, estimators, a, key)
        results[key] = {n: metrics(p, None if a.no_quarter else a.quarter_margin_m) for n, p in locs.items()}
        d = difficulty(root, city)
        if d:
            groups.setdefault(d, []).append(key)
    names = [n for n, _, _ in estimators]
    print(table(results, names, groups if len(groups) > 1 else None))
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()

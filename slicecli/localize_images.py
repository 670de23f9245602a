"""Stage: localize from images (``localize --root``): (panorama, tile) pairs -> slice poses ->
OSA-CVL -> LOC.csv.

For every pair: read the panorama and the tile, apply the orientation noise (a seeded roll per
query, as CCVPE does), cut the slices, estimate every slice's pose with the chosen estimator
(and the single-shot baseline's pose), and journal the result keyed by (query_id, ref_id).
OSA-CVL then runs over all journaled pairs at once, and the outputs are written together:

    LOC.csv            SPEC 5.3 + truth and errors (m, deg) + lat/lon of the estimate
    LOC.slices.csv     per slice: theta, inlier flag, scene-point truth and error
    LOC.poses.csv      SPEC 5.2 slice poses of every pair (``localize --slice-poses`` reruns OSA)
    LOC.single.csv     the single-shot baseline's pose, confidence and errors
    LOC.meta.json      settings, dataset, counts, timing (``slicecli show`` reads it)
    LOC.journal.jsonl  the per-pair records; ``--resume`` skips the pairs already there

A run interrupted at any moment resumes from the journal without losing or duplicating pairs:
each record is one JSON line written and flushed whole; a torn last line is discarded.
"""

from __future__ import annotations

import json
import math
import os
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError


@dataclass
class ImageLocalizeConf:
    """Settings of image-based localization (units: deg, m, px)."""

    estimator: str = "bev"
    estimator_conf: dict = field(default_factory=dict)
    slices: int = 12
    hfov: float = 90.0
    vfov: float = 90.0
    pitch: float = 30.0
    slice_size: int = 512
    scene_window_m: float | None = 20.0
    rotation_noise: float = 45.0  # +- deg, uniform, seeded per query (0 = north-aligned)
    heading_margin: float = 5.0  # searched heading window = rotation_noise + margin
    seed: int = 0
    single_shot: bool = True
    camera_height_m: float | None = None  # None: meta.json's value, else 2.5 m
    workers: int = 1  # worker processes (local) or actors (ray)
    executor: str = "local"  # local | ray (slicecli.execution)
    ray_address: str | None = None  # ray: a running cluster to join (auto | HOST:PORT); None: start one
    gpus_per_worker: float = 0.0  # ray: GPUs each actor reserves
    batch: int | None = None  # pairs per worker call (one forward pass of a batching estimator); None: 8 on a GPU, else 1
    skip_bad: bool = False
    resume: bool = False
    tau: float = 0.0
    filter: bool = False
    null: str | None = None
    heading_from: str = "all"
    rerank: bool = False  # also write LOC.rerank.csv: per query the candidate with the lowest lg NFA
    limit: int | None = None  # first N pairs only (quick looks)
    layout: str | None = None  # dataset layout of root: vigor | dress-d | None = detect

    @classmethod
    def from_dict(cls, d):
        from slicecli.config import check_keys

        return cls(**check_keys(cls, d, "localize"))

    def execution(self):
        from slicecli.execution import ExecConf

        return ExecConf(executor=self.executor, workers=int(self.workers), address=self.ray_address,
                        gpus_per_worker=self.gpus_per_worker)

    def slicing(self):
        from slicecli.slicing import SliceConf

        return SliceConf(n=self.slices, hfov=self.hfov, vfov=self.vfov, pitch=self.pitch,
                         size=self.slice_size, window_m=self.scene_window_m)


def output_paths(out) -> dict:
    out = Path(out)
    stem, suf = out.stem, out.suffix or ".csv"
    return {"loc": out, "slices": out.with_name(stem + ".slices" + suf), "poses": out.with_name(stem + ".poses" + suf),
            "single": out.with_name(stem + ".single" + suf), "meta": out.with_name(stem + ".meta.json"),
            "rerank": out.with_name(stem + ".rerank" + suf),
            "journal": out.with_name(stem + ".journal.jsonl")}


def rotation_for(query_id: str, conf: ImageLocalizeConf, o_rand: float | None = None) -> float:
    """The query's orientation noise (deg): uniform in +-rotation_noise, from (seed, query_id),
    so it does not depend on the order, the workers or the subset of queries run; with the
    dataset's own draw ``o_rand`` (DReSS-D's protocol) ``o_rand * rotation_noise``."""
    if o_rand is not None:
        return o_rand * conf.rotation_noise
    if conf.rotation_noise <= 0:
        return 0.0
    rng = np.random.default_rng([int(conf.seed), zlib.crc32(query_id.encode())])
    return float(rng.uniform(-conf.rotation_noise, conf.rotation_noise))


# --------------------------------------------------------------------------------------------
# pairs
@dataclass
class Pair:
    query: object  # slicecli.datasets.vigor.Query
    ref_id: str
    tile_path: Path
    rank: int = 1
    retrieval_score: float = math.nan


def default_pairs(split):
    return [Pair(q, q.positive.name, q.positive.path) for q in split.queries]


def read_pairs(path, split, *, topk: int | None = None, skip_bad: bool = False):
    """Pairs from a CSV with ``query_id,ref_id`` (+ optional ``rank``, ``score``: a retrieval
    file ``RET.csv`` works as is). ``ref_id`` is a tile file name of the city."""
    from slicecli.formats import read_text_table

    header, rows, lines, hline = read_text_table(path, kind="pairs CSV")
    for c in ("query_id", "ref_id"):
        if c not in header:
            raise SlicecliError(f"missing column {c} (need query_id,ref_id[,rank,score])", path=path, line=hline)
    col = {c: header.index(c) for c in header}
    by_id = {q.query_id: q for q in split.queries}
    sat_dir = split.info.tile_dir
    pairs, skipped = [], []
    for rec, line in zip(rows, lines):
        try:
            if len(rec) != len(header):
                raise SlicecliError(f"expected {len(header)} fields, got {len(rec)}", path=path, line=line)
            qid, rid = rec[col["query_id"]], rec[col["ref_id"]]
            rank = int(rec[col["rank"]]) if "rank" in col else 1
            score = float(rec[col["score"]]) if "score" in col else math.nan
            if topk is not None and rank > topk:
                continue
            if qid not in by_id:
                raise SlicecliError(f"unknown query id {qid!r} (not in {split.path.name})", path=path, line=line)
            tp = sat_dir / rid
            if not rid or not tp.exists():
                raise SlicecliError(f"unknown tile {rid!r} (no {tp})", path=path, line=line)
        except (SlicecliError, ValueError) as exc:
            err = exc if isinstance(exc, SlicecliError) else SlicecliError(f"bad number ({exc})", path=path, line=line)
            if not skip_bad:
                raise err from None
            skipped.append(str(err))
            continue
        pairs.append(Pair(by_id[qid], rid, tp, rank, score))
    if not pairs:
        raise SlicecliError("no pairs to localize", path=path)
    return pairs, skipped


# --------------------------------------------------------------------------------------------
# one pair
def init_worker(conf_dict, info_dict) -> dict:
    """A worker's state (:mod:`slicecli.execution` recipe): the settings and the estimator, built
    once per worker (a learned estimator loads its network here)."""
    conf = ImageLocalizeConf.from_dict(conf_dict)
    from slicecli.estimators import get_estimator

    return {"conf": conf, "est": get_estimator(conf.estimator, dict(conf.estimator_conf)), "info": info_dict}


def _read_image(path: Path, kind: str):
    from slicecli.images import read_image

    return read_image(path, kind)


def process_batch(state, tasks):
    """Worker: a chunk of pairs -> one record (or ``{"error": ...}``) per task, in order.
    Batched estimators (``est.batched``: the learned ones) see the whole chunk at once, so a network
    runs one forward pass for all its slices; the others run pair by pair."""
    conf, est, info = state["conf"], state["est"], state["info"]
    out, ready = [None] * len(tasks), []
    for k, task in enumerate(tasks):
        try:
            ready.append((k, _prepare(task, conf, est, info)))
        except SlicecliError as exc:
            out[k] = {"query_id": task["query_id"], "ref_id": task["ref_id"], "error": str(exc)}
    if not ready:
        return out
    items = [p[1][0] for p in ready]
    t_est = time.perf_counter()
    try:
        if est.batched:
            results = est.run_many(items, single_shot=conf.single_shot)
        else:
            results = [est.run(it, single_shot=conf.single_shot) for it in items]
    except SlicecliError as exc:
        # a chunk of one: that pair's error record (--skip-bad skips it, else it stops the run);
        # a bigger chunk must not sink for one bad pair: run it one by one to find it
        results = [exc] if len(items) == 1 else [_run_one(est, it, conf) for it in items]
    share = (time.perf_counter() - t_est) / len(ready)  # the estimator's time, shared evenly
    for (k, (item, rec, prep_s)), res in zip(ready, results):
        if isinstance(res, SlicecliError):
            out[k] = {"query_id": rec["query_id"], "ref_id": rec["ref_id"], "error": str(res)}
            continue
        out[k] = _finish(rec, *res, prep_s + share)
    return out


def _run_one(est, item, conf):
    try:
        return est.run(item, single_shot=conf.single_shot)
    except SlicecliError as exc:
        return exc


def _prepare(task, conf, est, info):
    """Read and check one pair's images -> ``(PairInput, partial record, seconds it took)``."""
    from slicecli.estimators import PairInput
    from slicecli.slicing import roll_panorama, scene_positions

    t0 = time.perf_counter()
    S = info["tile_size"]
    mpp = task.get("mpp") or info["meters_per_pixel"]  # DReSS-D: the tile's own
    sc = conf.slicing()
    # DReSS-D's protocol draws the orientation noise per query (o_rand * range); else seeded
    rot = rotation_for(task["query_id"], conf, task.get("o_rand"))
    pano = tile = None
    if est.needs_images or task.get("depth_path"):
        pano = _read_image(Path(task["pano_path"]), "panorama")
        if pano.shape[1] != 2 * pano.shape[0]:
            raise SlicecliError(f"panorama is {pano.shape[1]} x {pano.shape[0]}, not 2:1 equirectangular",
                                path=task["pano_path"])
        pano, heading = roll_panorama(pano, rot)
    else:
        heading = (360.0 * round(rot / 360.0 * 1024) / 1024) % 360.0
    heading = (heading + task["pano_heading"]) % 360.0
    if est.needs_images:
        tile = _read_image(Path(task["tile_path"]), "tile")
        if tile.shape[0] != S or tile.shape[1] != S:
            raise SlicecliError(f"tile is {tile.shape[1]} x {tile.shape[0]} px, expected {S} x {S}", path=task["tile_path"])
        if any(task.get("tile_shift") or ()):
            from slicecli.datasets.dress import shift_tile

            tile = shift_tile(tile, *task["tile_shift"])
    truth = {"x": task["gt_x"], "y": task["gt_y"], "heading": heading, "tile_size": S}
    scene = None
    if task.get("depth_path"):
        if info.get("layout") == "dress-d" and task["positive"]:
            # the public find_coor on the original panorama (it reads the depth map itself), then
            # the evaluation shift, in our slice order
            from slicecli.datasets.dress import find_coor_scene, tile_geo

            geo = tile_geo(Path(task["tile_path"]).parent / "tl_pos.txt", S)
            pub = find_coor_scene(task["depth_path"], pano.shape, geo, task["lon"], task["lat"], rot, sc.n,
                                  sc.hfov, sc.pitch, sc.size) + np.asarray(task["tile_shift"])
            scene = pub[(np.arange(sc.n) + sc.n // 2) % sc.n]
        else:
            from slicecli.datasets import load_depth

            depth = load_depth(task["depth_path"], info.get("depth_unit_m", 0.01), pano.shape)
            if depth.shape[:2] != pano.shape[:2]:
                raise SlicecliError(f"depth map is {depth.shape[1]} x {depth.shape[0]}, panorama is "
                                    f"{pano.shape[1]} x {pano.shape[0]}", path=task["depth_path"])
            depth, _ = roll_panorama(depth, rot)
            scene, _ = scene_positions(depth, sc, (task["gt_x"], task["gt_y"]), mpp, heading, S)
        truth["scene"] = scene
    item = PairInput(task["query_id"], task["ref_id"], pano, tile, mpp, task["cam_h"], task["pano_heading"],
                     conf.rotation_noise + conf.heading_margin, sc, truth, not task["positive"])
    rec = {"query_id": task["query_id"], "ref_id": task["ref_id"], "rank": task["rank"],
           "retrieval_score": task["retrieval_score"], "positive": task["positive"], "rotation": rot,
           "gt_x": task["gt_x"], "gt_y": task["gt_y"], "gt_heading": heading, "mpp": mpp,
           "scene": None if scene is None else scene.tolist()}
    return item, rec, time.perf_counter() - t0


def _finish(rec, poses, ss, seconds):
    # full precision: the journal is where the final outputs are written from
    rec = {**rec, "xy": np.asarray(poses.xy, dtype=np.float64).tolist(),
           "heading": np.asarray(poses.heading, dtype=np.float64).tolist(),
           "score": [None if not np.isfinite(v) else float(v) for v in np.asarray(poses.score)],
           "seconds": seconds}
    if ss is not None:
        rec["single"] = {"x": ss.x, "y": ss.y, "heading": ss.heading, "score": ss.score}
    return rec


# --------------------------------------------------------------------------------------------
# journal
# settings that change what a pair's record holds; the rest (tau, null, filter, ...) only
# change the OSA-CVL pass and the outputs, which every run recomputes from the journal
RECORD_SETTINGS = ("estimator", "estimator_conf", "slices", "hfov", "vfov", "pitch", "slice_size",
                   "scene_window_m", "rotation_noise", "heading_margin", "seed", "single_shot", "camera_height_m")


def journal_header(path: Path):
    """The settings line a journal starts with (None for an empty or headerless journal)."""
    if not path.exists():
        return None
    with open(path, "rb") as fh:
        first = fh.readline()
    try:
        rec = json.loads(first)
    except json.JSONDecodeError:
        return None
    return rec.get("journal_settings") if isinstance(rec, dict) else None


def index_journal(path: Path) -> dict:
    """Where each finished pair's record is: {(query_id, ref_id): (byte offset, length)}; the
    first record of a pair wins, error records are not finished pairs. A torn last line
    (interrupted write) is cut off so appends stay line-aligned. Records stay on disk: the
    journal is the store, memory holds only this index."""
    index = {}
    if not path.exists():
        return index
    with open(path, "r+b") as fh:
        pos, keep = 0, 0
        for raw in fh:
            if not raw.endswith(b"\n"):
                break
            n = len(raw)
            try:
                rec = json.loads(raw)
            except json.JSONDecodeError:
                rec = None
            if isinstance(rec, dict) and isinstance(rec.get("query_id"), str) and isinstance(rec.get("ref_id"), str) \
                    and "error" not in rec:
                index.setdefault((rec.get("query_id"), rec.get("ref_id")), (pos, n))
            pos += n
            keep = pos
        if keep < path.stat().st_size:
            fh.truncate(keep)
    return index


def read_records(fh, index, keys) -> list:
    """The journal records of ``keys`` (in that order) from the open binary journal ``fh``."""
    out = []
    for k in keys:
        off, n = index[k]
        fh.seek(off)
        out.append(json.loads(fh.read(n)))
    return out


def read_journal(path: Path) -> dict:
    """Every finished record keyed by (query_id, ref_id) (small journals, tests)."""
    index = index_journal(path)
    if not index:
        return {}
    with open(path, "rb") as fh:
        return dict(zip(index, read_records(fh, index, list(index))))


def _task(pair: Pair, info, cam_h):
    q = pair.query
    from slicecli.datasets.vigor import camera_pixel_from_latlon

    if pair.ref_id == q.positive.name:
        gx, gy = q.positive.x, q.positive.y
    elif info.layout == "dress-d":  # another query's tile: the camera's lat/lon in its frame, shifted
        from slicecli.datasets.dress import tile_geo

        geo = tile_geo(Path(pair.tile_path).parent / "tl_pos.txt", info.tile_size)
        px, py = geo.to_pixel(q.lon, q.lat)
        gx, gy = float(px) + q.tile_shift[0], float(py) + q.tile_shift[1]
    else:
        tref = next((t for t in q.tiles if t.name == pair.ref_id), None)
        if tref is not None:
            gx, gy = tref.x, tref.y
        else:
            from slicecli.datasets.vigor import TileRef, parse_tile_name

            lat, lon = parse_tile_name(pair.ref_id)
            gx, gy = camera_pixel_from_latlon(q, TileRef(pair.ref_id, pair.tile_path, lat, lon, 0, 0, 0, 0), info)
    return {"query_id": q.query_id, "ref_id": pair.ref_id, "pano_path": str(q.pano_path),
            "tile_path": str(pair.tile_path), "depth_path": str(q.depth_path) if q.depth_path else None,
            "gt_x": float(gx), "gt_y": float(gy), "pano_heading": float(q.heading_deg), "cam_h": cam_h,
            "positive": pair.ref_id == q.positive.name, "rank": pair.rank,
            "retrieval_score": None if not math.isfinite(pair.retrieval_score) else pair.retrieval_score,
            "tile_shift": [float(v) for v in q.tile_shift], "o_rand": q.o_rand, "mpp": q.meters_per_pixel,
            "lat": q.lat, "lon": q.lon}


# --------------------------------------------------------------------------------------------
def main(conf, root, city, split, out, *, pairs=None, topk=None, progress=True) -> Path:
    """Localize the pairs of ``split`` (default: each query with its positive tile); returns
    the path of LOC.csv. See the module docstring for every file written."""
    return run(conf, root, city, split, out, pairs=pairs, topk=topk, progress=progress)["loc"]


def run(conf, root, city, split, out, *, pairs=None, topk=None, progress=True, console=None):
    """:func:`main` with every output path, the summary and the skipped pairs. One run at a
    time per output: a second one (on the same journal) refuses while the first lives."""
    from slicecli.atomic import output_lock

    lock = output_paths(out)["loc"]
    with output_lock(lock.with_name(lock.stem + ".lock"), "localize"):
        return _run(conf, root, city, split, out, pairs=pairs, topk=topk, progress=progress, console=console)


def _run(conf, root, city, split, out, *, pairs=None, topk=None, progress=True, console=None):
    from slicecli.datasets import read_split

    conf = conf if isinstance(conf, ImageLocalizeConf) else ImageLocalizeConf.from_dict(conf)
    conf.slicing()  # validate early
    paths = output_paths(out)
    t_start = time.perf_counter()
    sp = read_split(root, city, split, skip_bad=conf.skip_bad, layout=conf.layout)
    info = sp.info
    cam_h = conf.camera_height_m or float((info.meta or {}).get("camera_height_m", 2.5))
    skipped = [f"{sp.path}, line {ln}: {why}" for ln, why in sp.skipped]
    if pairs:
        plist, sk = read_pairs(pairs, sp, topk=topk, skip_bad=conf.skip_bad)
        skipped += sk
    else:
        plist = default_pairs(sp)
    if conf.limit:
        plist = plist[: conf.limit]
    keys = [(p.query.query_id, p.ref_id) for p in plist]
    if len(set(keys)) != len(keys):
        seen = set()
        dup = next(k for k in keys if k in seen or seen.add(k))
        raise SlicecliError(f"pair ({dup[0]}, {dup[1]}) is listed twice", path=pairs)

    journal = paths["journal"]
    journal.parent.mkdir(parents=True, exist_ok=True)
    header = {"root": str(Path(root).resolve()), "city": city, "split": str(split),
              **{k: getattr(conf, k) for k in RECORD_SETTINGS}}
    header = json.loads(json.dumps(header, default=str))
    old = journal_header(journal) if conf.resume else None
    if conf.resume and journal.exists() and journal.stat().st_size and old != header:
        diff = sorted(k for k in header if (old or {}).get(k) != header[k]) if old else ["(no settings line)"]
        raise SlicecliError(f"cannot resume: the journal was written with other settings ({', '.join(diff)}); "
                            "rerun without --resume to start over", path=journal)
    ex = conf.execution()
    fresh = not (conf.resume and journal.exists() and journal.stat().st_size)
    index = {} if fresh else index_journal(journal)
    todo = [p for p, k in zip(plist, keys) if k not in index]
    info_d = {"meters_per_pixel": info.meters_per_pixel, "tile_size": info.tile_size,
              "depth_unit_m": info.depth_unit_m, "layout": info.layout}
    conf_d = asdict(conf)
    errors = []
    from slicecli.estimators import estimator_class

    # pairs per worker call: a batching estimator runs them in one forward pass; the others run
    # them one by one (a chunk then only saves round trips to a Ray actor)
    chunk = max(1, conf.batch or (_auto_batch(conf) if estimator_class(conf.estimator).batched else 1))
    stats = {}
    # the journal is opened at the first finished pair: a run that fails before (a bad setting,
    # a checkpoint that does not fit) writes nothing and leaves an earlier journal as it was
    jf = None
    try:
        for rec in _map(_Chunks(todo, chunk, info, cam_h), conf_d, info_d, ex, progress, console, stats):
            if "error" in rec:
                if not conf.skip_bad:
                    raise SlicecliError(rec["error"])
                errors.append(rec["error"])
                continue
            if jf is None:
                jf = open(journal, "wb" if fresh else "ab")
                if fresh:
                    jf.write((json.dumps({"journal_settings": header}) + "\n").encode())
            line = (json.dumps(rec) + "\n").encode()
            index[(rec["query_id"], rec["ref_id"])] = (jf.tell(), len(line))
            jf.write(line)
            jf.flush()
    finally:
        if jf is not None:
            jf.close()
    keys = [k for k in keys if k in index]
    if not keys:
        raise SlicecliError("no pair could be localized" + (f" (first error: {errors[0]})" if errors else ""))
    summary = write_outputs(journal, index, keys, conf, info, paths, sp, root, city, split, pairs, skipped + errors,
                            time.perf_counter() - t_start, {**ex.to_dict(), **stats})
    return {**paths, "summary": summary, "skipped": skipped + errors}


class _Chunks:
    """The chunks of pairs still to run, as task dicts built when a worker asks for one (the
    whole list of task dicts would grow with the number of pairs)."""

    def __init__(self, pairs, size, info, cam_h):
        self.pairs, self.size, self.info, self.cam_h = pairs, size, info, cam_h

    def __len__(self):
        return (len(self.pairs) + self.size - 1) // self.size

    def __getitem__(self, i):
        if not 0 <= i < len(self):
            raise IndexError(i)
        return [_task(p, self.info, self.cam_h) for p in self.pairs[i * self.size:(i + 1) * self.size]]

    def pairs_in(self, i) -> int:
        return min(self.size, len(self.pairs) - i * self.size)


def _auto_batch(conf) -> int:
    """Pairs per forward pass when --batch is not given: 8 on a GPU; 1 on the CPU, where the
    tiny net's convolutions are compute-bound and batching measured no gain
    (benchmarks/bench_learned.py)."""
    from slicecli.learned.runtime import resolve_device

    return 8 if resolve_device((conf.estimator_conf or {}).get("device")).startswith("cuda") else 1


def _map(chunks, conf_d, info_d, ex, progress, console, stats):
    """Records of ``chunks`` as they finish (any order with several workers), run by the
    executor ``ex`` (:mod:`slicecli.execution`); one progress bar here, on the driver."""
    from slicecli.execution import map_chunks

    if not len(chunks):
        return
    bar = None
    if progress:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        bar = Progress(TextColumn("localizing" + (f" ({ex.executor}, {ex.workers} workers)" if ex.workers > 1 or
                                                   ex.executor != "local" else "")),
                       BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                       console=console or Console(stderr=True), transient=False)
    it = map_chunks(ex, init_worker, (conf_d, info_d), process_batch, chunks, stats)
    try:
        if bar:
            bar.start()
            task = bar.add_task("", total=len(chunks.pairs))
        for _, recs in it:
            for rec in recs:
                if bar:
                    bar.advance(task)
                yield rec
    finally:
        if bar:
            bar.stop()
        close = getattr(it, "close", None)
        if close:
            close()  # a pool or Ray actors are released at once, not when garbage-collected


# --------------------------------------------------------------------------------------------
def _ori_err(a, b):
    d = np.abs(np.asarray(a, float) - np.asarray(b, float)) % 360.0
    return np.minimum(d, 360.0 - d)


#: Pairs per chunk when the outputs are written from the journal (OSA-CVL runs per chunk).
WRITE_CHUNK = 4096


def write_outputs(journal, index, keys, conf, info, paths, sp, root, city, split, pairs, skipped, seconds,
                  execution=None):
    """Write every output from the journal's records of ``keys`` (in that order), a chunk of
    :data:`WRITE_CHUNK` pairs at a time: OSA-CVL per chunk (pairs are independent), rows
    appended to the temporary outputs, all renamed into place together at the end. Memory holds
    one chunk of records plus a few numbers per pair (for the summary and re-ranking)."""
    import csv

    from slicecli.atomic import atomic_group
    from slicecli.formats import float_text
    from slicecli.geo import local_to_latlon
    from slicecli.localize_poses import LocalizationWriter, LocalizeConf, run_osa, sidecar_path

    class _Q:  # what run_osa / LocalizationWriter need of a query
        def __init__(self, r):
            self.query_id, self.ref_id = r["query_id"], r["ref_id"]
            self.xy, self.heading = np.asarray(r["xy"], float), np.asarray(r["heading"], float)

    lconf = LocalizeConf(tau=conf.tau, null=conf.null, heading_from=conf.heading_from)
    S = info.tile_size
    shifts = {q.query_id: q.tile_shift for q in sp.queries}
    tiles = {t.name: t for q in sp.queries for t in q.tiles}

    def latlon(r, x, y, m):
        ref_id = r["ref_id"]
        if info.layout == "dress-d":  # the tile's own geography; x, y are in its shifted frame
            from slicecli.datasets.dress import tile_geo

            geo = tile_geo(info.tile_dir / Path(ref_id).parent / "tl_pos.txt", S)
            sx, sy = shifts.get(r["query_id"], (0.0, 0.0))
            lon, lat = geo.to_lonlat(x - sx, y - sy)
            return float(lat), float(lon)
        from slicecli.datasets.vigor import parse_tile_name

        t = tiles.get(ref_id)
        lat0, lon0 = (t.lat, t.lon) if t else parse_tile_name(ref_id)
        return local_to_latlon((x - S / 2) * m, (S / 2 - y) * m, lat0, lon0)

    def chunk_rows(records):
        """(queries, OSA results, extra LOC columns, mpp) of one chunk of records."""
        qs = [_Q(r) for r in records]
        res = run_osa(qs, lconf)
        mpp = np.array([r.get("mpp") or info.meters_per_pixel for r in records])
        gx = np.array([r["gt_x"] for r in records])
        gy = np.array([r["gt_y"] for r in records])
        gh = np.array([r["gt_heading"] for r in records])
        ex = np.array([r_["xy"][0] for r_ in res])
        ey = np.array([r_["xy"][1] for r_ in res])
        loc_err = np.hypot(ex - gx, ey - gy) * mpp
        ori_err = _ori_err([r_["heading"] for r_ in res], gh)
        lat, lon = zip(*[latlon(r, x, y, m) for r, x, y, m in zip(records, ex, ey, mpp)])
        extra = {"lat": [float_text(v) for v in lat], "lon": [float_text(v) for v in lon],
                 "gt_x": [float_text(v) for v in gx], "gt_y": [float_text(v) for v in gy],
                 "gt_heading": [float_text(v) for v in gh],
                 "loc_err_m": [float_text(v) for v in loc_err], "ori_err_deg": [float_text(v) for v in ori_err],
                 "positive": ["true" if r["positive"] else "false" for r in records],
                 "rank": [str(r["rank"]) for r in records],
                 "retrieval_score": ["" if r["retrieval_score"] is None else float_text(r["retrieval_score"])
                                     for r in records]}
        return qs, res, extra, mpp, loc_err

    spans = [keys[a:a + WRITE_CHUNK] for a in range(0, len(keys), WRITE_CHUNK)]
    n = len(keys)
    lg_nfa, accepted = np.empty(n), np.zeros(n, bool)
    loc_err_all, secs = np.empty(n), np.empty(n)
    ranks = np.empty(n, np.int64)
    group = [paths["poses"], paths["single"], paths["loc"], sidecar_path(paths["loc"])]
    if conf.rerank:
        group += [paths["rerank"], sidecar_path(paths["rerank"])]
    group.append(paths["meta"])  # last: it is renamed into place after every table
    with atomic_group(group) as tmps, open(journal, "rb") as jfh:
        t_poses, t_single, t_loc, t_side = tmps[:4]
        with open(t_poses, "w", newline="") as fp, open(t_single, "w", newline="") as fs, \
                open(t_loc, "w", newline="") as fo, open(t_side, "w", newline="") as fside:
            wp = csv.writer(fp, lineterminator="\n")
            ws = csv.writer(fs, lineterminator="\n")
            wp.writerow(["query_id", "slice", "x", "y", "heading", "ref_id", "score", "scene_x", "scene_y",
                         "slice_err_m"])
            ws.writerow(["query_id", "ref_id", "x", "y", "heading", "score", "lat", "lon", "loc_err_m", "ori_err_deg",
                         "positive"])
            loc = None
            a = 0
            for span in spans:
                records = read_records(jfh, index, span)
                qs, res, extra, mpp, loc_err = chunk_rows(records)
                if loc is None:
                    loc = LocalizationWriter(fo, fside, extra)
                b = a + len(records)
                lg_nfa[a:b] = [float(r_["lg_nfa"]) for r_ in res]
                accepted[a:b] = [bool(r_["accepted"]) for r_ in res]
                loc_err_all[a:b] = loc_err
                secs[a:b] = [r["seconds"] for r in records]
                ranks[a:b] = [r["rank"] for r in records]
                loc.write(qs, res, keep=accepted[a:b].tolist() if conf.filter else None, extra_columns=extra)
                for r, m in zip(records, mpp):
                    sc = r["scene"]
                    for k, (p, h) in enumerate(zip(r["xy"], r["heading"])):
                        s = r["score"][k]
                        if sc is not None:
                            e = math.hypot(p[0] - sc[k][0], p[1] - sc[k][1]) * m
                            tail = [float_text(sc[k][0]), float_text(sc[k][1]), float_text(e)]
                        else:
                            tail = ["", "", ""]
                        wp.writerow([r["query_id"], k, float_text(p[0]), float_text(p[1]), float_text(h), r["ref_id"],
                                     "" if s is None else float_text(s)] + tail)
                    s = r.get("single")
                    if s is None:
                        continue
                    la, lo = latlon(r, s["x"], s["y"], m)
                    ws.writerow([r["query_id"], r["ref_id"], float_text(s["x"]), float_text(s["y"]),
                                 float_text(s["heading"]), float_text(s["score"]), float_text(la), float_text(lo),
                                 float_text(math.hypot(s["x"] - r["gt_x"], s["y"] - r["gt_y"]) * m),
                                 float_text(float(_ori_err(s["heading"], r["gt_heading"]))),
                                 "true" if r["positive"] else "false"])
                a = b
        summary = {"pairs": n, "accepted": int(accepted.sum()), "skipped": len(skipped),
                   "loc_err_m_median": float(np.median(loc_err_all)), "seconds": seconds,
                   "seconds_per_pair_median": float(np.median(secs))}
        if conf.rerank:
            import pandas as pd

            from slicecli.rerank import select

            table = pd.DataFrame({"query_id": [k[0] for k in keys], "rank": ranks, "lg_nfa": lg_nfa,
                                  "_i": np.arange(n)})
            picked = np.zeros(n, bool)
            picked[select(table, tau=conf.tau)["_i"].to_numpy()] = True
            keep_r = picked & (accepted if conf.filter else True)
            with open(tmps[4], "w", newline="") as fo, open(tmps[5], "w", newline="") as fside:
                rer, a = None, 0
                for span in spans:  # OSA-CVL again, chunk by chunk: cheaper than keeping every result
                    qs, res, extra, _, _ = chunk_rows(read_records(jfh, index, span))
                    if rer is None:
                        rer = LocalizationWriter(fo, fside, extra)
                    rer.write(qs, res, keep=keep_r[a:a + len(qs)].tolist(), extra_columns=extra)
                    a += len(qs)
            summary["rerank_picks"] = int(picked.sum())
        meta = {"root": str(Path(root).resolve()), "city": city, "split": str(split), "pairs": str(pairs) if pairs else None,
                "meters_per_pixel": info.meters_per_pixel, "meters_per_pixel_source": info.mpp_source,
                "layout": info.layout, "tile_size": S, "settings": asdict(conf), "summary": summary,
                "execution": execution or {}, "skipped": skipped[:100]}
        Path(tmps[-1]).write_text(json.dumps(meta, indent=2) + "\n")
    return summary

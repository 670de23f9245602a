"""The per-pair work of image localization, on a worker (:mod:`slicecli.execution`): read a
pair's panorama and tile, apply the orientation noise (a seeded roll per query, as CCVPE
does), cut the slices, estimate every slice's pose (and the single-shot baseline's) and return
the pair's journal record.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError
from slicecli.localize.conf import ImageLocalizeConf, rotation_for


def make_task(pair, info, cam_h) -> dict:
    """What a worker needs of one pair (plain values: it travels to a process or a Ray actor):
    the files, the camera pixel in the reference tile (px; another query's tile: from the
    layout's geometry) and its m/px (None: the city's), heading (deg), camera height (m), rank,
    score, DReSS-D's shift and draw."""
    from slicecli.datasets import get_layout

    q = pair.query
    mpp = q.meters_per_pixel
    if pair.ref_id == q.positive.name:
        gx, gy = q.positive.x, q.positive.y
    else:
        layout = get_layout(info.layout)
        gx, gy = layout.camera_pixel(info, q, pair.ref_id, pair.tile_path)
        mpp = layout.pair_meters_per_pixel(info, q, pair.ref_id)
    return {"query_id": q.query_id, "ref_id": pair.ref_id, "pano_path": str(q.pano_path),
            "tile_path": str(pair.tile_path), "depth_path": str(q.depth_path) if q.depth_path else None,
            "gt_x": float(gx), "gt_y": float(gy), "pano_heading": float(q.heading_deg), "cam_h": cam_h,
            "positive": pair.ref_id == q.positive.name, "rank": pair.rank,
            "retrieval_score": None if not math.isfinite(pair.retrieval_score) else pair.retrieval_score,
            "tile_shift": [float(v) for v in q.tile_shift], "o_rand": q.o_rand, "mpp": mpp,
            "lat": q.lat, "lon": q.lon}


def init_worker(conf_dict, info) -> dict:
    """A worker's state (:mod:`slicecli.execution` recipe): the settings (``conf_dict``: the flat
    settings of :meth:`ImageLocalizeConf.to_dict`), the city (``info``: its
    :class:`slicecli.datasets.types.CityInfo`) and the estimator, built once per worker (a
    learned estimator loads its network here)."""
    from slicecli.estimators import get_estimator

    from slicecli.cache import LRU

    conf = ImageLocalizeConf.from_dict(conf_dict)
    return {"conf": conf, "est": get_estimator(conf.estimator, dict(conf.estimator_conf)), "info": info,
            "panoramas": LRU(PANORAMA_CACHE), "tiles": LRU(TILE_CACHE)}


#: rolled panoramas a worker keeps: its chunks hold whole queries (bev, bev-net), and a 1024 x
#: 512 panorama took ~4 ms to decode and ~1 ms to roll for each of its candidate tiles
PANORAMA_CACHE = 2
#: decoded tiles a worker keeps (~1.2 MB each at 640 px): all the tiles of a chunk of three
#: top-20 queries (:data:`slicecli.localize.stage.QUERY_CHUNK_QUERIES`), as chunks pack the
#: queries that share tiles, and a 640-px tile took ~10 ms to decode for each query that retrieved it
TILE_CACHE = 64


def _read_image(path: Path, kind: str):
    from slicecli.images import read_image

    return read_image(path, kind)


def process_batch(state, tasks):
    """Worker: a chunk of pairs -> one record (or ``{"error": ...}``) per task, in order.
    The estimator sees the whole chunk at once (:meth:`~slicecli.estimators.base.Estimator.run_many`):
    a batched one (the learned networks) runs one forward pass for all its slices, a grouping
    one (bev, bev-net) shares each query's work between its pairs, the others run pair by pair."""
    conf, est, info = state["conf"], state["est"], state["info"]
    out, ready = [None] * len(tasks), []
    for k, task in enumerate(tasks):
        try:
            ready.append((k, _prepare(task, conf, est, info, state.get("panoramas"), state.get("tiles"))))
        except SlicecliError as exc:
            out[k] = {"query_id": task["query_id"], "ref_id": task["ref_id"], "error": str(exc)}
    if not ready:
        return out
    items = [p[1][0] for p in ready]
    t_est = time.perf_counter()
    try:
        results = est.run_many(items, single_shot=conf.single_shot)
    except SlicecliError as exc:
        # a chunk of one: that pair's error record (--skip-bad skips it, else it stops the run);
        # a bigger chunk must not sink for one bad pair: run it one by one to find it
        results = [exc] if len(items) == 1 else [_run_one(est, it, conf) for it in items]
    share = (time.perf_counter() - t_est) / len(ready)  # the estimator's time, shared evenly
    for (k, (_, rec, prep_s)), res in zip(ready, results):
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


def _rolled_panorama(path: Path, rot: float):
    """``(rolled panorama, heading)`` of the panorama at ``path`` rolled by ``rot`` deg, frozen
    (:func:`slicecli.cache.freeze`: its content key is computed once); checked 2:1."""
    from slicecli.cache import freeze
    from slicecli.slicing import roll_panorama

    pano = _read_image(path, "panorama")
    if pano.shape[1] != 2 * pano.shape[0]:
        raise SlicecliError(f"panorama is {pano.shape[1]} x {pano.shape[0]}, not 2:1 equirectangular", path=path)
    rolled, heading = roll_panorama(pano, rot)
    return freeze(rolled), heading


def _tile(path: Path):
    from slicecli.cache import freeze

    return freeze(_read_image(path, "tile"))


def _prepare(task, conf, est, info, panoramas=None, tiles=None):
    """Read and check one pair's images -> ``(PairInput, partial record, seconds it took)``;
    ``panoramas``: an LRU of rolled panoramas by (path, rotation), ``tiles``: an LRU of decoded
    tiles by path (the files do not change during a run; the kept images are frozen, so no
    pair can change another's)."""
    from slicecli.datasets import get_layout
    from slicecli.estimators import PairInput

    t0 = time.perf_counter()
    S = info.tile_size
    mpp = task.get("mpp") or info.meters_per_pixel  # DReSS-D: the tile's own
    sc = conf.slicing
    # DReSS-D's protocol draws the orientation noise per query (o_rand * range); else seeded
    rot = rotation_for(task["query_id"], conf, task.get("o_rand"))
    pano = tile = None
    if est.needs_images or task.get("depth_path"):
        path = Path(task["pano_path"])
        pano, heading = (panoramas.get((str(path), rot), lambda: _rolled_panorama(path, rot)) if panoramas is not None
                         else _rolled_panorama(path, rot))
    else:
        heading = (360.0 * round(rot / 360.0 * 1024) / 1024) % 360.0
    heading = (heading + task["pano_heading"]) % 360.0
    if est.needs_images:
        tpath = Path(task["tile_path"])
        tile = tiles.get(str(tpath), lambda: _tile(tpath)) if tiles is not None else _tile(tpath)
        if tile.shape[0] != S or tile.shape[1] != S:
            raise SlicecliError(f"tile is {tile.shape[1]} x {tile.shape[0]} px, expected {S} x {S}", path=task["tile_path"])
        from slicecli.datasets import evaluated_tile

        tile = evaluated_tile(tile, task.get("tile_shift"))
    truth = {"x": task["gt_x"], "y": task["gt_y"], "heading": heading, "tile_size": S}
    scene = None
    if task.get("depth_path"):
        scene = get_layout(info.layout).scene_points(
            info, depth_path=task["depth_path"], pano=pano, rotation=rot, slicing=sc, heading=heading,
            camera_xy=(task["gt_x"], task["gt_y"]), mpp=mpp, tile_path=task["tile_path"],
            camera_lonlat=(task["lon"], task["lat"]), tile_shift=task["tile_shift"], own_tile=task["positive"])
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
    # the estimator's evidence beyond the poses (LOC.poses.csv's raw_x, raw_y, match_logit, match_peak)
    if "raw_xy" in poses.extra:
        rec["raw_xy"] = np.asarray(poses.extra["raw_xy"], dtype=np.float64).tolist()
    for key in ("match_logit", "match_peak"):
        if key in poses.extra:
            rec[key] = [None if not np.isfinite(v) else float(v) for v in np.asarray(poses.extra[key], dtype=np.float64)]
    if ss is not None:
        rec["single"] = {"x": ss.x, "y": ss.y, "heading": ss.heading, "score": ss.score}
    return rec

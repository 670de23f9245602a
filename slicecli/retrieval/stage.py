"""Stage: retrieve -- rank the aerial tiles of a city for every panorama of a split.

Entry point :func:`main` (``conf``, dataset root, city, split, ``RET.csv``) -> path of
``RET.csv``; :func:`retrieve` returns a :class:`RetrieveResult` with everything in memory,
:func:`slicecli.retrieval.outputs.write_outputs` writes it (the files are described there).
The CLI command ``slicecli retrieve`` is a thin layer over these.

Modules: :mod:`.encoders` (registry), :mod:`.index` (FAISS, sidecar, chunked search),
:mod:`.metrics` (chunked positive ranks), :mod:`.gps` (fixes, reject / restrict),
:mod:`.neighbours` (the grid-neighbour lift of the scores), :mod:`.parallel` (encoding on an
executor), :mod:`.outputs` (the files).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import numpy as np

from slicecli.config import check_keys, check_types
from slicecli.errors import SlicecliError
from slicecli.execution import STAGE_SETTINGS, ExecConf
from slicecli.retrieval.neighbours import MAX_NEIGHBOURS, grid_neighbours, lift
from slicecli.retrieval.outputs import write_outputs

#: Budget of the one (chunk, n_tiles) float32 score buffer when ``chunk = 0`` (auto).
SCORE_BUFFER_BYTES = 64 << 20


@dataclass
class RetrieveConf:
    """Settings of the retrieval stage.

    encoder:       polar | precomputed | sample4geo | learned
    weights:       encoder weights (precomputed: a directory; sample4geo, learned: a checkpoint;
                   "" = none, so a recipe's weights can be unset: --set retrieve.weights='""')
    encoder_opts:  encoder settings (polar: slicecli.retrieval.encoders.PolarSettings fields)
    index:         FAISS index file to reuse or create (with a JSON sidecar); None = in memory
    index_type:    flat (exact inner product) | ivf | hnsw
    nprobe:        IVF lists searched; ef_search: HNSW search breadth
    topk:          rows per query in RET.csv
    chunk:         queries per search / rank chunk; 0 = auto (a 64 MiB score buffer)
    gps_csv:       GPS fixes (query_id,lat,lon); gps_noise_m: simulate fixes from the truth
                   with this Gaussian noise (m per axis, seeded by gps_seed) when no gps_csv
    gps_radius_m:  gating radius (m); gps_mode: reject | restrict (see slicecli.retrieval.gps)
    neighbour_weight, neighbour_top: each tile's score lifted by the mean of its ``top`` best
                   grid neighbours' scores, with this weight (0 = the plain score, Sample4Geo's;
                   :mod:`slicecli.retrieval.neighbours`); exact search over every tile (flat only)
    skip_bad:      skip (and count) bad split lines instead of stopping
    progress:      rich progress bars on stderr while encoding
    execution:     where images are encoded (:class:`slicecli.execution.ExecConf`); in a flat
                   dict (recipe, CLI) its stage settings ``executor``, ``workers``, ``ray_address``,
                   ``gpus_per_worker`` (:data:`slicecli.execution.STAGE_SETTINGS`)
    """

    encoder: str = "polar"
    weights: str | None = None
    encoder_opts: dict = field(default_factory=dict)
    index: str | None = None
    index_type: str = "flat"
    nprobe: int = 16
    ef_search: int = 128
    topk: int = 10
    chunk: int = 0
    gps_csv: str | None = None
    gps_noise_m: float | None = None
    gps_seed: int = 0
    gps_radius_m: float = 1000.0
    gps_mode: str = "reject"
    neighbour_weight: float = 0.0
    neighbour_top: int = 2
    skip_bad: bool = False
    progress: bool = True
    execution: ExecConf = field(default_factory=ExecConf)

    @classmethod
    def from_dict(cls, d: dict | None) -> "RetrieveConf":
        d = check_keys(cls, d, "retrieve", extra=STAGE_SETTINGS)
        if d.get("weights") == "":
            d["weights"] = None
        ex = d.pop("execution", None)
        flat = {k: d.pop(k) for k in STAGE_SETTINGS if k in d}
        if ex is not None and flat:
            raise SlicecliError(f"retrieve: give execution or {', '.join(flat)}, not both")
        ex = ex if isinstance(ex, ExecConf) else ExecConf.from_dict(ex) if ex else ExecConf.from_stage_settings(flat)
        conf = cls(**d, execution=ex)
        check_types(conf, "retrieve")
        conf.check()
        return conf

    def check(self):
        from slicecli.retrieval.encoders import ENCODERS
        from slicecli.retrieval.gps import GPS_MODES
        from slicecli.retrieval.index import INDEX_TYPES

        if self.encoder not in ENCODERS:
            raise SlicecliError(f"unknown encoder {self.encoder!r}; choose one of {', '.join(ENCODERS)}")
        if self.index_type not in INDEX_TYPES:
            raise SlicecliError(f"unknown index type {self.index_type!r}; choose one of {', '.join(INDEX_TYPES)}")
        if self.gps_mode not in GPS_MODES:
            raise SlicecliError(f"unknown GPS mode {self.gps_mode!r}; choose one of {', '.join(GPS_MODES)}")
        if int(self.topk) < 1:
            raise SlicecliError(f"topk must be >= 1, got {self.topk}")
        if int(self.chunk) < 0:
            raise SlicecliError(f"chunk must be >= 0 (0 = auto), got {self.chunk}")
        if not (self.gps_radius_m > 0 and math.isfinite(self.gps_radius_m)):
            raise SlicecliError(f"gps_radius_m must be a positive number, got {self.gps_radius_m}")
        if self.gps_noise_m is not None and not (math.isfinite(self.gps_noise_m) and self.gps_noise_m >= 0):
            raise SlicecliError(f"gps_noise_m must be a number >= 0, got {self.gps_noise_m}")
        if not (math.isfinite(self.neighbour_weight) and self.neighbour_weight >= 0):
            raise SlicecliError(f"neighbour_weight must be a number >= 0, got {self.neighbour_weight}")
        if not 1 <= int(self.neighbour_top) <= MAX_NEIGHBOURS:
            raise SlicecliError(f"neighbour_top must be in 1..{MAX_NEIGHBOURS}, got {self.neighbour_top}")
        if self.neighbour_weight > 0 and self.index_type != "flat":
            raise SlicecliError(f"neighbour_weight needs index_type flat (the lift reads every tile's score), "
                                f"got {self.index_type!r}")
        if self.gps_csv and self.gps_noise_m is not None:
            raise SlicecliError("give either a GPS CSV or --gps-noise-m (simulated fixes), not both")

    @property
    def uses_gps(self) -> bool:
        return bool(self.gps_csv) or self.gps_noise_m is not None


@dataclass
class Database:
    """The tiles searched: ids (file names), paths, centre lat/lon (deg)."""

    ids: list
    paths: list
    lat: np.ndarray
    lon: np.ndarray

    def __len__(self):
        return len(self.ids)


@dataclass
class RetrieveResult:
    query_ids: list
    scores: np.ndarray  # (N, k) float32, -inf = no result
    ids: np.ndarray  # (N, k) tile indices, -1 = no result
    rank: np.ndarray  # (N,) tiles strictly above the positive
    rank_hit: np.ndarray  # (N,) same without semi-positives
    positive: np.ndarray  # (N,) tile index of the positive
    db: Database
    metrics: dict
    gps: dict | None = None  # lat, lon, dist (N, k), ok (N, k), error_m (N,)
    skipped: list = field(default_factory=list)
    seconds: dict = field(default_factory=dict)
    index_reused: bool = False


def load_database(root, city) -> Database:
    """All tiles of ``splits/<City>/satellite_list.txt``, with their centres from the names."""
    from slicecli.datasets import tile_ids

    names, paths, lat, lon = tile_ids(root, city)
    return Database(list(names), list(paths), lat, lon)


def auto_chunk(n_tiles: int, chunk: int = 0) -> int:
    return int(chunk) if chunk else max(1, min(4096, SCORE_BUFFER_BYTES // (4 * max(1, n_tiles))))


def retrieve(conf: RetrieveConf, root, city, split) -> RetrieveResult:
    """Run retrieval in memory (see the module doc); nothing is written except ``conf.index``."""
    from slicecli.datasets import read_split
    from slicecli.retrieval import gps as gpsmod
    from slicecli.retrieval.encoders import EncoderContext, make_encoder
    from slicecli.retrieval.index import build_index, index_vectors, open_index, save_index, search_chunked
    from slicecli.retrieval.metrics import positive_ranks, recall_metrics

    conf.check()
    t0 = time.perf_counter()
    sp = read_split(root, city, split, skip_bad=conf.skip_bad)
    if not sp.queries:
        raise SlicecliError("no usable query in the split", path=sp.path)
    db = load_database(root, city)
    where = {n: i for i, n in enumerate(db.ids)}
    lst = Path(root) / "splits" / city / "satellite_list.txt"
    positive = np.empty(len(sp.queries), np.int64)
    semi = np.full((len(sp.queries), 3), -1, np.int64)
    for qi, q in enumerate(sp.queries):
        if q.positive.name not in where:
            raise SlicecliError(f"positive tile {q.positive.name} of query {q.query_id} (split line {q.line}) "
                                f"is not in {lst}", path=sp.path, line=q.line)
        positive[qi] = where[q.positive.name]
        for j, t in enumerate(q.semi_positives[:3]):
            semi[qi, j] = where.get(t.name, -1)
    qids = [q.query_id for q in sp.queries]
    dup = len(set(qids)) != len(qids)
    if dup:
        seen = {}
        for q in sp.queries:
            if q.query_id in seen:
                raise SlicecliError(f"query {q.query_id} appears twice (lines {seen[q.query_id]} and {q.line})",
                                    path=sp.path, line=q.line)
            seen[q.query_id] = q.line

    info = sp.info
    h = float((info.meta or {}).get("camera_height_m", 2.5))
    ctx = EncoderContext(tile_size=info.tile_size, meters_per_pixel=info.meters_per_pixel, camera_height_m=h)
    enc = make_encoder(conf.encoder, weights=conf.weights, context=ctx, options=conf.encoder_opts,
                       progress=conf.progress)
    fp = enc.fingerprint()
    ex = conf.execution
    ex_stats = {"executor": ex.executor, "workers": ex.workers}
    # the precomputed "encoder" only reads arrays: nothing to spread over workers
    parallel = conf.encoder != "precomputed" and (ex.executor != "local" or ex.workers > 1)

    def encode(kind, paths, ids):
        if not parallel:
            return (enc.encode_tiles if kind == "tiles" else enc.encode_queries)(paths, ids)
        from slicecli.retrieval.parallel import encode as run

        return run(ex, enc, conf, ctx, kind, paths, ids, ex_stats, conf.progress)

    # GPS fixes first: a bad GPS file should fail before minutes of encoding
    gps = None
    if conf.uses_gps:
        qlat = np.array([q.lat for q in sp.queries])
        qlon = np.array([q.lon for q in sp.queries])
        if conf.gps_csv:
            glat, glon = gpsmod.read_gps_csv(conf.gps_csv, qids)
        else:
            glat, glon = gpsmod.simulate_gps(qlat, qlon, conf.gps_noise_m, conf.gps_seed)
        gps = {"lat": glat, "lon": glon, "error_m": gpsmod.haversine_m(glat, glon, qlat, qlon)}

    t1 = time.perf_counter()
    index = None
    reused = False
    t_emb = None
    if conf.index:
        index = open_index(conf.index, fingerprint=fp, dim=enc.dim, tile_ids=db.ids, index_type=conf.index_type,
                           nprobe=conf.nprobe, ef_search=conf.ef_search)
        reused = index is not None
    if index is None:
        t_emb = encode("tiles", db.paths, db.ids)
        _check_emb(t_emb, len(db), enc, "tile")
        index = build_index(t_emb, conf.index_type, nprobe=conf.nprobe, ef_search=conf.ef_search)
        if conf.index:
            save_index(index, conf.index, fingerprint=fp, tile_ids=db.ids, index_type=conf.index_type)
    else:
        t_emb = index_vectors(index)
    t2 = time.perf_counter()
    q_emb = encode("queries", [q.pano_path for q in sp.queries], qids)
    _check_emb(q_emb, len(qids), enc, "query")
    t3 = time.perf_counter()

    chunk = auto_chunk(len(db), conf.chunk)
    k = int(conf.topk)
    cand = None
    lifted = None
    if conf.neighbour_weight > 0:
        lifted = partial(lift, neighbours=grid_neighbours(db.lat, db.lon), weight=float(conf.neighbour_weight),
                         top=int(conf.neighbour_top))
        if not conf.chunk:  # the lift holds (chunk, M, 8) neighbour scores beside the (chunk, M) block
            chunk = max(1, chunk // (MAX_NEIGHBOURS + 1))
    if gps is not None and conf.gps_mode == "restrict":
        cand = gpsmod.within_radius(gps["lat"], gps["lon"], db.lat, db.lon, conf.gps_radius_m)
    if cand is not None or lifted is not None:
        scores, ids = gpsmod.restricted_search(q_emb, t_emb, k, cand, chunk=chunk, transform=lifted)
    else:
        scores, ids = search_chunked(index, q_emb, k, chunk=chunk)
    rank, rank_hit = positive_ranks(q_emb, t_emb, positive, semi, chunk=chunk, candidates=cand, transform=lifted)
    metrics = recall_metrics(rank, rank_hit, len(db))
    if gps is not None:
        dist = gpsmod.distances_to_tiles(gps["lat"], gps["lon"], db.lat, db.lon, ids)
        ok = dist <= conf.gps_radius_m
        gps.update(dist=dist, ok=ok)
        metrics["gps"] = _gps_metrics(conf, gps, ids, positive, semi)
    t4 = time.perf_counter()
    metrics.update({
        "encoder": conf.encoder, "fingerprint": fp, "dim": int(enc.dim), "index_type": conf.index_type,
        "index_reused": reused, "topk": k, "neighbour_weight": float(conf.neighbour_weight),
        "neighbour_top": int(conf.neighbour_top), "city": city, "split": str(sp.path), "skipped_lines": len(sp.skipped),
        "exact_ranks": True, "execution": {**ex.to_dict(), **ex_stats},
    })
    seconds = {"read": t1 - t0, "tiles": t2 - t1, "queries": t3 - t2, "search": t4 - t3}
    return RetrieveResult(qids, scores, ids, rank, rank_hit, positive, db, metrics, gps, sp.skipped, seconds, reused)


def _check_emb(x, n, enc, what):
    if x.ndim != 2 or x.shape != (n, enc.dim):
        raise SlicecliError(f"encoder {enc.name} returned {what} embeddings of shape {x.shape}, "
                            f"expected ({n}, {enc.dim})")


def _gps_metrics(conf, gps, ids, positive, semi) -> dict:
    """GPS gating of the top-1: TP = right and kept, FP = wrong and kept, TN = wrong and
    rejected, FN = right and rejected ("right" = the top-1 is the positive)."""
    top1 = ids[:, 0]
    has = top1 >= 0
    right = has & (top1 == positive)
    kept = has & gps["ok"][:, 0]
    tp = int(np.sum(right & kept))
    fp = int(np.sum(~right & kept))
    tn = int(np.sum(~right & ~kept))
    fn = int(np.sum(right & ~kept))
    return {
        "mode": conf.gps_mode, "radius_m": conf.gps_radius_m,
        "source": conf.gps_csv or f"simulated: gaussian {conf.gps_noise_m:g} m per axis, seed {conf.gps_seed}",
        "fix_error_m_mean": float(np.mean(gps["error_m"])), "fix_error_m_median": float(np.median(gps["error_m"])),
        "queries_without_result": int(np.sum(~has)),
        "rejected_top1": int(np.sum(has & ~gps["ok"][:, 0])),
        "TP": tp, "FP": fp, "TN": tn, "FN": fn,
        "R@1_after_gating": (100.0 * tp / (tp + fp)) if tp + fp else float("nan"),
        "RoTN": (100.0 * tn / (tn + fp)) if tn + fp else float("nan"),
        "PoTN": (100.0 * tn / (tn + fn)) if tn + fn else float("nan"),
        "Acc": 100.0 * (tp + tn) / max(1, len(top1)),
    }


def main(conf, root, city, split, out) -> Path:
    """Retrieve for every query of ``split`` of ``city``; returns the path of ``RET.csv``.

    conf: :class:`RetrieveConf` or a dict of its fields. Writes ``RET.csv``,
    ``RET.queries.csv`` and ``RET.metrics.json`` (see :mod:`slicecli.retrieval.outputs`), all or none.
    """
    conf = conf if isinstance(conf, RetrieveConf) else RetrieveConf.from_dict(conf)
    res = retrieve(conf, root, city, split)
    return write_outputs(res, out)[0]

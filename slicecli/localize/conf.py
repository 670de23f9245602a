"""The settings of image localization (:class:`ImageLocalizeConf`), its output file names and
the orientation noise of a query.

The conf nests the confs of the parts it drives -- :class:`slicecli.slicing.SliceConf` (how a
panorama is cut), :class:`slicecli.execution.ExecConf` (where the pairs run) and
:class:`slicecli.localize.poses.LocalizeConf` (OSA-CVL) -- instead of copying their fields. The
settings a user writes (recipe ``[localize]`` keys, the CLI's flags, ``LOC.meta.json``'s
``settings``, the stage names of ``slicecli run``) stay one flat table of names; :data:`FLAT_KEYS`
is the one place where a flat name meets its nested field, :meth:`ImageLocalizeConf.from_dict`
and :meth:`ImageLocalizeConf.to_dict` the two doors.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from slicecli.execution import STAGE_SETTINGS, ExecConf
from slicecli.localize.poses import LocalizeConf
from slicecli.slicing import SliceConf

#: The flat settings in their order (that of ``LOC.meta.json``'s ``settings`` and of the stage
#: records of ``slicecli run``) -> ``(nested conf field, its field)``, or None for a field of
#: :class:`ImageLocalizeConf` itself.
FLAT_KEYS = {
    "estimator": None,
    "estimator_conf": None,
    "slices": ("slicing", "n"),
    "hfov": ("slicing", "hfov"),
    "vfov": ("slicing", "vfov"),
    "pitch": ("slicing", "pitch"),
    "slice_size": ("slicing", "size"),
    "scene_window_m": ("slicing", "window_m"),
    "rotation_noise": None,
    "heading_margin": None,
    "seed": None,
    "single_shot": None,
    "camera_height_m": None,
    **{k: ("execution", STAGE_SETTINGS[k]) for k in ("workers", "executor", "ray_address", "gpus_per_worker")},
    "batch": None,
    "skip_bad": None,
    "resume": None,
    "tau": ("osa", "tau"),
    "filter": ("osa", "filter"),
    "null": ("osa", "null"),
    "heading_from": ("osa", "heading_from"),
    "rerank": None,
    "limit": None,
    "layout": None,
    "rerank_model": None,
    "rerank_mode": None,
    "min_posterior": None,
}

#: Settings written (LOC.meta.json, stage names) only when not at their default: a run without
#: them names and records its settings byte for byte as before they existed.
OPTIONAL_KEYS = {"rerank_model": None, "rerank_mode": None, "min_posterior": None}


@dataclass
class ImageLocalizeConf:
    """Settings of image-based localization (units: deg, m, px).

    slicing:        how each panorama is cut (n slices, FoVs, pitch, size, scene window)
    execution:      where the pairs run (executor, workers, Ray address, GPUs per actor)
    osa:            OSA-CVL over each pair's slice poses (tau, filter, null, heading_from)
    rotation_noise: +- deg, uniform, seeded per query (0 = north-aligned); heading_margin (deg)
                    widens the searched heading window beyond it
    camera_height_m: None = meta.json's value, else 2.5 m
    batch:          pairs per worker call (chunk); None: whole queries for an estimator that
                    groups by query (bev, bev-net, slice-loc: up to 32 pairs, packed by shared
                    tiles), else the estimator's pairs_per_call (8 on a GPU for ccvpe, else 1).
                    A learned estimator runs forward passes of its device's size inside a chunk
    rerank:         also write LOC.rerank.csv: per query the re-ranked candidate
                    (:mod:`slicecli.rerank`) with its evidence columns
    rerank_model:   a re-ranking model JSON (``slicecli calibrate --rerank``); implies ``rerank``
    rerank_mode:    nfa (lowest meaningful lg NFA, else rank 1) | posterior (the model's rule);
                    None: posterior with a model, else nfa
    min_posterior:  posterior mode: accept the selection iff its posterior >= this (None: the
                    model's calibrated threshold)
    limit:          first N pairs only (quick looks); layout: vigor | dress-d | None = detect
    """

    estimator: str = "bev"
    estimator_conf: dict = field(default_factory=dict)
    slicing: SliceConf = field(default_factory=SliceConf)
    rotation_noise: float = 45.0
    heading_margin: float = 5.0
    seed: int = 0
    single_shot: bool = True
    camera_height_m: float | None = None
    execution: ExecConf = field(default_factory=ExecConf)
    batch: int | None = None
    skip_bad: bool = False
    resume: bool = False
    osa: LocalizeConf = field(default_factory=LocalizeConf)
    rerank: bool = False
    limit: int | None = None
    layout: str | None = None
    rerank_model: str | None = None
    rerank_mode: str | None = None
    min_posterior: float | None = None

    def __post_init__(self):
        from slicecli.errors import SlicecliError
        from slicecli.rerank import RERANK_MODES

        if self.rerank_mode is not None and self.rerank_mode not in RERANK_MODES:
            raise SlicecliError(f"localize setting rerank_mode: expected one of {', '.join(RERANK_MODES)}, "
                                f"got {self.rerank_mode!r}")
        if self.rerank_mode == "posterior" and not self.rerank_model:
            raise SlicecliError("localize setting rerank_mode = posterior needs rerank_model "
                                "(a model from `slicecli calibrate --rerank`)")
        if self.min_posterior is not None and not 0.0 <= self.min_posterior <= 1.0:
            raise SlicecliError(f"localize setting min_posterior: expected 0..1, got {self.min_posterior!r}")
        if self.rerank_model:
            self.rerank = True

    @property
    def rerank_rule(self) -> str:
        """The re-ranking rule in effect: ``rerank_mode``, else posterior with a model, else nfa."""
        return self.rerank_mode or ("posterior" if self.rerank_model else "nfa")

    @classmethod
    def from_dict(cls, d) -> "ImageLocalizeConf":
        """The conf of the flat settings ``d`` (names of :data:`FLAT_KEYS`, the defaults for the
        rest): unknown names and wrongly typed values are refused, naming the flat setting."""
        from slicecli.config import check_keys, check_value

        d = check_keys(FLAT_KEYS, d, "localize")
        top, nested = {}, {"slicing": {}, "execution": {}, "osa": {}}
        for k, target in FLAT_KEYS.items():
            if k not in d:
                continue
            v = d[k]
            check_value(v, _FLAT_TYPES[k], f"localize setting {k}")
            if target is None:
                top[k] = v
            else:
                nested[target[0]][target[1]] = v
        return cls(**top, slicing=SliceConf(**nested["slicing"]), execution=ExecConf(**nested["execution"]),
                   osa=LocalizeConf(**nested["osa"]))

    def to_dict(self) -> dict:
        """The flat settings, in the order of :data:`FLAT_KEYS` (what ``LOC.meta.json`` holds and
        ``slicecli run`` names stages by), less the :data:`OPTIONAL_KEYS` at their default:
        ``from_dict(conf.to_dict())`` is ``conf``."""
        import copy

        out = {}
        for k, target in FLAT_KEYS.items():
            v = getattr(self, k) if target is None else getattr(getattr(self, target[0]), target[1])
            if k in OPTIONAL_KEYS and v == OPTIONAL_KEYS[k]:
                continue
            out[k] = copy.deepcopy(v)
        return out

    def replace(self, **flat) -> "ImageLocalizeConf":
        """A copy with some flat settings changed (``conf.replace(slices=8)``)."""
        return type(self).from_dict({**self.to_dict(), **flat})


def _flat_types() -> dict:
    """{flat setting: its field's annotation text}, from the nested dataclasses' fields."""
    own = {f.name: f for f in fields(ImageLocalizeConf)}
    nested = {"slicing": SliceConf, "execution": ExecConf, "osa": LocalizeConf}
    out = {}
    for k, target in FLAT_KEYS.items():
        f = own[k] if target is None else {g.name: g for g in fields(nested[target[0]])}[target[1]]
        out[k] = str(f.type)
    return out


_FLAT_TYPES = _flat_types()


def output_paths(out) -> dict:
    """Every file of a run writing ``out`` (``LOC.csv``): loc, slices, poses, single, meta,
    rerank, journal."""
    out = Path(out)
    stem, suf = out.stem, out.suffix or ".csv"
    return {"loc": out, "slices": out.with_name(stem + ".slices" + suf), "poses": out.with_name(stem + ".poses" + suf),
            "single": out.with_name(stem + ".single" + suf), "meta": out.with_name(stem + ".meta.json"),
            "rerank": out.with_name(stem + ".rerank" + suf),
            "journal": out.with_name(stem + ".journal.jsonl")}


def rotation_for(query_id: str, conf, o_rand: float | None = None) -> float:
    """The query's orientation noise (deg): uniform in +-``conf.rotation_noise``, from
    (``conf.seed``, query_id), so it does not depend on the order, the workers or the subset of
    queries run; with the dataset's own draw ``o_rand`` (DReSS-D's protocol) ``o_rand *
    rotation_noise``."""
    if o_rand is not None:
        return o_rand * conf.rotation_noise
    if conf.rotation_noise <= 0:
        return 0.0
    rng = np.random.default_rng([int(conf.seed), zlib.crc32(query_id.encode())])
    return float(rng.uniform(-conf.rotation_noise, conf.rotation_noise))

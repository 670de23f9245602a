"""Recipes: one TOML file chains the stages of a study; ``slicecli run RECIPE --out DIR``.

Sections (all optional but ``dataset`` or ``synth``; unknown sections or keys are errors):

    name = "..."                 description = "..."
    [synth]     generate a city first (slicecli.synth presets: preset, difficulty, seed, set = {...},
                layout = "vigor" | "dress-d")
    [dataset]   root, city, split (paths relative to the recipe file; with [synth], root = DIR/data)
    [retrieve]  slicecli.retrieval.RetrieveConf fields (encoder, topk, gps_noise_m, ...)
    [localize]  slicecli.localize.ImageLocalizeConf settings (estimator, slices, rotation_noise, ...)
                plus topk = K: how many retrieved candidates are validated (and re-ranked)
    [random]    the random-reference study: enabled, seed
    [rerank]    calibrate the re-ranker (slicecli.rerank) on other generated cities: seed = S, or
                seeds = [S1, S2, ...] (the [synth] cities with these seeds: neither trained on
                nor tested; with several the folds are the cities), radius_m, target_precision,
                delta (the promise's error level), form ("listwise" or "logistic", the
                posterior's); the retrieved-candidate localization then selects with it
                (``[localize] rerank_model = FILE`` instead: a model calibrated elsewhere)
    [report]    tau, gps_radius_m, html = true (also html/index.html: tables, plots, failure gallery),
                gallery_max (cards per gallery category, default 50; figures drawn on [execution])
    [sweep]     slices = [4, 6, 8, 12, 16]: the slice-number study on the positives

Every stage writes its outputs under DIR with names that say what settings made them
(``retrieve-polar-k5-<hash>.csv``, ``loc-bev-n12-rot45-retrieved-<hash>.csv``, ...) and a
``.stage.json`` record of the full settings; a rerun skips every stage whose record matches, so
an interrupted study continues where it stopped and a changed setting recomputes only what
depends on it.
"""

from __future__ import annotations

import copy
import hashlib
import json
import time
from pathlib import Path

from slicecli.config import check_keys, computed_settings
from slicecli.errors import SlicecliError
from slicecli.execution import STAGE_SETTINGS
from slicecli.models.catalog import WEIGHTS_KEYS, estimator_weights, recipe_path as recipe_path_of, resolve_weights

SECTIONS = {"name", "description", "synth", "dataset", "execution", "retrieve", "localize", "random", "report",
            "sweep", "rerank"}
SYNTH_KEYS = {"preset", "difficulty", "seed", "set", "layout"}
DATASET_KEYS = {"root", "city", "split", "layout"}
RANDOM_KEYS = {"enabled", "seed"}
REPORT_KEYS = {"tau", "gps_radius_m", "html", "gallery_max"}
SWEEP_KEYS = {"slices"}
RERANK_KEYS = {"seed", "seeds", "radius_m", "target_precision", "delta", "form", "without"}
# [execution] key (an ExecConf field) -> the stage setting it sets (slicecli.execution: where
# retrieval's encoding and image localization run); none of them changes a result, so none is
# part of a stage's name
EXECUTION_KEYS = {field: flat for flat, field in STAGE_SETTINGS.items()}
# "execution": a stage conf that nests its ExecConf under that name keeps it out of its stage name too
NOT_IN_NAMES = ("resume", "progress", "execution", *EXECUTION_KEYS.values())


def _load_toml(path: Path) -> dict:
    try:
        import tomllib
    except ImportError:  # Python < 3.11
        import tomli as tomllib
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SlicecliError("recipe not found", path=path) from None
    except UnicodeDecodeError as exc:
        raise SlicecliError(f"not UTF-8 text (byte {exc.start})", path=path) from None
    except tomllib.TOMLDecodeError as exc:
        raise SlicecliError(f"not valid TOML ({exc})", path=path) from None


def _parse_value(text: str):
    """A --set value: a TOML literal (number, bool, string in quotes, list), else a plain string."""
    try:
        import tomllib
    except ImportError:
        import tomli as tomllib
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except Exception:
        return text


def apply_sets(recipe: dict, sets, source="--set") -> dict:
    """``section.key=value`` overrides (nested keys with more dots)."""
    out = copy.deepcopy(recipe)
    for item in sets or ():
        if "=" not in item:
            raise SlicecliError(f"{source} expects section.key=value, got {item!r}")
        key, val = item.split("=", 1)
        parts = key.strip().split(".")
        if len(parts) < 2:
            raise SlicecliError(f"{source} {key!r}: give section.key (e.g. synth.seed=3)")
        d = out
        for p in parts[:-1]:
            d = d.setdefault(p, {})
            if not isinstance(d, dict):
                raise SlicecliError(f"{source} {key!r}: {p} is not a section")
        d[parts[-1]] = _parse_value(val.strip())
    return out


def load(path, sets=()) -> dict:
    path = Path(path)
    recipe = apply_sets(_load_toml(path), sets)
    check_keys(SECTIONS, recipe, "recipe", noun="section", path=path)
    for sec, keys in (("synth", SYNTH_KEYS), ("dataset", DATASET_KEYS), ("random", RANDOM_KEYS),
                      ("report", REPORT_KEYS), ("sweep", SWEEP_KEYS), ("execution", set(EXECUTION_KEYS)),
                      ("rerank", RERANK_KEYS)):
        try:
            check_keys(keys, recipe.get(sec, {}), "", noun="key")
        except SlicecliError as exc:
            raise SlicecliError(f"[{sec}]: {exc.message}", path=path) from None
    if "dataset" not in recipe and "synth" not in recipe:
        raise SlicecliError("a recipe needs a [dataset] or a [synth] section", path=path)
    recipe["_path"] = str(path.resolve())
    return recipe


def file_digests(paths) -> dict:
    """{path: SHA-256 prefix} of the files among ``paths`` (models, null models, pose or GPS
    files a stage reads; a folder: its files in order): part of a stage's settings, so a model
    replaced under the same name makes a new stage instead of a stale skip."""
    from slicecli.formats import file_digest

    out = {}
    for p in paths:
        if not isinstance(p, str) or not p:
            continue
        path = Path(p)
        files = sorted(f for f in path.rglob("*") if f.is_file()) if path.is_dir() else [path] if path.is_file() else []
        if len(files) == 1 and files[0] == path:
            out[str(p)] = file_digest(path)
        elif files:
            out[str(p)] = hashlib.sha256("".join(f"{f.relative_to(path)}:{file_digest(f)}\n"
                                                 for f in files).encode()).hexdigest()[:16]
    return out


def _digest(settings) -> str:
    return hashlib.sha1(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:8]


class Runner:
    """Runs the stages of a recipe under ``out_dir``, skipping those already done."""

    def __init__(self, recipe: dict, out_dir, console=None):
        from rich.console import Console

        self.r = recipe
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.con = console or Console(stderr=True, highlight=False, soft_wrap=True)
        self.base = Path(recipe["_path"]).parent
        self.log = []
        self.report_models = []  # re-ranking models whose posterior rows the report adds ([rerank] without GPS)

    def _portable(self, obj):
        """``obj`` with every path inside the output folder written relative to it (``<out>/...``):
        stage names and records then depend on settings and inputs, not on where the study
        lives, so two folders of one recipe name their stages alike and can be compared, merged
        or moved."""
        if isinstance(obj, dict):  # keys too: file_digests' are the files' paths
            return {self._portable(k): self._portable(v) for k, v in obj.items()}
        if isinstance(obj, (list, tuple)):
            return [self._portable(v) for v in obj]
        if isinstance(obj, Path) or (isinstance(obj, str) and obj.startswith(("/", "."))):
            try:
                rel = Path(obj).resolve().relative_to(self.out.resolve())
            except (ValueError, OSError):
                return str(obj)
            return f"<out>/{rel.as_posix()}"
        return obj

    def _digest(self, settings) -> str:
        return _digest(self._portable(settings))

    def _stage(self, name, settings, output: Path, fn):
        """Run ``fn()`` unless ``output`` and a matching ``.stage.json`` exist."""
        import slicecli

        settings = self._portable(settings)
        rec = output.with_name(output.name + ".stage.json")
        # the package version is part of what made an output: an upgrade recomputes
        settings = {"settings": settings, "slicecli": slicecli.__version__}
        want = {"stage": name, "settings": settings}
        if output.exists() and rec.exists():
            try:
                if json.loads(rec.read_text()).get("settings") == json.loads(json.dumps(settings, default=str)):
                    self.con.print(f"[dim]skip[/] {name}: {output.name} is up to date")
                    self.log.append((name, output, "skipped", 0.0))
                    return output
            except json.JSONDecodeError:
                pass
        self.con.print(f"[bold]run[/] {name} -> {output.name}")
        t = time.perf_counter()
        fn()
        dt = time.perf_counter() - t
        rec.write_text(json.dumps({**want, "seconds": dt}, indent=2, default=str) + "\n")
        self.log.append((name, output, "ran", dt))
        return output

    # --- stages -----------------------------------------------------------------------------
    def dataset(self, calibration=None):
        """(root, city, split) of the study's dataset; ``calibration``: the seed of the [rerank]
        calibration city instead (generated like the [synth] city, under ``calib-s<seed>-data``)."""
        ds = dict(self.r.get("dataset", {}))
        if "synth" in self.r:
            from slicecli.synth import main as synth_main, make_config

            sy = dict(self.r["synth"])
            seed = int(sy.get("seed", 0)) if calibration is None else int(calibration)
            conf = make_config(sy.get("preset", "small"), sy.get("difficulty", "medium"),
                               {**sy.get("set", {}), "seed": seed}, source=self.r["_path"])
            root = self.out / ("data" if calibration is None else f"calib-s{seed}-data")
            city = ds.get("city", conf.cities[-1])  # the last city is a cross-area "test" city
            marker = root / city / "meta.json"

            layout = sy.get("layout", "vigor")

            def run_synth():
                synth_main(conf, root, overwrite=True, layout=layout)

            self._stage("synth" if calibration is None else "synth (rerank calibration)",
                        {**conf.to_dict(), **({"layout": layout} if layout != "vigor" else {})}, marker, run_synth)
            return root, city, ds.get("split", "same_area_test")
        for k in ("root", "city"):
            if k not in ds:
                raise SlicecliError(f"[dataset] needs {k}", path=self.r["_path"])
        root = Path(ds["root"])
        root = root if root.is_absolute() else (self.base / root)
        return root, ds["city"], ds.get("split", "same_area_test")

    # --- the whole recipe, before the first stage ---------------------------------------------
    def check(self):
        """Every section, key and type, the dataset, the retrieval encoder and its weights, the
        localize settings and estimator (its checkpoints exist and load), the random, report and
        sweep settings: a mistake anywhere fails here, in one line naming the recipe and the
        section, before minutes of earlier stages."""
        path = self.r["_path"]
        for section, fn in (("synth", self._check_synth), ("dataset", self._check_dataset),
                            ("execution", self._check_execution),
                            ("retrieve", self._check_retrieve), ("localize", self._check_localize),
                            ("random", self._check_random), ("report", self._check_report),
                            ("sweep", self._check_sweep), ("rerank", self._check_rerank)):
            if section not in self.r and section not in ("dataset", "localize"):
                continue
            try:
                fn()
            except SlicecliError as exc:
                raise SlicecliError(f"[{section}] {exc}", path=path) from None
            except (TypeError, ValueError) as exc:
                raise SlicecliError(f"[{section}] {exc}", path=path) from None

    def _check_synth(self):
        from slicecli.synth import make_config

        sy = dict(self.r["synth"])
        if sy.get("layout", "vigor") not in ("vigor", "dress-d"):
            raise SlicecliError(f"layout: expected vigor or dress-d, got {sy['layout']!r}")
        make_config(sy.get("preset", "small"), sy.get("difficulty", "medium"),
                    {**sy.get("set", {}), "seed": int(sy.get("seed", 0))}, source=self.r["_path"])

    def _check_dataset(self):
        if "synth" in self.r:
            return
        ds = self.r.get("dataset", {})
        for k in ("root", "city"):
            if k not in ds:
                raise SlicecliError(f"needs {k}")
        root, city, _ = self.dataset()
        if not root.is_dir():
            raise SlicecliError("root: directory not found", path=root)
        if not (root / city).is_dir():
            raise SlicecliError(f"city {city!r}: no such folder", path=root / city)

    def _execution(self, section: str) -> dict:
        """The [execution] table as ``section``'s settings; a stage section that also sets one of
        them is refused (two places for one setting)."""
        ex = self.r.get("execution", {})
        both = sorted(v for k, v in EXECUTION_KEYS.items() if k in ex and v in self.r.get(section, {}))
        if both:
            raise SlicecliError(f"{', '.join(both)} set in both [execution] and [{section}]; keep it in [execution]")
        return {EXECUTION_KEYS[k]: v for k, v in ex.items()}

    def _check_execution(self):
        from slicecli.execution import ExecConf

        ExecConf.from_dict(dict(self.r["execution"]))

    def _retrieve_conf(self):
        from slicecli.retrieval import RetrieveConf

        rc = RetrieveConf.from_dict({**self.r["retrieve"], **self._execution("retrieve"), "progress": True})
        # files named in a recipe are relative to the recipe; weights may name a shipped model
        if rc.encoder in ("learned", "sample4geo"):
            rc.weights = resolve_weights(rc.weights, self.base)
        elif isinstance(rc.weights, str) and rc.weights and not Path(rc.weights).is_absolute():
            rc.weights = str(self.base / rc.weights)
        if isinstance(rc.gps_csv, str) and rc.gps_csv and not Path(rc.gps_csv).is_absolute():
            rc.gps_csv = str(self.base / rc.gps_csv)
        v = rc.encoder_opts.get("export_dir") if isinstance(rc.encoder_opts, dict) else None
        if isinstance(v, str) and v and not Path(v).is_absolute():
            rc.encoder_opts = {**rc.encoder_opts, "export_dir": str(self.base / v)}
        return rc

    def _check_retrieve(self):
        from slicecli.config import check_types
        from slicecli.retrieval.encoders import EncoderContext, make_encoder

        rc = self._retrieve_conf()
        check_types(rc, "retrieve")
        if rc.gps_csv and not Path(rc.gps_csv).is_file():
            raise SlicecliError("gps_csv: file not found", path=rc.gps_csv)
        make_encoder(rc.encoder, weights=rc.weights, context=EncoderContext(), options=rc.encoder_opts, progress=False)

    def _localize_conf(self):
        from slicecli.localize.conf import ImageLocalizeConf

        lconf = dict(self.r.get("localize", {}))
        topk = lconf.pop("topk", 1)
        if isinstance(topk, bool) or not isinstance(topk, int) or topk < 1:
            raise SlicecliError(f"localize setting topk: expected an int >= 1, got {topk!r}")
        # paths in a recipe are relative to it; weights may name a shipped model, and an estimator
        # with a shipped default gets that model's file (so its digest names the stage)
        est = dict(lconf.get("estimator_conf", {}))
        est = estimator_weights(str(lconf.get("estimator", "bev")),
                                {k: resolve_weights(v, self.base) if k in WEIGHTS_KEYS else v for k, v in est.items()})
        for key in ("path", "export_dir"):
            if isinstance(est.get(key), str) and not Path(est[key]).is_absolute():
                est[key] = str(self.base / est[key])
        if est:
            lconf["estimator_conf"] = est
        for key in ("null", "rerank_model"):
            if isinstance(lconf.get(key), str) and not Path(lconf[key]).is_absolute():
                lconf[key] = str(self.base / lconf[key])
        return ImageLocalizeConf.from_dict({**lconf, **self._execution("localize"), "resume": True}), topk

    def _check_localize(self):
        from slicecli.estimators import get_estimator

        conf, _ = self._localize_conf()  # names, types and the slicing settings are checked here
        if conf.osa.null:
            from slicecli.nullmodel import BackgroundModel

            BackgroundModel.load(conf.osa.null)
        if conf.rerank_model:
            from slicecli.rerank import RerankModel

            RerankModel.load(conf.rerank_model)
        get_estimator(conf.estimator, dict(conf.estimator_conf))  # settings, and checkpoints load

    def _check_random(self):
        rnd = self.r["random"]
        if not isinstance(rnd.get("enabled", False), bool):
            raise SlicecliError(f"enabled: expected true or false, got {rnd['enabled']!r}")
        if isinstance(rnd.get("seed", 0), bool) or not isinstance(rnd.get("seed", 0), int):
            raise SlicecliError(f"seed: expected an int, got {rnd['seed']!r}")

    def _check_report(self):
        from slicecli.config import check_types
        from slicecli.report import ReportConf

        check_types(ReportConf(**self.r["report"]), "report")

    def _check_rerank(self):
        rr = self.r["rerank"]
        if "synth" not in self.r:
            raise SlicecliError("calibrates on a generated city: it needs [synth] (with your own data, calibrate "
                                "with `slicecli calibrate --rerank` and set [localize] rerank_model)")
        if "retrieve" not in self.r:
            raise SlicecliError("re-ranks retrieved candidates: it needs [retrieve]")
        seeds = self._rerank_seeds()
        tested = int(self.r["synth"].get("seed", 0))
        if tested in seeds:
            raise SlicecliError(f"seed {tested} is the tested city's ([synth] seed): calibrate on another city")
        if self.r.get("localize", {}).get("rerank_model"):
            raise SlicecliError("both [rerank] and [localize] rerank_model: keep one")
        for k, lo in (("radius_m", 0.0), ("target_precision", 0.0), ("delta", 0.0)):
            v = rr.get(k)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not v > lo):
                raise SlicecliError(f"{k}: expected a number > {lo:g}, got {v!r}")
        if not 0 < float(rr.get("delta", 0.1)) < 1 or not float(rr.get("target_precision", 0.9)) <= 1:
            raise SlicecliError("delta must be in (0, 1) and target_precision in (0, 1]")
        from slicecli.rerank.model import FORMS, check_form

        try:
            check_form(rr.get("form", FORMS[0]))
        except ValueError as exc:
            raise SlicecliError(str(exc)) from None
        from slicecli.rerank.features import MODEL_FEATURES

        if not isinstance(w := rr.get("without", []), list) or any(f not in MODEL_FEATURES for f in w):
            raise SlicecliError(f"without: expected a list of the re-ranker's features ({', '.join(MODEL_FEATURES)}), "
                                f"got {w!r}")

    def _rerank_seeds(self) -> list:
        """[rerank]'s calibration cities: ``seed = S`` or ``seeds = [S1, ...]`` (distinct ints)."""
        rr = self.r["rerank"]
        if ("seed" in rr) == ("seeds" in rr):
            raise SlicecliError("give seed = S or seeds = [S1, S2, ...] (the calibration cities), one of them")
        seeds = [rr["seed"]] if "seed" in rr else rr["seeds"]
        if (not isinstance(seeds, list) or not seeds or len(set(map(str, seeds))) != len(seeds)
                or any(isinstance(v, bool) or not isinstance(v, int) for v in seeds)):
            raise SlicecliError(f"{'seed' if 'seed' in rr else 'seeds'}: expected an int or a list of distinct ints "
                                f"(the calibration cities'), got {rr.get('seed', rr.get('seeds'))!r}")
        return seeds

    def _check_sweep(self):
        n = self.r["sweep"].get("slices")
        if not isinstance(n, list) or not n or any(isinstance(v, bool) or not isinstance(v, int) or v < 3 for v in n):
            raise SlicecliError(f"slices: expected a list of ints >= 3, got {n!r}")

    def run(self):
        """Check the recipe, then every stage in order; one run per output folder at a time."""
        from slicecli.atomic import output_lock

        from slicecli.datasets import forced_layout

        with forced_layout(self.r.get("dataset", {}).get("layout")):
            self.check()
            with output_lock(self.out / ".slicecli-run.lock", "run"), self._ray_session():
                return self._run()

    def _ray_session(self):
        """With ``[execution] executor = "ray"``: one Ray connection for every stage of the run (a
        local Ray is started once, not per stage)."""
        import contextlib

        ex = self.r.get("execution", {})
        if ex.get("executor") != "ray":
            return contextlib.nullcontext()
        from slicecli.execution import ExecConf
        from slicecli.execution.ray_actors import session

        return session(ExecConf.from_dict(dict(ex)))

    def _run(self):
        from slicecli.datasets import read_split
        from slicecli.datasets import write_ground_truth

        root, city, split = self.dataset()
        gt = self.out / f"gt-{city}-{Path(str(split)).stem}.csv"
        self._stage("inspect", {"root": str(root), "city": city, "split": str(split)}, gt,
                    lambda: write_ground_truth(read_split(root, city, split), gt))
        outputs = {"gt": gt, "root": root, "city": city, "split": split}

        ret = None
        if "retrieve" in self.r:
            ret, _ = self.retrieve((root, city, split))
            outputs["retrieval"] = ret

        from slicecli.localize.stage import run as loc_run

        base_conf, topk = self._localize_conf()
        tag = f"{base_conf.estimator}-n{base_conf.slicing.n}-rot{base_conf.rotation_noise:g}"

        def localize(kind, pairs=None, k=None, conf=base_conf, data=(root, city, split)):
            root_, city_, split_ = data
            settings = {"conf": {kk: computed_settings(v) if kk == "estimator_conf" else v
                                 for kk, v in conf.to_dict().items() if kk not in NOT_IN_NAMES},
                        "root": str(root_), "city": city_, "split": str(split_), "pairs": str(pairs) if pairs else None,
                        "topk": k}
            est = conf.estimator_conf or {}
            files = file_digests([est.get("weights"), est.get("single_weights"), est.get("path"), conf.osa.null,
                                  conf.rerank_model])
            if files:
                settings["files"] = files
            out = self.out / f"loc-{conf.estimator}-n{conf.slicing.n}-rot{conf.rotation_noise:g}-{kind}-{self._digest(settings)}.csv"
            return self._stage(f"localize ({kind})", settings, out,
                               lambda: loc_run(conf, root_, city_, split_, out, pairs=pairs, topk=k, console=self.con))

        outputs["loc_positives"] = localize("positives")
        if ret is not None:
            conf = base_conf
            if "rerank" in self.r:
                outputs["rerank_model"] = self.calibrate_rerank(localize, base_conf, topk)
                conf = base_conf.replace(rerank_model=str(outputs["rerank_model"]))
            outputs["loc_retrieved"] = localize(f"retrieved-top{topk}", pairs=ret, k=topk, conf=conf)
        rnd = self.r.get("random", {})
        if rnd.get("enabled", False):
            from slicecli.localize.pairs import main as pairs_main

            seed = int(rnd.get("seed", 0))
            pairs = self.out / f"pairs-random-s{seed}-{city}.csv"
            self._stage("random pairs", {"seed": seed, "root": str(root), "city": city, "split": str(split)}, pairs,
                        lambda: pairs_main(root, city, split, pairs, mode="random", seed=seed))
            outputs["loc_random"] = localize(f"random-s{seed}", pairs=pairs)
        sweep = self.r.get("sweep", {}).get("slices")
        if sweep:
            outputs["sweep"] = {int(n): localize("positives", conf=base_conf.replace(slices=int(n))) for n in sweep}
        self.report(outputs, tag)
        return outputs

    def retrieve(self, data, *, calibration: bool = False):
        """[retrieve] on ``data`` = (root, city, split), a cached stage: ``(RET.csv path, its
        RetrieveConf)``. ``calibration``: the re-ranker's calibration city (``calib-`` names; its
        names and stage records always carried the file digests, empty or not, and the data as
        one list: kept, so that cached calibration outputs keep their names)."""
        from slicecli.retrieval import main as retrieve_main

        root, city, split = map(str, data)
        rc = self._retrieve_conf()
        rs = {k: computed_settings(v) if k == "encoder_opts" else v for k, v in vars(rc).items() if k not in NOT_IN_NAMES}
        files = file_digests([rc.weights, rc.gps_csv])
        if files or calibration:  # a model replaced under the same name is another stage
            rs = {**rs, "files": files}
        prefix, name = ("calib-retrieve", "retrieve (rerank calibration)") if calibration else ("retrieve", "retrieve")
        ret = self.out / f"{prefix}-{rc.encoder}-k{rc.topk}-{self._digest([rs, root, city, split])}.csv"
        settings = ({"conf": rs, "data": [root, city, split]} if calibration else
                    {"conf": rs, "root": root, "city": city, "split": split})
        self._stage(name, settings, ret, lambda: retrieve_main(rc, *data, ret))
        return ret, rc

    def calibrate_rerank(self, localize, conf, topk) -> Path:
        """[rerank]: generate the calibration city, retrieve and localize its top-K candidates as
        the study does, fit the re-ranker on them (each step a cached stage); returns the model."""
        from slicecli.calibrate import rerank_main

        rr = self.r["rerank"]
        locs, rets = [], []
        for seed in self._rerank_seeds():  # each city's generation, retrieval and localization: cached stages
            data = self.dataset(calibration=int(seed))
            ret, rc = self.retrieve(data, calibration=True)
            locs.append(localize(f"calib-s{int(seed)}-top{topk}", pairs=ret, k=topk, conf=conf, data=data))
            rets.append(ret)
        from slicecli.rerank.features import FEATURES_VERSION
        from slicecli.rerank.model import FORMS

        # the form always: a model cached before listwise became the default is another stage
        opts = {**{k: rr[k] for k in ("radius_m", "target_precision", "delta") if k in rr},
                "form": rr.get("form", FORMS[0]), **({"without": list(rr["without"])} if rr.get("without") else {})}
        files = file_digests([str(p) for pair in zip(locs, rets) for p in pair])
        # and the features' version: a model of older definitions (refused by localize) is another stage
        settings = ({"loc": str(locs[0]), "retrieval": str(rets[0]), "files": files, **opts} if len(locs) == 1 else
                    {"loc": [str(p) for p in locs], "retrieval": [str(p) for p in rets], "files": files, **opts})
        settings["features_version"] = FEATURES_VERSION
        out = self.out / f"rerank-{self._digest(settings)}.json"
        gps = rets if (rc.gps_csv or rc.gps_noise_m) else None  # the GPS distance is a feature where there is a fix
        self._stage("calibrate (rerank)", settings, out, lambda: rerank_main(locs, out, retrieval=gps, **opts))
        if gps is not None:  # the same fit without the GPS distance: the report's row beside the GPS one
            s2 = {**settings, "gps": False}
            out2 = self.out / f"rerank-nogps-{self._digest(s2)}.json"
            self._stage("calibrate (rerank, without GPS)", s2, out2, lambda: rerank_main(locs, out2, **opts))
            self.report_models.append(out2)
        return out

    def report(self, outputs, tag):
        from slicecli.atomic import atomic_open

        rep = dict(self.r.get("report", {}))
        ins = {k: outputs.get(k) for k in ("retrieval", "loc_retrieved", "loc_positives", "gt", "loc_random")}
        sweep = outputs.get("sweep") or {}
        settings = {"conf": rep, "inputs": {k: str(v) for k, v in ins.items()},
                    "sweep": {str(n): str(p) for n, p in sweep.items()}}
        if self.report_models:
            settings["rerank_models"] = [str(p) for p in self.report_models]
        rdir = self.out / f"report-{tag}-{self._digest(settings)}"

        def build():
            from slicecli.report import sweep as sw

            rdir.mkdir(parents=True, exist_ok=True)
            parts = []
            if ins["retrieval"] is not None:
                from slicecli.report import ReportConf, ReportInputs, main as report_main

                conf = ReportConf(**{k: v for k, v in rep.items()})
                if "execution" in self.r:  # the gallery's figures run where the other stages do
                    from slicecli.execution import ExecConf

                    conf.execution = ExecConf.from_dict(dict(self.r["execution"]))
                report_main(conf, ReportInputs(retrieval=ins["retrieval"], loc=ins["loc_retrieved"], gt=ins["gt"],
                                               random_loc=[ins["loc_random"]] if ins["loc_random"] else [],
                                               accuracy_loc=ins["loc_positives"],
                                               rerank_models=list(self.report_models)), rdir)
                parts.append((rdir / "report.md").read_text())
            if sweep:
                rows = sw.summarise(sweep, float(rep.get("tau", 0.0)))
                sw.write(rows, rdir)
                parts.append(sw.markdown(rows))
            if not parts:
                parts.append("Nothing to report: the recipe has neither [retrieve] nor [sweep].\n")
            with atomic_open(rdir / "report.md") as fh:
                fh.write("\n".join(parts))

        self._stage("report", settings, rdir / "report.md", build)
        outputs["report"] = rdir
        with atomic_open(self.out / "report.md") as fh:  # the latest report, at a fixed name
            fh.write(f"<!-- a copy of {rdir.name}/report.md: its paths are relative to that folder -->\n"
                     + (rdir / "report.md").read_text())


def main(recipe_path, out_dir, sets=(), console=None) -> Path:
    """Run a recipe (a file, or a shipped recipe's name: :func:`slicecli.models.recipe_path`);
    returns the report directory."""
    r = load(recipe_path_of(recipe_path), sets)
    return Runner(r, out_dir, console).run()["report"]

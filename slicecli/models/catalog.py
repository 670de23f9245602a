"""The shipped models and recipes, by name: where their files are (in the wheel or in the
checkout), what each model is for, and a name -> path resolution that every place taking a
weights path uses.

**Where the files are.** A wheel carries the checkout's ``recipes/`` and ``sample_data/``
(models, model cards, background models, the sample city) under ``slicecli/bundled/`` (setup.py
copies them at build time), so a recipe's relative paths (``../sample_data/...``) resolve inside
the wheel as they do in the checkout. An editable install or a source tree reads the checkout's
folders themselves (:func:`bundle_root`).

**Names.** A shipped model's name is its file's stem (``bev_net`` for
``sample_data/models/bev_net.pt``); a recipe's is its file's stem (``sample``). Resolution
(:func:`resolve_weights`): a value that names an existing file or folder is that path (a path
always wins), else a shipped model's name is its file, else the value is returned as it was, so
the caller's own "not found" error names it. :data:`DEFAULT_WEIGHTS`: the estimators that need
no ``weights`` setting because a shipped model is their default.

Pure bookkeeping: no torch, no model is loaded here (:mod:`slicecli.models.reference` runs the
model cards' REFERENCE checks).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from slicecli.errors import SlicecliError, first_line

BUNDLE_DIR = "bundled"  # under the installed package: slicecli/bundled/{recipes,sample_data}
BUNDLED = ("recipes", "sample_data")  # the checkout folders a wheel carries
MODELS_DIR = ("sample_data", "models")
SAMPLE_ROOT = ("sample_data", "vigor_synth")


@dataclass(frozen=True)
class ShippedModel:
    """One shipped model: ``name`` (its file's stem), ``family`` (the learned family that built
    it: ``bev-net``, ``ccvpe`` or ``retrieval``), ``use`` (how a command takes it), ``kind`` of its
    card's REFERENCE check (:mod:`slicecli.models.reference`), ``null`` the stem of its refitted
    background model (``<null>.json`` beside it; None: the reference constants), ``match`` the
    stem of its slice-match calibration (``<match>.json``, :mod:`slicecli.estimators.match`;
    the estimator's default ``calibration``) and, for a single-shot network, ``slice_model``: the
    slice network its reference run pairs it with."""

    name: str
    family: str
    use: str
    kind: str
    null: str | None = None
    slice_model: str | None = None
    match: str | None = None

    @property
    def path(self) -> Path:
        """The weights file (``.pt``)."""
        return models_dir() / f"{self.name}.pt"

    @property
    def card(self) -> Path:
        """The model card (``.md``): what it is, how it was trained, its REFERENCE lines."""
        return models_dir() / f"{self.name}.md"

    @property
    def null_path(self) -> Path | None:
        return models_dir() / f"{self.null}.json" if self.null else None

    @property
    def match_path(self) -> Path | None:
        return models_dir() / f"{self.match}.json" if self.match else None

    def summary(self) -> str:
        """The card's one-line summary: its title after the file name (``# Model card: `x.pt` —
        <summary>``), or the whole title."""
        try:
            first = self.card.read_text(encoding="utf-8").splitlines()[0]
        except (OSError, IndexError):
            return ""
        title = first.lstrip("#").strip()
        return title.split(" — ", 1)[1].strip() if " — " in title else title


# the shipped models (sample_data/models/*.pt; tests/models/test_catalog.py checks that the
# folder and this table agree, both ways)
MODELS = {m.name: m for m in (
    ShippedModel("bev_net", "bev-net", "--estimator bev-net --estimator-set weights=bev_net", "slice",
                 null="bev_net.null"),
    ShippedModel("bev_net_v2", "bev-net", "--estimator bev-net --estimator-set weights=bev_net_v2 (its calibration "
                 "comes along)", "slice", match="bev_net_v2.match"),
    ShippedModel("bev_net_v3", "bev-net", "--estimator bev-net --estimator-set weights=bev_net_v3 (its calibration "
                 "comes along)", "slice", match="bev_net_v3.match"),
    ShippedModel("bev_net_v3_30m", "bev-net", "--estimator bev-net (the default weights: v3's, searched on a 30-m BEV; "
                 "its calibration comes along)", "slice", match="bev_net_v3_30m.match"),
    ShippedModel("slice_match", "ccvpe", "--estimator ccvpe --estimator-set weights=slice_match", "slice",
                 null="slice_match.null"),
    ShippedModel("slice_tiny", "ccvpe", "--estimator ccvpe --estimator-set weights=slice_tiny", "slice"),
    ShippedModel("pano_tiny", "ccvpe", "--estimator ccvpe --estimator-set single_weights=pano_tiny", "single",
                 slice_model="slice_tiny"),
    ShippedModel("retrieval_polar_tiny", "retrieval", "retrieve --weights retrieval_polar_tiny", "retrieval"),
    ShippedModel("retrieval_polar_tiny_v2", "retrieval", "retrieve --weights retrieval_polar_tiny_v2 (the recipes')",
                 "retrieval"),
    ShippedModel("retrieval_tiny", "retrieval", "retrieve --weights retrieval_tiny", "retrieval"),
)}
# estimator -> the shipped model it takes when its settings name no weights
DEFAULT_WEIGHTS = {"bev-net": "bev_net_v3_30m"}
# the shipped estimator that is best on cities it has never seen (bev_net_v3_30m.md: on four fresh
# medium cities it accepts 84 % of the right tiles against v3's 75 % at 20 m and v1's 64 %, at
# 3.7 % of the wrong places against 3.6 / 6.3 %; bev 48 / 21 %), and the training-free one that needs no torch
BEST_ESTIMATOR = "bev-net"
FALLBACK_ESTIMATOR = "bev"
# the estimator settings that hold a checkpoint path (and the slice-match calibration's file,
# which resolves like them: a path, relative to a recipe, or a shipped model's name for its own)
WEIGHTS_KEYS = ("weights", "single_weights", "calibration")
NO_CALIBRATION = ("", "none")  # calibration = none: the network's own decision
# retrieval: the encoder that reads a shipped retrieval model
RETRIEVAL_ENCODER = "learned"


def bundle_root() -> Path:
    """The folder holding ``recipes/`` and ``sample_data/``: the wheel's ``slicecli/bundled``
    when installed from a wheel, else the checkout the package was imported from."""
    pkg = Path(__file__).resolve().parents[1]
    inside = pkg / BUNDLE_DIR
    if inside.is_dir():
        return inside
    checkout = pkg.parent
    if all((checkout / d).is_dir() for d in BUNDLED):
        return checkout
    raise SlicecliError(f"slicecli's shipped models and recipes are missing: neither {inside} nor a checkout's "
                        f"{' and '.join(BUNDLED)} beside {pkg} (an incomplete install? reinstall the wheel)")


def models_dir() -> Path:
    return bundle_root().joinpath(*MODELS_DIR)


def sample_root() -> Path:
    """The bundled sample city (VIGOR layout): what the REFERENCE lines were measured on."""
    return bundle_root().joinpath(*SAMPLE_ROOT)


def recipes() -> dict:
    """``{name: path}`` of the shipped recipes (``recipes/*.toml``)."""
    return {p.stem: p for p in sorted((bundle_root() / "recipes").glob("*.toml"))}


def get_model(name: str) -> ShippedModel:
    if name not in MODELS:
        raise SlicecliError(f"no shipped model {name!r}; shipped: {', '.join(MODELS)} (slicecli models)")
    return MODELS[name]


def resolve_weights(value, base=None):
    """A weights setting as a path: ``value`` itself where it names an existing file or folder
    (relative to ``base`` when given and ``value`` is relative), else the file of the shipped
    model of that name, else ``value`` unchanged (relative to ``base``), so that the caller's
    own "not found" error names what was given. None, "" and "none" (:data:`NO_CALIBRATION`:
    no file) stay as they are."""
    if not isinstance(value, (str, Path)) or str(value).strip().lower() in NO_CALIBRATION:
        return value
    p = Path(value)
    where = p if base is None or p.is_absolute() else Path(base) / p
    if where.exists():
        return str(where)
    if str(value) in MODELS:
        return str(MODELS[str(value)].path)
    return str(where)


def estimator_weights(estimator: str, conf: dict | None) -> dict:
    """An estimator's settings with its checkpoint settings resolved (:func:`resolve_weights`)
    and, where it names none and a shipped model is its default (:data:`DEFAULT_WEIGHTS`), that
    model's file as ``weights``."""
    d = dict(conf or {})
    cal = d.pop("calibration", None)
    for key in WEIGHTS_KEYS:  # what the user gave: a path wins over a name
        if key in d:
            d[key] = resolve_weights(d[key])
    if not d.get("weights") and estimator in DEFAULT_WEIGHTS:
        # the shipped file itself, not its name: a file or folder named bev_net in the working
        # directory must not stand in for a default nobody asked to replace
        d["weights"] = str(MODELS[DEFAULT_WEIGHTS[estimator]].path)
    if isinstance(cal, str) and cal.strip().lower() in NO_CALIBRATION:
        return d
    if cal is not None:
        m = MODELS.get(str(cal)) if not Path(str(cal)).exists() else None
        d["calibration"] = str(m.match_path) if m is not None and m.match else resolve_weights(cal)
        return d
    # a shipped model's weights bring its own calibration (the file of that name, not a look-alike)
    shipped = {str(m.path): m for m in MODELS.values()}
    m = shipped.get(str(d.get("weights")))
    if m is not None and m.match:
        d["calibration"] = str(m.match_path)
    return d


def default_estimator() -> tuple:
    """``(name, why)``: :data:`BEST_ESTIMATOR` where torch (the ``learned`` extra) is installed,
    else :data:`FALLBACK_ESTIMATOR`; ``why`` says it in one line."""
    import importlib
    import importlib.util

    if importlib.util.find_spec("torch") is None:
        return FALLBACK_ESTIMATOR, (f"{FALLBACK_ESTIMATOR}: {BEST_ESTIMATOR} needs torch, which is not installed "
                                    "(pip install 'slicecli[learned]')")
    try:  # installed is not enough: a torch built for another Python or CPU fails to import
        importlib.import_module("torch")
    except Exception as exc:  # noqa: BLE001  any import failure: fall back, saying why
        return FALLBACK_ESTIMATOR, (f"{FALLBACK_ESTIMATOR}: {BEST_ESTIMATOR} needs torch, which is installed but "
                                    f"does not import ({type(exc).__name__}: {first_line(exc)[:120]})")
    # the card of the weights it runs by default, not a name written here that outlives them
    return BEST_ESTIMATOR, (f"{BEST_ESTIMATOR}: the best shipped estimator on unseen cities "
                            f"(its card: {DEFAULT_WEIGHTS[BEST_ESTIMATOR]}.md)")


def retrieval_encoder_for(weights) -> str:
    """The retrieval encoder a ``--weights`` value implies when no ``--encoder`` is given: the
    learned encoder for a shipped retrieval model's name (and no file of that name), else the
    training-free ``polar``."""
    m = MODELS.get(str(weights)) if weights and not Path(str(weights)).exists() else None
    return RETRIEVAL_ENCODER if m is not None and m.family == "retrieval" else "polar"


def recipe_path(name_or_path) -> Path:
    """A recipe argument as a file: an existing file wins, else the shipped recipe of that name
    (``sample``, ``synth-city``, ...)."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    shipped = recipes()
    if str(name_or_path) in shipped:
        return shipped[str(name_or_path)]
    raise SlicecliError(f"recipe not found (no such file, and no shipped recipe of that name; shipped: "
                        f"{', '.join(shipped)})", path=p)

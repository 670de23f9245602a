"""ONNX Runtime for the learned models' CPU inference: a torch module exported once to ONNX,
cached next to its weights under their digest, and run by an ONNX Runtime session.

The optional extra ``pip install 'slicecli[onnx]'`` (onnxruntime, and onnx, which torch's
exporter needs); without it a mode that needs it is refused in one line (:func:`require`).

The export cache: ``<dir>/<weights stem>.<sha256 of the weights, 16 hex>.<graph tag>.onnx``
(:func:`export_path`), ``dir`` the weights' folder unless given. The tag hashes the graph's name,
:data:`EXPORT_VERSION`, the opset, the torch and slicecli versions and the source of every module
of the packages that define the exported networks (:func:`code_digest`), so a changed checkpoint,
exporter or model code exports anew (no hand-kept version to forget); a file is written
atomically, so an interrupted export leaves nothing, and concurrent workers wait for one export.
ONNX Runtime fuses and re-lays the graph for this CPU (NCHWc blocked convolutions) when the
session opens; that is not cached (it is machine specific and takes ~1 s).
"""

from __future__ import annotations

import hashlib
import warnings
from functools import lru_cache
from pathlib import Path

from slicecli.errors import SlicecliError, first_line

EXTRA = "pip install 'slicecli[onnx]'"
OPSET = 17
EXPORT_VERSION = 1  # bump when an exported graph's code changes: old cache files are then ignored


def require(what: str):
    """The ``onnxruntime`` module; a one-line :class:`SlicecliError` naming ``what`` and the
    extra when onnxruntime or onnx is missing."""
    try:
        import onnx  # noqa: F401  (torch.onnx.export needs it)
        import onnxruntime
    except ImportError as exc:
        raise SlicecliError(f"{what} needs onnxruntime and onnx ({EXTRA}): {exc}") from None
    return onnxruntime


def onnx_settings(d: dict, what: str) -> dict:
    """An estimator's settings ``d`` for ``mode=onnx``: onnxruntime must be there (checked first,
    before any checkpoint loads); ``device`` auto becomes cpu; another device or a precision
    other than float32 is refused in one line (the exported graph is float32, run on the CPU)."""
    require(f"{what} mode=onnx")
    device, precision = str(d.get("device") or "auto"), str(d.get("precision") or "float32")
    if device not in ("auto", "cpu") or precision != "float32":
        raise SlicecliError(f"{what} mode=onnx runs on the CPU in float32, not device={device} precision={precision}")
    return {**d, "device": "cpu"}


#: the packages whose code the exported graphs run (the networks, their backbones, the estimators'
#: inference wrappers); relative to the slicecli package folder
TRACED_CODE = ("learned", "retrieval")


@lru_cache(maxsize=1)
def code_digest() -> str:
    """sha256 (16 hex) of every ``.py`` file under :data:`TRACED_CODE` (paths and bytes): any edit
    of the code an export traced invalidates the cache (over-eager: a training-only change also
    re-exports once, ~20 s, which is the safe side)."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for pkg in TRACED_CODE:
        for f in sorted((root / pkg).rglob("*.py")):
            h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def graph_tag(name: str) -> str:
    """``name`` + 8 hex of (name, EXPORT_VERSION, OPSET, torch and slicecli versions,
    :func:`code_digest`): what else the file depends on."""
    import torch

    import slicecli

    key = (f"{name}|v{EXPORT_VERSION}|opset{OPSET}|torch{torch.__version__}|slicecli{slicecli.__version__}"
           f"|code{code_digest()}")
    return f"{name}-{hashlib.sha256(key.encode()).hexdigest()[:8]}"


def export_path(weights, name: str, directory=None) -> Path:
    """The cache file of graph ``name`` exported from checkpoint ``weights`` (module doc)."""
    from slicecli.formats import file_digest

    weights = Path(weights)
    try:
        digest = file_digest(weights)
    except OSError as exc:
        raise SlicecliError(f"{weights}: cannot read the weights to key the ONNX export: {exc.strerror}") from None
    return Path(directory or weights.parent) / f"{weights.stem}.{digest}.{graph_tag(name)}.onnx"


def cached_export(path, module, example, input_names, output_names, dynamic_axes) -> bool:
    """Export ``module`` (eval mode, float32) traced on the ``example`` tensors to ``path``
    unless it exists. Returns True when it exported. The axes in ``dynamic_axes`` stay symbolic,
    so the example can be small. An unwritable folder is a one-line error naming it."""
    import torch

    from slicecli.atomic import atomic_path

    path = Path(path)
    if path.exists():
        return False
    require(f"exporting {path.name}")
    # the exporter traces in eval mode and afterwards restores the wrapper's own mode, recursively:
    # a fresh wrapper (training mode) would leave the wrapped net with batch-statistics norms
    module.eval()
    try:
        # the TorchScript exporter's tracer warnings (shapes read as Python ints, advanced indexing
        # with non-negative indices only) say nothing to a user of the estimator
        with atomic_path(path, suffix=".onnx.tmp") as tmp, torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            torch.onnx.export(module, tuple(example), str(tmp), dynamo=False, opset_version=OPSET,
                              input_names=list(input_names), output_names=list(output_names),
                              dynamic_axes=dynamic_axes)
    except OSError as exc:
        raise unwritable(path, exc) from None
    return True


def unwritable(path, exc: OSError) -> SlicecliError:
    """The one-line error of an export folder that cannot be written (the export or its lock)."""
    return SlicecliError(f"{Path(path).parent}: cannot write the ONNX export there ({exc.strerror}); "
                         "give another folder with export_dir=DIR")


def graph_for(weights, name: str, build, export_dir=None, threads: int | None = None) -> "OrtGraph":
    """The session on graph ``name`` of checkpoint ``weights``: from its cache file
    (:func:`export_path`), exported first when there is none. ``build()`` -> ``(module,
    example, input_names, output_names, dynamic_axes)`` is called only then (it loads the
    checkpoint: a cached export starts without it). Workers starting together (``localize
    --workers N``) export once: the others wait on a lock file beside the export, then find it."""
    from slicecli.atomic import output_lock

    path = export_path(weights, name, export_dir)
    if not path.exists():
        try:
            with output_lock(path.with_name(path.name + ".lock"), "ONNX export", wait=True):
                if not path.exists():
                    cached_export(path, *build())
        except OSError as exc:
            raise unwritable(path, exc) from None
    return OrtGraph(path, threads)


class OrtGraph:
    """An ONNX Runtime session on one exported graph, called like the torch module it came
    from: ``graph(*tensors)`` (CPU float32 torch tensors) -> tuple of CPU torch tensors.

    threads: intra-op threads (None: torch's current count); one graph runs at a time
    (sequential execution, one inter-op thread); all graph optimisations (fusions, NCHWc)."""

    def __init__(self, path, threads: int | None = None):
        import torch

        ort = require(f"running {Path(path).name}")
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads or torch.get_num_threads())
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3  # its warnings about unused initialisers etc. are not the user's
        self.path = Path(path)
        try:
            self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime's own types (InvalidProtobuf, Fail, ...): a damaged cache file
            first = first_line(exc)
            raise SlicecliError(f"not a readable ONNX export ({first}); delete it to export anew",
                                path=path) from None
        self.inputs = [i.name for i in self.session.get_inputs()]

    def __call__(self, *tensors):
        import numpy as np
        import torch

        feed = {k: np.ascontiguousarray(t.detach().cpu().float().numpy()) for k, t in zip(self.inputs, tensors)}
        return tuple(torch.from_numpy(o) for o in self.session.run(None, feed))

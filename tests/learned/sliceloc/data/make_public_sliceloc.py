"""Write ``public_sliceloc_outputs.npz``: outputs of the PUBLIC Slice-Loc model (``CVM_Slice_Loc``
of github.com/bnothing/Slice-Loc, models.py, with the efficientnet_pytorch copy shipped in that
repository) on one deterministic pair, for tests/learned/test_sliceloc.py to compare
:class:`slicecli.learned.sliceloc.SliceLocNet` with.

Run it on a checkout of the public repository (nothing of slicecli is imported, so the numbers
are the public code's own)::

    python tests/learned/sliceloc/data/make_public_sliceloc.py --public /tmp/tests-public

Weights and inputs are not stored (60.5 M numbers: 484 MB in float64): :func:`seeded_state_dict`
and :func:`seeded_inputs` regenerate them from ``SEED`` (numpy's PCG64 streams: the same on
every platform, and unchanged since numpy 1.17), and the test builds the same ones. The whole
computation runs in float64. The 512 x 512 fields and the three finest score levels are stored on a strided grid
(odd offsets, so an off-by-one pixel or cell shows), the three coarsest score levels whole.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

SEED = 19
HERE = Path(__file__).resolve().parent
LAYOUT = HERE.parent / "fixtures" / "sliceloc_state_dict.json"  # names and shapes of the public model
OUT = HERE / "public_sliceloc_outputs.npz"
# (offset, stride) of the grid each stored output is sampled on, by output index (0, the flat
# logits, is stored as the (512, 512) map's grid); None: stored whole
SAMPLES = {0: (3, 8), 1: (3, 8), 2: (3, 8), 3: None, 4: None, 5: None, 6: (1, 2), 7: (3, 4), 8: (5, 8)}
NAMES = ("logits", "heatmap", "ori", "scores_1", "scores_2", "scores_3", "scores_4", "scores_5", "scores_6")


def seeded_state_dict(tensors, seed: int = SEED) -> dict:
    """A state_dict for the layout ``tensors`` = [(name, shape), ...] (the order of the public
    model), float64, tensor ``i`` drawn from ``default_rng([seed, i])``: weights N(0, 1/fan_in)
    (activations keep their scale through the ~100 layers), batch-norm weights 1 + N(0, 0.1^2),
    biases, batch-norm biases and running means N(0, 0.1^2), running variances U(0.5, 1.5),
    ``num_batches_tracked`` 0."""
    import torch

    sd = {}
    for i, (name, shape) in enumerate(tensors):
        shape = tuple(shape)
        rng = np.random.default_rng([seed, i])
        if name.endswith("num_batches_tracked"):
            sd[name] = torch.zeros(shape, dtype=torch.int64)
            continue
        if name.endswith("running_var"):
            v = rng.uniform(0.5, 1.5, shape)
        elif len(shape) >= 2:
            fan_in = int(np.prod(shape[1:]))
            v = rng.standard_normal(shape) / math.sqrt(fan_in)
        elif "_bn" in name and name.endswith(".weight"):
            v = 1.0 + 0.1 * rng.standard_normal(shape)
        else:
            v = 0.1 * rng.standard_normal(shape)
        sd[name] = torch.from_numpy(np.ascontiguousarray(v, dtype=np.float64))
    return sd


def seeded_inputs(seed: int = SEED):
    """``(grd, sat)``: (1, 3, 512, 512) float64 N(0, 1) each (ImageNet-normalised scale)."""
    import torch

    rng = np.random.default_rng([seed, 10_000])
    return (torch.from_numpy(rng.standard_normal((1, 3, 512, 512))), torch.from_numpy(rng.standard_normal((1, 3, 512, 512))))


def sample(k: int, t):
    """Output ``k`` of the forward (a torch tensor) -> the stored numpy array (see SAMPLES)."""
    a = t.detach().cpu().numpy()
    if k == 0:
        a = a.reshape(a.shape[0], 1, 512, 512)
    if SAMPLES[k] is None:
        return a
    o, s = SAMPLES[k]
    return a[..., o::s, o::s]


def layout():
    return [(n, tuple(s)) for n, s in json.loads(LAYOUT.read_text())["tensors"]]


def main(argv=None):
    import torch

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--public", required=True, help="checkout of github.com/bnothing/Slice-Loc")
    ap.add_argument("--commit", default="0360f368996fce76253da0797b04eb189b8f00aa", help="its commit (recorded)")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(Path(args.public).resolve()))
    import efficientnet_pytorch.model as epm  # the public repository's copy

    assert Path(epm.__file__).resolve().is_relative_to(Path(args.public).resolve()), epm.__file__
    epm.load_pretrained_weights = lambda *a, **k: None  # ImageNet weights: not downloadable, overwritten below
    import models  # the public models.py

    torch.set_num_threads(max(1, min(2, torch.get_num_threads())))
    net = models.CVM_Slice_Loc("cpu").double().eval()
    lay = layout()
    assert [(k, tuple(v.shape)) for k, v in net.state_dict().items()] == lay, "public layout differs from the fixture"
    net.load_state_dict(seeded_state_dict(lay), strict=True)
    grd, sat = seeded_inputs()
    with torch.no_grad():
        outs = net(grd, sat)
    # besides the grids: where the whole logits map peaks, its maximum, the heatmap's sum
    arrays = {"logits_argmax": np.array(int(outs[0].argmax())), "logits_max": np.array(float(outs[0].max())),
              "heatmap_sum": np.array(float(outs[1].sum()))}
    for k in range(9):
        arrays[NAMES[k]] = sample(k, outs[k])
    arrays["shapes"] = np.array([list(t.shape) + [0] * (4 - t.dim()) for t in outs])
    arrays["seed"] = np.array(SEED)
    np.savez_compressed(OUT, **arrays)
    for k, v in arrays.items():
        print(k, v.shape, float(np.abs(v).max()) if v.size else "")
    print(f"wrote {OUT} from public commit {args.commit}")


if __name__ == "__main__":
    main()

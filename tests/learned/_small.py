"""A very small CCVPENet config and a fixed random batch for fast tests (importable by the
tests in this folder via tests/ on pythonpath: ``from learned._small import ...``)."""
import numpy as np

SMALL = dict(tile_size=32, slice_size=16, out_size=32, widths=(8, 8, 16, 16), depths=(1, 1, 1, 1), expand=2,
             levels=(1, 2, 3), descriptor_dim=8, orientation_bins=4, decoder_width=8)


def small_conf(**kw):
    from slicecli.learned.ccvpe.model import make_conf

    return make_conf("tiny", {**SMALL, **kw})


def fixed_batch(conf, B=6, seed=0):
    import torch

    g = torch.Generator().manual_seed(seed)
    slices = torch.randn(B, 3, conf.slice_size, conf.slice_size, generator=g)
    tiles = torch.randn(B, 3, conf.tile_size, conf.tile_size, generator=g)
    rng = np.random.default_rng(seed)
    target = torch.from_numpy(rng.uniform(2, conf.out_size - 3, (B, 2))).float()
    az = torch.from_numpy(rng.uniform(0, 360, B)).float()
    return slices, tiles, target, az

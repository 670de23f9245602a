"""Depth maps of any layout: one reader that picks the format by the file name (its own module so
that the layouts and the table layout share it without importing each other)."""

from __future__ import annotations


def load_depth(path, unit_m: float = 0.01, shape=None):
    """(H, W) float32 range along each ray (m), 0 = none: a DReSS-D ``.depthmap.jpg`` (upsampled
    to ``shape``) or a VIGOR-layout 16-bit PNG / ``.npy``."""
    if str(path).endswith(".depthmap.jpg"):
        from slicecli.datasets.dress import load_depth as ld

        return ld(path, shape)
    from slicecli.datasets.vigor import load_depth as lv

    return lv(path, unit_m)

"""What every retrieval encoder shares: the interface (:class:`Encoder`), the dataset facts it
may use (:class:`EncoderContext`), the ids of panoramas and tiles, row normalisation."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError


@dataclass
class EncoderContext:
    """Facts about the dataset an encoder may need: tile size (px) and its metres per pixel,
    camera height above the ground (m)."""

    tile_size: int = 640
    meters_per_pixel: float = 0.111262
    camera_height_m: float = 2.5


def query_id_of(path) -> str:
    name = Path(path).name
    return name.split(",", 1)[0] if "," in name else Path(path).stem


def tile_id_of(path) -> str:
    return Path(path).name


def l2_normalise(x, *, what="embeddings", path=None) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    n = np.linalg.norm(x, axis=1, keepdims=True)
    bad = ~(np.isfinite(n[:, 0]) & (n[:, 0] > 0))
    if bad.any():
        raise SlicecliError(f"{int(bad.sum())} of {len(x)} {what} are zero or not finite "
                            f"(first row {int(np.flatnonzero(bad)[0])})", path=path)
    return np.ascontiguousarray(x / n, dtype=np.float32)


class Encoder:
    """Base class. Subclasses set ``name`` and ``dim`` and implement the two encode methods."""

    name = "base"
    dim = 0
    progress = True

    def fingerprint(self) -> str:  # pragma: no cover - abstract
        raise NotImplementedError

    def encode_queries(self, paths, ids=None) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def encode_tiles(self, paths, ids=None) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

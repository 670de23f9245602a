"""Image reading and resizing shared by the retrieval encoders and the retrieval trainer, and the
progress bar of their loops over images. Images are (H, W, 3) uint8 RGB arrays."""

from __future__ import annotations

import contextlib

import numpy as np


@contextlib.contextmanager
def progress_bar(desc: str, total: int, enabled: bool = True):
    """A rich progress bar on stderr; yields ``advance(n)``."""
    if not enabled or total <= 0:
        yield lambda n=1: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeRemainingColumn(), console=Console(stderr=True), transient=False) as bar:
        task = bar.add_task(desc, total=total)
        yield lambda n=1: bar.advance(task, n)


def read_rgb(path) -> np.ndarray:
    """(H, W, 3) uint8 RGB; a one-line error naming the file if it cannot be decoded."""
    import cv2

    from slicecli.images import read_image

    return cv2.cvtColor(read_image(path, "image"), cv2.COLOR_BGR2RGB)


def resize_rgb(img: np.ndarray, size) -> np.ndarray:
    """(H0, W0, 3) uint8 -> (H, W, 3) uint8 with ``size`` = (H, W): area when shrinking (no
    aliasing), bilinear when growing. Training and inference both use this."""
    import cv2

    h, w = int(size[0]), int(size[1])
    interp = cv2.INTER_AREA if img.shape[0] > h or img.shape[1] > w else cv2.INTER_LINEAR
    return cv2.resize(img, (w, h), interpolation=interp)


def load_images(paths, size, *, desc="images", progress=True) -> np.ndarray:
    """Decode and resize every image once: (N, H, W, 3) uint8 RGB (size = (H, W))."""
    paths = list(paths)
    out = np.empty((len(paths), int(size[0]), int(size[1]), 3), np.uint8)
    with progress_bar(desc, len(paths), progress) as adv:
        for i, p in enumerate(paths):
            out[i] = resize_rgb(read_rgb(p), size)
            adv(1)
    return out

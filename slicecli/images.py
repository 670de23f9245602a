"""Reading images safely: one reader for every panorama, tile, depth map and slice.

Before decoding, a cheap structural check (:func:`image_problem`: missing, empty, not a PNG or
JPEG, truncated) and a header read (PIL, no pixel data: size, mode). A header that claims more
pixels than OpenCV will decode (``CV_IO_MAX_IMAGE_PIXELS``, 2^30 unless the
``OPENCV_IO_MAX_IMAGE_PIXELS`` environment variable says otherwise) is refused naming the size
and the limit, as are colour images that are not 8-bit and depth maps that are not 16-bit
single-channel PNGs. Every problem is a one-line :class:`SlicecliError` naming the file; the
localize stage's ``--skip-bad`` skips such a pair.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError, first_line

# PIL modes of 8-bit images OpenCV decodes to 3-channel BGR without scaling
EIGHT_BIT_MODES = {"1", "L", "LA", "P", "PA", "RGB", "RGBA", "RGBX", "CMYK", "YCbCr", "La", "RGBa"}
SIXTEEN_BIT_GREY = {"I;16", "I;16B", "I;16L", "I;16N", "I"}


def max_pixels() -> int:
    """The pixel count OpenCV refuses to decode above (its default, or the environment's)."""
    try:
        return int(os.environ.get("OPENCV_IO_MAX_IMAGE_PIXELS", 1 << 30))
    except ValueError:
        return 1 << 30


def png_size(path: Path):
    """(width, height) from a PNG header, or None if it is not a PNG."""
    with open(path, "rb") as fh:
        head = fh.read(24)
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def image_problem(path: Path) -> str | None:
    """Cheap structural check (no decoding): None if ``path`` looks like a complete PNG or JPEG,
    else what is wrong (missing, empty, not an image, truncated)."""
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        return "missing"
    if size == 0:
        return "empty file"
    with open(path, "rb") as fh:
        head = fh.read(8)
        fh.seek(max(0, size - 64))
        tail = fh.read().rstrip(b"\x00")
    if head == b"\x89PNG\r\n\x1a\n":
        return None if tail.endswith(b"IEND\xaeB`\x82") else "truncated PNG (no IEND chunk)"
    if head[:2] == b"\xff\xd8":
        return None if tail.endswith(b"\xff\xd9") else "truncated JPEG (no end-of-image marker)"
    return "not a PNG or JPEG file"


def header(path: Path):
    """``(width, height, PIL mode)`` from the file's header, without decoding pixels."""
    from PIL import Image

    old = Image.MAX_IMAGE_PIXELS
    Image.MAX_IMAGE_PIXELS = None  # we apply OpenCV's limit ourselves, with the size in the message
    try:
        with Image.open(path) as im:
            return im.size[0], im.size[1], im.mode
    except Exception as exc:  # PIL raises many kinds on garbage
        msg = first_line(exc)
        raise SlicecliError(f"cannot read the image header ({msg[:120]})", path=path) from None
    finally:
        Image.MAX_IMAGE_PIXELS = old


def read_image(path, kind: str = "image", depth: bool = False) -> np.ndarray:
    """(H, W, 3) uint8 BGR (OpenCV's colour read), or with ``depth`` the (H, W) uint16 of a
    16-bit single-channel PNG. ``kind`` names the image in messages ("panorama", "tile", ...)."""
    import cv2

    path = Path(path)
    problem = image_problem(path)
    if problem == "missing":
        raise SlicecliError(f"{kind} not found", path=path)
    if problem is not None:
        raise SlicecliError(f"{kind}: {problem}", path=path)
    w, h, mode = header(path)
    if w * h > max_pixels():
        raise SlicecliError(f"{kind} header says {w} x {h} px, over the {max_pixels()} px OpenCV decodes "
                            "(a corrupt or hostile header; if the image is real, raise OPENCV_IO_MAX_IMAGE_PIXELS)",
                            path=path)
    if depth and mode not in SIXTEEN_BIT_GREY:
        raise SlicecliError(f"depth map is {mode!r}, not a single-channel 16-bit PNG", path=path)
    if not depth and mode not in EIGHT_BIT_MODES:
        raise SlicecliError(f"{kind} has {mode!r} pixels; panoramas and tiles must be 8-bit (grey, RGB, RGBA)",
                            path=path)
    try:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED if depth else cv2.IMREAD_COLOR)
    except cv2.error as exc:
        msg = str(exc).strip().splitlines()[-1] if str(exc).strip() else "cv2.error"
        raise SlicecliError(f"cannot decode {kind} ({msg[:120]})", path=path) from None
    if img is None:
        raise SlicecliError(f"cannot decode {kind} (corrupt or not an image)", path=path)
    if depth and (img.dtype != np.uint16 or img.ndim != 2):
        raise SlicecliError("depth map is not a single-channel 16-bit PNG", path=path)
    return img

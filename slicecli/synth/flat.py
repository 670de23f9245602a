"""A flat textured world rendered exactly: the simplest scene with known answers.

The ground is the tile itself (an orthophoto of a plane), seen by an equirectangular camera
``cam_h`` metres above pixel ``cam_xy`` with heading ``heading``. There are no buildings, so a
BEV projection of the panorama is exactly the tile around the camera: tests and benchmarks of
the slice-pose estimators use it where the synthetic city's facades would blur the answer.
"""

from __future__ import annotations

import numpy as np


def textured_tile(size: int, seed: int = 0, grain: int = 4, blur: float = 2.0):
    """(size, size, 3) uint8 smooth random colour texture."""
    import cv2

    rng = np.random.default_rng(seed)
    noise = rng.random((max(2, size // grain), max(2, size // grain), 3)).astype(np.float32)
    tile = cv2.resize(noise, (size, size), interpolation=cv2.INTER_CUBIC)
    tile = cv2.GaussianBlur(tile, (0, 0), blur)
    tile = (tile - tile.min()) / (tile.max() - tile.min())
    return (tile * 255).astype(np.uint8)


def render_flat_pano(tile, cam_xy, heading, meters_per_pixel, cam_h=2.5, W=1024, H=512,
                     sky=(235, 206, 135), outside=(128, 128, 128)):
    """(H, W, 3) uint8 panorama of the tile as a flat ground (SPEC section 1 conventions)."""
    import cv2

    u = np.arange(W)
    v = np.arange(H)
    az = np.radians(heading + 360.0 * (u - W / 2) / W)[None, :]
    elev = np.radians(90 - 180 * (v + 0.5) / H)[:, None]
    below = elev < -1e-3
    dist = np.where(below, cam_h / np.tan(np.where(below, -elev, 1.0)), 0.0)
    mx = (cam_xy[0] + dist * np.sin(az) / meters_per_pixel).astype(np.float32)
    my = (cam_xy[1] - dist * np.cos(az) / meters_per_pixel).astype(np.float32)
    pano = cv2.remap(tile, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=outside)
    pano[~np.broadcast_to(below, (H, W))] = sky
    return pano

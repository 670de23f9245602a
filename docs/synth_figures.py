"""Regenerate the preset pictures of docs/synth.md: ``.venv/bin/python docs/synth_figures.py``.

Each picture: the positive aerial tile (camera = red dot, north up) beside the panorama taken
there (north at the centre column), for one preset and difficulty, city 0, seed 0.
"""

from pathlib import Path

import cv2
import numpy as np

from slicecli.synth.config import make_config
from slicecli.synth.pano import render_panorama
from slicecli.synth.raster import render_tile
from slicecli.synth.world import generate_world, sample_cameras
from slicecli.synth.writer import covering_tiles, pano_appearance, tile_grid

OUT = Path(__file__).resolve().parent / "img"
CASES = [("sample", "medium"), ("small", "medium"), ("city", "medium"),
         ("small", "easy"), ("small", "hard")]


def figure(preset, difficulty, k=0):
    conf = make_config(preset, difficulty, {"seed": 0})
    world = generate_world(conf, 0)
    S, mpp = conf.tile_size_px, conf.meters_per_pixel
    half = S * mpp / 2
    centres = tile_grid(conf)
    cam = sample_cameras(world, k + 1, np.random.default_rng(np.random.SeedSequence([0, 0, 5])),
                         half + 0.5, centres[-1] - 0.5)[k]
    i, j = covering_tiles(cam[0], cam[1], centres, half)[0]
    tile = render_tile(world, (centres[i], centres[j]), S, mpp, texture=conf.texture_noise,
                       texture_cell_m=conf.texture_cell_m, shadow_strength=conf.shadow_strength)
    x, y = S / 2 + (cam[0] - centres[i]) / mpp, S / 2 + (cam[1] - centres[j]) / mpp
    tile = cv2.resize(tile, (384, 384), interpolation=cv2.INTER_AREA)
    cv2.circle(tile, (int(round(x * 384 / S)), int(round(y * 384 / S))), 5, (255, 0, 0), -1, cv2.LINE_AA)
    pano = render_panorama(world, cam, width=768, height=384, cam_h=conf.camera_height_m,
                           radius=conf.render_radius_m, look=pano_appearance(conf, 0, k)).rgb
    img = np.concatenate([tile, np.full((384, 8, 3), 255, np.uint8), pano], axis=1)
    path = OUT / f"synth_{preset}_{difficulty}.png"
    cv2.imwrite(str(path), img[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    return path


if __name__ == "__main__":
    OUT.mkdir(exist_ok=True)
    for p, d in CASES:
        print(figure(p, d))

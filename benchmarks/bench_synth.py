"""Rendering speed of the synthetic city: tiles/s and panoramas/s, including encoding.

    .venv/bin/python benchmarks/bench_synth.py [--n 20] [--preset small]

Panoramas: ray casting + ground patches + canopies + JPEG + 16-bit depth PNG, per size. Tiles:
rasterisation + PNG. Single process (the machines are shared), wall-clock.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from slicecli.synth.config import make_config
from slicecli.synth.pano import Appearance, render_panorama
from slicecli.synth.raster import render_tile
from slicecli.synth.world import generate_world, sample_cameras
from slicecli.synth.writer import tile_grid


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=20)
    ap.add_argument("--preset", default="small")
    a = ap.parse_args()
    conf = make_config(a.preset)
    t = time.perf_counter()
    world = generate_world(conf, 0)
    print(f"world ({a.preset}, {conf.world_size_m:.0f} m, {world.n_buildings} buildings, "
          f"{len(world.tree_r)} trees, {len(world.car_quads)} cars): {time.perf_counter() - t:.2f} s")
    half = conf.tile_size_px * conf.meters_per_pixel / 2
    cams = sample_cameras(world, a.n, np.random.default_rng(0), half, conf.world_size_m - half)
    png = [cv2.IMWRITE_PNG_COMPRESSION, conf.png_compression]
    look = Appearance(texture=conf.texture_noise, texture_cell_m=conf.texture_cell_m)

    centres = tile_grid(conf)
    t = time.perf_counter()
    for k in range(a.n):
        img = render_tile(world, (centres[k % len(centres)], centres[(3 * k) % len(centres)]), conf.tile_size_px,
                          conf.meters_per_pixel, texture=conf.texture_noise, texture_cell_m=conf.texture_cell_m)
        cv2.imencode(".png", img, png)
    dt = time.perf_counter() - t
    print(f"tiles {conf.tile_size_px} px + PNG: {a.n / dt:.1f} tiles/s")

    for w, h in ((1024, 512), (2048, 1024)):
        t = time.perf_counter()
        for cam in cams:
            r = render_panorama(world, cam, width=w, height=h, look=look)
            cv2.imencode(".jpg", r.rgb, [cv2.IMWRITE_JPEG_QUALITY, conf.jpeg_quality])
            cv2.imencode(".png", np.round(r.depth * 100).astype(np.uint16), png)
        dt = time.perf_counter() - t
        print(f"panoramas {w}x{h} + depth + JPEG/PNG: {a.n / dt:.2f} panos/s")


if __name__ == "__main__":
    main()

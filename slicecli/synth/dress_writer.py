"""Write a generated city in the DReSS-D layout (``slicecli synth --layout dress-d``), the one
:mod:`slicecli.datasets.dress` reads: the same world and cameras as the VIGOR writer, but per
panorama its own tile centred on the camera with ``tl_pos.txt``, the public 8-bit quarter-size
depth map and the ``split_slice_loc`` files with seeded ``o_rand x_rand y_rand`` draws.

Two deliberate choices: the depth maps carry the public name (``.depthmap.jpg``) but PNG bytes
(lossless: JPEG would blur the 0.2-m steps and the 255 = no-depth marks; OpenCV and PIL decode by
content, so the public reader reads them too); and ``x_rand, y_rand`` are drawn within
``+-min(1, S / 4 / 160)`` so that the shifted camera stays in the central half of a tile of
``S`` px (the public tiles are larger than 640 px; ours are the preset's size).
"""

from __future__ import annotations

import json

import numpy as np

from slicecli.geo import local_to_latlon
from slicecli.synth.config import GENERATOR_VERSION, SynthConfig

SPLIT_DIR = "split_slice_loc"


def write_city_dress(conf: SynthConfig, city_index: int, out, progress=None) -> dict:
    import cv2

    from slicecli.datasets.dress import DEPTH_INVALID, DEPTH_SCALE, DEPTH_UNIT_M, SHIFT_PX
    from slicecli.synth.pano import render_panorama
    from slicecli.synth.raster import render_tile
    from slicecli.synth.world import generate_world
    from slicecli.synth.writer import INCOMPLETE, city_cameras, encode_image, pano_appearance, write_bytes, write_text

    city = conf.cities[city_index]
    world = generate_world(conf, city_index)
    S, mpp = conf.tile_size_px, conf.meters_per_pixel
    lat0, lon0 = conf.origin_lat, conf.origin_lon + city_index * conf.city_lon_step
    # the same cameras as the VIGOR writer, so one world reads the same both ways
    cams, lat, lon, ids = city_cameras(conf, city_index, world)

    city_dir = out / city
    city_dir.mkdir(parents=True, exist_ok=True)
    (city_dir / INCOMPLETE).write_text("an interrupted slicecli synth: rerun the same command to finish\n")
    png = [cv2.IMWRITE_PNG_COMPRESSION, int(conf.png_compression)]
    jpg = [cv2.IMWRITE_JPEG_QUALITY, int(conf.jpeg_quality)]
    names = []
    task = progress.add_task(f"{city}: panoramas + tiles", total=len(cams)) if progress else None
    for k, (cam, flag) in enumerate(zip(cams, ids)):
        name = f"{city},{flag},{lat[k]:.6f},{lon[k]:.6f},{conf.camera_height_m:g},2026.jpg"
        names.append(name)
        r = render_panorama(world, cam, width=conf.pano_width, height=conf.pano_height, cam_h=conf.camera_height_m,
                            radius=conf.render_radius_m, look=pano_appearance(conf, city_index, k))
        write_bytes(city_dir / "panorama" / name, encode_image(".jpg", r.rgb[..., ::-1], jpg))
        # quarter size: depth pixel (u, v) covers panorama columns 4u..4u+3 (the public reader
        # indexes it at pixel / 4); sampled at the block's centre
        o = DEPTH_SCALE // 2
        q = r.depth[o::DEPTH_SCALE, o::DEPTH_SCALE]
        units = np.round(q / DEPTH_UNIT_M)
        d8 = np.where((q > 0) & (units <= DEPTH_INVALID - 1), units, DEPTH_INVALID).astype(np.uint8)
        write_bytes(city_dir / "depth" / "North" / f"{name[:-4]}.depthmap.jpg", encode_image(".png", d8, png))
        tdir = city_dir / "sat_img" / flag
        img = render_tile(world, (cam[0], cam[1]), S, mpp, texture=conf.texture_noise,
                          texture_cell_m=conf.texture_cell_m, shadow_strength=conf.shadow_strength)
        write_bytes(tdir / "satellite.jpg", encode_image(".jpg", img[..., ::-1], jpg))
        # corners: pixel i's centre is cam + (i - S/2) mpp, so the top-left corner is half a
        # pixel before pixel 0's centre (the public Geo2Ispace's -0.5)
        x_tl, y_tl = cam[0] - (S / 2 + 0.5) * mpp, cam[1] - (S / 2 + 0.5) * mpp
        tl_lat, tl_lon = local_to_latlon(x_tl, -y_tl, lat0, lon0)
        br_lat, br_lon = local_to_latlon(x_tl + S * mpp, -(y_tl + S * mpp), lat0, lon0)
        write_text(tdir / "tl_pos.txt", f"{float(tl_lon)!r} {float(tl_lat)!r}\n{float(br_lon)!r} {float(br_lat)!r}\n")
        if progress:
            progress.advance(task)

    # splits: the public files and their seeded U(-1, 1)-style draws
    drng = np.random.default_rng(np.random.SeedSequence([int(conf.seed), city_index, 23]))
    a = min(1.0, S / 4.0 / SHIFT_PX)
    o_rand = drng.uniform(-1, 1, len(names))
    xy_rand = drng.uniform(-a, a, (len(names), 2))
    lines = [f"{n} {o!r} {x!r} {y!r}" for n, o, (x, y) in zip(names, o_rand.tolist(), xy_rand.tolist())]
    perm = np.random.default_rng(np.random.SeedSequence([int(conf.seed), city_index, 17])).permutation(len(lines))
    test = np.zeros(len(lines), bool)
    test[perm[:int(round(len(lines) * conf.test_fraction))]] = True
    sdir = out / SPLIT_DIR / city
    write_text(sdir / "same_area_balanced_train.txt", "\n".join(l for l, t in zip(lines, test) if not t) + "\n")
    write_text(sdir / "same_area_balanced_test.txt", "\n".join(l for l, t in zip(lines, test) if t) + "\n")
    write_text(sdir / "pano_label_balanced.txt", "\n".join(lines) + "\n")

    n_train_cities = (len(conf.cities) + 1) // 2
    meta = {"generator": GENERATOR_VERSION, "layout": "dress-d", "city": city, "seed": int(conf.seed),
            "city_index": city_index, "cross_area_role": "train" if city_index < n_train_cities else "test",
            "meters_per_pixel": float(mpp), "tile_size": int(S), "n_panoramas": len(lines),
            "pano_size": [int(conf.pano_width), int(conf.pano_height)], "heading_deg": 0.0,
            "camera_height_m": float(conf.camera_height_m), "world_origin_lat": float(lat0),
            "world_origin_lon": float(lon0),
            "depth": {"format": "dress-d 8-bit quarter size (PNG bytes)", "unit_m": DEPTH_UNIT_M,
                      "invalid": DEPTH_INVALID, "scale": DEPTH_SCALE},
            "parameters": conf.to_dict()}
    write_text(city_dir / "meta.json", json.dumps(meta, indent=2, sort_keys=True) + "\n")
    (city_dir / INCOMPLETE).unlink()
    return {"city": city, "panoramas": len(lines), "test": int(test.sum())}

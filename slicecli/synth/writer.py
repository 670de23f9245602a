"""Write a generated city in the real VIGOR layout (SPEC 5.1), plus depth, meta.json and poses.csv.

::

    <root>/<City>/satellite/satellite_<lat>_<lon>.png   tile centre lat/lon, S x S, RGB
    <root>/<City>/panorama/<panoid>,<lat>,<lon>,.jpg    W x H, north-aligned
    <root>/<City>/depth/<panoid>.png                    uint16, range along the ray in cm, 0 = sky
    <root>/<City>/meta.json                             m/px, sizes, origin, version, parameters
    <root>/<City>/poses.csv                             the generator's truth per panorama
    <root>/splits/<City>/satellite_list.txt
    <root>/splits/<City>/same_area_balanced_{train,test}.txt
    <root>/splits/<City>/pano_label_balanced.txt        all panoramas (the cross-area split)

Geography: world point ``(x east, y south)`` m maps to lat/lon with
:func:`slicecli.geo.local_to_latlon` around the city origin (the world's north-west corner).
Panorama names carry 6 decimals like VIGOR's; the camera is placed exactly at the rounded lat/lon,
so the name is the truth. Every file is written atomically and bytes depend only on the config.
"""

from __future__ import annotations

import csv
import io
import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from slicecli.atomic import atomic_path
from slicecli.errors import SlicecliError
from slicecli.geo import latlon_to_local, local_to_latlon
from slicecli.synth.config import GENERATOR_VERSION, SynthConfig
from slicecli.synth.pano import Appearance, render_panorama
from slicecli.synth.raster import render_tile
from slicecli.synth.world import generate_world, sample_cameras

DEPTH_UNIT_M = 0.01  # depth PNG: 1 unit = 1 cm, so uint16 covers 655 m (> the render radius)
_UMASK = os.umask(0)
os.umask(_UMASK)
_ID_ALPHABET = np.array(list("ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789-_"))


def tile_grid(conf: SynthConfig) -> np.ndarray:
    """(n,) tile-centre coordinates (m) along either axis: half a tile apart, inside the world."""
    half = conf.tile_size_px * conf.meters_per_pixel / 2.0
    n = int(np.floor(conf.world_size_m / half)) - 1
    return half * (np.arange(n) + 1.0)


def covering_tiles(x: float, y: float, centres: np.ndarray, half: float):
    """The 4 tiles (col i, row j) holding world point (x, y): the positive first (central quarter),
    then the 3 semi-positives, nearest centre first."""
    def pair(v):
        i = int(np.clip(np.round(v / half) - 1, 0, len(centres) - 1))
        o = i + 1 if v >= centres[i] else i - 1
        if o < 0 or o >= len(centres):
            o = 2 * i - o
        return i, o

    (i, io), (j, jo) = pair(x), pair(y)
    semis = [(io, j), (i, jo), (io, jo)]
    semis.sort(key=lambda t: (centres[t[0]] - x) ** 2 + (centres[t[1]] - y) ** 2)
    return [(i, j)] + semis


def _fmt(v: float) -> str:
    return repr(round(float(v), 4))


def encode_image(ext: str, img: np.ndarray, params) -> bytes:
    """(H, W[, 3]) uint8 image (BGR) -> the bytes of its ``ext`` (".jpg", ".png") encoding."""
    ok, buf = cv2.imencode(ext, img, params)
    if not ok:  # pragma: no cover - cv2 failure, not user input
        raise RuntimeError(f"cv2 could not encode {ext}")
    return buf.tobytes()


def write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` atomically (a reader never sees half a file), with the umask's mode."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
        # mkstemp makes 0600 files; a dataset is meant to be shared like any other output.
        os.chmod(tmp, 0o666 & ~_UMASK)


def write_text(path: Path, text: str) -> None:
    """:func:`write_bytes` of ``text`` in UTF-8."""
    write_bytes(path, text.encode("utf-8"))


def pano_appearance(conf: SynthConfig, city_index: int, k: int) -> Appearance:
    """The ground capture's look for panorama ``k``: light, gamma and colour drawn per panorama."""
    prng = np.random.default_rng(np.random.SeedSequence([int(conf.seed), city_index, 11, k]))
    common = prng.uniform(-1, 1)
    gain = 1.0 + conf.light_change * common + conf.color_shift * prng.normal(0, 1, 3)
    return Appearance(gain=tuple(np.clip(gain, 0.4, 1.8).tolist()),
                      gamma=float(1.0 + conf.light_change * prng.uniform(-1, 1)),
                      season=conf.season, texture=conf.texture_noise, texture_cell_m=conf.texture_cell_m,
                      shadow_strength=conf.shadow_strength)


INCOMPLETE = ".synth-incomplete"  # in a city folder while it is being written


def _split_dir(out: Path, city: str, layout: str) -> Path:
    return out / ("split_slice_loc" if layout == "dress-d" else "splits") / city


def city_state(conf: SynthConfig, out: Path, city: str, layout: str = "vigor") -> str:
    """``absent``, ``done`` (complete, written with this very config: ``meta.json`` is the last
    file a city gets), ``partial`` (an interrupted synth left it: its marker is still there),
    or ``other`` (another dataset or another config)."""
    d, s = out / city, _split_dir(out, city, layout)
    if not any(p.exists() and any(p.iterdir()) for p in (d, s)):
        return "absent"
    if (d / INCOMPLETE).exists():
        return "partial"
    try:
        meta = json.loads((d / "meta.json").read_text())
    except (OSError, ValueError):
        return "other"
    same = (meta.get("parameters") == conf.to_dict() and meta.get("generator") == GENERATOR_VERSION
            and meta.get("layout", "vigor") == layout)
    return "done" if same and meta.get("city") == city else "other"


def prepare_out(conf: SynthConfig, out: Path, overwrite: bool, layout: str = "vigor") -> list:
    """The indices of the cities to write. A city already complete with this config is kept
    (so the same command after an interruption finishes the job); one an interrupted synth left
    half-written is removed and redone; another dataset's or config's city is refused unless
    ``overwrite`` (then removed)."""
    todo = []
    for i, city in enumerate(conf.cities):
        state = city_state(conf, out, city, layout)
        if state == "done" and not overwrite:
            continue
        if state == "other" and not overwrite:
            d = out / city if (out / city).exists() else _split_dir(out, city, layout)
            raise SlicecliError("output already holds this city (another dataset or other settings); pass "
                                "--overwrite to replace it", path=d)
        for d in (out / city, _split_dir(out, city, layout)):
            if d.exists():
                shutil.rmtree(d)
        todo.append(i)
    return todo


def city_cameras(conf: SynthConfig, city_index: int, world):
    """The city's cameras, as both layouts' writers place them: ``(cams (k, 2) world m, lat (k,),
    lon (k,), ids)``. On roads, inside the area where all four covering tiles exist; lat/lon
    rounded to the 6 decimals of the names, and the cameras moved to exactly what the names say."""
    half = conf.tile_size_px * conf.meters_per_pixel / 2.0
    lat0, lon0 = conf.origin_lat, conf.origin_lon + city_index * conf.city_lon_step
    rng = np.random.default_rng(np.random.SeedSequence([int(conf.seed), city_index, 5]))
    cams = sample_cameras(world, conf.panos_per_city, rng, half + 0.5, tile_grid(conf)[-1] - 0.5)
    lat, lon = local_to_latlon(cams[:, 0], -cams[:, 1], lat0, lon0)
    lat, lon = np.round(lat, 6), np.round(lon, 6)
    east, north = latlon_to_local(lat, lon, lat0, lon0)
    ids = ["".join(rng.choice(_ID_ALPHABET, 22)) for _ in range(len(cams))]
    return np.stack([east, -north], 1), lat, lon, ids


def write_city(conf: SynthConfig, city_index: int, out: Path, progress=None) -> dict:
    """Generate, render and write city ``conf.cities[city_index]``; returns a summary dict."""
    city = conf.cities[city_index]
    world = generate_world(conf, city_index)
    S, mpp = conf.tile_size_px, conf.meters_per_pixel
    half = S * mpp / 2.0
    lat0, lon0 = conf.origin_lat, conf.origin_lon + city_index * conf.city_lon_step
    centres = tile_grid(conf)
    n = len(centres)
    png = [cv2.IMWRITE_PNG_COMPRESSION, int(conf.png_compression)]

    # Tile names from the tile-centre lat/lon (repr: the shortest exact float, like VIGOR's).
    tile_names = np.empty((n, n), dtype=object)  # [row j, col i]
    for j, cy in enumerate(centres):
        for i, cx in enumerate(centres):
            lat, lon = local_to_latlon(cx, -cy, lat0, lon0)
            tile_names[j, i] = f"satellite_{float(lat)!r}_{float(lon)!r}.png"

    cams, lat, lon, ids = city_cameras(conf, city_index, world)

    city_dir = out / city
    city_dir.mkdir(parents=True, exist_ok=True)
    (city_dir / INCOMPLETE).write_text("an interrupted slicecli synth: rerun the same command to finish\n")
    task = progress.add_task(f"{city}: tiles", total=n * n) if progress else None
    for j in range(n):
        for i in range(n):
            img = render_tile(world, (centres[i], centres[j]), S, mpp, texture=conf.texture_noise,
                              texture_cell_m=conf.texture_cell_m, shadow_strength=conf.shadow_strength)
            write_bytes(city_dir / "satellite" / tile_names[j, i], encode_image(".png", img[..., ::-1], png))
            if progress:
                progress.advance(task)

    lines, poses = [], []
    task = progress.add_task(f"{city}: panoramas", total=len(cams)) if progress else None
    jpg = [cv2.IMWRITE_JPEG_QUALITY, int(conf.jpeg_quality)]
    for k, (cam, pid) in enumerate(zip(cams, ids)):
        look = pano_appearance(conf, city_index, k)
        r = render_panorama(world, cam, width=conf.pano_width, height=conf.pano_height,
                            cam_h=conf.camera_height_m, radius=conf.render_radius_m, look=look)
        pano = f"{pid},{lat[k]:.6f},{lon[k]:.6f},.jpg"
        write_bytes(city_dir / "panorama" / pano, encode_image(".jpg", r.rgb[..., ::-1], jpg))
        dcm = np.where(r.depth > 0, np.clip(np.round(r.depth / DEPTH_UNIT_M), 1, 65535), 0)
        write_bytes(city_dir / "depth" / f"{pid}.png", encode_image(".png", dcm.astype(np.uint16), png))

        groups, truth = [], None
        for (i, j) in covering_tiles(cam[0], cam[1], centres, half):
            gx = S / 2 + (cam[0] - centres[i]) / mpp
            gy = S / 2 + (cam[1] - centres[j]) / mpp
            truth = truth or (tile_names[j, i], gx, gy)
            groups.append(f"{tile_names[j, i]} {_fmt(gy - S / 2)} {_fmt(S / 2 - gx)}")
        lines.append(pano + " " + " ".join(groups))
        poses.append([pid, pano, f"{cam[0]:.4f}", f"{-cam[1]:.4f}", conf.camera_height_m, 0.0,
                      f"{lat[k]:.6f}", f"{lon[k]:.6f}", truth[0], f"{truth[1]:.4f}", f"{truth[2]:.4f}"])
        if progress:
            progress.advance(task)

    # Splits: VIGOR's file names; a seeded same-area partition of this city's panoramas.
    split_dir = out / "splits" / city
    perm = np.random.default_rng(np.random.SeedSequence([int(conf.seed), city_index, 17])).permutation(len(lines))
    n_test = int(round(len(lines) * conf.test_fraction))
    test = np.zeros(len(lines), bool)
    test[perm[:n_test]] = True
    write_text(split_dir / "satellite_list.txt", "\n".join(tile_names.ravel().tolist()) + "\n")
    write_text(split_dir / "same_area_balanced_train.txt",
                "\n".join(l for l, t in zip(lines, test) if not t) + "\n")
    write_text(split_dir / "same_area_balanced_test.txt",
                "\n".join(l for l, t in zip(lines, test) if t) + "\n")
    write_text(split_dir / "pano_label_balanced.txt", "\n".join(lines) + "\n")

    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(["panoid", "pano", "east_m", "north_m", "height_m", "heading_deg", "lat", "lon",
                 "positive", "gt_x", "gt_y"])
    wr.writerows(poses)
    write_text(city_dir / "poses.csv", buf.getvalue())

    n_train_cities = (len(conf.cities) + 1) // 2
    meta = {
        "generator": GENERATOR_VERSION,
        "city": city,
        "preset": conf.preset,
        "difficulty": conf.difficulty,
        "seed": int(conf.seed),
        "city_index": city_index,
        "cross_area_role": "train" if city_index < n_train_cities else "test",
        "meters_per_pixel": float(mpp),
        "tile_size": int(S),
        "tile_spacing_px": int(S // 2),
        "n_tiles": int(n * n),
        "n_panoramas": len(lines),
        "pano_size": [int(conf.pano_width), int(conf.pano_height)],
        "heading_deg": 0.0,
        "camera_height_m": float(conf.camera_height_m),
        "world_origin_lat": float(lat0),
        "world_origin_lon": float(lon0),
        "world_origin": "north-west corner of the world; x east, y south in metres; lat/lon by "
                        "slicecli.geo.local_to_latlon (local equirectangular)",
        "world_size_m": float(conf.world_size_m),
        "depth": {"dir": "depth", "format": "png16", "unit_m": DEPTH_UNIT_M, "invalid": 0,
                  "quantity": "range along the viewing ray from the camera centre, metres = value * unit_m; 0 = sky / nothing within render_radius_m"},
        "sun_aerial_deg": [round(v, 6) for v in world.sun_aerial],
        "sun_ground_deg": [round(v, 6) for v in world.sun_ground],
        "style": world.style,
        "parameters": conf.to_dict(),
    }
    write_text(city_dir / "meta.json", json.dumps(meta, indent=2, sort_keys=True) + "\n")
    (city_dir / INCOMPLETE).unlink()
    return {"city": city, "tiles": int(n * n), "panoramas": len(lines), "train": int((~test).sum()),
            "test": int(test.sum())}

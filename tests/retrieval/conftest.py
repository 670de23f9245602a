"""A tiny VIGOR-layout dataset (random images) for retrieval tests; built in a few ms."""
import json

import numpy as np
import pytest


@pytest.fixture
def one_torch_thread():
    """torch on one thread for the test (the learned-encoder tests compare exact values)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def make_tiny_vigor(root, *, side=4, n_queries=6, tile=64, mpp=1.0, seed=0, city="Tiny"):
    """``side x side`` tiles spaced half a tile apart, ``n_queries`` panoramas each at the centre
    of a tile (positive) with three neighbours as semi-positives. Returns a dict of facts."""
    import cv2

    rng = np.random.default_rng(seed)
    cdir = root / city
    (cdir / "satellite").mkdir(parents=True)
    (cdir / "panorama").mkdir()
    (root / "splits" / city).mkdir(parents=True)
    (cdir / "meta.json").write_text(json.dumps({"meters_per_pixel": mpp, "tile_size": tile,
                                                "camera_height_m": 2.5, "heading_deg": 0.0}))
    lat0, lon0 = 40.0, -75.0
    step = tile * mpp / 2 / 111195.0  # ~half a tile in degrees
    names, grid = [], {}
    for i in range(side):
        for j in range(side):
            lat, lon = float(lat0 - i * step), float(lon0 + j * step / np.cos(np.radians(lat0)))
            n = f"satellite_{lat!r}_{lon!r}.png"
            cv2.imwrite(str(cdir / "satellite" / n), rng.integers(0, 255, (tile, tile, 3), dtype=np.uint8))
            names.append(n)
            grid[i, j] = (n, lat, lon)
    (root / "splits" / city / "satellite_list.txt").write_text("\r\n".join(names))
    lines, queries = [], []
    cells = [(i, j) for i in range(side - 1) for j in range(side - 1)]
    for q in range(n_queries):
        i, j = cells[q % len(cells)]
        n, lat, lon = grid[i, j]
        pid = f"q{q:03d}"
        pano = f"{pid},{lat:.6f},{lon:.6f},.jpg"
        cv2.imwrite(str(cdir / "panorama" / pano), rng.integers(0, 255, (32, 64, 3), dtype=np.uint8))
        semis = [grid[i, j + 1][0], grid[i + 1, j][0], grid[i + 1, j + 1][0]]
        h = tile / 2
        lines.append(" ".join([pano, n, "0", "0", semis[0], "0", str(h), semis[1], str(-h), "0",
                               semis[2], str(-h), str(h)]))
        queries.append({"id": pid, "positive": n, "semi": semis, "lat": lat, "lon": lon})
    (root / "splits" / city / "same_area_balanced_test.txt").write_text("\n".join(lines) + "\n")
    return {"root": root, "city": city, "tiles": names, "queries": queries}


@pytest.fixture
def tiny_vigor(tmp_path):
    return make_tiny_vigor(tmp_path / "data")

"""Stage: show — one query's localization as a figure (paper Figs. 9 and 12 style).

Top: the panorama's slices as the estimator saw them (after the orientation noise), framed
green for inliers and red for outliers. Bottom: the tile with each slice's scene point and ray
(from the estimated camera along the slice's azimuth), the estimate, the single-shot
baseline and the truth.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError


def _read(path, kind):
    import pandas as pd

    from slicecli.formats import read_text_table

    read_text_table(path, kind=kind)
    return pd.read_csv(path, dtype={"query_id": str, "ref_id": str}, keep_default_na=False)


def main(conf, loc, query, out, ref=None) -> Path:
    """Draw query ``query`` (and ``ref``, default its first row) of LOC.csv into ``out`` (PNG)."""
    import cv2
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from slicecli.localize.conf import ImageLocalizeConf, output_paths, rotation_for
    from slicecli.images import read_image
    from slicecli.slicing import make_slices, roll_panorama

    paths = output_paths(loc)
    for k in ("meta", "poses"):
        if not paths[k].exists():
            raise SlicecliError(f"needs {paths[k].name} next to it (written by localize on images)", path=loc)
    meta = json.loads(paths["meta"].read_text())
    df = _read(loc, "localization CSV")
    rows = df[df.query_id == query]
    if ref is not None:
        rows = rows[rows.ref_id == ref]
    if rows.empty:
        raise SlicecliError(f"query {query}" + (f" with ref {ref}" if ref else "") + " is not in the file", path=loc)
    row = rows.iloc[0]
    poses = _read(paths["poses"], "slice-pose CSV")
    poses = poses[(poses.query_id == query) & (poses.ref_id == row.ref_id)].sort_values("slice")
    side = _read(paths["slices"], "slice CSV") if paths["slices"].exists() else None
    inl = np.zeros(len(poses), bool)
    for k in str(row.inliers).split(";"):
        if k != "":
            inl[int(k)] = True
    single = None
    if paths["single"].exists():
        s = _read(paths["single"], "single-shot CSV")
        s = s[(s.query_id == query) & (s.ref_id == row.ref_id)]
        single = s.iloc[0] if len(s) else None

    settings = ImageLocalizeConf.from_dict(meta["settings"])
    root, city = Path(meta["root"]), meta["city"]
    from slicecli.datasets import get_layout, read_split

    sp = read_split(root, city, meta["split"], check_images=False, layout=meta.get("layout"))
    tile = read_image(get_layout(sp.info.layout).tile_path(sp.info, row.ref_id), "tile")
    q = next((qq for qq in sp.queries if qq.query_id == query), None)
    if tile is None or q is None:
        raise SlicecliError(f"cannot find the tile or panorama of query {query} under {root / city}")
    from slicecli.datasets import evaluated_tile

    tile = evaluated_tile(tile, q.tile_shift)  # the poses live in the tile the estimator saw
    pano = read_image(q.pano_path, "panorama")
    pano, _ = roll_panorama(pano, rotation_for(query, settings, q.o_rand))
    sc = settings.slicing
    from dataclasses import replace

    slices = make_slices(pano, replace(sc, size=160))
    n = len(poses)

    fig = plt.figure(figsize=(max(8, n * 0.9), 9.5))
    gs = fig.add_gridspec(2, n, height_ratios=[1, n / 1.6])
    for k in range(n):
        ax = fig.add_subplot(gs[0, k])
        ax.imshow(cv2.cvtColor(slices[k], cv2.COLOR_BGR2RGB))
        ax.set_xticks([]), ax.set_yticks([])
        for sp_ in ax.spines.values():
            sp_.set_color("tab:green" if inl[k] else "tab:red")
            sp_.set_linewidth(3)
        th = (side[(side.query_id == query) & (side.ref_id == row.ref_id) & (side.slice == k)]
              if side is not None else None)
        ax.set_title(f"{k}" + (f"\n{float(th.theta.iloc[0]):.0f}°" if th is not None and len(th) else ""), fontsize=8)
    ax = fig.add_subplot(gs[1, :])
    ax.imshow(cv2.cvtColor(tile, cv2.COLOR_BGR2RGB))
    cx, cy = float(row.x), float(row.y)
    hd = float(row.heading)
    S = tile.shape[0]
    for k, (_, p) in enumerate(poses.iterrows()):
        a = math.radians(hd + 360.0 * k / n)
        L = max(math.hypot(p.x - cx, p.y - cy), 0.15 * S)
        col = "tab:green" if inl[k] else "tab:red"
        ax.plot([cx, cx + L * math.sin(a)], [cy, cy - L * math.cos(a)], color=col, lw=1, alpha=0.7)
        ax.plot(p.x, p.y, "o" if inl[k] else "x", color=col, ms=6, mew=2)
        ax.annotate(str(k), (p.x, p.y), color="white", fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.plot(cx, cy, "*", color="tab:blue", ms=16, mec="white", label=f"Slice-Loc ({float(row.loc_err_m):.1f} m)")
    if "gt_x" in row:
        ax.plot(float(row.gt_x), float(row.gt_y), "*", color="gold", ms=16, mec="black", label="truth")
    if single is not None:
        ax.plot(float(single.x), float(single.y), "^", color="magenta", ms=10, mec="white",
                label=f"single-shot ({float(single.loc_err_m):.1f} m, score {float(single.score):.2f})")
    ax.set_xlim(-0.5, S - 0.5)
    ax.set_ylim(S - 0.5, -0.5)
    acc = str(row.accepted).lower() == "true"
    ax.set_title(f"{query} vs {row.ref_id}\nlg NFA {float(row.lg_nfa):.2f} -> {'accepted' if acc else 'rejected'}, "
                 f"{int(row.n_inliers)}/{n} inliers, heading error {float(row.ori_err_deg):.1f}°", fontsize=10)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    out = Path(out)
    from slicecli.atomic import atomic_path

    with atomic_path(out, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return out

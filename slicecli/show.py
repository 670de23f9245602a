"""Stage: show — one query's localization as a figure (paper Figs. 9 and 12 style).

Top: the panorama's slices as the estimator saw them (after the orientation noise), framed
green for inliers and red for outliers. Bottom: the tile with each slice's scene point and ray
(from the estimated camera along the slice's azimuth), the estimate, the single-shot
baseline and the truth.

:func:`main` draws one pair of a LOC.csv; the pieces are public for drawing many (the HTML
report's gallery): :func:`pair_rows` (a pair's rows of LOC.csv and its sidecars, as a
:class:`ShowPair`), :func:`open_scene` (the dataset of a LOC.meta.json, opened once) and
:func:`draw` (one figure to a file).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError


def _read(path, kind):
    import pandas as pd

    from slicecli.formats import read_text_table

    read_text_table(path, kind=kind)
    return pd.read_csv(path, dtype={"query_id": str, "ref_id": str}, keep_default_na=False)


@dataclass
class ShowPair:
    """What one figure draws of a (query, ref) pair: ``row`` its LOC.csv row (query_id, ref_id,
    x, y in tile px, heading in deg, lg_nfa, n_inliers, inliers, accepted, loc_err_m, ori_err_deg,
    gt_x, gt_y optional), ``poses`` its LOC.poses.csv rows sorted by slice (x, y in tile px),
    ``side`` its LOC.slices.csv rows (theta, deg) or None, ``single`` its LOC.single.csv row or
    None."""

    row: object
    poses: object
    side: object = None
    single: object = None


@dataclass
class Scene:
    """The dataset a localization ran on (from LOC.meta.json): its settings, where its tiles are
    and its queries by id."""

    settings: object
    info: object  # the split's CityInfo
    queries: dict
    where: str

    def tile_path(self, ref_id) -> Path:
        """The file of tile ``ref_id`` (the layout's own place for it)."""
        from slicecli.datasets import get_layout

        return get_layout(self.info.layout).tile_path(self.info, ref_id)


def pair_rows(loc, query, ref=None) -> ShowPair:
    """The :class:`ShowPair` of ``query`` (and ``ref``, default its first row) in LOC.csv ``loc``."""
    from slicecli.localize.conf import output_paths

    paths = output_paths(loc)
    if not paths["poses"].exists():
        raise SlicecliError(f"needs {paths['poses'].name} next to it (written by localize on images)", path=loc)
    df = _read(loc, "localization CSV")
    rows = df[df.query_id == query]
    if ref is not None:
        rows = rows[rows.ref_id == ref]
    if rows.empty:
        raise SlicecliError(f"query {query}" + (f" with ref {ref}" if ref else "") + " is not in the file", path=loc)
    row = rows.iloc[0]
    poses = _read(paths["poses"], "slice-pose CSV")
    poses = poses[(poses.query_id == query) & (poses.ref_id == row.ref_id)].sort_values("slice")
    side = None
    if paths["slices"].exists():
        side = _read(paths["slices"], "slice CSV")
        side = side[(side.query_id == query) & (side.ref_id == row.ref_id)]
    single = None
    if paths["single"].exists():
        s = _read(paths["single"], "single-shot CSV")
        s = s[(s.query_id == query) & (s.ref_id == row.ref_id)]
        single = s.iloc[0] if len(s) else None
    return ShowPair(row, poses, side, single)


def open_scene(meta: dict) -> Scene:
    """The :class:`Scene` of a LOC.meta.json's content (``root``, ``city``, ``split``, ``settings``)."""
    from slicecli.datasets import read_split
    from slicecli.localize.conf import ImageLocalizeConf

    if not meta.get("root") or not meta.get("city") or "settings" not in meta:
        raise SlicecliError("LOC.meta.json names no dataset (root, city, settings): localize on images writes them")
    root, city = Path(meta["root"]), meta["city"]
    sp = read_split(root, city, meta["split"], check_images=False, layout=meta.get("layout"))
    return Scene(ImageLocalizeConf.from_dict(meta["settings"]), sp.info, {q.query_id: q for q in sp.queries},
                 str(root / city))


def figure(scene: Scene, pair: ShowPair):
    """The matplotlib Figure (Agg canvas, no pyplot state) of ``pair`` in ``scene``."""
    import cv2
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from slicecli.datasets import evaluated_tile
    from slicecli.images import read_image
    from slicecli.localize.conf import rotation_for
    from slicecli.slicing import make_slices, roll_panorama

    row, poses, side, single = pair.row, pair.poses, pair.side, pair.single
    query = row.query_id
    q = scene.queries.get(query)
    tile = read_image(scene.tile_path(row.ref_id), "tile")
    if tile is None or q is None:
        raise SlicecliError(f"cannot find the tile or panorama of query {query} under {scene.where}")
    tile = evaluated_tile(tile, q.tile_shift)  # the poses live in the tile the estimator saw
    pano = read_image(q.pano_path, "panorama")
    pano, _ = roll_panorama(pano, rotation_for(query, scene.settings, q.o_rand))
    from dataclasses import replace

    slices = make_slices(pano, replace(scene.settings.slicing, size=160))
    n = len(poses)
    inl = np.zeros(n, bool)
    for k in str(row.inliers).split(";"):
        if k != "":
            inl[int(k)] = True

    fig = Figure(figsize=(max(8, n * 0.9), 9.5))
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(2, 1, height_ratios=[1, n / 1.6])
    # the slices as one strip image (one axes, not n: a figure draws several times faster),
    # each framed green (inlier) or red (outlier), its index and theta above it
    ax = fig.add_subplot(gs[0, 0])
    ax.imshow(_strip(slices, inl))
    ax.set_axis_off()
    w = slices[0].shape[1] + 2 * STRIP_FRAME + STRIP_GAP
    for k in range(n):
        th = side[side.slice.astype(int) == k] if side is not None else None
        ax.text(k * w + w / 2, -4, f"{k}" + (f"\n{float(th.theta.iloc[0]):.0f}°" if th is not None and len(th) else ""),
                ha="center", va="bottom", fontsize=8)
    ax = fig.add_subplot(gs[1, 0])
    ax.imshow(cv2.cvtColor(tile, cv2.COLOR_BGR2RGB))
    cx, cy = float(row.x), float(row.y)
    hd = float(row.heading)
    S = tile.shape[0]
    for k, (_, p) in enumerate(poses.iterrows()):
        a = math.radians(hd + 360.0 * k / n)
        px, py = float(p.x), float(p.y)
        L = max(math.hypot(px - cx, py - cy), 0.15 * S)
        col = "tab:green" if inl[k] else "tab:red"
        ax.plot([cx, cx + L * math.sin(a)], [cy, cy - L * math.cos(a)], color=col, lw=1, alpha=0.7)
        ax.plot(px, py, "o" if inl[k] else "x", color=col, ms=6, mew=2)
        ax.annotate(str(k), (px, py), color="white", fontsize=7, xytext=(3, 3), textcoords="offset points")
    # without a known camera (locate without --camera) there is no truth to mark and no error to
    # quote: the LOC.csv's truth cells are empty or NaN, and its heading "truth" is the prior
    truth = known_truth(row)
    ax.plot(cx, cy, "*", color="tab:blue", ms=16, mec="white",
            label=f"Slice-Loc ({float(row.loc_err_m):.1f} m)" if truth else "Slice-Loc")
    if truth:
        ax.plot(float(row.gt_x), float(row.gt_y), "*", color="gold", ms=16, mec="black", label="truth")
    if single is not None:
        err = f"{float(single.loc_err_m):.1f} m, " if truth else ""
        ax.plot(float(single.x), float(single.y), "^", color="magenta", ms=10, mec="white",
                label=f"single-shot ({err}score {float(single.score):.2f})")
    ax.set_xlim(-0.5, S - 0.5)
    ax.set_ylim(S - 0.5, -0.5)
    acc = str(row.accepted).lower() == "true"
    ax.set_title(f"{query} vs {row.ref_id}\nlg NFA {float(row.lg_nfa):.2f} -> {'accepted' if acc else 'rejected'}, "
                 f"{int(float(row.n_inliers))}/{n} inliers"
                 + (f", heading error {float(row.ori_err_deg):.1f}°" if truth else ""), fontsize=10)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    return fig


def known_truth(row) -> bool:
    """Whether a LOC.csv row carries the camera's truth: finite ``gt_x``, ``gt_y`` and
    ``loc_err_m`` (absent, empty or NaN when the camera is unknown)."""
    def finite(key):
        try:
            return math.isfinite(float(row[key]))
        except (KeyError, TypeError, ValueError):
            return False

    return all(finite(k) for k in ("gt_x", "gt_y", "loc_err_m"))


STRIP_FRAME = 6  # px of each slice's inlier / outlier frame in the strip
STRIP_GAP = 12  # px between two framed slices


def _strip(slices, inl):
    """(H + 2F, n (W + 2F + G), 3) uint8 RGB: the (H, W, 3) BGR ``slices`` side by side on white,
    each framed green where ``inl`` (bool (n,)) is true, red elsewhere (F, G: :data:`STRIP_FRAME`,
    :data:`STRIP_GAP`)."""
    import cv2

    h, w = slices[0].shape[:2]
    F, G = STRIP_FRAME, STRIP_GAP
    out = np.full((h + 2 * F, len(slices) * (w + 2 * F + G), 3), 255, np.uint8)
    for k, s in enumerate(slices):
        x = k * (w + 2 * F + G) + G // 2
        out[:, x:x + w + 2 * F] = (44, 160, 44) if inl[k] else (214, 39, 40)  # matplotlib's tab:green / tab:red
        out[F:F + h, x + F:x + F + w] = cv2.cvtColor(s, cv2.COLOR_BGR2RGB)
    return out


def draw(scene: Scene, pair: ShowPair, out, dpi: float = 110, fmt: str = "png") -> Path:
    """Draw ``pair`` into the image file ``out`` (``fmt``: png or jpg; written atomically)."""
    from slicecli.atomic import atomic_path

    fig = figure(scene, pair)
    out = Path(out)
    with atomic_path(out, suffix="." + fmt) as tmp:
        fig.savefig(tmp, dpi=dpi, format=fmt, **({"pil_kwargs": {"quality": 80}} if fmt == "jpg" else {}))
    return out


def main(conf, loc, query, out, ref=None) -> Path:
    """Draw query ``query`` (and ``ref``, default its first row) of LOC.csv into ``out`` (PNG)."""
    from slicecli.localize.conf import output_paths

    meta_p = output_paths(loc)["meta"]
    if not meta_p.exists():
        raise SlicecliError(f"needs {meta_p.name} next to it (written by localize on images)", path=loc)
    pair = pair_rows(loc, query, ref)
    return draw(open_scene(json.loads(meta_p.read_text())), pair, out)

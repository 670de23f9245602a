"""Top-down rasterisation of the vector world: aerial tiles and the panorama's ground patches.

One function, :func:`render_topdown`, draws any axis-aligned window of the world at any scale from
only the objects whose bounding boxes reach it, so a 640 px tile touches a few hundred polygons and
memory never depends on the city size. The aerial capture draws everything seen from above (roofs,
canopies, cars, shadows of the aerial sun); the ground capture draws only the ground surface with
the ground sun's shadows, because the panorama renders buildings, trees and cars in 3-D itself.
Both share the base colours and the world-anchored texture, so the road a panorama sees is the road
in the tile.
"""

from __future__ import annotations

import cv2
import numpy as np

from slicecli.synth import world as W

_SHIFT = 4  # cv2 sub-pixel bits: polygon vertices are placed to 1/16 px


def _bbox_of_quads(q):
    return np.concatenate([q.min(axis=1), q.max(axis=1)], axis=1) if len(q) else np.zeros((0, 4))


def _cached(world, name, fn):
    cache = world.__dict__.setdefault("_cache", {})
    if name not in cache:
        cache[name] = fn()
    return cache[name]


def _select(bbox, x0, y0, x1, y1, pad=0.0):
    """Indices of boxes (N, 4) = xmin, ymin, xmax, ymax overlapping [x0, x1] x [y0, y1] + pad."""
    return np.nonzero((bbox[:, 0] <= x1 + pad) & (bbox[:, 2] >= x0 - pad)
                      & (bbox[:, 1] <= y1 + pad) & (bbox[:, 3] >= y0 - pad))[0]


def sun_shadow_vector(sun) -> np.ndarray:
    """Ground offset (m) of the shadow of a point 1 m high, for sun (azimuth deg, elevation deg)."""
    az, el = np.radians(sun[0]), np.radians(sun[1])
    return -np.array([np.sin(az), -np.cos(az)]) / np.tan(el)


def texture_factor(world, xs, ys, amplitude, cell_m=0.25):
    """(len(ys), len(xs)) multiplicative texture ``1 + amplitude * noise`` at world coords (m).

    The noise is a 512 x 512 table repeated every ``512 * cell_m`` m, anchored to the world, so
    the aerial and the ground capture see the same grain at the same place.
    """
    ix = np.floor(np.asarray(xs) / cell_m).astype(np.int64) & 511
    iy = np.floor(np.asarray(ys) / cell_m).astype(np.int64) & 511
    return 1.0 + amplitude * world.noise[iy[:, None], ix[None, :]]


def render_topdown(world: "W.World", x0: float, y0: float, width: int, height: int, mpp: float,
                   *, capture: str = "aerial", texture: float = 0.05, texture_cell_m: float = 0.25,
                   shadow_strength: float = 0.45) -> np.ndarray:
    """Draw the world window whose pixel (0, 0) is at world ``(x0, y0)`` m, ``mpp`` m/px.

    Returns an (height, width, 3) uint8 RGB image; pixel (c, r) shows world point
    ``(x0 + c * mpp, y0 + r * mpp)``. ``capture`` is ``"aerial"`` (everything, aerial sun) or
    ``"ground"`` (ground surface only, ground sun shadows).
    """
    aerial = capture == "aerial"
    x1, y1 = x0 + width * mpp, y0 + height * mpp
    scale = float(1 << _SHIFT) / mpp

    def px(pts):
        return np.round((np.asarray(pts) - (x0, y0)) * scale).astype(np.int32)

    img = np.empty((height, width, 3), np.uint8)
    img[:] = W.ASPHALT

    curb_bb = _cached(world, "curb_bb", lambda: _bbox_of_quads(world.block_curb))
    grass = tuple(np.clip(np.array(W.GRASS) + world.style.get("grass_tint", 0.0), 0, 255).tolist())
    lot_color = {W.KIND_BUILDINGS: W.PLAZA, W.KIND_PARK: grass, W.KIND_PARKING: W.PARKING}
    for b in _select(curb_bb, x0, y0, x1, y1):
        cv2.fillConvexPoly(img, px(world.block_curb[b]), W.SIDEWALK, cv2.LINE_AA, _SHIFT)
        cv2.fillConvexPoly(img, px(world.block_lot[b]), lot_color[int(world.block_kind[b])],
                           cv2.LINE_AA, _SHIFT)

    mark_bb = _cached(world, "mark_bb", lambda: _bbox_of_quads(world.mark_quads))
    sel = _select(mark_bb, x0, y0, x1, y1)
    for m in sel:
        cv2.fillConvexPoly(img, px(world.mark_quads[m]), tuple(world.mark_color[m].tolist()),
                           cv2.LINE_AA, _SHIFT)

    cars, car_col = (world.car_quads, world.car_color) if aerial else (world.gcar_quads, world.gcar_color)
    car_bb = _cached(world, f"car_bb_{capture}", lambda: _bbox_of_quads(cars))
    car_sel = _select(car_bb, x0, y0, x1, y1, pad=5.0)
    if aerial:
        for c in car_sel:
            q = cars[c]
            cv2.fillConvexPoly(img, px(q), tuple(car_col[c].tolist()), cv2.LINE_AA, _SHIFT)
            centre = q.mean(axis=0)
            glass = centre + (q - centre) * np.array([[0.55], [0.55], [0.55], [0.55]])
            cv2.fillConvexPoly(img, px(glass), (40, 44, 52), cv2.LINE_AA, _SHIFT)

    # Cast shadows: the sweep of each footprint along the sun's shadow vector (exact for any
    # polygon: the union of the swept edges and the translated outline).
    sun = world.sun_aerial if aerial else world.sun_ground
    sv = sun_shadow_vector(sun)
    hmax = float(world.bld_height.max()) if world.n_buildings else 0.0
    reach = hmax * float(np.hypot(*sv))
    mask = np.zeros((height, width), np.uint8)
    bsel = _select(world.bld_bbox, x0, y0, x1, y1, pad=reach)
    for b in bsel:
        poly = world.building_polygon(b)
        off = sv * world.bld_height[b]
        moved = poly + off
        cv2.fillPoly(mask, [px(moved)], 255, cv2.LINE_AA, _SHIFT)
        nxt = np.roll(poly, -1, axis=0)
        for p, q in zip(poly, nxt):
            cv2.fillConvexPoly(mask, px(np.stack([p, q, q + off, p + off])), 255, cv2.LINE_AA, _SHIFT)
    tree_bb = _cached(world, "tree_bb", lambda: np.concatenate(
        [world.tree_xy - world.tree_r[:, None], world.tree_xy + world.tree_r[:, None]], 1))
    tsel = _select(tree_bb, x0, y0, x1, y1, pad=12.0 * float(np.hypot(*sv)) + 1.0)
    for t in tsel:
        c = px(world.tree_xy[t] + sv * world.tree_zc[t])
        cv2.circle(mask, (int(c[0]), int(c[1])), int(round(world.tree_r[t] * 0.9 * scale)), 255, -1,
                   cv2.LINE_AA, _SHIFT)
    for c in car_sel:
        q = cars[c]
        off = sv * W.CAR_HEIGHT_M
        # A car body is a low box: its shadow is about the footprint shifted by half its height.
        cv2.fillConvexPoly(mask, px(q + off * 0.6), 255, cv2.LINE_AA, _SHIFT)
    shade = 1.0 - shadow_strength * (mask.astype(np.float32) / 255.0)
    img = np.clip(img * shade[..., None], 0, 255).astype(np.uint8)

    if aerial:
        order = bsel[np.argsort(world.bld_height[bsel], kind="stable")]
        rb_bb = _cached(world, "rb_bb", lambda: _bbox_of_quads(world.roofbox_quads))
        for b in order:
            if not (world.bld_bbox[b, 0] <= x1 and world.bld_bbox[b, 2] >= x0
                    and world.bld_bbox[b, 1] <= y1 and world.bld_bbox[b, 3] >= y0):
                continue
            poly = px(world.building_polygon(b))
            roof = world.bld_roof[b]
            cv2.fillPoly(img, [poly], tuple(roof.tolist()), cv2.LINE_AA, _SHIFT)
            # Parapet: a darker rim about 0.4 m wide.
            thick = max(1, int(round(0.4 / mpp)))
            cv2.polylines(img, [poly], True, tuple((roof * 0.72).tolist()), thick, cv2.LINE_AA, _SHIFT)
        for k in _select(rb_bb, x0, y0, x1, y1):
            cv2.fillConvexPoly(img, px(world.roofbox_quads[k]), tuple(world.roofbox_color[k].tolist()),
                               cv2.LINE_AA, _SHIFT)
        for t in _select(tree_bb, x0, y0, x1, y1):
            c = px(world.tree_xy[t])
            r = int(round(world.tree_r[t] * scale))
            col = world.tree_color[t]
            cv2.circle(img, (int(c[0]), int(c[1])), r, tuple((col * 0.75).tolist()), -1, cv2.LINE_AA, _SHIFT)
            cv2.circle(img, (int(c[0]), int(c[1])), int(r * 0.75), tuple(col.tolist()), -1, cv2.LINE_AA,
                       _SHIFT)
            hl = c + np.round(np.array([-0.25, -0.25]) * world.tree_r[t] * scale).astype(np.int32)
            cv2.circle(img, (int(hl[0]), int(hl[1])), int(r * 0.35),
                       tuple(np.clip(col * 1.2, 0, 255).tolist()), -1, cv2.LINE_AA, _SHIFT)

    if texture > 0:
        f = texture_factor(world, x0 + np.arange(width) * mpp, y0 + np.arange(height) * mpp, texture,
                           texture_cell_m)
        img = np.clip(img * f[..., None] + 0.5, 0, 255).astype(np.uint8)
    return img


def render_tile(world, center_xy, size_px: int, mpp: float, **kw) -> np.ndarray:
    """(S, S, 3) uint8 RGB aerial tile centred on world ``center_xy`` (m); the centre is pixel S/2."""
    half = size_px / 2.0
    return render_topdown(world, center_xy[0] - half * mpp, center_xy[1] - half * mpp, size_px,
                          size_px, mpp, capture="aerial", **kw)

"""Ground panoramas with per-pixel depth, by vectorised ray casting in the 2.5-D world.

Equirectangular, north-aligned (heading ``psi = 0``), SPEC section 1: column ``u`` looks at azimuth
``360 * (u - W/2) / W`` deg, row ``v`` at elevation ``90 - 180 * (v + 0.5) / H`` deg.

How a panorama is cast (no per-pixel Python loops):

1. every column's horizontal ray is intersected with all front-facing vertical faces near the
   camera (building walls, car sides, tree trunks) at once, a (W, N) problem;
2. every face starts at the ground, so a farther face is visible only where its top is higher (in
   elevation angle) than every nearer one: a per-column running maximum keeps the visible
   "skyline" steps, and each pixel finds its face with one ``searchsorted``;
3. rays below the horizon that miss every face land on the ground; their colour is sampled from
   the same top-down raster the aerial tiles are drawn with (two local patches, near and far);
4. tree canopies (spheres) are then drawn with a depth test, one bounding box per tree.

Depth is the **range along the viewing ray** from the camera centre, in metres (not the
planar z-depth); sky has depth 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from slicecli.synth import world as W
from slicecli.synth.raster import render_topdown

SKY, GROUND, BUILDING, CAR, TRUNK, CANOPY = 0, 1, 2, 3, 4, 5

_NEAR_R, _NEAR_MPP = 40.0, 0.08  # ground patch near the camera: fine
_FAR_MPP = 0.5  # ... and the rest of the render radius: coarse
_SMALL_RANGE_M = 90.0  # cars and trunks farther than this are not cast (a few px at most)
_TREE_RANGE_M = 140.0


@dataclass
class Appearance:
    """The ground capture's look. gain (3,) per-channel multiplier, gamma, season name."""

    gain: tuple = (1.0, 1.0, 1.0)
    gamma: float = 1.0
    season: str = "summer"
    texture: float = 0.05
    texture_cell_m: float = 0.25
    shadow_strength: float = 0.45


@dataclass
class PanoRender:
    """rgb (H, W, 3) uint8; depth (H, W) float32 m, range along the ray, 0 = sky;
    label (H, W) uint8 in SKY..CANOPY; obj (H, W) int32: the wall index (``world.wall_*``) for
    BUILDING pixels, the tree index for CANOPY/TRUNK, the ground-capture car index for CAR, -1
    otherwise."""

    rgb: np.ndarray
    depth: np.ndarray
    label: np.ndarray
    obj: np.ndarray


def ray_angles(width: int, height: int):
    """Azimuth (W,) and elevation (H,) in radians of the panorama's columns and rows (psi = 0)."""
    az = 2 * np.pi * (np.arange(width) - width / 2) / width
    el = np.pi / 2 - np.pi * (np.arange(height) + 0.5) / height
    return az, el


def _faces(world, cam, radius):
    """Front-facing vertical faces near ``cam``: p0 (N, 2), edge (N, 2), top (N,) m, kind, ref."""
    out = []
    # Buildings: every wall of each building whose box is within the radius.
    bb = world.bld_bbox
    near_b = ((bb[:, 0] <= cam[0] + radius) & (bb[:, 2] >= cam[0] - radius)
              & (bb[:, 1] <= cam[1] + radius) & (bb[:, 3] >= cam[1] - radius))
    wsel = np.nonzero(near_b[world.wall_bld])[0] if len(world.wall_bld) else np.zeros(0, int)
    p0 = world.wall_p0[wsel]
    n = world.wall_normal[wsel]
    front = np.einsum("ij,ij->i", cam - p0, n) > 0  # back faces are always behind a front face
    wsel = wsel[front]
    out.append((world.wall_p0[wsel], world.wall_p1[wsel] - world.wall_p0[wsel],
                world.bld_height[world.wall_bld[wsel]], np.full(len(wsel), BUILDING), wsel))

    def boxes(quads, height, kind):
        if not len(quads):
            return
        c = quads.mean(axis=1)
        near = np.hypot(*(c - cam).T) < _SMALL_RANGE_M
        q = quads[near]
        idx = np.nonzero(near)[0]
        a = q.reshape(-1, 2)
        b = np.roll(q, -1, axis=1).reshape(-1, 2)
        e = b - a
        mid = (a + b) / 2 - np.repeat(c[near], 4, axis=0)
        nrm = np.stack([e[:, 1], -e[:, 0]], 1)
        nrm *= np.sign(np.einsum("ij,ij->i", nrm, mid))[:, None]
        front = np.einsum("ij,ij->i", cam - a, nrm) > 0
        h = np.broadcast_to(np.asarray(height, float), (len(quads),))[near]
        out.append((a[front], e[front], np.repeat(h, 4)[front], np.full(int(front.sum()), kind),
                    np.repeat(idx, 4)[front]))

    boxes(world.gcar_quads, W.CAR_HEIGHT_M, CAR)
    s = W.TRUNK_HALF_M
    sq = np.array([[-s, -s], [s, -s], [s, s], [-s, s]])
    boxes(world.tree_xy[:, None, :] + sq[None], world.tree_zc, TRUNK)
    return [np.concatenate(x) for x in zip(*out)]


def render_panorama(world, cam_xy, *, width: int = 1024, height: int = 512, cam_h: float = 2.5,
                    radius: float = 220.0, look: Appearance | None = None) -> PanoRender:
    """Render the panorama seen from world ``cam_xy`` (m), ``cam_h`` m above the ground."""
    look = look or Appearance()
    cam = np.asarray(cam_xy, float)
    az, el = ray_angles(width, height)
    dx, dy = np.sin(az), -np.cos(az)
    tan_el = np.tan(el)

    # 1. columns x faces
    p0, e, top, kind, ref = _faces(world, cam, radius)
    w = p0 - cam
    denom = dx[:, None] * e[None, :, 1] - dy[:, None] * e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[None, :, 0] * e[None, :, 1] - w[None, :, 1] * e[None, :, 0]) / denom
        s = (w[None, :, 0] * dy[:, None] - w[None, :, 1] * dx[:, None]) / denom
    ok = (t > 0.05) & (t < radius) & (s >= 0) & (s <= 1)
    col, face = np.nonzero(ok)
    th, sh = t[col, face], s[col, face]

    # 2. skyline: sort hits by (column, distance); keep those whose top rises above all nearer ones.
    order = np.lexsort((th, col))
    col, face, th, sh = col[order], face[order], th[order], sh[order]
    hi = np.arctan2(top[face] - cam_h, th)
    key = hi + 8.0 * col  # column offsets larger than any elevation span: one global sort order
    prev = np.concatenate([[-np.inf], np.maximum.accumulate(key)[:-1]])
    vis = key > prev
    col, face, th, sh, key = col[vis], face[vis], th[vis], sh[vis], key[vis]
    lo = np.arctan2(-cam_h, th)

    uu = np.broadcast_to(np.arange(width)[None, :], (height, width))
    k = np.searchsorted(key, el[:, None] + 8.0 * uu, side="left")
    kc = np.minimum(k, max(len(key) - 1, 0))
    if len(key):
        is_face = (k < len(key)) & (col[kc] == uu) & (lo[kc] <= el[:, None])
    else:
        is_face = np.zeros((height, width), bool)
    below = el[:, None] < 0
    is_ground = ~is_face & below

    label = np.zeros((height, width), np.uint8)
    obj = np.full((height, width), -1, np.int32)
    depth = np.zeros((height, width), np.float32)
    rgb = np.zeros((height, width, 3), np.float32)

    # Sky: horizon haze to zenith blue.
    elev = np.clip(el, 0, None)[:, None, None]
    sky = np.array([205, 218, 232], np.float32) * (1 - np.sqrt(elev / (np.pi / 2))) \
        + np.array([95, 145, 212], np.float32) * np.sqrt(elev / (np.pi / 2))
    rgb[:] = sky

    gaz, gel = np.radians(world.sun_ground[0]), np.radians(world.sun_ground[1])
    sun_h = np.array([np.sin(gaz), -np.cos(gaz)])

    # Faces.
    fv, fu = np.nonzero(is_face)
    fk = kc[fv, fu]
    f = face[fk]
    tf = th[fk]
    ef = el[fv]
    z = cam_h + tf * tan_el[fv]
    depth[fv, fu] = tf / np.cos(ef)
    fkind = kind[f]
    label[fv, fu] = fkind
    obj[fv, fu] = ref[f]
    length = np.hypot(e[f, 0], e[f, 1])
    nrm = np.stack([e[f, 1], -e[f, 0]], 1) / length[:, None]
    nrm *= np.sign(np.einsum("ij,ij->i", cam - p0[f], nrm))[:, None]  # face the camera
    shade = 0.62 + 0.38 * np.clip(nrm @ sun_h, 0, 1) * np.cos(gel) + 0.1 * np.sin(gel)
    colors = np.zeros((len(f), 3), np.float32)

    m = fkind == BUILDING
    if m.any():
        b = world.wall_bld[ref[f[m]]]
        arc = world.wall_s0[ref[f[m]]] + sh[fk][m] * length[m]
        sp, fh, wf, hf = world.bld_window[b].T
        zz = z[m]
        fu_ = np.mod(arc / sp, 1.0)
        fz = np.mod(zz / fh, 1.0)
        upper = (zz > fh) & (zz < world.bld_height[b] - 0.9)
        win = upper & (np.abs(fu_ - 0.5) < wf / 2) & (np.abs(fz - 0.5) < hf / 2)
        shop = (zz <= fh) & (zz > 0.35) & (zz < 0.8 * fh) & (np.mod(arc / (2 * sp), 1.0) < 0.62)
        base = world.bld_facade[b].astype(np.float32)
        parapet = zz > world.bld_height[b] - 0.5
        c = np.where(parapet[:, None], base * 0.78, base)
        glass = np.array([52, 66, 84], np.float32) + 40 * np.clip(ef[m], 0, 1)[:, None]
        c = np.where((win | shop)[:, None], glass, c)
        colors[m] = c
    m = fkind == CAR
    if m.any():
        c = world.gcar_color[ref[f[m]]].astype(np.float32)
        zz = z[m]
        c = np.where(((zz > 0.95) & (zz < 1.4))[:, None], np.array([40, 44, 52], np.float32), c)
        c = np.where((zz < 0.35)[:, None], np.array([25, 25, 25], np.float32), c)
        colors[m] = c
    m = fkind == TRUNK
    colors[m] = (92, 72, 52)
    rgb[fv, fu] = colors * shade[:, None]

    # 3. ground
    gv, gu = np.nonzero(is_ground)
    tg = cam_h / -tan_el[gv]
    gx, gy = cam[0] + tg * dx[gu], cam[1] + tg * dy[gu]
    depth[gv, gu] = cam_h / np.sin(-el[gv])
    label[gv, gu] = GROUND
    kw = dict(capture="ground", texture=look.texture, texture_cell_m=look.texture_cell_m,
              shadow_strength=look.shadow_strength)
    near = tg < _NEAR_R - 1.0
    ground = np.zeros((len(gv), 3), np.float32)
    for sel, r, mpp in ((near, _NEAR_R, _NEAR_MPP), (~near, radius, _FAR_MPP)):
        if not sel.any():
            continue
        npx = int(np.ceil(2 * r / mpp))
        x0, y0 = cam[0] - r, cam[1] - r
        patch = render_topdown(world, x0, y0, npx, npx, mpp, **kw)
        ground[sel] = _sample(patch, (gx[sel] - x0) / mpp, (gy[sel] - y0) / mpp)
    rgb[gv, gu] = ground

    # 4. tree canopies, spheres, with a depth test against what is drawn
    zbuf = np.where(depth > 0, depth, np.inf)
    season_scale = {"summer": 1.0, "autumn": 0.95, "winter": 0.6}[look.season]
    rel = world.tree_xy - cam
    rho = np.hypot(rel[:, 0], rel[:, 1])
    sun3 = np.array([np.sin(gaz) * np.cos(gel), -np.cos(gaz) * np.cos(gel), np.sin(gel)])
    cos_el, sin_el = np.cos(el), np.sin(el)
    for ti in np.nonzero((rho < _TREE_RANGE_M) & (rho > 0.3))[0]:
        r = world.tree_r[ti] * season_scale
        zc = world.tree_zc[ti]
        theta = np.arctan2(rel[ti, 0], -rel[ti, 1])
        half = np.arcsin(min(1.0, r / rho[ti])) if rho[ti] > r else np.pi
        d3 = np.hypot(rho[ti], zc - cam_h)
        alpha = np.arcsin(min(1.0, r / d3))
        beta = np.arctan2(zc - cam_h, rho[ti])
        v0 = max(0, int(np.floor((np.pi / 2 - (beta + alpha)) / np.pi * height - 0.5)))
        v1 = min(height, int(np.ceil((np.pi / 2 - (beta - alpha)) / np.pi * height - 0.5)) + 1)
        if half >= np.pi:
            us = np.arange(width)
        else:
            u0 = int(np.floor(width / 2 + (theta - half) * width / (2 * np.pi))) - 1
            u1 = int(np.ceil(width / 2 + (theta + half) * width / (2 * np.pi))) + 2
            us = np.arange(u0, u1) % width
        vs = np.arange(v0, v1)
        if not len(vs) or not len(us):
            continue
        D = np.stack(np.broadcast_arrays(cos_el[vs, None] * dx[None, us], cos_el[vs, None] * dy[None, us],
                                         sin_el[vs, None]), -1)
        L = np.array([rel[ti, 0], rel[ti, 1], zc - cam_h])
        tca = D @ L
        d2 = L @ L - tca ** 2
        hit = d2 < r * r
        t0 = tca - np.sqrt(np.maximum(r * r - d2, 0))
        zsub = zbuf[vs[:, None], us[None, :]]
        hit &= (t0 > 0.1) & (t0 < zsub)
        tex = world.noise[(vs[:, None] * 5) & 511, (us[None, :] * 3) & 511]
        if look.season == "winter":  # bare crowns: see through between the branches
            hit &= tex > 0.15
        if not hit.any():
            continue
        hv, hu = np.nonzero(hit)
        V, U = vs[hv], us[hu]
        tt = t0[hv, hu]
        P = D[hv, hu] * tt[:, None] - L
        lam = 0.55 + 0.45 * np.clip((P / r) @ sun3, 0, 1)
        base = _canopy_color(world.tree_color[ti], look.season)
        rgb[V, U] = base[None] * (lam * (0.85 + 0.25 * tex[hv, hu]))[:, None]
        zbuf[V, U] = tt
        depth[V, U] = tt
        label[V, U] = CANOPY
        obj[V, U] = ti

    # Distance haze, then the ground capture's light and colour.
    fog = (1.0 - np.exp(-depth / 900.0))[..., None]
    rgb = rgb * (1 - fog) + np.array([200, 210, 222], np.float32) * fog
    # the power in float64, rounded once to float32: numpy's float32 power differs between CPUs (its
    # AVX-512 loop is not libm's powf: ~20 % of values off by an ulp), so the same seed drew other
    # pixels on another machine; the float64 power rounded to float32 is the same on the AVX2 and
    # AVX-512 paths and equals the AVX2 powf but for ~0.07 % of values by an ulp, which no pixel of
    # the committed sample feels (tests/synth/test_sample_data.py regenerates it byte for byte)
    gamma = np.float64(np.float32(look.gamma))  # the exponent float32 power used
    lit = (np.clip(rgb / 255.0, 0, 1).astype(np.float64) ** gamma).astype(np.float32)
    rgb = 255.0 * lit * np.asarray(look.gain, np.float32)
    return PanoRender(rgb=np.clip(rgb + 0.5, 0, 255).astype(np.uint8), depth=depth, label=label, obj=obj)


def _sample(img, x, y):
    """Bilinear samples (N, 3) float32 of ``img`` at pixel coordinates x, y (N,)."""
    n = len(x)
    cols = 1024  # cv2.remap wants a 2-D map narrower than 32767 px
    rows = -(-n // cols)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n], my[:n] = x, y
    out = cv2.remap(img, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 3)[:n].astype(np.float32)


def _canopy_color(c, season):
    c = np.asarray(c, np.float32)
    if season == "autumn":
        return 0.4 * c + 0.6 * np.array([176, 104, 38], np.float32)
    if season == "winter":
        return 0.25 * c + 0.75 * np.array([104, 90, 76], np.float32)
    return c

"""The vector world: a seeded 2.5-D city laid out in metres.

World frame: ``x`` east, ``y`` south, in metres, origin at the north-west corner of the square
``[0, size_m]^2`` -- the same orientation as the aerial tile frame (SPEC section 1), so a tile pixel
is just ``(X - X0) / meters_per_pixel``. Heights ``z`` are metres above the (flat) ground.

Everything is stored as numpy arrays (polygons as flat vertex lists with start offsets), so
rasterising a tile or ray-casting a panorama only selects the objects near it by bounding box;
nothing city-sized is ever rasterised.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from slicecli.synth.config import SynthConfig

# Ground materials (RGB).
ASPHALT = (78, 78, 82)
SIDEWALK = (168, 163, 152)
PLAZA = (150, 144, 132)
GRASS = (82, 122, 58)
PARKING = (96, 96, 98)
WHITE = (232, 232, 226)
YELLOW = (222, 186, 60)

KIND_BUILDINGS, KIND_PARK, KIND_PARKING = 0, 1, 2

CAR_LENGTH_M, CAR_WIDTH_M, CAR_HEIGHT_M = 4.5, 1.8, 1.5
TRUNK_HALF_M = 0.2  # trunks are 0.4 m square posts

FACADE_PALETTES = [
    [(150, 72, 56), (172, 96, 72), (128, 62, 52), (186, 122, 92), (160, 110, 90)],  # brick
    [(214, 200, 170), (198, 184, 150), (226, 214, 190), (188, 170, 140), (205, 190, 160)],  # stone
    [(140, 150, 162), (112, 126, 142), (170, 176, 182), (92, 102, 118), (128, 140, 150)],  # glass
    [(222, 182, 170), (180, 202, 212), (212, 210, 172), (190, 212, 182), (230, 200, 150)],  # pastel
]
ROOF_PALETTE = np.array([
    (92, 92, 98), (132, 132, 132), (162, 150, 140), (112, 82, 72), (72, 82, 94),
    (184, 184, 178), (124, 112, 92), (150, 120, 100), (60, 64, 70), (200, 196, 186),
], dtype=float)
CAR_PALETTE = np.array([
    (200, 200, 205), (30, 30, 35), (150, 20, 25), (40, 60, 120), (120, 120, 125),
    (235, 235, 235), (60, 90, 60), (170, 140, 60),
], dtype=float)


@dataclass
class World:
    """A generated city. Shapes: N buildings with V vertices in all, M walls, T trees, C cars.

    bld_verts (V, 2) m, bld_start (N+1,) offsets into bld_verts (polygons counter-clockwise in
    the x-east/y-south frame, i.e. positive shoelace area), bld_height (N,) m, bld_facade/bld_roof
    (N, 3) RGB, bld_window (N, 4) = window spacing m, floor height m, window width and height
    fractions; walls wall_p0/wall_p1 (M, 2) m with wall_bld (M,), wall_s0 (M,) m = arc length of
    the wall start along its building's outline, wall_normal (M, 2) outward unit normals.
    """

    size_m: float
    seed: int
    style: dict
    sun_aerial: tuple  # (azimuth deg, elevation deg) of the sun at the aerial capture
    sun_ground: tuple  # ... and at the ground capture
    block_curb: np.ndarray  # (B, 4, 2) NW, NE, SE, SW corners of the sidewalk's outer edge
    block_lot: np.ndarray  # (B, 4, 2) the lot inside the sidewalk
    block_kind: np.ndarray  # (B,)
    road_seg: np.ndarray  # (G, 2, 2) road centre-line segments between intersection centres
    road_seg_width: np.ndarray  # (G,) m
    mark_quads: np.ndarray  # (Q, 4, 2) lane markings, crosswalk and parking stripes
    mark_color: np.ndarray  # (Q, 3)
    bld_verts: np.ndarray
    bld_start: np.ndarray
    bld_height: np.ndarray
    bld_facade: np.ndarray
    bld_roof: np.ndarray
    bld_window: np.ndarray
    bld_bbox: np.ndarray  # (N, 4) xmin, ymin, xmax, ymax
    roofbox_quads: np.ndarray  # (K, 4, 2) rooftop equipment (aerial only)
    roofbox_color: np.ndarray
    tree_xy: np.ndarray  # (T, 2) m
    tree_r: np.ndarray  # (T,) canopy radius m
    tree_zc: np.ndarray  # (T,) canopy centre height m
    tree_color: np.ndarray  # (T, 3)
    car_quads: np.ndarray  # (C, 4, 2) cars at the aerial capture
    car_color: np.ndarray
    gcar_quads: np.ndarray  # cars at the ground capture (some moved or gone)
    gcar_color: np.ndarray
    noise: np.ndarray  # (512, 512) float32 in [-1, 1], the world-anchored texture
    wall_p0: np.ndarray = None
    wall_p1: np.ndarray = None
    wall_bld: np.ndarray = None
    wall_s0: np.ndarray = None
    wall_normal: np.ndarray = None

    def __post_init__(self):
        self._build_walls()

    @property
    def n_buildings(self) -> int:
        return len(self.bld_height)

    def building_polygon(self, i: int) -> np.ndarray:
        """(k, 2) vertices of building ``i`` in metres."""
        return self.bld_verts[self.bld_start[i]:self.bld_start[i + 1]]

    def _build_walls(self):
        p0 = self.bld_verts
        nxt = np.arange(len(p0)) + 1
        owner = np.repeat(np.arange(self.n_buildings), np.diff(self.bld_start))
        ends = self.bld_start[1:] - 1
        nxt[ends] = self.bld_start[:-1]  # close each polygon
        p1 = p0[nxt]
        e = p1 - p0
        length = np.hypot(e[:, 0], e[:, 1])
        cum = np.cumsum(length) - length
        s0 = cum - cum[self.bld_start[:-1]][owner] if len(owner) else cum
        self.wall_p0, self.wall_p1, self.wall_bld, self.wall_s0 = p0, p1, owner, s0
        # Outward normal of a counter-clockwise (positive-area) polygon in this frame is (ey, -ex).
        with np.errstate(invalid="ignore", divide="ignore"):
            self.wall_normal = np.stack([e[:, 1], -e[:, 0]], 1) / length[:, None]


# --------------------------------------------------------------------------------------------
# generation

def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _intersect(p1, d1, p2, d2):
    """Intersection of lines ``p1 + t d1`` and ``p2 + s d2`` (2-vectors)."""
    cr = d1[0] * d2[1] - d1[1] * d2[0]
    w = p2 - p1
    t = (w[0] * d2[1] - w[1] * d2[0]) / cr
    return p1 + t * d1


def _bilinear(quad, uv):
    """Map unit-square coordinates ``uv`` (..., 2) into ``quad`` (4, 2) = NW, NE, SE, SW."""
    u, v = uv[..., :1], uv[..., 1:]
    return ((1 - u) * (1 - v) * quad[0] + u * (1 - v) * quad[1] + u * v * quad[2]
            + (1 - u) * v * quad[3])


def _area(poly):
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _seg_quad(a, b, half_width):
    """(4, 2) rectangle of half width ``half_width`` around the segment a-b."""
    u = _unit(b - a)
    n = np.array([-u[1], u[0]]) * half_width
    return np.stack([a + n, b + n, b - n, a - n])


def _car_quad(center, direction):
    u = _unit(direction)
    n = np.array([-u[1], u[0]])
    hl, hw = CAR_LENGTH_M / 2, CAR_WIDTH_M / 2
    return np.stack([center + u * hl + n * hw, center - u * hl + n * hw,
                     center - u * hl - n * hw, center + u * hl - n * hw])


def make_style(rng: np.random.Generator, city_index: int) -> dict:
    """City style: palettes, height scale, vegetation; the cross-area 'look' of a city."""
    pal = city_index % len(FACADE_PALETTES)
    pal2 = int(rng.integers(len(FACADE_PALETTES)))
    return dict(
        facade_palette=pal,
        facade_palette2=pal2,
        height_scale=float(rng.uniform(0.6, 1.3)),
        tree_density=float(rng.uniform(0.5, 1.0)),
        roof_subset=sorted(rng.choice(len(ROOF_PALETTE), size=6, replace=False).tolist()),
        grass_tint=float(rng.uniform(-12, 12)),
    )


def _facade_color(rng, style):
    pal = FACADE_PALETTES[style["facade_palette"] if rng.random() < 0.75 else style["facade_palette2"]]
    c = np.array(pal[int(rng.integers(len(pal)))], float) + rng.normal(0, 8, 3)
    return np.clip(c, 0, 255)


def _roof_color(rng, style):
    c = ROOF_PALETTE[style["roof_subset"][int(rng.integers(len(style["roof_subset"])))]]
    return np.clip(c + rng.normal(0, 10, 3), 0, 255)


def _make_template(rng, conf: SynthConfig, style, size_m):
    """A building block layout in unit-square coordinates (reused as-is by repeated blocks)."""
    w_m, h_m = size_m
    nu = int(np.clip(round(w_m / rng.uniform(22, 45)), 1, 4))
    nv = int(np.clip(round(h_m / rng.uniform(22, 45)), 1, 4))

    def cuts(n):
        x = np.concatenate([[0.0], np.cumsum(rng.uniform(0.6, 1.4, n))])
        return x / x[-1]

    us, vs = cuts(nu), cuts(nv)
    hmin, hmax = conf.building_height_m
    buildings = []
    for i in range(nu):
        for j in range(nv):
            # Interior parcels of big blocks are courtyards more often than edge ones.
            interior = 0 < i < nu - 1 and 0 < j < nv - 1
            if rng.random() < (0.5 if interior else 0.08):
                continue
            u0, u1, v0, v1 = us[i], us[i + 1], vs[j], vs[j + 1]
            du, dv = u1 - u0, v1 - v0
            m = rng.uniform(0.02, 0.12, 4)
            a, c = u0 + m[0] * du, u1 - m[1] * du
            b, d = v0 + m[2] * dv, v1 - m[3] * dv
            rect = np.array([[a, b], [c, b], [c, d], [a, d]])
            cut = None
            if rng.random() < 0.35:  # L-shape: cut one corner off the rectangle
                k = int(rng.integers(4))
                fu, fv = rng.uniform(0.3, 0.6, 2)
                cx, cy = rect[k]
                cu = a + fu * (c - a) if k in (0, 3) else c - fu * (c - a)
                cv = b + fv * (d - b) if k in (0, 1) else d - fv * (d - b)
                cut = (k, cu, cv)
                # The corner becomes three vertices stepping around the cut-out rectangle, in the
                # polygon's own (counter-clockwise) order.
                if k % 2 == 0:
                    pts = [(cx, cv), (cu, cv), (cu, cy)]
                else:
                    pts = [(cu, cy), (cu, cv), (cx, cv)]
                poly = np.array([p for q in range(4) for p in (pts if q == k else [tuple(rect[q])])])
            else:
                poly = rect
            hgt = hmin + (hmax - hmin) * min(1.0, rng.beta(1.3, 4.0) * style["height_scale"])
            boxes = []
            for _ in range(int(rng.integers(0, 4))):
                bu, bv = rng.uniform(0.2, 0.8, 2)
                cu_, cv_ = a + bu * (c - a), b + bv * (d - b)
                if cut is not None:
                    k, xu, xv = cut
                    in_u = cu_ < xu if k in (0, 3) else cu_ > xu
                    in_v = cv_ < xv if k in (0, 1) else cv_ > xv
                    if in_u and in_v:
                        continue
                su, sv = rng.uniform(0.04, 0.1) * (c - a), rng.uniform(0.04, 0.1) * (d - b)
                boxes.append(np.array([[cu_ - su, cv_ - sv], [cu_ + su, cv_ - sv],
                                       [cu_ + su, cv_ + sv], [cu_ - su, cv_ + sv]]))
            buildings.append(dict(
                poly=poly, height=float(hgt), facade=_facade_color(rng, style),
                roof=_roof_color(rng, style),
                window=np.array([rng.uniform(2.4, 4.0), rng.uniform(3.0, 3.8),
                                 rng.uniform(0.35, 0.7), rng.uniform(0.4, 0.65)]),
                boxes=boxes, box_color=np.clip(_roof_color(rng, style) + 35, 0, 255),
            ))
    return buildings


def generate_world(conf: SynthConfig, city_index: int) -> World:
    """Generate city ``city_index`` of ``conf`` (deterministic in ``conf.seed`` and the index)."""
    rng = np.random.default_rng(np.random.SeedSequence([int(conf.seed), int(city_index), 3]))
    style = make_style(rng, city_index)
    L = float(conf.world_size_m)
    bmin, bmax = conf.block_size_m
    margin = bmax + 40.0
    span = L + 2 * margin
    block_sizes = rng.uniform(bmin, bmax, 3)  # few distinct block sizes: real grids repeat too

    def road_lines(axis):
        pos, widths, sw = [], [], []
        x = -margin + rng.uniform(0, bmax)
        while x < L + margin:
            w = rng.uniform(*conf.road_width_m)
            pos.append(x)
            widths.append(w)
            sw.append(rng.uniform(*conf.sidewalk_m))
            x += w / 2 + rng.choice(block_sizes) + 2 * conf.sidewalk_m[1] + 10.0
        pos, widths = np.array(pos), np.array(widths)
        drift = rng.uniform(-1, 1, len(pos)) * min(np.tan(np.radians(conf.road_angle_deg)) * span,
                                                   0.15 * bmin)
        if axis == 0:  # north-south roads: x = pos at mid-height, drifting by `drift` end to end
            p = np.stack([pos - drift / 2, np.full(len(pos), -margin)], 1)
            q = np.stack([pos + drift / 2, np.full(len(pos), L + margin)], 1)
            normal_sign = 1.0  # +x (east)
        else:
            p = np.stack([np.full(len(pos), -margin), pos - drift / 2], 1)
            q = np.stack([np.full(len(pos), L + margin), pos + drift / 2], 1)
            normal_sign = -1.0
        d = _unit(q - p)
        # Normals pointing east for N-S roads and south for E-W roads.
        n = np.stack([d[:, 1], -d[:, 0]], 1) * normal_sign
        return p, d, n, widths, np.array(sw)

    vp, vd, vn, vw, vsw = road_lines(0)
    hp, hd, hn, hw, hsw = road_lines(1)

    def cross_pt(k, j, ok=0.0, oj=0.0):
        return _intersect(vp[k] + vn[k] * ok, vd[k], hp[j] + hn[j] * oj, hd[j])

    # --- blocks ---
    curbs, lots, kinds, lot_sizes = [], [], [], []
    for k in range(len(vp) - 1):
        for j in range(len(hp) - 1):
            oc = [(vw[k] / 2, -vw[k + 1] / 2, hw[j] / 2, -hw[j + 1] / 2)]
            ol = [(vw[k] / 2 + vsw[k], -vw[k + 1] / 2 - vsw[k + 1],
                   hw[j] / 2 + hsw[j], -hw[j + 1] / 2 - hsw[j + 1])]
            quads = []
            for a, b, c, d in oc + ol:
                quads.append(np.stack([
                    _intersect(vp[k] + vn[k] * a, vd[k], hp[j] + hn[j] * c, hd[j]),
                    _intersect(vp[k + 1] + vn[k + 1] * b, vd[k + 1], hp[j] + hn[j] * c, hd[j]),
                    _intersect(vp[k + 1] + vn[k + 1] * b, vd[k + 1], hp[j + 1] + hn[j + 1] * d, hd[j + 1]),
                    _intersect(vp[k] + vn[k] * a, vd[k], hp[j + 1] + hn[j + 1] * d, hd[j + 1]),
                ]))
            curb, lot = quads
            if curb[:, 0].max() < -20 or curb[:, 0].min() > L + 20 or curb[:, 1].max() < -20 \
                    or curb[:, 1].min() > L + 20:
                continue
            r = rng.random()
            kind = KIND_PARK if r < conf.park_fraction else (
                KIND_PARKING if r < conf.park_fraction + conf.parking_fraction else KIND_BUILDINGS)
            curbs.append(curb)
            lots.append(lot)
            kinds.append(kind)
            lot_sizes.append((np.linalg.norm(lot[1] - lot[0]), np.linalg.norm(lot[3] - lot[0])))

    # --- road segments, markings ---
    segs, seg_w, marks, mark_col = [], [], [], []

    def add_markings(a, b, w, w_a, w_b):
        u = _unit(b - a)
        n = np.array([-u[1], u[0]])
        length = float(np.linalg.norm(b - a))
        s0, s1 = w_a / 2 + 1.0, length - w_b / 2 - 1.0
        if s1 - s0 < 12:
            return
        for s in (s0, s1 - 3.0):  # crosswalk stripes at both ends
            for o in np.arange(-w / 2 + 1.0, w / 2 - 1.0, 1.1):
                c0, c1 = a + u * s + n * (o + 0.25), a + u * (s + 3.0) + n * (o + 0.25)
                marks.append(_seg_quad(c0, c1, 0.25))
                mark_col.append(WHITE)
        d0, d1 = s0 + 5.0, s1 - 5.0
        if w >= 15.0:  # arterial: double yellow line
            for o in (-0.2, 0.2):
                marks.append(_seg_quad(a + u * d0 + n * o, a + u * d1 + n * o, 0.07))
                mark_col.append(YELLOW)
        else:
            for s in np.arange(d0, d1 - 3.0, 6.0):
                marks.append(_seg_quad(a + u * s, a + u * (s + 3.0), 0.08))
                mark_col.append(WHITE)

    for k in range(len(vp)):
        for j in range(len(hp) - 1):
            a, b = cross_pt(k, j), cross_pt(k, j + 1)
            segs.append((a, b))
            seg_w.append(vw[k])
            add_markings(a, b, vw[k], hw[j], hw[j + 1])
    for j in range(len(hp)):
        for k in range(len(vp) - 1):
            a, b = cross_pt(k, j), cross_pt(k + 1, j)
            segs.append((a, b))
            seg_w.append(hw[j])
            add_markings(a, b, hw[j], vw[k], vw[k + 1])

    # --- block contents ---
    pool = []
    mean_size = (float(np.mean(block_sizes)),) * 2
    bverts, bstart, bh, bfac, broof, bwin = [], [0], [], [], [], []
    rboxes, rcol = [], []
    trees_xy, trees_r, trees_zc, trees_col = [], [], [], []
    cars, car_col = [], []

    def add_tree(p, big=False):
        r = rng.uniform(2.0, 3.6) if not big else rng.uniform(2.8, 4.5)
        trees_xy.append(p)
        trees_r.append(r)
        trees_zc.append(r + rng.uniform(2.2, 3.8))
        trees_col.append(np.clip(np.array((58, 104, 44), float) + rng.normal(0, 10, 3), 0, 255))

    for curb, lot, kind, size in zip(curbs, lots, kinds, lot_sizes):
        if kind == KIND_BUILDINGS:
            if rng.random() < conf.repetition:
                idx = int(rng.integers(conf.n_templates))
                while len(pool) <= idx:
                    pool.append(_make_template(rng, conf, style, mean_size))
                template = pool[idx]
            else:
                template = _make_template(rng, conf, style, size)
            for b in template:
                poly = _bilinear(lot, b["poly"])
                if _area(poly) < 0:
                    poly = poly[::-1]
                bverts.append(poly)
                bstart.append(bstart[-1] + len(poly))
                bh.append(b["height"])
                bfac.append(b["facade"])
                broof.append(b["roof"])
                bwin.append(b["window"])
                for box in b["boxes"]:
                    rboxes.append(_bilinear(lot, box))
                    rcol.append(b["box_color"])
        elif kind == KIND_PARK:
            area = size[0] * size[1]
            n = rng.poisson(area / 90.0 * style["tree_density"])
            for uv in rng.uniform(0.06, 0.94, (n, 2)):
                add_tree(_bilinear(lot, uv), big=True)
        else:  # parking: stall stripes and cars in rows along the lot's u axis
            wu, wv = size
            row_pitch = 13.0
            n_rows = max(1, int((wv - 2) // row_pitch))
            n_stalls = max(1, int((wu - 2) // 2.7))
            for r in range(n_rows):
                for side in (0, 1):
                    v_mid = (1.0 + r * row_pitch + 3.0 + side * 5.5) / wv
                    if v_mid > 0.97:
                        continue
                    for s in range(n_stalls + 1):
                        u = (1.0 + s * 2.7) / wu
                        if u > 0.99:
                            break
                        a = _bilinear(lot, np.array([u, (1.0 + r * row_pitch + side * 5.5) / wv]))
                        b = _bilinear(lot, np.array([u, (1.0 + r * row_pitch + side * 5.5 + 5.0) / wv]))
                        marks.append(_seg_quad(a, b, 0.06))
                        mark_col.append(WHITE)
                        if s < n_stalls and rng.random() < 0.55 * min(1.0, 0.5 + conf.occlusion / 2):
                            c = _bilinear(lot, np.array([u + 1.35 / wu, v_mid]))
                            ax = _bilinear(lot, np.array([u + 1.35 / wu, v_mid + 1.0 / wv])) - c
                            cars.append(_car_quad(c, ax))
                            car_col.append(CAR_PALETTE[int(rng.integers(len(CAR_PALETTE)))])
        # Street trees on the sidewalk and cars parked at the curb, along the four sides.
        for e in range(4):
            a, b = curb[e], curb[(e + 1) % 4]
            la, lb = lot[e], lot[(e + 1) % 4]
            u = _unit(b - a)
            length = float(np.linalg.norm(b - a))
            inward = _unit((la + lb) / 2 - (a + b) / 2)
            sw = float(np.linalg.norm((la + lb) / 2 - (a + b) / 2))
            p_tree = min(1.0, 0.55 * style["tree_density"] * conf.occlusion)
            for s in np.arange(6.0, length - 6.0, rng.uniform(8.0, 12.0)):
                if rng.random() < p_tree:
                    add_tree(a + u * s + inward * min(sw / 2, 1.4))
            p_car = min(1.0, 0.3 * conf.occlusion)
            for s in np.arange(9.0, length - 9.0, 6.5):
                if rng.random() < p_car:
                    cars.append(_car_quad(a + u * s - inward * 1.25, u))
                    car_col.append(CAR_PALETTE[int(rng.integers(len(CAR_PALETTE)))])

    cars = np.array(cars).reshape(-1, 4, 2)
    car_col = np.array(car_col).reshape(-1, 3)
    # Ground capture: moved cars are either gone or slid along their axis (a different parking).
    moved = rng.random(len(cars)) < conf.cars_moved
    gone = moved & (rng.random(len(cars)) < 0.5)
    slide = (cars[:, 0] - cars[:, 1]) / CAR_LENGTH_M * rng.uniform(3.0, 9.0, (len(cars), 1)) \
        * rng.choice([-1.0, 1.0], (len(cars), 1))
    gcars = cars + np.where(moved & ~gone, 1.0, 0.0)[:, None, None] * slide[:, None, :]
    keep = ~gone

    sun_az = float(rng.uniform(110, 250))
    sun_el = float(rng.uniform(40, 65))
    g_az = (sun_az + conf.sun_change_deg * rng.choice([-1.0, 1.0])) % 360.0
    g_el = float(np.clip(sun_el + rng.uniform(-10, 10) * (conf.sun_change_deg > 0), 15, 75))

    noise = rng.uniform(-1, 1, (512, 512)).astype(np.float32)
    # Smooth a little so the texture reads as surface grain rather than pixel noise.
    noise = (noise + np.roll(noise, 1, 0) + np.roll(noise, 1, 1) + np.roll(np.roll(noise, 1, 0), 1, 1)) / 2.0

    bverts_a = np.concatenate(bverts) if bverts else np.zeros((0, 2))
    bstart_a = np.array(bstart, dtype=np.int64)
    if len(bh):
        owner = np.repeat(np.arange(len(bh)), np.diff(bstart_a))
        bbox = np.stack([np.full(len(bh), np.inf)] * 2 + [np.full(len(bh), -np.inf)] * 2, 1)
        np.minimum.at(bbox[:, 0], owner, bverts_a[:, 0])
        np.minimum.at(bbox[:, 1], owner, bverts_a[:, 1])
        np.maximum.at(bbox[:, 2], owner, bverts_a[:, 0])
        np.maximum.at(bbox[:, 3], owner, bverts_a[:, 1])
    else:
        bbox = np.zeros((0, 4))

    return World(
        size_m=L, seed=int(conf.seed), style=style,
        sun_aerial=(sun_az, sun_el), sun_ground=(g_az, g_el),
        block_curb=np.array(curbs).reshape(-1, 4, 2), block_lot=np.array(lots).reshape(-1, 4, 2),
        block_kind=np.array(kinds, dtype=np.int64),
        road_seg=np.array(segs).reshape(-1, 2, 2), road_seg_width=np.array(seg_w),
        mark_quads=np.array(marks).reshape(-1, 4, 2), mark_color=np.array(mark_col, float).reshape(-1, 3),
        bld_verts=bverts_a, bld_start=bstart_a, bld_height=np.array(bh),
        bld_facade=np.array(bfac).reshape(-1, 3), bld_roof=np.array(broof).reshape(-1, 3),
        bld_window=np.array(bwin).reshape(-1, 4), bld_bbox=bbox,
        roofbox_quads=np.array(rboxes).reshape(-1, 4, 2), roofbox_color=np.array(rcol).reshape(-1, 3),
        tree_xy=np.array(trees_xy).reshape(-1, 2), tree_r=np.array(trees_r),
        tree_zc=np.array(trees_zc), tree_color=np.array(trees_col).reshape(-1, 3),
        car_quads=cars, car_color=car_col, gcar_quads=gcars[keep], gcar_color=car_col[keep],
        noise=noise,
    )


def sample_cameras(world: World, n: int, rng: np.random.Generator, lo: float, hi: float,
                   clearance: float = 0.6) -> np.ndarray:
    """(n, 2) camera positions (m) on the roads, like a street-view car, inside ``[lo, hi]^2``.

    A camera drives in a lane: within ``width/2 - 3.5`` m of the centre line (so clear of the cars
    parked at the curb), and keeps ``clearance`` m from every car, trunk and canopy.
    """
    a, b = world.road_seg[:, 0], world.road_seg[:, 1]
    length = np.hypot(*(b - a).T)
    lateral = np.maximum(world.road_seg_width / 2 - 3.5, 0.0)
    inside = ((np.minimum(a, b) < hi) & (np.maximum(a, b) > lo)).all(axis=1)
    prob = np.where(inside, length, 0.0)
    if prob.sum() <= 0:
        raise ValueError("no road inside the camera area")
    prob = prob / prob.sum()
    cars = np.concatenate([world.car_quads.mean(axis=1), world.gcar_quads.mean(axis=1)])
    out = []
    tries = 0
    while len(out) < n:
        tries += 1
        if tries > 200 * n + 1000:
            raise ValueError(f"could not place {n} cameras (placed {len(out)})")
        g = int(rng.choice(len(prob), p=prob))
        u = (b[g] - a[g]) / length[g]
        p = a[g] + u * rng.uniform(0, length[g]) + np.array([-u[1], u[0]]) * rng.uniform(-1, 1) * lateral[g]
        if not ((p >= lo) & (p <= hi)).all():
            continue
        if len(cars) and np.min(np.hypot(*(cars - p).T)) < W_CAR_CLEAR + clearance:
            continue
        if len(world.tree_r) and np.min(np.hypot(*(world.tree_xy - p).T) - world.tree_r) < clearance:
            continue
        out.append(p)
    return np.array(out).reshape(-1, 2)


W_CAR_CLEAR = float(np.hypot(CAR_LENGTH_M, CAR_WIDTH_M) / 2)


def world_from_parts(buildings=(), trees=(), cars=(), size_m: float = 100.0, sun=(180.0, 45.0)) -> World:
    """A hand-made world (for tests and figures): no roads or blocks, just the given objects.

    buildings: iterable of ``(polygon (k, 2) m, height m)``; trees: ``(x, y, radius, centre
    height)``; cars: ``(x, y, heading_deg)``. Colours are fixed greys.
    """
    polys, hs = [], []
    for poly, h in buildings:
        poly = np.asarray(poly, float)
        polys.append(poly if _area(poly) > 0 else poly[::-1])
        hs.append(float(h))
    n = len(polys)
    verts = np.concatenate(polys) if polys else np.zeros((0, 2))
    start = np.concatenate([[0], np.cumsum([len(p) for p in polys])]).astype(np.int64)
    bbox = np.array([[p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()] for p in polys]).reshape(-1, 4)
    t = np.asarray(list(trees), float).reshape(-1, 4)
    cq = np.array([_car_quad(np.array([x, y]), np.array([np.sin(np.radians(a)), -np.cos(np.radians(a))]))
                   for x, y, a in cars]).reshape(-1, 4, 2)
    grey = np.full((n, 3), 150.0)
    return World(
        size_m=float(size_m), seed=0, style={"grass_tint": 0.0}, sun_aerial=tuple(sun), sun_ground=tuple(sun),
        block_curb=np.zeros((0, 4, 2)), block_lot=np.zeros((0, 4, 2)), block_kind=np.zeros(0, np.int64),
        road_seg=np.zeros((0, 2, 2)), road_seg_width=np.zeros(0),
        mark_quads=np.zeros((0, 4, 2)), mark_color=np.zeros((0, 3)),
        bld_verts=verts, bld_start=start, bld_height=np.array(hs), bld_facade=grey, bld_roof=grey * 0.8,
        bld_window=np.tile([3.0, 3.2, 0.5, 0.5], (n, 1)), bld_bbox=bbox,
        roofbox_quads=np.zeros((0, 4, 2)), roofbox_color=np.zeros((0, 3)),
        tree_xy=t[:, :2], tree_r=t[:, 2], tree_zc=t[:, 3], tree_color=np.tile([60.0, 110.0, 50.0], (len(t), 1)),
        car_quads=cq, car_color=np.full((len(cq), 3), 120.0), gcar_quads=cq, gcar_color=np.full((len(cq), 3), 120.0),
        noise=np.zeros((512, 512), np.float32),
    )

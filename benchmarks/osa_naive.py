"""Naive per-query, per-pair pure-Python OSA-CVL (SPEC sections 3 and 4).

This module is the speed baseline and an independent cross-check of the
vectorised core in ``slicecli.osa``.  It is written in the style of a
straightforward research script on purpose: plain lists, one query at a time,
one candidate pair at a time, the ``math`` module only.  The single exception
is the L1 refinement, which uses ``scipy.optimize.minimize(method="L-BFGS-B")``
started at the best candidate, as the public reference implementation does.

Conventions (SPEC 1): tile pixels, x east, y south; azimuths in degrees
clockwise from north; the unit vector of azimuth ``a`` is ``(sin a, -cos a)``.
"""

import math

# SPEC 4 constants of the public reference implementation.
X1 = 49.82
Y1 = 5.48496e-3
X2 = 126.474
Y2 = 3.59354e-4

SINGULAR_EPS = 1e-12  # |det| below this: the pair's rays do not intersect
OPPOSITE_MAX_DEG = 45.0  # opposite-slice rule: angle must be below this
ZERO_STEP = 1e-4  # zero handling: add index * ZERO_STEP


# ---------------------------------------------------------------------------
# SPEC 4: background model Q(theta)
# ---------------------------------------------------------------------------

def make_q(x1=X1, y1=Y1, x2=X2, y2=Y2):
    """Return Q(t) built from the four constants (SPEC 4)."""
    k = (y1 - y2) / (x1 - x2)
    b = y1 - k * x1
    x0 = -b / k
    int0 = x1 * y1 + (x0 - x1) * y1 / 2.0

    def q(t):
        if t < x1:
            return t * y1 / int0
        if t < x0:
            return (x1 * y1 + (y1 + k * t + b) * (t - x1) / 2.0) / int0
        return 1.0

    q.params = {"k": k, "b": b, "x0": x0, "int0": int0}
    return q


# ---------------------------------------------------------------------------
# small geometry helpers
# ---------------------------------------------------------------------------

def unit(az_deg):
    a = math.radians(az_deg)
    return (math.sin(a), -math.cos(a))


def angle_deg(ux, uy, vx, vy):
    """Angle in degrees, in [0, 180], between vectors u and v (both non-zero)."""
    cross = ux * vy - uy * vx
    dot = ux * vx + uy * vy
    return math.degrees(math.atan2(abs(cross), dot))


def circular_mean_unwrapped(headings):
    """SPEC 3.1: arithmetic mean after unwrapping to within +-180 of the circular mean.

    Each psi_i is moved by a whole number of turns only (psi_i + 360*m_i), towards the
    circular mean taken in [0, 360), so that without wrap-around the values are used
    unchanged and the result is bit-identical to the reference's plain mean.
    """
    s = 0.0
    c = 0.0
    for h in headings:
        s += math.sin(math.radians(h))
        c += math.cos(math.radians(h))
    cm = math.degrees(math.atan2(s, c)) % 360.0
    total = 0.0
    for h in headings:
        m = round((cm - h) / 360.0)
        total += h + 360.0 * m
    return total / len(headings)


def log10_comb_table(n):
    """log10 C(n, k) for k = 0..n; 0 for k >= n or k <= 0 (as in the reference)."""
    table = []
    for k in range(n + 1):
        if k <= 0 or k >= n:
            table.append(0.0)
        else:
            table.append(math.log10(math.comb(n, k)))
    return table


def l1_objective(xy, points, dirs):
    """sum_k |(x - x_k) d_y - (y - y_k) d_x| over the given points and unit directions."""
    x = xy[0]
    y = xy[1]
    total = 0.0
    for (px, py), (dx, dy) in zip(points, dirs):
        total += abs((x - px) * dy - (y - py) * dx)
    return total


def refine_l1(start, points, dirs):
    """L1 point-to-line refinement with L-BFGS-B from ``start`` (reference behaviour)."""
    from scipy.optimize import minimize  # the one place scipy is allowed

    res = minimize(lambda v: l1_objective(v, points, dirs), [start[0], start[1]],
                   method="L-BFGS-B")
    return (float(res.x[0]), float(res.x[1]))


# ---------------------------------------------------------------------------
# SPEC 3: OSA-CVL for one query
# ---------------------------------------------------------------------------

def candidate_for_pair(i, j, n, points, dirs):
    """SPEC 3.3: candidate camera position of pair (i, j), or None if invalid."""
    pix, piy = points[i]
    pjx, pjy = points[j]
    uix, uiy = dirs[i]
    ujx, ujy = dirs[j]
    if n % 2 == 0 and j - i == n // 2:
        vx = pjx - pix
        vy = pjy - piy
        if vx == 0.0 and vy == 0.0:
            return None
        if angle_deg(-uix, -uiy, vx, vy) < OPPOSITE_MAX_DEG:
            return ((pix + pjx) / 2.0, (piy + pjy) / 2.0)
        return None
    # p_i - t u_i = p_j - s u_j   <=>   -t u_i + s u_j = p_j - p_i
    a11, a12 = -uix, ujx
    a21, a22 = -uiy, ujy
    rx = pjx - pix
    ry = pjy - piy
    det = a11 * a22 - a12 * a21
    if abs(det) < SINGULAR_EPS:
        return None
    t = (rx * a22 - a12 * ry) / det
    s = (a11 * ry - rx * a21) / det
    if t >= 0.0 and s >= 0.0:
        return (pix - t * uix, piy - t * uiy)
    return None


def errors_at(c, points, dirs):
    """SPEC 3.4: theta_k in degrees at camera position c (180 when p_k == c)."""
    out = []
    for (px, py), (ux, uy) in zip(points, dirs):
        vx = px - c[0]
        vy = py - c[1]
        if vx == 0.0 and vy == 0.0:
            out.append(180.0)
        else:
            out.append(angle_deg(ux, uy, vx, vy))
    return out


def score_candidate(i, j, theta, n, q, lcnk):
    """SPEC 3.5: (score, inlier list) for one valid candidate with raw errors theta."""
    errs = list(theta)
    errs[i] = 0.0
    errs[j] = 0.0
    order = sorted(range(n), key=lambda m: errs[m])  # stable: ties keep slice order
    srt = [errs[m] for m in order]
    if srt[2] <= 0.0:
        for idx in range(2, n):
            if srt[idx] <= 0.0:
                srt[idx] += idx * ZERO_STEP
    best = math.inf
    best_k = None
    for k in range(3, n + 1):
        alpha = srt[k - 1]
        lg = (math.log10(n - 2) + (k - 2) * math.log10(q(alpha))
              + lcnk[k] + math.log10(k * (k - 1) // 2))
        if best_k is None or lg < best:
            best = lg
            best_k = k
    return best, order[:best_k]


def estimate_one(points, headings, x1=X1, y1=Y1, x2=X2, y2=Y2, tau=0.0, q=None, refine=True):
    """OSA-CVL for one query (SPEC 3).

    points: list of n (x, y) scene points in tile px; headings: list of n degrees.
    Returns dict with xy, heading, lg_nfa, inliers, accepted (plus diagnostics:
    candidate, theta at the best candidate, best_pair).  ``refine=False`` skips the
    L1 refinement (location = best candidate); used only to time the stages apart.
    """
    n = len(points)
    pts = [(float(p[0]), float(p[1])) for p in points]
    if q is None:
        q = make_q(x1, y1, x2, y2)
    lcnk = log10_comb_table(n)

    psi_bar = circular_mean_unwrapped([float(h) for h in headings])
    dirs = [unit(psi_bar + 360.0 * k / n) for k in range(n)]

    best_score = math.inf
    best_inl = None
    best_c = None
    best_pair = None
    best_theta = None
    for i in range(n if n >= 3 else 0):  # k runs over 3..n: no score exists for n < 3
        for j in range(i + 1, n):
            c = candidate_for_pair(i, j, n, pts, dirs)
            if c is None:
                continue
            theta = errors_at(c, pts, dirs)
            score, inl = score_candidate(i, j, theta, n, q, lcnk)
            if best_inl is None or score < best_score:
                best_score = score
                best_inl = inl
                best_c = c
                best_pair = (i, j)
                best_theta = theta

    heading = psi_bar % 360.0
    if heading >= 360.0:  # -tiny % 360 can round to 360.0
        heading = 0.0

    if best_inl is None:
        mx = sum(p[0] for p in pts) / n
        my = sum(p[1] for p in pts) / n
        return {"xy": (mx, my), "heading": heading, "lg_nfa": math.inf,
                "inliers": [], "accepted": False,
                "candidate": None, "theta": None, "best_pair": None}

    inl = sorted(best_inl)
    if refine and len(inl) > 2:
        ipts = [pts[m] for m in inl]
        idirs = [(-dirs[m][0], -dirs[m][1]) for m in inl]
        xy = refine_l1(best_c, ipts, idirs)
    else:
        xy = best_c
    return {"xy": xy, "heading": heading, "lg_nfa": best_score, "inliers": inl,
            "accepted": best_score < tau,
            "candidate": best_c, "theta": best_theta, "best_pair": best_pair}


def estimate_batch(xy_list, heading_list, **kw):
    """Loop estimate_one over queries; xy_list[q] is n points, heading_list[q] n degrees."""
    if "q" not in kw:
        kw["q"] = make_q(kw.get("x1", X1), kw.get("y1", Y1), kw.get("x2", X2), kw.get("y2", Y2))
    out = []
    for pts, hd in zip(xy_list, heading_list):
        out.append(estimate_one([(p[0], p[1]) for p in pts], list(hd), **kw))
    return out


def inlier_dirs(heading, inliers, n):
    """d_k = -u_k for the inliers, given the output heading (psi_bar)."""
    res = []
    for k in inliers:
        ux, uy = unit(heading + 360.0 * k / n)
        res.append((-ux, -uy))
    return res

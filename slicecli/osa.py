"""OSA-CVL: the a-contrario camera estimator of Slice-Loc (SPEC section 3). Pure, no I/O.

Input per query: the scene points ``p_i`` of its ``n`` slices (tile px) and the per-slice
camera-heading estimates ``psi_i`` (deg, clockwise from north). Output: camera position, heading,
lg NFA, inliers, and whether the result is 1-meaningful (``lg_nfa < tau``).

Everything is vectorised over the ``n(n-1)/2`` slice pairs and batched over queries; the only
Python loop is over chunks of queries (to bound memory at ``chunk * P * n`` floats).

Conventions (tile frame): ``x`` = column (east), ``y`` = row (south); azimuth ``a`` has the unit
vector ``(sin a, -cos a)``; slice ``k`` looks along azimuth ``psi_bar + 360 k / n``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from slicecli.nullmodel import BackgroundModel

__all__ = ["OSAResult", "estimate", "lg_comb_table", "lg_nfa_curve", "mean_heading",
           "geometric_errors", "candidates", "l1_objective", "l1_camera"]

# Added to errors that are exactly 0 from sorted position 2 on (SPEC 3.5): a candidate through
# three exactly collinear slices would otherwise give log10 Q(0) = -inf.
ZERO_STEP = 1e-4
# Opposite slices (j - i == n/2) give parallel rays; their midpoint is a candidate only if p_j lies
# within this angle (deg) of the backward ray of slice i.
OPPOSITE_MAX_DEG = 45.0
_SINGULAR = 1e-12
# L1 objective values within this relative tolerance of the minimum are one flat minimum.
L1_TIE = 1e-9


@dataclass
class OSAResult:
    """Result of :func:`estimate`. Leading axis ``Q`` (dropped for a single ``(n, 2)`` query).

    xy        (Q, 2)  camera position, tile px (refined by L1 over the inliers)
    heading   (Q,)    camera heading, deg in [0, 360)
    lg_nfa    (Q,)    log10 NFA of the best candidate; +inf when no candidate was valid
    inliers   (Q, n)  bool, slices of the best subset
    accepted  (Q,)    bool, lg_nfa < tau (1-meaningful for tau = 0)
    theta     (Q, n)  geometric error of every slice at the final ``xy``, deg in [0, 180]
    candidate (Q, 2)  best pair candidate before refinement, tile px (mean of points if none)
    valid     (Q,)    bool, at least one pair gave a valid candidate
    l1_start  (Q,)    L1 point-to-line objective over the inliers at ``candidate`` (px)
    l1_final  (Q,)    the same objective at ``xy`` (px); never larger than ``l1_start``
    """

    xy: np.ndarray
    heading: np.ndarray
    lg_nfa: np.ndarray
    inliers: np.ndarray
    accepted: np.ndarray
    theta: np.ndarray
    candidate: np.ndarray
    valid: np.ndarray
    l1_start: np.ndarray
    l1_final: np.ndarray
    tau: float = 0.0

    @property
    def n_inliers(self):
        return self.inliers.sum(axis=-1)


# ---------------------------------------------------------------------------------------------
# combinatorics
@lru_cache(maxsize=None)
def lg_comb_table(n_max: int) -> np.ndarray:
    """``T[n, k] = log10 C(n, k)`` for ``0 < k < n <= n_max``, else 0 (as the reference).

    Exact in float64: each entry is ``math.log10`` of the exact integer binomial, not a sum of
    logs or a ``lgamma`` approximation. Shape ``(n_max + 1, n_max + 1)``; read-only.
    """
    t = np.zeros((n_max + 1, n_max + 1), dtype=np.float64)
    for n in range(2, n_max + 1):
        for k in range(1, n):
            t[n, k] = math.log10(math.comb(n, k))
    t.setflags(write=False)
    return t


def lg_nfa_curve(sorted_errors, null: BackgroundModel, n: int | None = None):
    """lg eps(k) for k = 3..n from ascending errors (SPEC 3.5, zero handling included).

    sorted_errors: (..., n) ascending errors in deg, the candidate's own pair already set to 0.
    Returns (..., n - 2) array; entry ``m`` is ``lg eps(k = m + 3)``.
    """
    s = np.asarray(sorted_errors, dtype=np.float64)
    n = s.shape[-1] if n is None else n
    idx = np.arange(n, dtype=np.float64)
    bump = (s[..., 2:3] <= 0.0) & (s <= 0.0) & (idx >= 2)
    s = s + np.where(bump, idx * ZERO_STEP, 0.0)
    ks = np.arange(3, n + 1)
    table = lg_comb_table(max(n, 3))
    const = math.log10(n - 2) + table[n, ks] + table[ks, 2]
    with np.errstate(divide="ignore"):
        lq = np.log10(null.cdf(s[..., 2:]))
    return const + (ks - 2) * lq


# ---------------------------------------------------------------------------------------------
# geometry
def _unit(az_deg):
    a = np.deg2rad(az_deg)
    return np.stack([np.sin(a), -np.cos(a)], axis=-1)


def mean_heading(heading, mask=None):
    """Mean of headings after unwrapping each to within +-180 deg of their circular mean.

    heading: (..., n) deg; mask: optional (..., n) bool of slices to use (all if None; rows with
    an empty mask fall back to all). Returns (...) deg in [0, 360).
    """
    h = np.asarray(heading, dtype=np.float64)
    if mask is None:
        w = np.ones_like(h)
    else:
        w = np.asarray(mask, dtype=np.float64)
        empty = w.sum(axis=-1, keepdims=True) == 0
        w = np.where(empty, 1.0, w)
    r = np.deg2rad(h)
    c = np.mod(np.rad2deg(np.arctan2((w * np.sin(r)).sum(-1), (w * np.cos(r)).sum(-1))), 360.0)
    # shift by whole turns only, so headings without wrap-around keep their exact values and
    # the result is bit-identical to the reference's plain mean
    unwrapped = h - 360.0 * np.round((h - c[..., None]) / 360.0)
    return _wrap360((w * unwrapped).sum(-1) / w.sum(-1))


def _wrap360(a):
    a = np.mod(a, 360.0)
    return np.where(a >= 360.0, a - 360.0, a)  # mod of a tiny negative rounds up to 360.0


def _angle_deg(ux, uy, vx, vy):
    """Angle in deg between direction u and vector v, in [0, 180]; 180 where v = 0."""
    ang = np.rad2deg(np.arctan2(np.abs(ux * vy - uy * vx), ux * vx + uy * vy))
    return np.where((vx == 0.0) & (vy == 0.0), 180.0, ang)


def geometric_errors(points, u, cam):
    """theta_k (deg) of every slice at camera position(s).

    points: (..., n, 2) px; u: (..., n, 2) unit slice directions; cam: (..., m, 2) px.
    Returns (..., m, n).
    """
    v = points[..., None, :, :] - cam[..., :, None, :]
    uu = u[..., None, :, :]
    return _angle_deg(uu[..., 0], uu[..., 1], v[..., 0], v[..., 1])


def candidates(points, u):
    """Camera candidates from every slice pair i < j (lexicographic), SPEC 3.3.

    points, u: (Q, n, 2). Returns ``(cand (Q, P, 2), valid (Q, P), vertex (Q, P, 2),
    vertex_ok (P,))`` where ``vertex`` is the intersection of the two full lines (used by the L1
    refinement) and ``vertex_ok`` marks the non-parallel pairs.
    """
    n = points.shape[-2]
    I, J = np.triu_indices(n, 1)
    pi, pj = points[:, I], points[:, J]
    ui, uj = u[:, I], u[:, J]
    r = pj - pi
    det = -ui[..., 0] * uj[..., 1] + uj[..., 0] * ui[..., 1]
    opposite = 2 * (J - I) == n
    nonsing = np.abs(det) > _SINGULAR
    safe = np.where(nonsing, det, 1.0)
    t = (r[..., 0] * uj[..., 1] - uj[..., 0] * r[..., 1]) / safe
    s = (r[..., 0] * ui[..., 1] - ui[..., 0] * r[..., 1]) / safe
    vertex = pi - t[..., None] * ui
    valid_gen = nonsing & (t >= 0.0) & (s >= 0.0)
    # opposite pair: midpoint, if p_j lies ahead along slice i's backward ray (within 45 deg)
    back = _angle_deg(-ui[..., 0], -ui[..., 1], r[..., 0], r[..., 1])
    nonzero = (r[..., 0] != 0.0) | (r[..., 1] != 0.0)
    valid_opp = nonzero & (back < OPPOSITE_MAX_DEG)
    cand = np.where(opposite[:, None], 0.5 * (pi + pj), vertex)
    valid = np.where(opposite, valid_opp, valid_gen & ~opposite)
    vertex_ok = nonsing & ~opposite
    return cand, valid, vertex, vertex_ok


def l1_objective(xy, points, d, mask):
    """Sum over masked slices of |(x - x_k) d_y - (y - y_k) d_x| (px).

    xy: (..., m, 2); points, d: (..., n, 2) (d unit directions); mask: (..., n) bool.
    Returns (..., m).
    """
    dx = xy[..., :, None, 0] - points[..., None, :, 0]
    dy = xy[..., :, None, 1] - points[..., None, :, 1]
    dist = np.abs(dx * d[..., None, :, 1] - dy * d[..., None, :, 0])
    return np.where(mask[..., None, :], dist, 0.0).sum(-1)


def project_onto_hull(start, pts):
    """Nearest point to ``start`` (2,) in the convex hull of ``pts`` (m, 2), exactly.

    The hull's boundary edges are among the segments between pairs of points, and the nearest
    hull point of an outside ``start`` lies on the boundary; an inside ``start`` is its own
    projection, reached through any segment that passes through it only when it is one of the
    points, so callers include ``start`` in ``pts`` when it belongs to the set.
    """
    a = pts[:, None, :]
    ab = pts[None, :, :] - a  # (m, m, 2)
    den = (ab ** 2).sum(-1)
    t = np.where(den > 0, ((start - a) * ab).sum(-1) / np.where(den > 0, den, 1.0), 0.0)
    x = a + np.clip(t, 0.0, 1.0)[..., None] * ab
    d = ((x - start) ** 2).sum(-1)
    i, j = np.unravel_index(np.argmin(d), d.shape)
    return x[i, j]


def _refine_l1(points, u, vertex, vertex_ok, inliers, start):
    """Exact minimiser of the L1 point-to-line objective over the inliers.

    The objective is convex and piecewise linear, so its minimum is attained at a vertex of the
    arrangement of the inlier lines, i.e. at an intersection of two non-parallel inlier lines
    (all of which are the pair vertices already computed). Evaluating every such vertex and the
    start point gives the global minimum, never worse than the start. The minimum can be a whole
    segment or polygon (always so when the inliers are one opposite pair and one more slice: the
    summed distance to two parallel lines is constant between them); then the point of that set
    nearest the start is returned, which is where a local descent from the start would stop and
    which does not depend on rounding.

    points, u: (Q, n, 2); vertex: (Q, P, 2); vertex_ok: (Q, P); inliers: (Q, n); start: (Q, 2).
    Returns (xy (Q, 2), f_start (Q,), f_final (Q,)).
    """
    n = points.shape[-2]
    I, J = np.triu_indices(n, 1)
    d = -u
    usable = inliers[:, I] & inliers[:, J] & vertex_ok
    cand = np.concatenate([start[:, None, :], vertex], axis=1)  # (Q, 1+P, 2)
    f = l1_objective(cand, points, d, inliers)
    ok = np.concatenate([np.ones((len(start), 1), bool), usable], axis=1)
    f = np.where(ok, f, np.inf)
    fmin = f.min(axis=1, keepdims=True)
    tied = f <= fmin + L1_TIE * (1.0 + fmin)
    xy = cand[np.arange(len(start)), tied.argmax(axis=1)]
    for q in np.flatnonzero(tied.sum(axis=1) > 1):  # rare: a flat minimum
        xy[q] = project_onto_hull(start[q], cand[q, tied[q]])
    f1 = l1_objective(xy[:, None], points, d, inliers)[:, 0]
    return xy, f[:, 0], f1


def l1_camera(xy, heading, mask=None):
    """Camera from the given slices without outlier removal (the paper's ablation "step 1").

    The exact minimiser of the L1 point-to-line objective over the slices in ``mask`` (all by
    default), with the rays from the mean heading. xy: (Q, n, 2) px; heading: (Q, n) deg;
    mask: (Q, n) bool. Returns (Q, 2) px; flat minima resolve toward the points' mean.
    """
    p = np.asarray(xy, dtype=np.float64)
    h = np.asarray(heading, dtype=np.float64)
    Q, n = h.shape
    m = np.ones((Q, n), bool) if mask is None else np.asarray(mask, bool)
    u = _unit(mean_heading(h)[:, None] + 360.0 * np.arange(n) / n)
    _, _, vertex, vertex_ok = candidates(p, u)
    return _refine_l1(p, u, vertex, vertex_ok, m, p.mean(axis=1))[0]


# ---------------------------------------------------------------------------------------------
def _estimate_chunk(p, h, null, tau, heading_from, refine):
    Q, n, _ = p.shape
    rows = np.arange(Q)
    psi_bar = mean_heading(h)
    u = _unit(psi_bar[:, None] + 360.0 * np.arange(n) / n)  # (Q, n, 2)

    cand, valid, vertex, vertex_ok = candidates(p, u)  # (Q, P, 2), (Q, P)
    P = cand.shape[1]
    I, J = np.triu_indices(n, 1)
    theta = geometric_errors(p, u, cand)  # (Q, P, n)
    pr = np.arange(P)
    theta[:, pr, I] = 0.0  # the pair that made the candidate fits it by construction
    theta[:, pr, J] = 0.0
    s = np.sort(theta, axis=-1)
    curve = lg_nfa_curve(s, null, n)  # (Q, P, n-2)
    kbest = curve.argmin(axis=-1)  # first minimum wins
    score = np.take_along_axis(curve, kbest[..., None], axis=-1)[..., 0]
    score = np.where(valid, score, np.inf)
    best = score.argmin(axis=1)  # first pair wins ties
    has_valid = valid.any(axis=1)
    lg = np.where(has_valid, score[rows, best], np.inf)

    # inliers: the k smallest errors of the best candidate, ties kept in slice order
    order = np.argsort(theta[rows, best], axis=-1, kind="stable")
    k = kbest[rows, best] + 3
    inl_sorted = np.arange(n)[None, :] < k[:, None]
    inliers = np.zeros((Q, n), bool)
    np.put_along_axis(inliers, order, inl_sorted, axis=-1)
    inliers &= has_valid[:, None]

    start = np.where(has_valid[:, None], cand[rows, best], p.mean(axis=1))
    if refine:
        xy, f0, f1 = _refine_l1(p, u, vertex, vertex_ok, inliers, start)
        xy = np.where(has_valid[:, None], xy, start)
    else:
        xy = start
        f0 = f1 = l1_objective(start[:, None], p, -u, inliers)[:, 0]
    heading = psi_bar if heading_from == "all" else mean_heading(h, inliers)
    theta_final = geometric_errors(p, u, xy[:, None, :])[:, 0]
    return dict(xy=xy, heading=heading, lg_nfa=lg, inliers=inliers, accepted=lg < tau,
                theta=theta_final, candidate=start, valid=has_valid, l1_start=f0, l1_final=f1)


# Below this many queries the numpy path wins: numba's import and cache load cost ~0.5 s.
NUMBA_MIN_QUERIES = 512


def numba_available() -> bool:
    try:
        import numba  # noqa: F401  (availability probe)
    except ImportError:
        return False
    return True


def estimate(xy, heading, *, null: BackgroundModel | None = None, tau: float = 0.0,
             heading_from: str = "all", refine: bool = True, chunk: int = 2048,
             backend: str = "auto") -> OSAResult:
    """Estimate the camera pose from per-slice poses with OSA-CVL (SPEC section 3).

    Parameters
    ----------
    xy : (Q, n, 2) or (n, 2) array
        Scene point of every slice in tile pixels; slice ``i`` looks along
        ``psi + 360 i / n``. All queries of one call share ``n`` (>= 3).
    heading : (Q, n) or (n,) array
        Per-slice camera-heading estimate, deg clockwise from north.
    null : BackgroundModel, optional
        Background model Q; the reference constants when omitted.
    tau : float
        Acceptance threshold on lg NFA (accepted iff ``lg_nfa < tau``; 0 = 1-meaningful).
    heading_from : {"all", "inliers"}
        Camera heading = unwrapped mean of all slices (the paper) or of the inliers only.
    refine : bool
        L1 refinement of the location over the inliers (SPEC 3.7).
    chunk : int
        Queries per vectorised block of the numpy path (memory ~ ``chunk * n^3 * 8`` bytes).
    backend : {"auto", "numpy", "numba"}
        ``numba`` runs the compiled kernel (same semantics, ~10x faster); ``auto`` uses it for
        batches of at least ``NUMBA_MIN_QUERIES`` queries when numba is installed.

    Returns
    -------
    OSAResult; arrays lose the leading axis when a single ``(n, 2)`` query was given.

    Raises
    ------
    ValueError
        On shape mismatch, ``n < 3`` or non-finite input (naming the first bad query).
    """
    if heading_from not in ("all", "inliers"):
        raise ValueError(f"heading_from must be 'all' or 'inliers', got {heading_from!r}")
    p = np.asarray(xy, dtype=np.float64)
    h = np.asarray(heading, dtype=np.float64)
    single = p.ndim == 2
    if single:
        p, h = p[None], h[None]
    if p.ndim != 3 or p.shape[-1] != 2:
        raise ValueError(f"xy must have shape (Q, n, 2) or (n, 2), got {np.shape(xy)}")
    if h.shape != p.shape[:2]:
        raise ValueError(f"heading must have shape {p.shape[:2]} to match xy, got {np.shape(heading)}")
    Q, n = h.shape
    if n < 3:
        raise ValueError(f"OSA-CVL needs at least 3 slices per query, got {n}")
    bad = ~(np.isfinite(p).all(axis=(1, 2)) & np.isfinite(h).all(axis=1))
    if bad.any():
        raise ValueError(f"query {int(np.flatnonzero(bad)[0])}: non-finite scene point or heading")
    null = BackgroundModel.default() if null is None else null
    if backend not in ("auto", "numpy", "numba"):
        raise ValueError(f"backend must be 'auto', 'numpy' or 'numba', got {backend!r}")
    if backend == "auto":
        backend = "numba" if Q >= NUMBA_MIN_QUERIES and numba_available() else "numpy"
    if backend == "numba":
        from slicecli import _osa_numba

        out = _osa_numba.run(p, h, null, tau, heading_from, refine, lg_comb_table(max(n, 3)),
                             ZERO_STEP, OPPOSITE_MAX_DEG, L1_TIE)
        if single:
            out = {k: v[0] for k, v in out.items()}
        return OSAResult(**out, tau=float(tau))

    parts = [_estimate_chunk(p[a:a + chunk], h[a:a + chunk], null, tau, heading_from, refine)
             for a in range(0, Q, max(1, int(chunk)))]
    if not parts:  # Q == 0
        parts = [_estimate_chunk(p, h, null, tau, heading_from, refine)]
    out = {k: np.concatenate([d[k] for d in parts]) for k in parts[0]}
    if single:
        out = {k: v[0] for k, v in out.items()}
    return OSAResult(**out, tau=float(tau))

"""Compiled OSA-CVL kernel (numba): the same semantics as the numpy path in :mod:`slicecli.osa`.

Why a second implementation: the numpy path materialises ``Q * P * n`` temporaries a dozen
times and is memory-bound (~130 us per query at n = 12); a fused loop is ~10x faster. The
numpy path stays the readable statement of SPEC section 3, and the test suite checks that the
two agree on random and adversarial inputs. Imported lazily: numba's import and the first
compilation (cached on disk afterwards) cost seconds.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_DEG = 180.0 / math.pi


@njit(cache=True, inline="always")
def _angle(ux, uy, vx, vy):
    if vx == 0.0 and vy == 0.0:
        return 180.0
    return math.atan2(abs(ux * vy - uy * vx), ux * vx + uy * vy) * _DEG


@njit(cache=True, inline="always")
def _cdf(t, x1, y1, k, b, x0, int0):
    if t < 0.0:
        t = 0.0
    if t < x1:
        return t * (y1 / int0)
    if t < x0:
        return (x1 * y1 + (y1 + k * t + b) * (t - x1) / 2.0) / int0
    return 1.0


@njit(cache=True, inline="always")
def _cdf_inv(q, x1, y1, k, b, x0, int0):
    """Smallest t with Q(t) >= q (deg); +inf when q >= 1."""
    if q >= 1.0:
        return math.inf
    if q <= 0.0:
        return 0.0
    if q <= x1 * y1 / int0:
        return q * int0 / y1
    # (k/2) t^2 + ((y1 + b - k x1)/2) t + (x1 y1 - (y1 + b) x1/2 - q int0) = 0, root in [x1, x0]
    A = 0.5 * k
    B = 0.5 * (y1 + b - k * x1)
    C = x1 * y1 - 0.5 * (y1 + b) * x1 - q * int0
    disc = B * B - 4.0 * A * C
    if disc < 0.0:
        return x0
    r = (-B + math.sqrt(disc)) / (2.0 * A)
    r2 = (-B - math.sqrt(disc)) / (2.0 * A)
    t = r if x1 - 1e-9 <= r <= x0 + 1e-9 else r2
    return min(max(t, x1), x0)


@njit(cache=True)
def _mean_heading(h, w):
    n = h.shape[0]
    ws = 0.0
    for i in range(n):
        ws += w[i]
    if ws == 0.0:
        for i in range(n):
            w[i] = 1.0
        ws = float(n)
    ss = 0.0
    cs = 0.0
    for i in range(n):
        r = h[i] / _DEG
        ss += w[i] * math.sin(r)
        cs += w[i] * math.cos(r)
    c = (math.atan2(ss, cs) * _DEG) % 360.0
    acc = 0.0
    for i in range(n):
        acc += w[i] * (h[i] - 360.0 * np.round((h[i] - c) / 360.0))
    m = (acc / ws) % 360.0
    return m - 360.0 if m >= 360.0 else m


@njit(cache=True, nogil=True)
def osa_kernel(p, h, lgc, x1, y1, k, b, x0, int0, tau, refine, inlier_heading, zero_step, opp_max,
               l1_tie):
    """p: (Q, n, 2) px; h: (Q, n) deg; lgc: log10 C table. Returns the OSAResult arrays."""
    Q = p.shape[0]
    n = p.shape[1]
    out_xy = np.empty((Q, 2))
    out_h = np.empty(Q)
    out_lg = np.empty(Q)
    out_inl = np.zeros((Q, n), np.bool_)
    out_theta = np.empty((Q, n))
    out_cand = np.empty((Q, 2))
    out_valid = np.zeros(Q, np.bool_)
    out_f0 = np.empty(Q)
    out_f1 = np.empty(Q)

    ux = np.empty(n)
    uy = np.empty(n)
    th = np.empty(n)
    srt = np.empty(n)
    order = np.empty(n, np.int64)
    ones = np.ones(n)
    lg_n2 = math.log10(n - 2)
    const = np.empty(n + 1)
    thr = np.empty(n + 1)
    for kk in range(3, n + 1):
        const[kk] = lg_n2 + lgc[n, kk] + lgc[kk, 2]
    half = n // 2 if n % 2 == 0 else -1
    cos2_x0 = math.cos(x0 / _DEG) ** 2 if x0 > 90.0 else math.inf

    for q in range(Q):
        for i in range(n):
            ones[i] = 1.0
        psi = _mean_heading(h[q], ones)
        for i in range(n):
            a = (psi + 360.0 * i / n) / _DEG
            ux[i] = math.sin(a)
            uy[i] = -math.cos(a)

        best = math.inf
        bk = 0
        bi = -1
        bj = -1
        bcx = 0.0
        bcy = 0.0
        # A candidate can only beat `best` through a k with alpha_k < thr[k], where thr[k] solves
        # const[k] + (k-2) log10 Q(thr) = best. Errors above every threshold cannot matter, so
        # they skip the atan2, and ks failing their threshold skip the log10. Exact: whatever
        # is skipped could not have produced a strictly smaller score.
        for kk in range(3, n + 1):
            thr[kk] = math.inf
        thr_max = math.inf
        cos_max = -2.0
        for i in range(n - 1):
            pix = p[q, i, 0]
            piy = p[q, i, 1]
            for j in range(i + 1, n):
                rx = p[q, j, 0] - pix
                ry = p[q, j, 1] - piy
                if j - i == half:
                    if rx == 0.0 and ry == 0.0:
                        continue
                    if not (_angle(-ux[i], -uy[i], rx, ry) < opp_max):
                        continue
                    cx = pix + 0.5 * rx
                    cy = piy + 0.5 * ry
                else:
                    det = -ux[i] * uy[j] + ux[j] * uy[i]
                    if not (abs(det) > 1e-12):
                        continue
                    t = (rx * uy[j] - ux[j] * ry) / det
                    s = (rx * uy[i] - ux[i] * ry) / det
                    if not (t >= 0.0 and s >= 0.0):
                        continue
                    cx = pix - t * ux[i]
                    cy = piy - t * uy[i]
                for m in range(n):
                    if m == i or m == j:
                        srt[m] = 0.0
                        continue
                    vx = p[q, m, 0] - cx
                    vy = p[q, m, 1] - cy
                    cr = ux[m] * vy - uy[m] * vx
                    dt = ux[m] * vx + uy[m] * vy
                    # errors >= x0 all have Q = 1, and errors above every threshold cannot make
                    # this candidate win: their exact value is not needed (the inlier step
                    # recomputes the winner's errors exactly)
                    if dt < 0.0 and dt * dt >= cos2_x0 * (cr * cr + dt * dt) and (vx != 0.0 or vy != 0.0):
                        srt[m] = 180.0
                    elif cos_max > -2.0 and dt <= cos_max * math.sqrt(cr * cr + dt * dt) and (vx != 0.0 or vy != 0.0):
                        srt[m] = 180.0
                    else:
                        srt[m] = _angle(ux[m], uy[m], vx, vy)
                # insertion sort (n is small)
                for m in range(1, n):
                    v = srt[m]
                    z = m - 1
                    while z >= 0 and srt[z] > v:
                        srt[z + 1] = srt[z]
                        z -= 1
                    srt[z + 1] = v
                bump = srt[2] <= 0.0
                cmin = math.inf
                ck = 3
                for kk in range(3, n + 1):
                    al = srt[kk - 1]
                    if bump and al <= 0.0:
                        al = al + (kk - 1) * zero_step
                    if not (al < thr[kk]):
                        continue
                    if al >= x0:
                        val = const[kk]
                    else:
                        qv = _cdf(al, x1, y1, k, b, x0, int0)
                        lq = math.log10(qv) if qv > 0.0 else -math.inf
                        val = const[kk] + (kk - 2) * lq
                    if val < cmin:
                        cmin = val
                        ck = kk
                if cmin < best:
                    best = cmin
                    bk = ck
                    bi = i
                    bj = j
                    bcx = cx
                    bcy = cy
                    thr_max = 0.0
                    for kk in range(3, n + 1):
                        t_k = _cdf_inv(10.0 ** ((best - const[kk]) / (kk - 2)), x1, y1, k, b, x0, int0)
                        thr[kk] = t_k * (1.0 + 1e-9) + 1e-12  # slack: rounding never skips a winner
                        thr_max = max(thr_max, thr[kk])
                    # the cosine test resolves angles only down to ~1e-6 deg: below 0.01 deg it is
                    # not used (and a 1e-4 deg margin absorbs its rounding)
                    cos_max = math.cos((thr_max + 1e-4) / _DEG) if 0.01 <= thr_max < 180.0 else -2.0

        if bi < 0:
            mx = 0.0
            my = 0.0
            for i in range(n):
                mx += p[q, i, 0]
                my += p[q, i, 1]
            mx /= n
            my /= n
            out_xy[q, 0] = mx
            out_xy[q, 1] = my
            out_cand[q, 0] = mx
            out_cand[q, 1] = my
            out_lg[q] = math.inf
            out_h[q] = psi
            out_f0[q] = 0.0
            out_f1[q] = 0.0
            for m in range(n):
                out_theta[q, m] = _angle(ux[m], uy[m], p[q, m, 0] - mx, p[q, m, 1] - my)
            continue

        out_valid[q] = True
        out_lg[q] = best
        out_cand[q, 0] = bcx
        out_cand[q, 1] = bcy
        # inliers: bk smallest errors at the best candidate, ties in slice order (stable)
        for m in range(n):
            if m == bi or m == bj:
                th[m] = 0.0
            else:
                th[m] = _angle(ux[m], uy[m], p[q, m, 0] - bcx, p[q, m, 1] - bcy)
            order[m] = m
        for m in range(1, n):
            o = order[m]
            v = th[o]
            z = m - 1
            while z >= 0 and th[order[z]] > v:
                order[z + 1] = order[z]
                z -= 1
            order[z + 1] = o
        for m in range(bk):
            out_inl[q, order[m]] = True

        # L1 refinement: exact, over the vertices of the inlier-line arrangement (see osa.py)
        f0 = 0.0
        for m in range(n):
            if out_inl[q, m]:
                f0 += abs((bcx - p[q, m, 0]) * (-uy[m]) - (bcy - p[q, m, 1]) * (-ux[m]))
        fx = bcx
        fy = bcy
        fbest = f0
        if refine:
            # the start is candidate 0; minima within tolerance prefer the nearest to the start
            vx_list = np.empty(n * (n - 1) // 2 + 1)
            vy_list = np.empty(n * (n - 1) // 2 + 1)
            fv = np.empty(n * (n - 1) // 2 + 1)
            nv = 1
            vx_list[0] = bcx
            vy_list[0] = bcy
            fv[0] = f0
            fmin = f0
            for i in range(n - 1):
                if not out_inl[q, i]:
                    continue
                for j in range(i + 1, n):
                    if not out_inl[q, j] or j - i == half:
                        continue
                    det = -ux[i] * uy[j] + ux[j] * uy[i]
                    if not (abs(det) > 1e-12):
                        continue
                    rx = p[q, j, 0] - p[q, i, 0]
                    ry = p[q, j, 1] - p[q, i, 1]
                    t = (rx * uy[j] - ux[j] * ry) / det
                    vx = p[q, i, 0] - t * ux[i]
                    vy = p[q, i, 1] - t * uy[i]
                    f = 0.0
                    for m in range(n):
                        if out_inl[q, m]:
                            f += abs((vx - p[q, m, 0]) * (-uy[m]) - (vy - p[q, m, 1]) * (-ux[m]))
                    vx_list[nv] = vx
                    vy_list[nv] = vy
                    fv[nv] = f
                    nv += 1
                    if f < fmin:
                        fmin = f
            tol = fmin + l1_tie * (1.0 + fmin)
            nt = 0
            for c in range(nv):
                if fv[c] <= tol:
                    vx_list[nt] = vx_list[c]
                    vy_list[nt] = vy_list[c]
                    nt += 1
            fx = vx_list[0]
            fy = vy_list[0]
            if nt > 1:  # flat minimum: the point of the tied set's hull nearest the start
                dbest = math.inf
                for a in range(nt):
                    for c in range(a, nt):
                        abx = vx_list[c] - vx_list[a]
                        aby = vy_list[c] - vy_list[a]
                        den = abx * abx + aby * aby
                        t = 0.0
                        if den > 0.0:
                            t = ((bcx - vx_list[a]) * abx + (bcy - vy_list[a]) * aby) / den
                            t = min(max(t, 0.0), 1.0)
                        xx = vx_list[a] + t * abx
                        yy = vy_list[a] + t * aby
                        d = (xx - bcx) ** 2 + (yy - bcy) ** 2
                        if d < dbest:
                            dbest = d
                            fx = xx
                            fy = yy
            fbest = 0.0
            for m in range(n):
                if out_inl[q, m]:
                    fbest += abs((fx - p[q, m, 0]) * (-uy[m]) - (fy - p[q, m, 1]) * (-ux[m]))
        out_xy[q, 0] = fx
        out_xy[q, 1] = fy
        out_f0[q] = f0
        out_f1[q] = fbest
        if inlier_heading:
            w = np.zeros(n)
            for m in range(n):
                if out_inl[q, m]:
                    w[m] = 1.0
            out_h[q] = _mean_heading(h[q], w)
        else:
            out_h[q] = psi
        for m in range(n):
            out_theta[q, m] = _angle(ux[m], uy[m], p[q, m, 0] - fx, p[q, m, 1] - fy)

    out_acc = out_lg < tau
    return out_xy, out_h, out_lg, out_inl, out_acc, out_theta, out_cand, out_valid, out_f0, out_f1


PARALLEL_MIN_QUERIES = 4096  # below this, threads cost more than they save


def run(p, h, null, tau, heading_from, refine, lgc, zero_step, opp_max, l1_tie, threads=None):
    """The kernel over all queries; big batches split across threads (the kernel releases the
    GIL; every query is computed alone, so the split changes no bit of the result)."""
    import os

    keys = ("xy", "heading", "lg_nfa", "inliers", "accepted", "theta", "candidate", "valid",
            "l1_start", "l1_final")
    p, h = np.ascontiguousarray(p), np.ascontiguousarray(h)

    def kernel(a, b):
        return osa_kernel(p[a:b], h[a:b], lgc, null.x1, null.y1, null.k, null.b, null.x0, null.int0, float(tau),
                          bool(refine), heading_from == "inliers", zero_step, opp_max, l1_tie)

    Q = p.shape[0]
    if threads is None:
        threads = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    t = max(1, min(int(threads), Q // (PARALLEL_MIN_QUERIES // 2) or 1))
    if t == 1:
        return dict(zip(keys, kernel(0, Q)))
    from concurrent.futures import ThreadPoolExecutor

    cuts = np.linspace(0, Q, t + 1).astype(int)
    with ThreadPoolExecutor(t) as ex:
        parts = list(ex.map(lambda ab: kernel(*ab), zip(cuts[:-1], cuts[1:])))
    return dict(zip(keys, (np.concatenate([pt[i] for pt in parts]) for i in range(len(keys)))))

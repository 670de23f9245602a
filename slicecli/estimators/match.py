"""The calibrated slice decision: when a slice's match is evidence and when it is replaced by
the NFA's null (pure numpy, no I/O but :meth:`MatchCalibration.read` / :meth:`write`).

An estimator with a "no match" output (bev-net) gives per slice a **match logit** ``z`` (nats):
bev-net's ``z = LSE - b``, the log-sum-exp of the scaled scores over every searched heading and
cell minus the learned no-match logit, so that the network's own ``p(no match) = sigmoid(-z)``.
That probability was trained on the training cities; on a city the model never saw the same
``z`` does not mean the same (issue 30: at ``p(no match) >= 0.5`` two thirds of the rejected
right tiles were localized within 5 m). The calibration re-reads it, fitted on validation
cities only:

    p(match) = sigmoid(a z + a_peak peak + c)       (Platt: fitted by logistic regression)
    a slice is replaced  iff  1 - p(match) >= match_threshold

with ``peak`` the log share of the best cell in the estimator's softmax (<= 0; bev-net's
``match_peak``: how concentrated the evidence is), used when ``a_peak`` is not 0.

``a, c`` are fitted on slices labelled "right" against the rest, over every candidate tile of
the validation runs: a slice is right when its tile holds the camera and its own point, seen from
the true camera, lies within ``angle_deg`` of the slice's true viewing direction (the NFA's own
measure: the angle ``theta`` of SPEC 3 at the true pose), i.e. evidence the NFA should count; ``match_threshold`` is then chosen by the rule of
:func:`choose_threshold` on the same cities' NFA decisions. The identity calibration ``a = 1,
c = 0, match_threshold = 0.5`` is the uncalibrated decision.

A replaced slice gets the pair's seeded uniform points (:func:`slicecli.learned.negatives.null_points`):
each slice's decision depends on its own ``z`` alone, so under a wrong tile the slices stay as
independent as the background model assumes (no common hypothesis ties them).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError

WHAT = "slice-match calibration"


def _sigmoid(x):
    x = np.asarray(x, dtype=np.float64)
    return np.where(x >= 0, 1.0 / (1.0 + np.exp(-np.abs(x))), np.exp(-np.abs(x)) / (1.0 + np.exp(-np.abs(x))))


@dataclass(frozen=True)
class MatchCalibration:
    """``p(match) = sigmoid(a z + a_peak peak + c)``; replace iff ``1 - p(match) >=
    match_threshold`` (module doc)."""

    a: float = 1.0
    c: float = 0.0
    a_peak: float = 0.0  # 0: the match logit alone
    match_threshold: float = 0.5
    angle_deg: float = 10.0  # the label of the fit: a slice this close in angle at the true pose is "right"
    fitted_on: list = field(default_factory=list)  # the validation runs (informative)
    summary: dict = field(default_factory=dict)  # the fit's numbers (informative)

    def __post_init__(self):
        for k in ("a", "c", "a_peak", "match_threshold", "angle_deg"):
            v = getattr(self, k)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise SlicecliError(f"{WHAT}: {k} must be a finite number, got {v!r}")
        if not self.a > 0:  # a larger logit must stay more likely a match
            raise SlicecliError(f"{WHAT}: a must be positive, got {self.a!r}")
        if not 0.0 < self.match_threshold <= 1.0:  # 0 would replace every slice
            raise SlicecliError(f"{WHAT}: match_threshold must be in (0, 1], got {self.match_threshold!r}")

    def logit(self, z, peak=None) -> np.ndarray:
        """``a z + a_peak peak + c`` (any shape; ``peak`` the shape of ``z``, needed when
        ``a_peak`` is not 0), float64."""
        out = self.a * np.asarray(z, dtype=np.float64) + self.c
        if self.a_peak:
            if peak is None:
                raise SlicecliError(f"{WHAT}: this calibration weighs match_peak, which the run does not have")
            out = out + self.a_peak * np.asarray(peak, dtype=np.float64)
        return out

    def p_match(self, z, peak=None) -> np.ndarray:
        """Calibrated ``p(match)`` of match logits ``z`` (and peaks), float64."""
        return _sigmoid(self.logit(z, peak))

    def replaced(self, z, peak=None) -> np.ndarray:
        """Boolean, the shape of ``z``: the slices that get null points. Decided on the logit
        side (``a z + a_peak peak + c <= logit(1 - t)``) so that saturated probabilities still
        order right."""
        t = self.match_threshold
        lhs = self.logit(z, peak)
        # t = 1: 1 - p(match) >= 1 never holds for a finite logit
        return lhs <= (math.log((1.0 - t) / t) if t < 1.0 else -math.inf)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d, where="") -> "MatchCalibration":
        from slicecli.config import check_keys

        if not isinstance(d, dict):
            raise SlicecliError(f"{WHAT}: expected a JSON object", path=where or None)
        d = dict(check_keys(cls, d, WHAT, path=where or None))
        d["fitted_on"] = list(d.get("fitted_on") or [])
        d["summary"] = dict(d.get("summary") or {})
        return cls(**d)

    @classmethod
    def read(cls, path) -> "MatchCalibration":
        p = Path(path)
        try:
            d = json.loads(p.read_text())
        except FileNotFoundError:
            raise SlicecliError(f"{WHAT} not found", path=str(p)) from None
        except (OSError, ValueError) as e:
            raise SlicecliError(f"{WHAT}: not readable JSON ({e})", path=str(p)) from None
        try:
            return cls.from_dict(d, str(p))
        except SlicecliError as e:
            raise SlicecliError(str(e), path=str(p)) from None

    def write(self, path) -> Path:
        from slicecli.atomic import atomic_open

        p = Path(path)
        with atomic_open(p) as fh:  # json writes floats by repr: they read back bit-identical
            fh.write(json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")
        return p


IDENTITY = MatchCalibration()


def fit_platt(z, right, peak=None, l2: float = 1e-6, iters: int = 100) -> tuple:
    """``(a, c, a_peak)`` maximising the Bernoulli likelihood of ``right (N,)`` under
    ``sigmoid(a z + a_peak peak + c)`` (Newton's method on the logistic regression, a tiny ridge
    ``l2`` for separable data; ``a_peak = 0`` without ``peak``). ``z, peak (N,)`` finite."""
    z = np.asarray(z, dtype=np.float64)
    y = np.asarray(right, dtype=np.float64)
    if z.shape != y.shape or z.ndim != 1 or not len(z):
        raise SlicecliError(f"{WHAT}: need matching non-empty 1-d logits and labels")
    cols = [z] + ([np.asarray(peak, dtype=np.float64)] if peak is not None else [])
    if any(c.shape != z.shape for c in cols) or not all(np.isfinite(c).all() for c in cols):
        raise SlicecliError(f"{WHAT}: non-finite or mismatched match logits / peaks")
    if y.min() == y.max():
        raise SlicecliError(f"{WHAT}: every slice is labelled {'right' if y[0] else 'wrong'}: nothing to fit")
    X = np.stack(cols + [np.ones_like(z)], axis=1)

    def objective(w):  # the penalised negative log-likelihood: log(1 + e^t) - y t, overflow-free
        t = X @ w
        return float(np.sum(np.logaddexp(0.0, t) - y * t) + 0.5 * l2 * (w @ w))

    # start at the base rate (slopes 0): from there every Newton step is checked to lower the
    # objective. A full step from a poor start diverges where the logits sit far from 0 (bev-net
    # searched at 35 m: z ~ -5 +- 0.3, p(1 - p) ~ 0.007 at the identity, a slope of 2e11 came out)
    w = np.zeros(X.shape[1])
    w[-1] = math.log(y.mean() / (1.0 - y.mean()))
    f = objective(w)
    for _ in range(iters):
        p = _sigmoid(X @ w)
        g = X.T @ (p - y) + l2 * w
        H = (X * (p * (1 - p))[:, None]).T @ X + l2 * np.eye(X.shape[1])
        step = np.linalg.solve(H, g)
        t = 1.0
        while True:
            f_new = objective(w - t * step)
            if f_new <= f or t < 1e-8:
                break
            t *= 0.5
        w, f = w - t * step, f_new
        if np.max(np.abs(t * step)) < 1e-12 * (1 + np.max(np.abs(w))):
            break
    a, c = float(w[0]), float(w[-1])
    a_peak = float(w[1]) if peak is not None else 0.0
    if not a > 0:
        raise SlicecliError(f"{WHAT}: the fitted slope is {a:.3g}: on these runs a larger match logit is not "
                            "more often right (wrong labels or an estimator without evidence)")
    return a, c, a_peak


def redecide(raw_xy, z, null_xy, cal: MatchCalibration, peak=None) -> np.ndarray:
    """Scene points ``(..., n, 2)`` after the calibrated decision: ``raw_xy`` (the estimator's own
    points) where kept, ``null_xy`` (the pair's seeded uniform points) where replaced; ``z
    (..., n)`` the match logits, ``peak`` their peaks (when the calibration weighs them)."""
    rep = cal.replaced(z, peak)
    return np.where(rep[..., None], np.asarray(null_xy, dtype=np.float64), np.asarray(raw_xy, dtype=np.float64))


# The rule that chooses match_threshold, fixed before any model was measured with it (issue 30):
# on the validation cities' top-K runs, the threshold maximising the mean share of positive
# candidates accepted, among those whose mean share of wrong-place candidates accepted is at most
# MAX_WRONG and whose mean top-1 reference-validation RoTN is at least MIN_ROTN; ties -> the
# larger threshold (fewer slices kept); none feasible -> the one with the fewest wrong-place
# acceptances.
THRESHOLDS = tuple(round(0.01 * k, 2) for k in range(1, 100))
MAX_WRONG = 4.0  # %
MIN_ROTN = 90.0  # %


def choose_threshold(table: list) -> dict:
    """The row of ``table`` (dicts with ``match_threshold``, ``positives``, ``wrong``, ``rotn``:
    the means over the validation cities, %) that the rule above picks."""
    if not table:
        raise SlicecliError(f"{WHAT}: no thresholds measured")
    ok = [r for r in table if r["wrong"] <= MAX_WRONG and r["rotn"] >= MIN_ROTN]
    if ok:
        return max(ok, key=lambda r: (r["positives"], r["match_threshold"]))
    return min(table, key=lambda r: (r["wrong"], -r["positives"]))


def nfa_decisions(raw_xy, heading, z, null_xy, cal: MatchCalibration, *, peak=None, null=None, tau: float = 0.0,
                  heading_from: str = "all") -> tuple:
    """``(lg_nfa (P,), accepted (P,))`` of ``P`` pairs after the calibrated decision
    (:func:`redecide`), by the paper's OSA-CVL (:func:`slicecli.osa.estimate`); ``raw_xy (P, n,
    2)`` px, ``heading (P, n)`` deg, ``z (P, n)``, ``null_xy (P, n, 2)`` px, ``null`` the
    background model (None: SPEC 4's)."""
    from slicecli import osa

    r = osa.estimate(redecide(raw_xy, z, null_xy, cal, peak), np.asarray(heading, dtype=np.float64), null=null, tau=tau,
                     heading_from=heading_from)
    return np.asarray(r.lg_nfa, dtype=np.float64), np.asarray(r.accepted, dtype=bool)


def candidate_shares(accepted, positive, in_tile, rank) -> dict:
    """A top-K run's acceptance shares (%): ``positives`` of the positive candidates accepted,
    ``wrong`` of the candidates whose tile misses the camera (``in_tile`` false) accepted, and the
    top-1 reference validation of the rank-1 candidates (SPEC 6: TP positive and accepted, FP
    not positive and accepted): ``tpr`` = TP / (TP + FN) and ``rotn`` = TN / (TN + FP). NaN
    where a share has no candidates. Inputs (P,) arrays."""
    acc, pos, inside, top = (np.asarray(v, dtype=bool) for v in (accepted, positive, in_tile, np.asarray(rank) == 1))

    def pct(num, den):
        return float(100.0 * num / den) if den else float("nan")

    tp, fn = int((top & pos & acc).sum()), int((top & pos & ~acc).sum())
    fp, tn = int((top & ~pos & acc).sum()), int((top & ~pos & ~acc).sum())
    return {"positives": pct(int((pos & acc).sum()), int(pos.sum())),
            "wrong": pct(int((~inside & acc).sum()), int((~inside).sum())),
            "tpr": pct(tp, tp + fn), "rotn": pct(tn, tn + fp), "tp": tp, "fn": fn, "fp": fp, "tn": tn}


def right_slices(raw_xy, camera_xy, heading_deg, in_tile, angle_deg: float) -> np.ndarray:
    """The fit's labels ``(P, n)`` bool: slice ``i`` of a pair is right when the pair's tile holds
    the camera (``in_tile (P,)``) and the angle at the true camera ``camera_xy (P, 2)`` px between
    its point ``raw_xy (P, n, 2)`` px and its true viewing direction ``heading + 360 i / n`` deg
    clockwise from north (image y down, as :mod:`slicecli.osa`) is at most ``angle_deg``."""
    raw = np.asarray(raw_xy, dtype=np.float64)
    n = raw.shape[1]
    az = np.deg2rad(np.asarray(heading_deg, dtype=np.float64)[:, None] + 360.0 * np.arange(n) / n)
    ux, uy = np.sin(az), -np.cos(az)
    vx = raw[..., 0] - np.asarray(camera_xy, dtype=np.float64)[:, None, 0]
    vy = raw[..., 1] - np.asarray(camera_xy, dtype=np.float64)[:, None, 1]
    ang = np.rad2deg(np.arctan2(np.abs(ux * vy - uy * vx), ux * vx + uy * vy))
    ang = np.where((vx == 0.0) & (vy == 0.0), 180.0, ang)
    return (ang <= angle_deg) & np.asarray(in_tile, dtype=bool)[:, None]

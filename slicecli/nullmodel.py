"""Background model Q(theta) of the a-contrario test (SPEC section 4).

Under the null hypothesis a slice's geometric error ``theta`` (deg) has the piecewise density

    q(t) = y1                    for 0 <= t < x1
    q(t) = k*t + b               for x1 <= t < x0      (the line through (x1, y1) and (x2, y2))
    q(t) = 0                     for t >= x0           (x0 = -b/k, where the line reaches zero)

normalised by ``int0 = x1*y1 + (x0 - x1)*y1/2``. ``Q`` is its CDF. The model is data: the four
constants live in a small JSON file (``slicecli/data/null_default.json`` holds the reference
ones) that ``calibrate`` can re-fit and ``localize --null`` can load.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

_KEYS = ("x1", "y1", "x2", "y2")


@dataclass(frozen=True)
class BackgroundModel:
    """Piecewise-linear null density of the slice geometric error, in degrees."""

    x1: float
    y1: float
    x2: float
    y2: float
    name: str = "custom"
    description: str = field(default="", compare=False)

    def __post_init__(self):
        for key in _KEYS:
            value = getattr(self, key)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"background model: {key} must be a finite number, got {value!r}")
        if not (0 < self.x1 < self.x2):
            raise ValueError(f"background model: need 0 < x1 < x2, got x1={self.x1}, x2={self.x2}")
        if not (self.y1 > self.y2 >= 0):
            raise ValueError(f"background model: need y1 > y2 >= 0 (a decreasing line), got y1={self.y1}, y2={self.y2}")

    # --- derived constants (SPEC section 4) ---------------------------------------------------
    @property
    def k(self) -> float:
        """Slope of the linear part (1/deg^2, negative)."""
        return (self.y1 - self.y2) / (self.x1 - self.x2)

    @property
    def b(self) -> float:
        """Intercept of the linear part (1/deg)."""
        return self.y1 - self.k * self.x1

    @property
    def x0(self) -> float:
        """Error (deg) where the density reaches zero; Q = 1 from here on."""
        return -self.b / self.k

    @property
    def int0(self) -> float:
        """Integral of the unnormalised density over [0, x0]."""
        return self.x1 * self.y1 + (self.x0 - self.x1) * self.y1 / 2.0

    # --- evaluation ---------------------------------------------------------------------------
    def cdf(self, theta):
        """Q(theta): probability that a null slice error is <= theta.

        theta: array of errors in degrees (any shape); values below 0 give 0. Returns float64
        array of the same shape in [0, 1].
        """
        t = np.maximum(np.asarray(theta, dtype=np.float64), 0.0)
        flat = t * (self.y1 / self.int0)
        lin = (self.x1 * self.y1 + (self.y1 + self.k * t + self.b) * (t - self.x1) / 2.0) / self.int0
        return np.where(t < self.x1, flat, np.where(t < self.x0, lin, 1.0))

    def pdf(self, theta):
        """Normalised density q(theta)/int0 (1/deg), same shape as ``theta``."""
        t = np.asarray(theta, dtype=np.float64)
        dens = np.where(t < self.x1, self.y1, self.k * t + self.b)
        return np.where((t >= 0) & (t < self.x0), dens, 0.0) / self.int0

    # --- data file ----------------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {"name": self.name, "description": self.description,
                **{k: float(getattr(self, k)) for k in _KEYS}}

    def save(self, path) -> Path:
        from slicecli.atomic import atomic_open

        path = Path(path)
        with atomic_open(path) as fh:
            json.dump(self.to_dict(), fh, indent=2)
            fh.write("\n")
        return path

    @classmethod
    def from_dict(cls, data: dict, source: str = "background model") -> "BackgroundModel":
        if not isinstance(data, dict):
            raise ValueError(f"{source}: expected a JSON object with keys {', '.join(_KEYS)}")
        allowed = set(_KEYS) | {"name", "description", "derived"}
        unknown = sorted(set(data) - allowed)
        if unknown:
            raise ValueError(f"{source}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(allowed))}")
        missing = [k for k in _KEYS if k not in data]
        if missing:
            raise ValueError(f"{source}: missing key(s) {', '.join(missing)}")
        values = {}
        for k in _KEYS:
            v = data[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"{source}: {k} must be a number, got {v!r}")
            values[k] = float(v)
        return cls(**values, name=str(data.get("name", "custom")), description=str(data.get("description", "")))

    @classmethod
    def load(cls, path) -> "BackgroundModel":
        """Read a model file; problems raise :class:`slicecli.errors.SlicecliError` naming it."""
        from slicecli.errors import SlicecliError

        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise SlicecliError("background model file not found", path=path) from None
        except (OSError, UnicodeDecodeError) as exc:
            raise SlicecliError(f"cannot read background model ({exc.__class__.__name__})", path=path) from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SlicecliError(f"not valid JSON ({exc.msg})", path=path, line=exc.lineno) from None
        try:
            return cls.from_dict(data, source="background model")
        except ValueError as exc:
            raise SlicecliError(str(exc).removeprefix("background model: "), path=path) from None

    @classmethod
    def default(cls) -> "BackgroundModel":
        """The constants of the public reference implementation (SPEC section 4)."""
        return _default()


def _default() -> BackgroundModel:
    global _DEFAULT
    if _DEFAULT is None:
        text = resources.files("slicecli").joinpath("data/null_default.json").read_text(encoding="utf-8")
        _DEFAULT = BackgroundModel.from_dict(json.loads(text), source="slicecli/data/null_default.json")
    return _DEFAULT


_DEFAULT: BackgroundModel | None = None


def drop_two_smallest(group, theta) -> np.ndarray:
    """The null model's sample of a wrong-reference pair: its slice errors without the two that
    define the pose (SPEC 4). ``theta`` (S,) without the two smallest values of each ``group`` (S,) int label, in row
    order: a group's rows ranked by value, ties by row order (pandas' rank "first"); NaN values
    and negative labels (a missing key) are never kept. One sort, no per-group Python work."""
    group = np.asarray(group)
    theta = np.asarray(theta, dtype=float)
    n = len(theta)
    if not n:
        return theta.copy()
    bad = np.isnan(theta)
    order = np.lexsort((np.arange(n), np.where(bad, np.inf, theta), group))
    g = group[order]
    start = np.concatenate([[0], np.flatnonzero(g[1:] != g[:-1]) + 1])
    rank = np.arange(n) - np.repeat(start, np.diff(np.concatenate([start, [n]])))  # 0-based within the group
    keep = np.empty(n, bool)
    keep[order] = rank >= 2
    return theta[keep & ~bad & (group >= 0)]

"""The report stage's settings (:class:`ReportConf`, the recipe's ``[report]`` section) and its
input paths (:class:`ReportInputs`)."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from slicecli.execution.conf import ExecConf


def gallery_execution() -> ExecConf:
    """Where the HTML gallery's figures are drawn by default: a local pool of up to 4 processes."""
    return ExecConf(workers=max(1, min(4, os.cpu_count() or 1)))


@dataclass
class ReportConf:
    """Acceptance thresholds (lg NFA, dimensionless) and the GPS gate (m); the HTML page."""

    tau: float = 0.0  # accept iff lg NFA < tau
    tau_strict: float = -1.0  # the "Slice-Loc tau-1" row
    # the "+quarter" validation rows: a rank-1 reference is validated iff lg NFA < tau and the
    # estimate lies in the layout's positive square (VIGOR: the central quarter) widened by this (m;
    # 0 by the rule of docs/learned.md); None: no such rows
    quarter_margin_m: float | None = 0.0
    gps_radius_m: float | None = None  # None: the retrieval run's own gating columns
    html: bool = False  # also write html/index.html: tables, plots, failure gallery (slicecli.report.html)
    gallery_max: int = 50  # at most this many gallery cards per category
    execution: ExecConf = field(default_factory=gallery_execution)  # where the gallery's figures are drawn

    def __post_init__(self):
        from slicecli.errors import SlicecliError

        g = self.gallery_max
        q = self.quarter_margin_m
        if q is not None and (isinstance(q, bool) or not isinstance(q, (int, float)) or not q >= 0):
            raise SlicecliError(f"quarter_margin_m must be a number of metres >= 0 (or omitted), got {q!r}")
        if isinstance(g, bool) or not isinstance(g, int) or g < 0:
            raise SlicecliError(f"gallery_max must be an integer >= 0, got {g!r}")


@dataclass
class ReportInputs:
    """Paths of the report's input CSVs (their sidecars are found beside them)."""

    retrieval: Path
    loc: Path
    gt: Path
    random_loc: list = field(default_factory=list)
    accuracy_loc: Path | None = None  # a positives run for accuracy.csv (default: --loc's positive rows)
    # re-ranking models (calibrate --rerank) whose posterior@K rows the report adds, side by side
    # (e.g. one with the GPS distance and one without), computed over --loc's candidates
    rerank_models: list = field(default_factory=list)

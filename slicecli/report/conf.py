"""The report stage's settings (:class:`ReportConf`, the recipe's ``[report]`` section) and its
input paths (:class:`ReportInputs`)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class ReportConf:
    """Acceptance thresholds (lg NFA, dimensionless) and the GPS gate (m)."""

    tau: float = 0.0  # accept iff lg NFA < tau
    tau_strict: float = -1.0  # the "Slice-Loc tau-1" row
    gps_radius_m: float | None = None  # None: the retrieval run's own gating columns


@dataclass
class ReportInputs:
    """Paths of the report's input CSVs (their sidecars are found beside them)."""

    retrieval: Path
    loc: Path
    gt: Path
    random_loc: list = field(default_factory=list)
    accuracy_loc: Path | None = None  # a positives run for accuracy.csv (default: --loc's positive rows)

"""The paper's numbers that report.md prints beside ours, in separate, labelled tables (never as
our results): SPEC section 7 and the paper's ablation table. Rates in %, errors in m and deg."""

from __future__ import annotations

PAPER_RETRIEVED = [  # method, TP, FP, TN, FN, PoTN, RoTN, Acc, R@1, Avg (m)
    ("Retrieval", 15641, 9838, 0, 0, None, 0.0, 61.38, 61.38, 461.5),
    ("GPS-1km", 15641, 5906, 3932, 0, 100, 39.96, 76.82, 72.59, 61.1),
    ("Slice-Loc", 12698, 2303, 7535, 2943, 71.91, 76.59, 79.41, 84.64, 172.1),
    ("GPS-1km+Slice-Loc", 12698, 1438, 8400, 2943, 74.05, 85.38, 82.80, 89.82, 20.4),
]
PAPER_RANDOM = [("test", 82.81, 90.53, 86.51, 85.88), ("train", 90.42, 90.62, 90.52, 90.61)]
PAPER_ABLATION = [  # stage, loc mean, median, >10m %, ori mean, median, >10deg %, PoR %
    ("CCVPE", 3.36, 1.03, 8.64, 2.73, 1.71, 2.37, 100),
    ("Slice-Loc step 1", 3.18, 1.57, 6.71, 1.53, 0.85, 1.65, 100),
    ("Slice-Loc step 2", 2.31, 0.86, 5.61, 1.57, 0.83, 2.01, 100),
    ("Slice-Loc step 3, lg NFA < 0", 1.07, 0.73, 0.68, 1.14, 0.78, 0.46, 78.18),
    ("Slice-Loc step 3, lg NFA < -1", 0.89, 0.69, 0.24, 1.04, 0.75, 0.18, 66.70),
]

"""Regenerate the bundled slice-pose sample used by `make demo` and the tests:

    .venv/bin/python sample_data/slice_poses/make_sample.py

200 queries on 640-px tiles at 0.111262 m/px (VIGOR Chicago's scale): 70 % against the right
tile (oracle noise 4 px, 3 deg, 15 % outlier slices), 30 % against a wrong tile (all slices
outliers). Writes sample_poses.csv (SPEC 5.2, with ref_id) and sample_truth.csv.
"""

from pathlib import Path

import numpy as np

from slicecli.formats import float_text, write_slice_poses
from slicecli.estimators.oracle import OracleConf, oracle_slice_poses

HERE = Path(__file__).resolve().parent


def main(seed: int = 2026, count: int = 200):
    rng = np.random.default_rng(seed)
    conf = OracleConf()
    cam = rng.uniform(160, 480, (count, 2))
    psi = rng.uniform(0, 360, count)
    wrong = rng.random(count) < 0.3
    xy, hd, _ = oracle_slice_poses(cam, psi, conf, rng, wrong_reference=wrong)
    ids = [f"q{i:04d}" for i in range(count)]
    refs = [("wrong_" if w else "pos_") + q for q, w in zip(ids, wrong)]
    write_slice_poses(HERE / "sample_poses.csv", [(q, r, xy[i], hd[i], None) for i, (q, r) in enumerate(zip(ids, refs))])
    with open(HERE / "sample_truth.csv", "w") as fh:
        fh.write("query_id,x,y,heading,right_reference\n")
        for i, q in enumerate(ids):
            fh.write(f"{q},{float_text(cam[i, 0])},{float_text(cam[i, 1])},{float_text(psi[i])},"
                     f"{str(not wrong[i]).lower()}\n")


if __name__ == "__main__":
    main()

"""Benchmark (not a test): the paper's supervision table ("Impact of Supervision Type") for
bev-net checkpoints on a city they never saw: per-slice localization error (m: mean, median,
< 5 m) and orientation error (deg: mean, median, < 5 deg) of the argmax of the slice's score
volume, against the scene point (the paper's scene supervision) and against the camera (CCVPE's
camera supervision) of every slice, the positive tile only, with the trainer's validation
protocol (``bevnet.train.evaluate``: a seeded orientation noise per panorama, ``rotation_noise``
deg, slices whose anchor is outside the tile left out).

    .venv/bin/python benchmarks/slice_supervision.py --root R --city V1 --weights scene.pt \
        --weights camera.pt [--split same_area_test] [--limit 100] [--threads 1] [--json out.json]

The paper compares each model against its own kind of truth (scene model / scene point, camera
model / camera); the two cross rows are printed too.
"""

import argparse
import json
import os
from dataclasses import replace


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", required=True)
    ap.add_argument("--city", required=True)
    ap.add_argument("--weights", action="append", required=True)
    ap.add_argument("--split", default="same_area_test")
    ap.add_argument("--limit", type=int, default=100, help="first N panoramas of the split (0: all)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[v] = str(a.threads)
    import torch

    torch.set_num_threads(a.threads)
    from slicecli.datasets import read_split
    from slicecli.learned.bevnet.data import precompute
    from slicecli.learned.bevnet.model import load_bevnet
    from slicecli.learned.bevnet.train import BevNetTrainConf, evaluate
    from slicecli.learned.records import training_records

    records, _ = training_records(a.root, [a.city], a.split, None, a.limit or None)
    cam_h = float((read_split(a.root, a.city, a.split).info.meta or {}).get("camera_height_m", 2.5))
    out = []
    for w in a.weights:
        model, ckpt = load_bevnet(w)
        conf = BevNetTrainConf(**ckpt["config"]["train"])  # its slicing, noise and validation seed
        trained = conf.supervision
        vset = precompute(records, conf.slicing(), model.conf, {a.city: cam_h}, None, 0)
        for truth in ("scene", "camera"):
            m = evaluate(model, vset, replace(conf, supervision=truth))
            row = {"weights": w, "supervision": trained, "truth": truth, **m}
            out.append(row)
            print(f"{w} ({trained} supervision) against the {truth}: {m['slices']} slices, "
                  f"loc mean {m['mean_err_m']:.2f} m, median {m['median_err_m']:.2f} m, < 5 m "
                  f"{100 * m['share_lt5m']:.1f} %; ori mean {m['mean_ori_deg']:.2f} deg, median "
                  f"{m['median_ori_deg']:.2f} deg, < 5 deg {100 * m['share_ori_lt5deg']:.1f} %", flush=True)
    if a.json:
        with open(a.json, "w", encoding="utf-8") as fh:
            json.dump(out, fh, indent=1)


if __name__ == "__main__":
    main()

"""The one training loop's epoch plan: the seeded draws both slice families train on."""
import numpy as np

from slicecli.learned.trainer import panorama_epoch, slice_line, slice_metrics


def test_panorama_epoch_is_the_seeded_permutation_with_its_noise_and_per_panorama_rngs():
    steps = panorama_epoch(3, 2, 5, 2, 45.0)
    rng = np.random.default_rng([3, 2])
    order = rng.permutation(5)
    rots = rng.uniform(-45.0, 45.0, 5)
    assert [[i for i, _, _ in s] for s in steps] == [list(order[:2]), list(order[2:4]), list(order[4:])]
    for s in steps:
        for i, rot, r in s:
            assert rot == rots[i]
            assert r.random() == np.random.default_rng([3, 2, i]).random()
    # no orientation noise: zeros, and the permutation is the same draw
    quiet = panorama_epoch(3, 2, 5, 5, 0.0)
    assert [i for i, _, _ in quiet[0]] == list(order) and all(rot == 0.0 for _, rot, _ in quiet[0])


def test_slice_metrics_and_line():
    m = slice_metrics([np.array([1.0, 4.0]), np.array([6.0])], [np.array([2.0, 30.0]), np.array([20.0])])
    # errors 1, 4, 6 m: two under 5 m, one under 3 m; headings 2, 30, 20 deg: one under 5 deg
    assert m == {"slices": 3, "median_err_m": 4.0, "share_lt3m": 1 / 3, "mean_err_m": 11 / 3, "median_ori_deg": 20.0,
                 "share_lt5m": 2 / 3, "mean_ori_deg": 52 / 3, "share_ori_lt5deg": 1 / 3}
    assert slice_line(0, 2, {"loss": 1.5}, m, "camera") == ("epoch 1/2: loss 1.5000; val median camera error 4.00 m, "
                                                            "< 3 m 33.3 %, median heading error 20.0 deg")
    assert slice_line(1, 2, {}, {}) == "epoch 2/2: loss nan"


def test_worker_processes_prepare_the_same_steps(tmp_path):
    """--workers: the steps' samples built in 2 DataLoader processes train the same weights,
    bitwise (a sample depends on its step's seeded RNGs only), in the same step order."""
    import torch

    from learned import _ddp_worker
    from slicecli.learned.trainer import train

    runs = []
    for workers in (0, 2):
        fam = _ddp_worker.family("ccvpe")
        fam.conf.epochs = 1
        train(fam, _ddp_worker.ROOT, ["SynthA"], "same_area_train", "none", tmp_path / f"w{workers}.pt", threads=1,
              progress=False, workers=workers)
        runs.append((torch.load(tmp_path / f"w{workers}.pt", weights_only=True), fam.sizes))
    (a, sa), (b, sb) = runs
    assert sa == [2, 1] and sb == []  # the panoramas per step: prepared here, then in the workers
    assert all(torch.equal(a["state_dict"][k], v) for k, v in b["state_dict"].items())
    assert a["metrics"]["train"] == b["metrics"]["train"]


def test_resume_restores_the_grad_scaler(tmp_path, monkeypatch):
    """--amp fp16 keeps the grad scaler's state in the checkpoint: a resumed run goes on from the
    scale it reached, not from a fresh 2**16 (which costs skipped steps finding it again). A CPU
    scaler (the fp16 path itself needs CUDA) doubling every step stands in: after epoch 1 the
    scale is init * 2**steps, after the resumed epoch 2 init * 2**(2 steps); a resume that
    dropped the state would give init * 2**steps again. fp32 checkpoints carry no stepper entry."""
    import torch

    from learned import _ddp_worker
    from slicecli.learned import trainer

    class ScaledStepper(trainer.Stepper):
        def __init__(self, device="cpu", amp=None):
            super().__init__(device, amp)
            self.scaler = torch.amp.GradScaler("cpu", init_scale=4.0, growth_interval=1)

    out = tmp_path / "w.pt"
    assert trainer.Stepper("cpu", None).state_dict() == {}, "fp32 checkpoints would gain a stepper entry"
    monkeypatch.setattr(trainer, "Stepper", ScaledStepper)
    fam = _ddp_worker.family("ccvpe")
    fam.conf.epochs = 1
    trainer.train(fam, _ddp_worker.ROOT, ["SynthA"], "same_area_train", "none", out, threads=1, progress=False)
    steps = fam.stepper.updates
    ck = torch.load(out, weights_only=True)
    assert steps > 0 and ck["stepper"]["scaler"]["scale"] == 4.0 * 2 ** steps
    fam = _ddp_worker.family("ccvpe")
    fam.conf.epochs = 2
    trainer.train(fam, _ddp_worker.ROOT, ["SynthA"], "same_area_train", "none", out, ckpt=ck, start_epoch=1,
                  threads=1, progress=False)
    ck = torch.load(out, weights_only=True)
    assert ck["epoch"] == 1 and ck["stepper"]["scaler"]["scale"] == 4.0 * 2 ** (2 * steps), ck["stepper"]


def test_every_slice_family_checks_its_schedule():
    """The three slice families' train confs share check_panorama_schedule: an unknown supervision
    or an empty schedule is a one-line error in each (a family that dropped the call would train
    with it)."""
    import pytest

    from slicecli.errors import SlicecliError
    from slicecli.learned.bevnet.train import BevNetTrainConf
    from slicecli.learned.ccvpe.train import CCVPETrainConf
    from slicecli.learned.sliceloc.train import SliceLocTrainConf

    for cls in (BevNetTrainConf, CCVPETrainConf, SliceLocTrainConf):
        with pytest.raises(SlicecliError, match="supervision must be scene or camera"):
            cls(supervision="gps")
        with pytest.raises(SlicecliError, match="epochs and batch_panos must be >= 1"):
            cls(epochs=0)
        with pytest.raises(SlicecliError, match="epochs and batch_panos must be >= 1"):
            cls(batch_panos=0)

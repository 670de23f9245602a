"""bev-net training's refusals: settings a step would divide by or fail on are one-line errors
before any data is read."""
import pytest

pytest.importorskip("torch")

from slicecli.errors import SlicecliError  # noqa: E402
from slicecli.learned.bevnet import train as bevnet_train  # noqa: E402


def test_a_gpu_device_is_refused_before_training(tmp_path, monkeypatch):
    """Its inputs and search are CPU tensors: on a GPU the first step would fail with a device
    mismatch traceback; the refusal names the device and the fix, and reads no data."""
    monkeypatch.setattr(bevnet_train, "resolve_device", lambda spec=None: "cuda:0")
    with pytest.raises(SlicecliError) as e:
        bevnet_train.main(tmp_path / "no-data", ["C"], "train", "none", tmp_path / "w.pt", device="cuda")
    msg = str(e.value)
    assert "\n" not in msg and "CPU only" in msg and "cuda:0" in msg and "--device cpu" in msg, msg


def test_a_zero_heading_step_is_refused():
    """heading_step_deg divides the prior window into search bins: 0 was a ZeroDivisionError."""
    with pytest.raises(SlicecliError, match="heading_step_deg > 0"):
        bevnet_train.main("unused", ["C"], "train", "none", "w.pt", sets={"heading_step_deg": 0.0})

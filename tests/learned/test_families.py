"""Which family trains a --config, and on --resume the family of the checkpoint."""
import pytest

torch = pytest.importorskip("torch")

from slicecli.errors import SlicecliError  # noqa: E402
from slicecli.learned.families import checkpoint_family, trainer_for  # noqa: E402


def test_configs_dispatch_to_their_family(tmp_path):
    for config in ("tiny", "tiny-pano", "paper"):
        assert trainer_for(config).__name__ == "slicecli.learned.ccvpe.train"
    assert trainer_for("slice-loc").__name__ == "slicecli.learned.sliceloc.train"
    assert trainer_for("bev-net").__name__ == "slicecli.learned.bevnet.train"
    with pytest.raises(SlicecliError, match="unknown learned config"):
        trainer_for("big")
    # resuming: the checkpoint's family wins; no file yet: the config's
    ck = tmp_path / "w.pt"
    assert checkpoint_family(ck) is None and trainer_for("tiny", ck).__name__.endswith("ccvpe.train")
    torch.save({"config": {"model": {"name": "slice-loc"}}, "state_dict": {"a": torch.zeros(1)}}, ck)
    assert checkpoint_family(ck) == "slice-loc" and trainer_for("tiny", ck).__name__.endswith("sliceloc.train")
    torch.save({"config": {"model": {"name": "tiny"}}, "state_dict": {"a": torch.zeros(1)}}, ck)
    assert checkpoint_family(ck) == "ccvpe" and trainer_for("slice-loc", ck).__name__.endswith("ccvpe.train")
    torch.save({"config": {"model": {"name": "bev-net"}}, "state_dict": {"a": torch.zeros(1)}}, ck)
    assert checkpoint_family(ck) == "bev-net" and trainer_for("tiny", ck).__name__.endswith("bevnet.train")

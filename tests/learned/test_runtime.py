"""The shared torch runtime: precision settings, ``--amp`` checks, bf16 refusal (the CPU's bf16
units from /proc/cpuinfo flags), autocast."""

import contextlib

import pytest

torch = pytest.importorskip("torch")

from slicecli.errors import SlicecliError  # noqa: E402
from slicecli.learned import runtime  # noqa: E402


def test_amp_bf16_needs_bf16_units_and_fp16_needs_cuda():
    """A CPU without avx512_bf16 / amx_bf16 would emulate bf16 (slower than fp32): refused in
    one line naming the missing flags; fp16 needs CUDA's grad scaler; none: fp32."""
    assert runtime.check_amp(None, "cpu") is None
    with pytest.raises(SlicecliError,
                       match="--amp bf16: this CPU has no bf16 units \\(/proc/cpuinfo flags lack avx512_bf16 and amx_bf16\\)"):
        runtime.check_amp("bf16", "cpu", flags={"avx512f", "avx512_vnni"})
    assert runtime.check_amp("bf16", "cpu", flags={"avx512f", "amx_bf16"}) is torch.bfloat16
    assert runtime.check_amp("bf16", "cpu", flags={"avx512_bf16"}) is torch.bfloat16
    with pytest.raises(SlicecliError, match="--amp fp16 needs a CUDA device"):
        runtime.check_amp("fp16", "cpu")
    with pytest.raises(SlicecliError, match="--amp must be one of bf16, fp16"):
        runtime.check_amp("int8", "cpu")


def test_train_amp_bf16_on_this_cpu_is_one_line(capsys, tmp_path):
    """On this machine (no bf16 units, see the issue) ``train slice --amp bf16`` stops before any
    data is read; on a CPU with them it would train (nothing to check here then)."""
    from _helpers import run_cli

    if {"avx512_bf16", "amx_bf16"} & runtime.cpu_flags():
        pytest.skip("this CPU has bf16 units")
    code, _, err = run_cli(capsys, "train", "slice", "--root", tmp_path / "nowhere", "--city", "X", "--epochs", 1,
                           "--out", tmp_path / "w.pt", "--amp", "bf16", "--no-progress")
    assert code == 2 and err.count("\n") == 1 and "no bf16 units" in err, repr(err)
    assert not (tmp_path / "w.pt").exists()


def test_cpu_flags_reads_the_first_flags_line(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu avx2 avx512_bf16\nprocessor\t: 1\nflags\t\t: fpu\n")
    assert runtime.cpu_flags(str(info)) == {"fpu", "avx2", "avx512_bf16"}
    assert runtime.cpu_flags(str(tmp_path / "none")) == set()


def test_bf16_is_refused_in_one_line_naming_the_missing_cpu_features():
    with pytest.raises(SlicecliError) as e:
        runtime.check_bf16("cpu", "slice-loc", flags={"fpu", "avx2", "avx512f"})
    msg = str(e.value)
    assert "\n" not in msg and "avx512_bf16" in msg and "amx_bf16" in msg and "slice-loc" in msg
    for flag in runtime.CPU_BF16_FLAGS:  # either unit is enough
        runtime.check_bf16("cpu", "slice-loc", flags={"fpu", flag})


def test_precision_settings():
    assert runtime.runtime_settings({"device": "cpu"}, "m") == ("cpu", torch.float32)
    assert runtime.runtime_settings({"device": "cpu", "precision": "float64"}, "m") == ("cpu", torch.float64)
    # a model whose forward does not run under autocast does not take bf16 at all
    with pytest.raises(SlicecliError, match="float32, float64, got 'bf16'"):
        runtime.runtime_settings({"device": "cpu", "precision": "bf16"}, "m")
    with pytest.raises(SlicecliError, match="got 'half'"):
        runtime.runtime_settings({"device": "cpu", "precision": "half"}, "m", bf16=True)
    if not runtime.cpu_flags() & set(runtime.CPU_BF16_FLAGS):  # this machine: refused
        with pytest.raises(SlicecliError, match="no bf16 units"):
            runtime.runtime_settings({"device": "cpu", "precision": "bf16"}, "m", bf16=True)
    else:  # float32 weights, bf16 autocast
        assert runtime.runtime_settings({"device": "cpu", "precision": "bf16"}, "m", bf16=True)[1] == torch.float32


def test_autocast_is_bf16_only_for_bf16():
    assert isinstance(runtime.autocast("cpu", "float32"), contextlib.nullcontext)
    assert isinstance(runtime.autocast("cpu", None), contextlib.nullcontext)
    with runtime.autocast("cpu", "bf16"):
        y = torch.ones(2, 2) @ torch.ones(2, 2)
    assert y.dtype == torch.bfloat16


def test_training_autocast_is_the_runtime_one():
    """Stepper.autocast (train --amp: a torch dtype, or None for fp32) is runtime.autocast: the
    dtype's autocast on the device's type, nothing without one."""
    from slicecli.learned.trainer import Stepper

    assert isinstance(Stepper("cpu", None).autocast(), contextlib.nullcontext)
    with Stepper("cpu", torch.bfloat16).autocast():
        y = torch.ones(2, 2) @ torch.ones(2, 2)
    assert y.dtype == torch.bfloat16, "--amp bf16: the forward must run in bfloat16"
    with runtime.autocast("cpu", torch.float16):  # the dtype --amp fp16 gives (a Stepper with it wants CUDA)
        y = torch.ones(2, 2) @ torch.ones(2, 2)
    assert y.dtype == torch.float16, "--amp fp16: the forward must run in float16"

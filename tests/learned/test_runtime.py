"""The shared torch runtime: ``--amp`` checks (the CPU's bf16 units from /proc/cpuinfo flags)."""
import pytest

torch = pytest.importorskip("torch")

from slicecli.errors import SlicecliError  # noqa: E402
from slicecli.learned.runtime import check_amp, cpu_flags  # noqa: E402


def test_amp_bf16_needs_bf16_units_and_fp16_needs_cuda(tmp_path):
    """A CPU without avx512_bf16 / amx_bf16 would emulate bf16 (slower than fp32): refused in
    one line naming the missing flags; fp16 needs CUDA's grad scaler; none: fp32."""
    assert check_amp(None, "cpu") is None
    with pytest.raises(SlicecliError, match="no bf16 units \\(neither avx512_bf16 nor amx_bf16 in /proc/cpuinfo"):
        check_amp("bf16", "cpu", flags={"avx512f", "avx512_vnni"})
    assert check_amp("bf16", "cpu", flags={"avx512f", "amx_bf16"}) is torch.bfloat16
    assert check_amp("bf16", "cpu", flags={"avx512_bf16"}) is torch.bfloat16
    with pytest.raises(SlicecliError, match="--amp fp16 needs a CUDA device"):
        check_amp("fp16", "cpu")
    with pytest.raises(SlicecliError, match="--amp must be one of bf16, fp16"):
        check_amp("int8", "cpu")
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nflags\t\t: fpu avx512f amx_bf16\n")
    assert cpu_flags(info) == {"fpu", "avx512f", "amx_bf16"} and cpu_flags(tmp_path / "none") == set()


def test_train_amp_bf16_on_this_cpu_is_one_line(capsys, tmp_path):
    """On this machine (no bf16 units, see the issue) ``train slice --amp bf16`` stops before any
    data is read; on a CPU with them it would train (nothing to check here then)."""
    from _helpers import run_cli

    if {"avx512_bf16", "amx_bf16"} & cpu_flags():
        pytest.skip("this CPU has bf16 units")
    code, _, err = run_cli(capsys, "train", "slice", "--root", tmp_path / "nowhere", "--city", "X", "--epochs", 1,
                           "--out", tmp_path / "w.pt", "--amp", "bf16", "--no-progress")
    assert code == 2 and err.count("\n") == 1 and "no bf16 units" in err, repr(err)
    assert not (tmp_path / "w.pt").exists()

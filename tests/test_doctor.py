"""`slicecli doctor`: what the machine has and what slicecli will use there, with reasons."""
import json

from _helpers import run_cli
from slicecli import doctor
from slicecli.estimators.registry import REGISTRY


def test_the_report_covers_every_estimator_and_library():
    rep = doctor.main()
    assert set(rep) == {"slicecli", "machine", "packages", "binaries", "gpu", "estimators", "choices"}
    # an estimator added to the registry without a doctor row would show runs=None
    assert [e["name"] for e in rep["estimators"]] == sorted(REGISTRY)
    assert all(isinstance(e["runs"], bool) and e["why"] for e in rep["estimators"]), rep["estimators"]
    assert set(doctor.PACKAGES) <= set(rep["packages"]) and rep["packages"]["numpy"]["ok"]
    assert rep["machine"]["cores"] >= 1 and set(rep["machine"]["flags"]) == set(doctor.FLAGS)
    json.dumps(rep, allow_nan=False)  # --json must hold plain values only


def test_a_library_that_fails_to_import_is_reported_not_raised():
    assert doctor.package("no-such-distribution-xyz", "x") == {"version": None, "ok": False, "error": "not installed"}
    got = doctor.package("numpy", "slicecli_no_such_module_xyz")  # installed, but its import fails
    assert got["version"] and not got["ok"] and "ModuleNotFoundError" in got["error"]


def _machine(flags):
    return {"flags": {f: f in flags for f in doctor.FLAGS}, "cores": 2, "openblas_coretype": None}


def _packages(**ok):
    return {d: {"version": "1.0" if ok.get(d, True) else None, "ok": ok.get(d, True),
                "error": None if ok.get(d, True) else "not installed"} for d in doctor.PACKAGES}


def test_estimator_rows_follow_the_machine():
    """bf16 is offered only where the hardware has bf16 units; without torch the learned
    estimators do not run and say what to install; a GPU makes device=auto take CUDA."""
    cpu = {"cuda": False, "devices": []}
    rows = {e["name"]: e for e in doctor.estimators(_packages(), cpu, _machine({"avx2", "avx512_bf16"}))}
    assert "precision=bf16 possible (the CPU has avx512_bf16)" in rows["slice-loc"]["why"]
    assert rows["slice-loc"]["device"] == "cpu" and rows["slice-loc"]["precision"] == "float32"
    rows = {e["name"]: e for e in doctor.estimators(_packages(), cpu, _machine({"avx2"}))}
    assert "precision=bf16 refused here" in rows["slice-loc"]["why"]
    rows = {e["name"]: e for e in doctor.estimators(_packages(torch=False, onnxruntime=False), cpu, _machine(set()))}
    assert not rows["bev-net"]["runs"] and "slicecli[learned]" in rows["bev-net"]["why"]
    assert not rows["slice-loc"]["runs"] and rows["bev"]["runs"]
    gpu = {"cuda": True, "devices": ["X"], "bf16": True}
    rows = {e["name"]: e for e in doctor.estimators(_packages(), gpu, _machine(set()))}
    assert rows["ccvpe"]["device"] == "cuda" and rows["bev-net"]["device"] == "cpu"
    assert "the GPU has bf16" in rows["slice-loc"]["why"]


def test_choices_say_why(monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "torch" else real(name, *a))
    got = {c["what"]: c for c in doctor.choices(_packages(numba=False, ray=False, timm=False), _machine(set()))}
    assert got["locate's estimator"]["uses"] == "bev" and "needs torch" in got["locate's estimator"]["why"]
    assert got["OSA-CVL backend (auto)"]["uses"] == "numpy"
    assert got["ray executor"]["uses"] == "unavailable" and "slicecli[ray]" in got["ray executor"]["why"]
    assert "sample4geo" not in got["retrieval encoders"]["uses"]


def test_doctor_command(capsys):
    code, out, err = run_cli(capsys, "doctor", "--json")
    assert code == 0, err
    assert json.loads(out)["estimators"]
    code, out, err = run_cli(capsys, "doctor")
    assert code == 0, err
    assert "estimators on this machine" in out and "CPU flags" in out and "locate's estimator" in out


def test_install_hints_survive_the_terminal(capsys, monkeypatch):
    """rich reads '[onnx]' as markup: the printed hint must keep it (it printed "pip install
    'slicecli'")."""
    real = doctor.package
    monkeypatch.setattr(doctor, "package", lambda d, m: {"version": None, "ok": False, "error": "not installed"}
                        if d in ("onnxruntime", "ray") else real(d, m))
    code, out, err = run_cli(capsys, "doctor")
    assert code == 0, err
    assert "slicecli[onnx]" in out and "slicecli[ray]" in out

"""The shipped models and recipes by name: the catalog agrees with the folder, a name resolves
where a weights path is taken (a path always wins), and the commands take names."""
import json
from pathlib import Path

import pytest

from _helpers import run_cli
from slicecli.errors import SlicecliError
from slicecli.models import catalog
from slicecli.models import (MODELS, bundle_root, estimator_weights, get_model, models_dir, recipe_path, recipes,
                             resolve_weights, retrieval_encoder_for)

REPO = Path(__file__).resolve().parents[2]


def test_the_catalog_and_the_models_folder_agree():
    """Every shipped .pt has an entry and every entry its weights, card and background model: a
    model added to the folder without an entry (or an entry whose file was removed) fails here."""
    on_disk = {p.stem for p in models_dir().glob("*.pt")}
    assert on_disk == set(MODELS)
    for m in MODELS.values():
        assert m.path.is_file() and m.card.is_file(), m.name
        assert m.null_path is None or m.null_path.is_file(), m.name
        assert m.summary() and not m.summary().startswith("Model card"), m.name
        assert m.slice_model is None or m.slice_model in MODELS
        assert m.path.stat().st_size <= 5e6, "a shipped model is meant to be small (the wheel carries it)"
    assert get_model("bev_net").summary().startswith("learned features for bev's search")


def test_the_bundle_is_the_checkout_here():
    # an editable install reads the checkout's folders; a wheel carries them under slicecli/bundled
    assert bundle_root() == REPO
    assert set(recipes()) == {p.stem for p in (REPO / "recipes").glob("*.toml")}


def test_resolve_weights_a_path_wins_then_a_name(tmp_path, monkeypatch):
    shipped = str(models_dir() / "bev_net.pt")
    assert resolve_weights("bev_net") == shipped
    assert resolve_weights(None) is None and resolve_weights("") == ""
    # an unknown name is returned as given, so the estimator's own "not found" names it
    assert resolve_weights("no_such_model") == "no_such_model"
    assert resolve_weights("x.pt", tmp_path) == str(tmp_path / "x.pt")
    (tmp_path / "bev_net").write_bytes(b"mine")
    monkeypatch.chdir(tmp_path)
    assert resolve_weights("bev_net") == "bev_net"  # a file of that name here wins over the shipped model
    assert resolve_weights("bev_net", tmp_path) == str(tmp_path / "bev_net")


def test_estimator_weights_fill_the_shipped_default():
    shipped = {"weights": str(models_dir() / "bev_net_v3_30m.pt"),
               "calibration": str(models_dir() / "bev_net_v3_30m.match.json")}
    assert estimator_weights("bev-net", None) == shipped
    assert estimator_weights("bev-net", {"threads": 1}) == {**shipped, "threads": 1}
    assert estimator_weights("ccvpe", {"weights": "slice_tiny", "single_weights": "pano_tiny"}) == {
        "weights": str(models_dir() / "slice_tiny.pt"), "single_weights": str(models_dir() / "pano_tiny.pt")}
    assert estimator_weights("ccvpe", {}) == {}  # no shipped default: the estimator's own error stays
    assert estimator_weights("bev", {"range_m": 25}) == {"range_m": 25}


def test_a_same_named_file_here_does_not_replace_a_default_nobody_gave(tmp_path, monkeypatch):
    """bev-net with no weights takes the shipped file itself: a file or folder named bev_net in
    the working directory (a user's own training output) is not silently loaded instead."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "bev_net").mkdir()
    (tmp_path / "bev_net_v3_30m").mkdir()
    assert estimator_weights("bev-net", {}) == {"weights": str(models_dir() / "bev_net_v3_30m.pt"),
                                                "calibration": str(models_dir() / "bev_net_v3_30m.match.json")}
    # given: the path wins
    assert estimator_weights("bev-net", {"weights": "bev_net_v3_30m"}) == {"weights": "bev_net_v3_30m"}


def test_recipe_path_and_the_retrieval_encoder_of_a_name(tmp_path):
    assert recipe_path("sample") == REPO / "recipes" / "sample.toml"
    f = tmp_path / "sample"
    f.write_text("")
    assert recipe_path(f) == f  # a file wins
    with pytest.raises(SlicecliError, match="shipped: .*sample"):
        recipe_path(tmp_path / "nope.toml")
    assert retrieval_encoder_for("retrieval_polar_tiny") == "learned"
    assert retrieval_encoder_for("bev_net") == "polar"  # not a retrieval model
    assert retrieval_encoder_for(None) == "polar"


def test_bev_net_needs_no_weights_and_takes_a_name(capsys, tmp_path):
    """``localize --estimator bev-net`` without weights runs the shipped model (v3 at 30 m, with
    its calibration), bit for bit as with its name and with its path."""
    root = bundle_root() / "sample_data" / "vigor_synth"
    rows = []
    for i, extra in enumerate(([], ["--estimator-set", "weights=bev_net_v3_30m"],
                               ["--estimator-set", f"weights={models_dir() / 'bev_net_v3_30m.pt'}"])):
        out = tmp_path / f"loc{i}.csv"
        code, _, err = run_cli(capsys, "localize", "--root", root, "--city", "SynthB", "--estimator", "bev-net", *extra,
                               "--limit", 1, "--no-single-shot", "--no-progress", "--out", out)
        assert code == 0, err
        rows.append(out.read_text())
    assert rows[0] == rows[1] == rows[2]
    code, _, err = run_cli(capsys, "localize", "--root", root, "--city", "SynthB", "--estimator", "bev-net",
                           "--estimator-set", "weights=no_such_model", "--limit", 1, "--out", tmp_path / "bad.csv")
    assert code == 2 and "no_such_model" in err and len(err.strip().splitlines()) == 1


def test_retrieve_takes_a_shipped_model_by_name(capsys, tmp_path):
    root = bundle_root() / "sample_data" / "vigor_synth"
    code, _, err = run_cli(capsys, "retrieve", "--root", root, "--city", "SynthB", "--weights", "retrieval_polar_tiny",
                           "--encoder-opt", "threads=1", "--topk", 5, "--no-progress", "--out", tmp_path / "r.csv")
    assert code == 0, err
    assert "encoder learned" in err  # the name implied the learned encoder
    got = json.loads((tmp_path / "r.metrics.json").read_text())
    assert got["R@1"] == pytest.approx(75.0, abs=100 / 12 + 0.01)  # the card's REFERENCE R@1, one query of slack


def test_run_a_shipped_recipe_by_name_from_any_folder(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # no recipes/ here: the name finds the shipped one
    code, _, err = run_cli(capsys, "run", "sample", "--out", "s", "--no-print-report",
                           "--set", 'localize.estimator="oracle"', "--set", "localize.topk=1", "--set", "retrieve.topk=1",
                           "--set", "random.enabled=false")
    assert code == 0, err
    assert (tmp_path / "s" / "report.md").is_file()
    code, _, err = run_cli(capsys, "run", "no-such-recipe", "--out", "s2")
    assert code == 2 and "shipped: " in err and "sample" in err and len(err.strip().splitlines()) == 1


def test_models_lists_every_shipped_model(capsys):
    code, out, err = run_cli(capsys, "models", "--no-check", "--json")
    assert code == 0, err
    got = json.loads(out)
    assert [m["name"] for m in got["models"]] == list(MODELS)
    assert all(m["reference"] is None and m["bytes"] > 0 for m in got["models"])
    assert "sample" in got["recipes"]
    code, out, _ = run_cli(capsys, "models", "--no-check")
    assert code == 0 and all(name in out for name in MODELS) and "not run" in out
    code, _, err = run_cli(capsys, "models", "nope")
    assert code == 2 and "no shipped model 'nope'" in err


def test_the_default_estimator_falls_back_when_torch_does_not_import(monkeypatch):
    """A torch that is installed but fails to import (another build's binary) is no torch: the
    best estimator would fail later; bev is taken, saying why in one line."""
    import importlib

    from slicecli.models import default_estimator

    pytest.importorskip("torch")
    assert default_estimator()[0] == "bev-net"
    real = importlib.import_module

    def broken(name, *a, **kw):
        if name == "torch":
            raise OSError("libtorch_cpu.so: cannot open shared object file")
        return real(name, *a, **kw)

    monkeypatch.setattr(importlib, "import_module", broken)
    name, why = default_estimator()
    assert name == "bev" and "installed but does not import (OSError: libtorch_cpu.so" in why


def test_a_shipped_model_brings_its_calibration_unless_told_otherwise(tmp_path):
    """bev_net_v2's weights (by name or as the shipped path) bring its slice-match calibration;
    calibration=none gives the network's own decision; a given calibration wins (a path, or a
    shipped model's name for that model's own file); v1 has none; a copy of the weights elsewhere
    is the user's file and gets none."""
    v2, cal = str(models_dir() / "bev_net_v2.pt"), str(models_dir() / "bev_net_v2.match.json")
    assert estimator_weights("bev-net", {"weights": "bev_net_v2"})["calibration"] == cal
    assert estimator_weights("bev-net", {"weights": v2})["calibration"] == cal
    assert "calibration" not in estimator_weights("bev-net", {"calibration": "none"})
    # a recipe resolves its settings against its folder first: "none" must stay "none", not DIR/none
    assert resolve_weights("none", tmp_path) == "none"
    assert "calibration" not in estimator_weights("bev-net", {"calibration": resolve_weights("None", tmp_path)})
    assert "calibration" not in estimator_weights("bev-net", {"weights": "bev_net"})
    mine = tmp_path / "cal.json"
    mine.write_text("{}")
    assert estimator_weights("bev-net", {"calibration": str(mine)})["calibration"] == str(mine)
    assert estimator_weights("bev-net", {"weights": "bev_net", "calibration": "bev_net_v2"})["calibration"] == cal
    copy = tmp_path / "w.pt"
    copy.write_bytes(Path(v2).read_bytes())
    assert "calibration" not in estimator_weights("bev-net", {"weights": str(copy)})


def test_the_default_estimators_reason_names_the_card_of_its_default_weights():
    # the line `locate` / `doctor` print said "its card: bev_net_v2.md" after v3 became the default
    name, why = catalog.default_estimator()
    assert name == catalog.BEST_ESTIMATOR == "bev-net"
    card = catalog.MODELS[catalog.DEFAULT_WEIGHTS["bev-net"]].card
    assert f"(its card: {card.name})" in why and card.is_file()


def test_bev_net_v3_30m_is_v3s_weights_on_a_30m_bev():
    """Its card says: v3's weights bit for bit, only the search's BEV range changed (20 -> 30 m);
    a retrained or differently configured file under that name would make the card's table a lie."""
    torch = pytest.importorskip("torch")
    a = torch.load(models_dir() / "bev_net_v3.pt", map_location="cpu", weights_only=True)
    b = torch.load(models_dir() / "bev_net_v3_30m.pt", map_location="cpu", weights_only=True)
    assert a["state_dict"].keys() == b["state_dict"].keys()
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in a["state_dict"])
    ma, mb = a["config"]["model"], b["config"]["model"]
    assert (ma["range_m"], mb["range_m"]) == (20.0, 30.0)
    assert {k: v for k, v in ma.items() if k != "range_m"} == {k: v for k, v in mb.items() if k != "range_m"}

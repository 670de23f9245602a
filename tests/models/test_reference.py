"""The model cards' REFERENCE checks (slicecli.models.reference): every shipped model
reproduces its card here, and a card whose numbers the model does not reproduce fails."""
import shutil

import pytest

from slicecli.models import MODELS
from slicecli.models import catalog
from slicecli.models.reference import check

torch = pytest.importorskip("torch")


@pytest.mark.parametrize("name", list(MODELS))
def test_every_shipped_model_reproduces_its_card(name):
    """``localize`` / ``retrieve`` on the bundled sample with the shipped weights give the card's
    numbers within the float tolerance of another x86-64 CPU (reference.TOLERANCES says why)."""
    c = check(name)
    assert c.ok, c.detail


def _copy_models(tmp_path, monkeypatch):
    """The shipped models folder copied to ``tmp_path``, the catalog pointed at it."""
    dst = tmp_path / "models"
    shutil.copytree(catalog.models_dir(), dst)
    monkeypatch.setattr(catalog, "models_dir", lambda: dst)
    return dst


@pytest.mark.parametrize("name, old, new, what", [
    ("bev_net", "median slice scene-position error 7.85 m", "median slice scene-position error 7.95 m",
     "median slice error off"),
    ("bev_net", "REFERENCE no-match: 5 of 24", "REFERENCE no-match: 6 of 24", "no-match slices differ"),
    ("retrieval_tiny", "R@1 8.33 R@5 25.00", "R@1 16.67 R@5 25.00", "R@1"),
    # v2's stage-1 weights gave 66.67 here: a card left at them must fail
    ("retrieval_polar_tiny_v2", "R@1 75.00 R@5 100.00", "R@1 66.67 R@5 100.00", "R@1"),
    # v2's count is its calibration's: 7, the network's own p >= 0.5 count, must fail
    ("bev_net_v2", "REFERENCE no-match: 8 of 24", "REFERENCE no-match: 7 of 24", "no-match slices differ"),
    # v3's count is its calibration's as well: 7, the network's own count, must fail
    ("bev_net_v3", "REFERENCE no-match: 9 of 24", "REFERENCE no-match: 7 of 24", "no-match slices differ"),
    # the 30-m search's count is its own calibration's too: the network's own 22 must fail
    ("bev_net_v3_30m", "REFERENCE no-match: 7 of 24", "REFERENCE no-match: 22 of 24", "no-match slices differ"),
    ("bev_net_v3_30m", "median slice heading error 1.88 deg", "median slice heading error 2.52 deg", "median heading"),
])
def test_a_card_the_model_does_not_reproduce_fails(tmp_path, monkeypatch, name, old, new, what):
    """A check that cannot fail would bless any card: each broken number is caught, naming it."""
    dst = _copy_models(tmp_path, monkeypatch)
    card = dst / f"{name}.md"
    text = card.read_text()
    assert old in text
    card.write_text(text.replace(old, new))
    c = check(name)
    assert not c.ok and what in c.detail, c.detail


def test_a_card_without_its_line_fails(tmp_path, monkeypatch):
    dst = _copy_models(tmp_path, monkeypatch)
    card = dst / "retrieval_tiny.md"
    card.write_text(card.read_text().replace("REFERENCE:", "REF:"))
    c = check("retrieval_tiny")
    assert not c.ok and "lacks its REFERENCE line" in c.detail


def test_models_exits_non_zero_when_a_check_fails(tmp_path, monkeypatch, capsys):
    from _helpers import run_cli

    dst = _copy_models(tmp_path, monkeypatch)
    card = dst / "retrieval_tiny.md"
    card.write_text(card.read_text().replace("R@1 8.33 R@5 25.00", "R@1 16.67 R@5 25.00"))
    code, out, err = run_cli(capsys, "models", "retrieval_tiny", "retrieval_polar_tiny")
    assert code == 1, err
    assert "FAIL" in out and "pass" in out

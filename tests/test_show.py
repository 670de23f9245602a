import pandas as pd

from _helpers import run_cli
from localize.test_stage import SAMPLE, CITY


def test_show_draws_a_figure(tmp_path, capsys):
    out = tmp_path / "loc.csv"
    assert run_cli(capsys, "localize", "--root", SAMPLE, "--city", CITY, "--estimator", "oracle", "--limit", 1,
                   "--out", out)[0] == 0
    q = pd.read_csv(out, dtype=str).query_id[0]
    png = tmp_path / "fig.png"
    code, _, err = run_cli(capsys, "show", "--loc", out, "--query", q, "--out", png)
    assert code == 0, err
    import cv2

    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 500 and img.shape[1] > 800
    assert img.std() > 20  # not a blank canvas
    code, _, err = run_cli(capsys, "show", "--loc", out, "--query", "nope", "--out", tmp_path / "x.png")
    assert code != 0 and "query nope" in err and not (tmp_path / "x.png").exists()

"""report plots: what precision_share.png draws, read back from its figure."""
import numpy as np
import pandas as pd

from slicecli.report.metrics import oracle_rows, selection_metrics
from slicecli.report.plots import plot_precision_share, precision_share_figure


def test_precision_share_draws_each_curve_its_point_and_the_oracle():
    loc = pd.DataFrame({"query_id": ["a", "a", "b", "b", "c"], "rank": [1, 2, 1, 2, 1],
                        "ref_id": ["A1", "A2", "B1", "B2", "C1"], "right": [False, True, True, False, False],
                        "loc_err_m": [50.0, 1.0, 2.0, 60.0, 70.0], "lg_nfa": [-3.0, -1.0, -2.0, 1.0, 0.5]})
    qs = ["a", "b", "c", "d"]
    top = loc[loc["rank"] == 1]
    rows = [{"method": "Slice-Loc", **selection_metrics(top, loc, qs, top["lg_nfa"].to_numpy() < 0,
                                                        score="lg_nfa")}]
    sel = pd.DataFrame({"query_id": ["a", "b", "c"], "ref_id": ["A2", "B1", "C1"], "posterior": [0.9, 0.6, 0.2]})
    rows.append({"method": "rerank", **selection_metrics(sel, loc, qs, sel["posterior"].to_numpy() >= 0.5,
                                                         score="posterior")})
    rows += oracle_rows(loc, qs, 2)
    ax = precision_share_figure(rows).axes[0]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    # lg NFA -3 (a, wrong), -2 (b, right), 0.5 (c, wrong) over 4 queries
    nfa = lines["Slice-Loc (lg NFA threshold)"]
    assert np.allclose(nfa.get_xdata(), [25, 50, 75]) and np.allclose(nfa.get_ydata(), [0, 50, 100 / 3]), \
        "the lg NFA curve must accept the lowest lg NFA first, over all 4 queries"
    post = lines["rerank (posterior threshold)"]
    assert np.allclose(post.get_xdata(), [25, 50, 75]) and np.allclose(post.get_ydata(), [100, 100, 200 / 3]), \
        "the posterior curve must accept the highest posterior first"
    points = [(ln.get_xdata()[0], ln.get_ydata()[0]) for ln in ax.get_lines() if ln.get_marker() == "o"]
    assert np.allclose(points, [(50, 50), (50, 100)]), "each row's operating point (its own threshold)"
    assert np.allclose(lines["oracle@2: positive in the top 2"].get_xydata(), [[50, 100]]), \
        "oracle@2: a and b of 4 queries, at precision 100 %"
    assert plot_precision_share(rows)[:8] == b"\x89PNG\r\n\x1a\n"
    assert plot_precision_share([{"method": "Retrieval"}])[:8] == b"\x89PNG\r\n\x1a\n"  # nothing to sweep

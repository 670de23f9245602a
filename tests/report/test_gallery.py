"""report gallery: which pairs get a card, worked out by hand on the tables of
tests/report/test_studies.make_inputs, the cap per category, and safe figure names."""
import pandas as pd
import pytest
from report.test_studies import T, make_inputs

from slicecli.report.gallery import CATEGORIES, choose, figure_name
from slicecli.report.inputs import load_inputs

EVIL = "<img src=x onerror=alert(1)>"


def _cards(cards, cat):
    c = cards[cards["category"] == cat]
    return list(zip(c["query_id"], c["ref_id"]))


def test_categories_of_the_hand_made_study(tmp_path):
    """tau 0 on make_inputs' candidates: rank 1 is q1/A (-5, right), q2/E (-2, wrong), q3/F (2, wrong),
    q4/D (0.5, right): one FP (q2/E), one FN (q4/D); accepted right pairs q2/B (2 m) and q1/A (1 m);
    the re-ranking (lowest meaningful lg NFA) moves q2 E -> B (wrong to right) and q3 F -> E (wrong to wrong)."""
    d = load_inputs(make_inputs(tmp_path))
    cards, totals = choose(d.loc, 0.0, 50)
    assert _cards(cards, "false_positive") == [("q2", T["E"])], "a wrong rank-1 tile accepted is a false positive"
    assert _cards(cards, "false_negative") == [("q4", T["D"])], "a right rank-1 tile rejected is a false negative"
    assert _cards(cards, "largest_error") == [("q2", T["B"]), ("q1", T["A"])], "largest error first, any rank"
    assert _cards(cards, "rerank_wrong_to_right") == [("q2", T["B"])]
    assert _cards(cards, "rerank_wrong_to_wrong") == [("q3", T["E"])]
    assert _cards(cards, "rerank_right_to_wrong") == []
    r = cards[cards["category"] == "rerank_wrong_to_right"].iloc[0]
    assert (r["from_ref"], r["from_rank"], r["from_lg_nfa"]) == (T["E"], 1, -2.0), "the rank-1 pair it replaced"
    assert totals == {"false_positive": 1, "false_negative": 1, "largest_error": 2, "rerank_right_to_wrong": 0,
                      "rerank_wrong_to_right": 1, "rerank_wrong_to_wrong": 1}
    order = cards["category"].tolist()
    assert order == sorted(order, key=list(CATEGORIES).index), "cards come in the page's category order"
    # a stricter tau: q2/E (-2) is no longer accepted -> no FP; q1/A (-5) still accepted
    cards, totals = choose(d.loc, -3.0, 50)
    assert totals["false_positive"] == 0 and _cards(cards, "largest_error") == [("q2", T["B"]), ("q1", T["A"])]
    assert _cards(cards, "false_negative") == [("q4", T["D"])]


def _many(n_fp, n_flip):
    """n_fp queries whose wrong rank-1 tile is accepted (lg NFA -1 - i/10) before a rejected
    right rank-2 one (not a false negative: not rank 1), and n_flip queries whose rejected right
    rank-1 tile (lg NFA 0.5) loses to an accepted wrong rank-2 one."""
    rows = []
    for i in range(n_fp):
        rows += [(f"f{i:03d}", "w", 1, -1.0 - i / 10, 100.0 + i, False), (f"f{i:03d}", "p", 2, 1.0, 3.0, True)]
    for i in range(n_flip):
        rows += [(f"r{i:03d}", "p", 1, 0.5, 1.0, True), (f"r{i:03d}", "w2", 2, -2.0 - i, 300.0, False)]
    return pd.DataFrame(rows, columns=["query_id", "ref_id", "rank", "lg_nfa", "loc_err_m", "right"])


def test_cap_per_category():
    """At most cap cards per category, the first ones in the category's order; totals count them all."""
    loc = _many(120, 7)
    cards, totals = choose(loc, 0.0, 50)
    fp = cards[cards["category"] == "false_positive"]
    assert len(fp) == 50 and totals["false_positive"] == 120, "the cap must cut a category to 50 cards"
    assert fp["query_id"].tolist() == [f"f{i:03d}" for i in range(119, 69, -1)], "lowest lg NFA first"
    rw = cards[cards["category"] == "rerank_right_to_wrong"]
    assert totals["rerank_right_to_wrong"] == 7 and len(rw) == 7
    assert rw["query_id"].tolist() == [f"r{i:03d}" for i in range(6, -1, -1)] and set(rw["ref_id"]) == {"w2"}
    assert totals["false_negative"] == 7, "the rejected right rank-1 tiles are false negatives too"
    cards, totals = choose(loc, 0.0, 3)
    assert cards.groupby("category").size().to_dict() == {"false_negative": 3, "false_positive": 3,
                                                           "rerank_right_to_wrong": 3}
    cards, totals = choose(loc, 0.0, 0)
    assert len(cards) == 0 and totals["false_positive"] == 120


def test_the_posterior_rule_s_picks_drive_the_re_ranking_cards():
    """With a posterior selection (localize --rerank-model) the re-ranking cards show that rule's
    changes, not the nfa rule's: here it keeps q2's rank-1 tile E (the nfa rule moves it to B)
    and moves q4 D -> C, so the cards would be wrong if the nfa rule still chose them."""
    loc = pd.DataFrame([("q2", "E", 1, -2.0, 300.0, False), ("q2", "B", 2, -4.0, 2.0, True),
                        ("q4", "D", 1, 0.5, 1.0, True), ("q4", "C", 2, 3.0, 250.0, False)],
                       columns=["query_id", "ref_id", "rank", "lg_nfa", "loc_err_m", "right"])
    nfa_cards, _ = choose(loc, 0.0, 50)
    assert _cards(nfa_cards, "rerank_wrong_to_right") == [("q2", "B")], "the nfa rule: lowest meaningful lg NFA"
    picks = pd.DataFrame({"query_id": ["q2", "q4"], "ref_id": ["E", "C"], "posterior": [0.4, 0.7],
                          "rerank_accepted": ["false", "true"]})
    cards, totals = choose(loc, 0.0, 50, picks=picks)
    assert _cards(cards, "rerank_wrong_to_right") == [] and _cards(cards, "rerank_right_to_wrong") == [("q4", "C")]
    assert totals["rerank_right_to_wrong"] == 1 and totals["rerank_wrong_to_wrong"] == 0
    r = cards[cards["category"] == "rerank_right_to_wrong"].iloc[0]
    assert (r["from_ref"], r["rank"], r["loc_err_m"]) == ("D", 2, 250.0), "the card carries the picked pair's row"
    assert r["accepted"], "a posterior pick's verdict is its rerank_accepted (true), not lg NFA 3.0 < tau 0"


def test_figure_names_are_safe():
    names = {figure_name(q, r) for q in (EVIL, "a/b", "../x", "q 1") for r in ("t.png", "../../etc")}
    assert len(names) == 8, "one file per pair"
    for n in names:
        assert n.startswith("pair-") and n.endswith(".jpg") and all(c.isalnum() or c in "-." for c in n), n
    assert figure_name("a", "bc") != figure_name("ab", "c")


@pytest.mark.parametrize("bad", [-1, 1.5, True, "50"])
def test_gallery_max_is_checked(bad):
    from slicecli.errors import SlicecliError
    from slicecli.report import ReportConf

    with pytest.raises(SlicecliError, match="gallery_max"):
        ReportConf(gallery_max=bad)
    assert ReportConf().gallery_max == 50


def test_figures_drawn_from_a_real_run(tmp_path, capsys):
    """show_pairs + draw_figures on one oracle-localized pair of the sample: a JPEG of the show
    figure at the gallery's size, and a reason (not a crash) for a pair it cannot draw."""
    import json

    import cv2
    from _helpers import run_cli
    from localize.test_stage import CITY, SAMPLE

    from slicecli.execution import ExecConf
    from slicecli.report.gallery import FIGURE_DPI, draw_figures, show_pairs

    out = tmp_path / "loc.csv"
    assert run_cli(capsys, "localize", "--root", SAMPLE, "--city", CITY, "--estimator", "oracle", "--limit", 1,
                   "--out", out)[0] == 0
    loc = pd.read_csv(out, dtype=str)
    cards = pd.DataFrame({"query_id": [loc.query_id[0], "nope"], "ref_id": [loc.ref_id[0], loc.ref_id[0]]})
    pairs = show_pairs(out, cards)
    assert set(pairs) == {(loc.query_id[0], loc.ref_id[0])}, "a pair not in LOC.csv has no rows"
    row, sp = pairs[(loc.query_id[0], loc.ref_id[0])]
    assert len(sp.poses) == 12 and sp.poses["slice"].tolist() == list(range(12)) and sp.single is not None
    meta = json.loads((tmp_path / "loc.meta.json").read_text())
    ghost = type(sp)(sp.row.copy(), sp.poses, sp.side, sp.single)
    ghost.row["query_id"] = "nope"
    done = draw_figures(ExecConf(), meta, [("a.jpg", sp), ("b.jpg", ghost)], tmp_path / "fig")
    assert done["a.jpg"] is None and "cannot find the tile or panorama of query nope" in done["b.jpg"]
    img = cv2.imread(str(tmp_path / "fig" / "a.jpg"))
    assert img is not None and img.std() > 20
    assert img.shape[:2] == (round(9.5 * FIGURE_DPI), round(10.8 * FIGURE_DPI)), "12 slices: 10.8 x 9.5 in"
    assert not (tmp_path / "fig" / "b.jpg").exists()

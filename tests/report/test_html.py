"""report --html on make_inputs' tables (no images: no figures drawn): every string from an
input escaped, the data for the script JSON with no markup, links relative and inside the
folder, the tables' cells the CSV's, a failed report keeping the previous page."""
import html
import json
from html.parser import HTMLParser
from pathlib import Path

import pytest
from _helpers import run_cli
from report.test_studies import make_inputs

from slicecli.execution import ExecConf
from slicecli.report import ReportConf, ReportInputs, main
from slicecli.report.html import cell_text, script_json, table_html

EVIL = "<img src=x onerror=alert(1)>"


class Page(HTMLParser):
    """Elements (tag, attrs) and the text of a page."""

    def __init__(self, text):
        super().__init__()
        self.elements, self.text, self.scripts = [], [], []
        self._in_script = None
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        self.elements.append((tag, dict(attrs)))
        if tag == "script":
            self._in_script = dict(attrs).get("type", "")

    def handle_endtag(self, tag):
        if tag == "script":
            self._in_script = None

    def handle_data(self, data):
        (self.scripts if self._in_script is not None else self.text).append((self._in_script, data))


def evil_study(d: Path) -> ReportInputs:
    """make_inputs' study with query q2 renamed to EVIL and the LOC files named EVIL.csv."""
    inp = make_inputs(d)
    for p in d.iterdir():
        p.write_text(p.read_text().replace("q2,", EVIL + ","))
    stem = EVIL.replace("/", "_")
    for p in list(d.glob("LOC.*")):
        p.rename(d / (stem + p.name[len("LOC"):]))
    return ReportInputs(retrieval=inp.retrieval, loc=d / f"{stem}.csv", gt=inp.gt)


@pytest.fixture(scope="module")
def evil_report(tmp_path_factory):
    """The report folder of :func:`evil_study` (one worker: no figures to draw)."""
    d = tmp_path_factory.mktemp("evil")
    return main(ReportConf(html=True, execution=ExecConf()), evil_study(d / "in"), d / "rep")


def test_ids_and_file_names_are_escaped(evil_report):
    out = evil_report
    text = (out / "html" / "index.html").read_text(encoding="utf-8")
    assert EVIL not in text, "a raw id in the page is markup: it must be escaped"
    assert html.escape(EVIL) in text
    page = Page(text)
    assert not [a for _, a in page.elements if any(k.startswith("on") for k in a)], "no inline event handler"
    n_png = len(list(out.glob("*.png")))
    assert n_png >= 3 and [t for t, _ in page.elements].count("img") == n_png, \
        "the report's plots; the cards have no figure (no images)"
    shown = "".join(t for _, t in page.text)
    assert f"query{EVIL}" in shown.replace("\n", ""), "the id is shown as text"
    assert f"{EVIL}.csv" in shown, "the LOC file name is shown as text"
    assert shown.count("no figure: LOC.meta.json names no dataset") == 6, "each card says why it has no figure"
    (kind, blob), = [s for s in page.scripts if s[0] == "application/json"]
    assert "<" not in blob and ">" not in blob and "&" not in blob
    data = json.loads(blob)
    assert [c["total"] for c in data["categories"]] == [1, 1, 2, 0, 1, 1] and data["cards"] == 6
    cards = [a for t, a in page.elements if t == "article"]
    assert {a["data-query"] for a in cards} == {"q1", EVIL, "q3", "q4"}, "data attributes hold the raw ids"


def test_links_are_relative_and_inside(evil_report):
    hdir = (evil_report / "html").resolve()
    page = Page((hdir / "index.html").read_text(encoding="utf-8"))
    links = [a.get("src") or a.get("href") for t, a in page.elements if t in ("img", "a", "link", "script")]
    links = [x for x in links if x is not None]
    n_files = len(list(evil_report.glob("*.csv"))) + len(list(evil_report.glob("*.png")))
    assert len(links) == 3 + n_files, "nav, the tables' csv links, the plots"
    for x in links:
        if x.startswith("#"):
            continue
        assert "://" not in x and not x.startswith("/") and ":" not in x, f"{x}: not a relative path"
        f = (hdir / x).resolve()
        assert f.is_file() and hdir in f.parents, f"{x}: not a file inside the report folder"
    assert not [t for t, a in page.elements if t in ("link", "iframe", "object", "embed")]
    assert not [a for t, a in page.elements if t == "script" and "src" in a], "scripts are inline"


def test_tables_show_the_csv_numbers(evil_report):
    import csv

    out = evil_report
    page = (out / "html" / "index.html").read_text(encoding="utf-8")
    for name in ("validation.csv", "accuracy.csv"):
        rows = list(csv.reader((out / name).open()))
        assert (out / "html" / "tables" / name).read_bytes() == (out / name).read_bytes()
        for r in rows[1:]:
            for v in r:
                assert f'<td data-v="{html.escape(v)}" title="{html.escape(v)}">{html.escape(cell_text(v))}</td>' \
                    in page, (name, v)
    assert cell_text("") == "-" and cell_text("12") == "12" and cell_text("66.66666666666667") == "66.67"
    assert cell_text("Slice-Loc") == "Slice-Loc" and cell_text("true") == "true"
    t = table_html("x.csv", f'a,b\n"{EVIL}",1.5\n')
    assert EVIL not in t and html.escape(EVIL) in t and ">1.50</td>" in t


def test_script_json_cannot_end_the_script():
    obj = {"id": "</script><script>alert(1)</script><!-- & \u2028", "n": [1, 2.5]}
    s = script_json(obj)
    assert not set("<>&") & set(s) and json.loads(s) == obj


def test_cli_and_failed_report_keeps_the_page(tmp_path, capsys):
    inp = make_inputs(tmp_path / "in")
    rep = tmp_path / "rep"
    args = ["report", "--retrieval", inp.retrieval, "--loc", inp.loc, "--gt", inp.gt, "--out", rep, "--html",
            "--workers", "1", "--gallery-max", "1"]
    code, out, err = run_cli(capsys, *args)
    assert code == 0, err
    assert "html/index.html" in out
    page = (rep / "html" / "index.html").read_text(encoding="utf-8")
    assert page.count('<article class="card"') == 5, "gallery-max 1: one card in each non-empty category"
    before = {p.relative_to(rep): p.read_bytes() for p in rep.rglob("*") if p.is_file()}
    inp.gt.write_text("query_id,positive,lat,lon\n")
    code, _, err = run_cli(capsys, *args)
    assert code == 2 and "no data rows" in err
    assert {p.relative_to(rep): p.read_bytes() for p in rep.rglob("*") if p.is_file()} == before
    assert not [p for p in rep.iterdir() if p.name.startswith(".")], "no temporary folder left"
    code, _, err = run_cli(capsys, *args[:-1], "-1")
    assert code == 2 and "gallery-max" in err


@pytest.mark.parametrize("bad", ["html = 1", "gallery_max = -2", "galery_max = 3"])
def test_recipe_report_keys(tmp_path, bad):
    from slicecli.errors import SlicecliError
    from slicecli.recipe import Runner, load

    root = Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth"
    r = tmp_path / "r.toml"
    r.write_text(f'[dataset]\nroot = "{root}"\ncity = "SynthB"\nsplit = "same_area_test"\n[report]\n{bad}\n')
    with pytest.raises(SlicecliError) as e:
        Runner(load(r), tmp_path / "o")._check_report()
    assert ("galery_max" in str(e.value) and "gallery_max" in str(e.value)) or bad.split()[0] in str(e.value)


def test_posterior_cards_show_the_posterior_rule_s_verdict():
    """A re-ranking card of a posterior selection (localize --rerank-model) says accepted / rejected
    as that rule decided (LOC.rerank.csv's rerank_accepted, the posterior@K row's acceptance), not by
    lg NFA < tau: q4's pick C (lg NFA 3.0 > tau) was accepted by its posterior, q5's pick G
    (lg NFA -3.0 < tau) rejected; the other cards keep lg NFA < tau."""
    import pandas as pd

    from slicecli.report.gallery import choose
    from slicecli.report.html import card_html

    loc = pd.DataFrame([("q4", "D", 1, 0.5, 1.0, True), ("q4", "C", 2, 3.0, 250.0, False),
                        ("q5", "F", 1, -1.0, 1.0, True), ("q5", "G", 2, -3.0, 90.0, False)],
                       columns=["query_id", "ref_id", "rank", "lg_nfa", "loc_err_m", "right"])
    picks = pd.DataFrame({"query_id": ["q4", "q5"], "ref_id": ["C", "G"], "posterior": [0.9, 0.2],
                          "rerank_accepted": ["true", "false"]})
    cards, _ = choose(loc, 0.0, 50, picks=picks)
    verdict = {}
    for i, card in cards.iterrows():
        text = card_html(i, card, None, 12, None, "no figure")
        verdict[(card["category"], card["query_id"], card["ref_id"])] = (
            'data-accepted="true"' in text, "accepted, " in text)
    assert verdict[("rerank_right_to_wrong", "q4", "C")] == (True, True), "posterior-accepted pick shown rejected"
    assert verdict[("rerank_right_to_wrong", "q5", "G")] == (False, False), "posterior-rejected pick shown accepted"
    assert verdict[("largest_error", "q5", "F")] == (True, True), "a rank-1 card's verdict is lg NFA < tau"
    assert verdict[("false_negative", "q4", "D")] == (False, False), "a rank-1 card's verdict is lg NFA < tau"


def test_the_nfa_selection_is_made_once_per_report(tmp_path, monkeypatch):
    """The Slice-Loc rerank@K row and the gallery's re-ranking cards are one selection (the nfa
    rule over every candidate): the report computes it once and both use it (at VIGOR scale each
    select() sorts every candidate). Fails if validation or the gallery selects on its own."""
    import slicecli.rerank as rr

    calls = []
    real = rr.select

    def counting(df, **kw):
        calls.append(len(df))
        return real(df, **kw)

    monkeypatch.setattr(rr, "select", counting)
    inp = make_inputs(tmp_path / "in")
    main(ReportConf(html=True, execution=ExecConf()), inp, tmp_path / "rep")
    n = sum(1 for _ in open(inp.loc)) - 1
    assert calls.count(n) == 1, f"select over all {n} candidates ran {calls.count(n)} times"
    page = (tmp_path / "rep" / "html" / "index.html").read_text()
    assert 'data-category="rerank_wrong_to_right"' in page, "the gallery lost its re-ranking cards"

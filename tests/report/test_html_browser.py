"""report --html in a real browser (headless Chromium from Debian, driven by selenium; `make
test-browser`): on a study of the bundled sample (retrieval + oracle localization of the top 3)
the page loads with no console error, the tables show the CSV numbers and sort, every image
loads, the filters leave the cards Python chose and the sorting orders them; on make_inputs'
study with the id ``<img src=x onerror=alert(1)>`` that id shows as text and nothing runs. A
screenshot is kept as an artifact (its path is printed).

Without selenium or a Chromium + chromedriver the tests skip with the reason; with
SLICECLI_REQUIRE_BROWSER=1 (CI) they fail instead."""
import csv
import math
import os
import shutil
from pathlib import Path

import pytest
from report.test_html import EVIL, evil_study

from slicecli.execution import ExecConf
from slicecli.report import ReportConf, main
from slicecli.report.gallery import choose
from slicecli.report.inputs import load_inputs

pytestmark = pytest.mark.browser
SAMPLE = Path(__file__).resolve().parents[2] / "sample_data" / "vigor_synth"
ALERT_TRAP = "window.__alerts = []; window.alert = function (m) { window.__alerts.push(String(m)); };"


def _unavailable(why):
    if os.environ.get("SLICECLI_REQUIRE_BROWSER") == "1":
        pytest.fail(f"SLICECLI_REQUIRE_BROWSER=1 but {why}")
    pytest.skip(why)


@pytest.fixture(scope="module")
def driver():
    try:
        from selenium import webdriver
    except ImportError:
        _unavailable("selenium is not installed (pip install -e '.[browser]')")
    binary = next((shutil.which(b) for b in ("chromium", "chromium-browser") if shutil.which(b)), None)
    drv = shutil.which("chromedriver")
    if binary is None or drv is None:
        _unavailable("no chromium / chromedriver on PATH (apt-get install chromium chromium-driver)")
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    opts = Options()
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1400,1000"):
        opts.add_argument(a)
    opts.binary_location = binary
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    d = webdriver.Chrome(service=Service(drv), options=opts)
    d.execute_cdp_cmd("Page.addScriptToEvaluateOnNewDocument", {"source": ALERT_TRAP})
    yield d
    d.quit()


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    """(report folder, ReportData) of the sample: polar retrieval top 3, oracle localization."""
    tmp = tmp_path_factory.mktemp("study")
    common = ["--root", SAMPLE, "--city", "SynthB"]
    ret, loc, gt = tmp / "RET.csv", tmp / "LOC.csv", tmp / "gt.csv"
    steps = [["retrieve", *common, "--encoder", "polar", "--topk", "3", "--gps-noise-m", "200", "--no-progress",
              "--out", ret],
             ["localize", *common, "--retrieval", ret, "--topk", "3", "--estimator", "oracle", "--out", loc],
             ["inspect", *common, "--split", "same_area_test", "--out", gt],
             ["report", "--retrieval", ret, "--loc", loc, "--gt", gt, "--out", tmp / "rep", "--html", "--workers", "2"]]
    from slicecli.cli import main as cli

    for s in steps:
        try:
            cli([str(a) for a in s])
        except SystemExit as e:
            assert e.code in (0, None), (s[0], e.code)
    from slicecli.report import ReportInputs

    d = load_inputs(ReportInputs(retrieval=ret, loc=loc, gt=gt))
    return tmp / "rep", d


def _open(driver, folder):
    driver.get((Path(folder) / "html" / "index.html").resolve().as_uri())
    driver.execute_script("document.querySelectorAll('img').forEach(function (i) { i.loading = 'eager'; });")
    from selenium.webdriver.support.ui import WebDriverWait

    WebDriverWait(driver, 30).until(lambda d: d.execute_script(
        "return Array.prototype.every.call(document.images, function (i) { return i.complete; })"))
    return driver


def _severe(driver):
    return [e for e in driver.get_log("browser") if e.get("level") == "SEVERE"]


def _visible(driver, attr):
    return driver.execute_script(
        "return Array.prototype.filter.call(document.querySelectorAll('#cards .card'), function (c) {"
        " return !c.hidden; }).map(function (c) { return c.getAttribute(arguments[0]); });".replace(
            "arguments[0]", repr(attr)))


def _set(driver, id_, value):
    driver.execute_script("var e = document.getElementById(arguments[0]); e.value = arguments[1];"
                          "e.dispatchEvent(new Event('change'));", id_, value)


def test_page_loads_tables_images(driver, study):
    rep, _ = study
    _open(driver, rep)
    assert _severe(driver) == [], "console errors on load"
    imgs = driver.execute_script("return Array.prototype.map.call(document.images, function (i) {"
                                 " return [i.getAttribute('src'), i.naturalWidth]; });")
    cards = driver.find_elements("css selector", "#cards .card")
    assert len(cards) > 0 and not driver.find_elements("css selector", ".nofig"), "every card has its figure"
    assert len(imgs) == len(list(rep.glob("*.png"))) + len(cards), "the report's plots and one figure per card"
    assert all(w > 0 for _, w in imgs), [s for s, w in imgs if not w]
    for name in ("validation.csv", "accuracy.csv"):
        rows = list(csv.reader((rep / name).open()))
        table = driver.find_element("css selector", f'table[data-file="{name}"]')
        heads = [th.text for th in table.find_elements("css selector", "thead th")]
        assert heads == rows[0]
        shown = [[td.text for td in tr.find_elements("tag name", "td")]
                 for tr in table.find_elements("css selector", "tbody tr")]
        assert len(shown) == len(rows) - 1 and all(len(r) == len(rows[0]) for r in shown)
        for got, want in zip(shown, rows[1:]):
            for g, w in zip(got, want):
                assert _same_number(g, w), f"{name}: the page shows {g!r} for the CSV's {w!r}"


def _same_number(shown: str, csv_text: str) -> bool:
    """The page's cell ``shown`` is the CSV's value: '-' for an empty cell, the integer itself,
    a float rounded to 2 decimals (within half a unit of the last one), other text unchanged."""
    if csv_text == "":
        return shown == "-"
    try:
        int(csv_text)
        return shown == csv_text
    except ValueError:
        pass
    try:
        v = float(csv_text)
    except ValueError:
        return shown == csv_text
    return len(shown.split(".")[-1]) == 2 and abs(float(shown) - v) <= 0.005 + 1e-9 * abs(v)


def test_table_sorting(driver, study):
    rep, _ = study
    _open(driver, rep)
    rows = list(csv.reader((rep / "validation.csv").open()))
    col = rows[0].index("avg_m")
    table = driver.find_element("css selector", 'table[data-file="validation.csv"]')
    th = table.find_elements("css selector", "thead th")[col]

    def column():
        return [tr.find_elements("tag name", "td")[col].get_attribute("data-v")
                for tr in table.find_elements("css selector", "tbody tr")]

    vals = [float(r[col]) if r[col] else math.nan for r in rows[1:]]
    want = sorted([v for v in vals if not math.isnan(v)])
    th.click()
    got = [float(v) for v in column() if v]
    assert got == want and th.get_attribute("aria-sort") == "ascending"
    th.click()
    assert [float(v) for v in column() if v] == want[::-1], "a second click sorts descending"


def test_filters_and_sorting(driver, study, capsys):
    rep, d = study
    cards, _ = choose(d.loc, 0.0, 50)
    _open(driver, rep)
    assert len(_visible(driver, "data-order")) == len(cards)
    counts = cards["category"].value_counts()
    cat = counts.index[-1]  # the smallest non-empty category
    _set(driver, "f-category", cat)
    assert len(_visible(driver, "data-order")) == counts[cat], f"category filter {cat}"
    _set(driver, "f-category", "")
    _set(driver, "f-accepted", "false")
    assert len(_visible(driver, "data-order")) == int((cards["lg_nfa"] >= 0).sum()), "rejected filter"
    _set(driver, "f-accepted", "")
    err = cards["loc_err_m"].astype(float)
    lo, hi = float(err.quantile(0.25)), float(err.quantile(0.75))
    _set(driver, "f-err-min", repr(lo))
    _set(driver, "f-err-max", repr(hi))
    n = int(((err >= lo) & (err <= hi)).sum())
    assert 0 < n and len(_visible(driver, "data-order")) == n, "error range filter"
    _set(driver, "f-err-min", "")
    _set(driver, "f-err-max", "")
    _set(driver, "sort-key", "locErr")
    _set(driver, "sort-dir", "desc")
    got = [float(v) for v in _visible(driver, "data-loc-err")]
    assert got == sorted(err.tolist(), reverse=True), "sorted by loc error, descending"
    _set(driver, "sort-key", "lgNfa")
    _set(driver, "sort-dir", "asc")
    assert [float(v) for v in _visible(driver, "data-lg-nfa")] == sorted(cards["lg_nfa"].astype(float).tolist())
    assert driver.find_element("id", "shown").text.startswith(f"{len(cards)} of {len(cards)} cards shown")
    art = Path(os.environ.get("SLICECLI_TEST_ARTIFACTS") or rep.parent / "artifacts")
    art.mkdir(parents=True, exist_ok=True)
    driver.execute_script("document.getElementById('gallery').scrollIntoView();")
    shot = art / "report-html-gallery.png"
    assert driver.save_screenshot(str(shot)) and shot.stat().st_size > 10_000
    with capsys.disabled():  # the artifact's path on the terminal, whatever the capture mode
        print(f"\nscreenshot: {shot}")
    assert _severe(driver) == []


def test_escaped_id_shows_as_text(driver, tmp_path):
    rep = main(ReportConf(html=True, execution=ExecConf()), evil_study(tmp_path / "in"), tmp_path / "rep")
    _open(driver, rep)
    assert _severe(driver) == []
    assert driver.execute_script("return window.__alerts") == [], "an alert ran"
    assert driver.execute_script("return document.querySelectorAll('[onerror], #cards img').length") == 0
    q = [e.text for e in driver.find_elements("css selector", "#cards dd.f-query")]
    assert q.count(EVIL) == 3, "the id shows as text on each of its cards (FP, largest error, re-ranking)"
    assert any(e.text.endswith(f"{EVIL}.csv") for e in driver.find_elements("css selector", ".inputs code"))

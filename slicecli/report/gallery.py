"""The HTML report's failure gallery: which pairs get a card (:func:`choose`, pure, over the
report's localization table) and their ``slicecli show`` figures, drawn on the executors
(:func:`draw_figures`, through :func:`slicecli.execution.map_chunks`).

Categories (:data:`CATEGORIES`; acceptance = lg NFA < the report's tau, as in validation.csv, except on
the re-ranking cards of a posterior selection: its ``rerank_accepted``, as in the posterior@K row):

``false_positive``         rank-1 pairs on a wrong tile that were accepted (validation.csv's FP
                           of the Slice-Loc row); lowest lg NFA (most confident) first.
``false_negative``         rank-1 pairs on the positive tile that were rejected (its FN);
                           smallest localization error first (the clearest misses).
``largest_error``          accepted pairs on the positive tile, any rank (accuracy.csv's
                           ``Slice-Loc`` filtered population without ``--accuracy-loc``); largest
                           localization error first.
``rerank_right_to_wrong``, ``rerank_wrong_to_right``, ``rerank_wrong_to_wrong``
                           queries whose re-ranked pick (:func:`slicecli.rerank.select`, the
                           ``Slice-Loc rerank@K`` row) is not the rank-1 tile, by whether the
                           rank-1 and the picked tile are the positive; the card is the picked
                           pair; lowest lg NFA first.

Each category keeps at most ``cap`` cards (the first in its order); ties are broken by query
id and rank, so the choice is deterministic.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError

#: key -> (label, what the category holds) in the page's order.
CATEGORIES = {
    "false_positive": ("false positives", "wrong tile accepted (rank 1); lowest lg NFA first"),
    "false_negative": ("false negatives", "right tile rejected (rank 1); smallest localization error first"),
    "largest_error": ("largest errors", "accepted on the right tile (any rank); largest localization error first"),
    "rerank_right_to_wrong": ("re-ranking: right to wrong",
                              "the re-ranked pick replaced a right rank-1 tile by a wrong one"),
    "rerank_wrong_to_right": ("re-ranking: wrong to right",
                              "the re-ranked pick replaced a wrong rank-1 tile by the right one"),
    "rerank_wrong_to_wrong": ("re-ranking: wrong to wrong",
                              "the re-ranked pick replaced a wrong rank-1 tile by another wrong one"),
}

#: LOC.csv columns a card and its figure read.
CARD_COLUMNS = ("query_id", "ref_id", "rank", "x", "y", "heading", "lg_nfa", "n_inliers", "inliers", "accepted",
                "loc_err_m", "ori_err_deg", "gt_x", "gt_y", "retrieval_score")
FIGURE_DPI = 60  # ~650 x 570 px for 12 slices: a card's thumbnail, sharp enough when opened
FIGURE_FORMAT = "jpg"  # photos: a tenth of the PNG's bytes
CHUNK = 4  # figures per executor chunk: small enough for the workers to share a short gallery


def _ordered(df, key, ascending):
    """``df`` sorted by ``key`` (NaN last), ties by query id then rank."""
    return df.sort_values([key, "query_id", "rank"], ascending=[ascending, True, True], kind="mergesort",
                          na_position="last")


def choose(loc, tau: float, cap: int, picks=None, nfa=None):
    """(cards, totals): the gallery's cards, a DataFrame with columns ``category``, ``query_id``,
    ``ref_id``, ``rank``, ``lg_nfa``, ``loc_err_m`` (m), ``right``, ``accepted`` (bool: lg NFA < tau,
    or on a posterior pick its ``rerank_accepted``) and, for the re-ranking categories, ``from_ref``, ``from_rank``,
    ``from_lg_nfa`` (the rank-1 pair the pick replaced; NaN / "" elsewhere), in page order; and
    {category: how many pairs it holds before the cap}. ``loc``: the report's localization
    table (``query_id``, ``ref_id``, ``rank``, ``lg_nfa``, ``loc_err_m``, ``right``); ``cap``:
    cards per category (>= 0). ``picks``: the re-ranked choice per query (``query_id``,
    ``ref_id``, ``rerank_accepted``: LOC.rerank.csv of a posterior rule, :attr:`ReportData.rerank`) for the re-ranking
    categories; None: the ``nfa`` rule's (:func:`slicecli.rerank.select`), as the rerank@K row
    (``nfa``: that selection when already computed, :meth:`ReportData.nfa_selection`)."""
    import pandas as pd

    from slicecli.rerank import select
    from slicecli.report.tables import flags

    acc = loc["lg_nfa"].to_numpy(float) < tau
    loc = loc.reset_index(drop=True).assign(accepted=acc)
    right = loc["right"].to_numpy(bool)
    top = (loc["rank"] == 1).to_numpy()
    parts = {"false_positive": _ordered(loc[top & acc & ~right], "lg_nfa", True),
             "false_negative": _ordered(loc[top & ~acc & right], "loc_err_m", True),
             "largest_error": _ordered(loc[acc & right].drop_duplicates(["query_id", "ref_id"]), "loc_err_m", False)}
    if picks is not None:  # the posterior rule's choice: the re-ranking a report with a model shows
        key = ["query_id", "ref_id"]
        sel = picks[key + ["rerank_accepted"]].merge(loc.drop_duplicates(key).drop(columns="accepted"), on=key,
                                                     how="inner")
        sel["accepted"] = flags(sel.pop("rerank_accepted"))  # the posterior rule's verdict, not lg NFA < tau
    elif nfa is not None:
        sel = nfa.assign(accepted=nfa["lg_nfa"].to_numpy(float) < tau)
    else:
        sel = select(loc, topk=None, rerank=True, tau=tau) if len(loc) else loc
    first = loc[top].drop_duplicates("query_id").set_index("query_id")  # one rank-1 row per query
    sel = sel[sel["query_id"].isin(first.index)]
    f = first.loc[sel["query_id"]]
    changed = sel[(sel["ref_id"].to_numpy() != f["ref_id"].to_numpy())].copy()
    f = first.loc[changed["query_id"]]
    changed["from_ref"] = f["ref_id"].to_numpy()
    changed["from_rank"] = f["rank"].to_numpy()
    changed["from_lg_nfa"] = f["lg_nfa"].to_numpy(float)
    was, now = f["right"].to_numpy(bool), changed["right"].to_numpy(bool)
    for key, mask in (("rerank_right_to_wrong", was & ~now), ("rerank_wrong_to_right", ~was & now),
                      ("rerank_wrong_to_wrong", ~was & ~now)):
        parts[key] = _ordered(changed[mask], "lg_nfa", True)
    totals = {k: int(len(parts[k])) for k in CATEGORIES}
    cols = ["category", "query_id", "ref_id", "rank", "lg_nfa", "loc_err_m", "right", "accepted", "from_ref",
            "from_rank", "from_lg_nfa"]
    frames = [p.head(cap).assign(category=k) for k, p in parts.items()]
    cards = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame(columns=cols)
    for c, fill in (("from_ref", ""), ("from_rank", np.nan), ("from_lg_nfa", np.nan)):
        cards[c] = cards[c].fillna(fill) if c in cards.columns else fill
    return cards[cols].reset_index(drop=True), totals


def figure_name(query_id: str, ref_id: str) -> str:
    """The figure file of a pair: a digest of its ids, so any id (``/``, ``<``, spaces) gives a
    plain, safe file name; one file per pair even when it is in several categories."""
    h = hashlib.sha256(f"{query_id}\x1f{ref_id}".encode("utf-8")).hexdigest()[:20]
    return f"pair-{h}.{FIGURE_FORMAT}"


def rows_of_pairs(path, keys, queries, usecols, chunk_rows: int = 500_000):
    """The rows of CSV ``path`` (strings) whose (query_id, ref_id) pair key
    (:func:`slicecli.report.tables.pair_keys`) is in ``keys``, read in chunks (a VIGOR-scale
    sidecar never sits whole in memory); None when the file is missing. ``queries``: the query
    ids of ``keys``: rows of other queries are dropped first (a vectorised look-up), so pair keys
    are built only for the few rows of the cards' queries, not for millions of slice rows."""
    import pandas as pd

    from slicecli.report.tables import pair_keys

    path = Path(path)
    if not path.exists():
        return None
    keys = set(keys)
    parts = []
    try:
        for df in pd.read_csv(path, dtype=str, keep_default_na=False, chunksize=chunk_rows,
                              usecols=lambda c: c in usecols):
            df = df[df["query_id"].isin(queries)]
            pk = pd.Series(pair_keys(df["query_id"].to_numpy(), df["ref_id"].to_numpy()), index=df.index)
            parts.append(df[pk.isin(keys)])  # a hash look-up per row
    except (ValueError, pd.errors.ParserError, UnicodeDecodeError) as exc:
        raise SlicecliError(f"cannot read ({exc.__class__.__name__}: {exc})", path=path) from None
    return pd.concat(parts, ignore_index=True) if parts else None


def show_pairs(loc_path, cards):
    """{(query_id, ref_id): (LOC.csv row as a string Series, :class:`slicecli.show.ShowPair` or
    the reason there is none)} for the pairs of ``cards``, from LOC.csv and its sidecars."""
    from slicecli.localize.conf import output_paths
    from slicecli.report.tables import pair_keys
    from slicecli.show import ShowPair

    paths = output_paths(loc_path)
    keys = set(pair_keys(cards["query_id"].to_numpy(), cards["ref_id"].to_numpy()))
    qs = set(cards["query_id"])
    rows = rows_of_pairs(loc_path, keys, qs, CARD_COLUMNS)
    poses = rows_of_pairs(paths["poses"], keys, qs, ("query_id", "ref_id", "slice", "x", "y"))
    side = rows_of_pairs(paths["slices"], keys, qs, ("query_id", "ref_id", "slice", "theta"))
    single = rows_of_pairs(paths["single"], keys, qs, ("query_id", "ref_id", "x", "y", "score", "loc_err_m"))
    groups = {}
    for name, df in (("poses", poses), ("side", side), ("single", single)):
        groups[name] = {} if df is None else {k: g for k, g in df.groupby(["query_id", "ref_id"], sort=False)}
    out = {}
    for _, row in (rows if rows is not None else []).iterrows():
        k = (row["query_id"], row["ref_id"])
        if k in out:
            continue
        p = groups["poses"].get(k)
        if p is None or not len(p):
            out[k] = (row, f"no slice poses in {paths['poses'].name}")
            continue
        p = p.assign(slice=p["slice"].astype(int)).sort_values("slice")
        s = groups["single"].get(k)
        out[k] = (row, ShowPair(row, p, groups["side"].get(k), None if s is None else s.iloc[0]))
    return out


def init_worker(meta: dict):
    """A worker's state: the :class:`slicecli.show.Scene` of LOC.meta.json's dataset, or the
    one-line reason it cannot be opened (every card then says it)."""
    from slicecli.show import open_scene

    try:
        return open_scene(meta)
    except SlicecliError as exc:
        return str(exc)


def draw_chunk(scene, chunk):
    """[(figure path, None or the reason it was not drawn)] for ``chunk``: [(path, ShowPair)]."""
    from slicecli.show import draw

    out = []
    for path, pair in chunk:
        if isinstance(scene, str):
            out.append((path, scene))
            continue
        try:
            draw(scene, pair, path, dpi=FIGURE_DPI, fmt=FIGURE_FORMAT)
            out.append((path, None))
        except (SlicecliError, OSError, ValueError, KeyError, IndexError) as exc:
            out.append((path, str(exc) if isinstance(exc, SlicecliError) else f"{exc.__class__.__name__}: {exc}"))
    return out


def draw_figures(ex, meta: dict, jobs, fig_dir) -> dict:
    """Draw the figures of ``jobs`` ([(file name, ShowPair)]) into ``fig_dir`` on the executor
    ``ex`` (an :class:`slicecli.execution.ExecConf`); returns {file name: None (drawn) or the
    reason it was not}."""
    import sys

    from slicecli.execution import map_chunks
    from slicecli.retrieval.imageio import progress_bar

    fig_dir = Path(fig_dir)
    fig_dir.mkdir(parents=True, exist_ok=True)
    items = [(str(fig_dir / name), pair) for name, pair in jobs]
    chunks = [items[a:a + CHUNK] for a in range(0, len(items), CHUNK)]
    done = {}
    with progress_bar("gallery figures", len(items), enabled=sys.stderr.isatty()) as advance:
        it = map_chunks(ex, init_worker, (meta,), draw_chunk, chunks)
        try:
            for _, res in it:
                for path, why in res:
                    done[Path(path).name] = why
                advance(len(res))
        finally:
            close = getattr(it, "close", None)
            if close:
                close()
    return done

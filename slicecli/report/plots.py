"""The report's figures as PNG bytes, drawn on an Agg canvas (no pyplot state):
``nfa_vs_error.png`` (paper Fig. 11), ``theta_hist.png`` (Fig. 8), ``recall.png``,
``precision_share.png`` (precision against accepted share of the validation rows' selections)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from slicecli.errors import SlicecliError


def _fig(w=7.0, h=4.0, ncols=1):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=110)
    FigureCanvasAgg(fig)
    axes = [fig.add_subplot(1, ncols, i + 1) for i in range(ncols)]
    return fig, axes


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def plot_nfa_vs_error(loc, pop, conf) -> bytes:
    """PNG bytes of (a) lg NFA against localization error (m, log axis) of every LOC.csv row,
    the thresholds ``conf.tau`` and ``conf.tau_strict`` drawn, and (b) the share of rejected
    results per 2-m error bin of ``pop`` (the positive references of the accuracy study)."""
    fig, (a, b) = _fig(11, 4.2, 2)
    lg = loc["lg_nfa"].to_numpy(float)
    fin = np.isfinite(lg)
    top = (np.nanmax(lg[fin]) if fin.any() else 0.0) + 1.0
    shown = np.where(fin, lg, top)
    err = np.maximum(loc["loc_err_m"].to_numpy(float), 1e-2)
    right = loc["right"].to_numpy(bool)
    a.scatter(err[right], shown[right], s=12, c="tab:blue", label="positive reference")
    a.scatter(err[~right], shown[~right], s=12, c="tab:red", marker="x", label="wrong reference")
    if (~fin).any():
        a.axhline(top, color="grey", lw=0.5, ls=":")
        a.text(err.min(), top, " lg NFA = inf", va="bottom", fontsize=7, color="grey")
    a.axhline(conf.tau, color="k", lw=0.8, ls="--", label=f"tau = {conf.tau:g}")
    a.axhline(conf.tau_strict, color="k", lw=0.8, ls=":", label=f"tau = {conf.tau_strict:g}")
    a.set_xscale("log")
    a.set_xlabel("localization error (m)")
    a.set_ylabel("lg NFA")
    a.set_title("(a) lg NFA vs localization error")
    a.legend(fontsize=7)
    # (b) share of rejected results per 2-m error bin, positive references (the localization study)
    e = pop["loc_err_m"].to_numpy(float)
    pl = pop["lg_nfa"].to_numpy(float)
    edges = np.arange(0, 22, 2.0)
    labels = [f"{int(lo)}-{int(hi)}" for lo, hi in zip(edges[:-1], edges[1:])] + [">20"]
    idx = np.minimum(np.searchsorted(edges, e, side="right") - 1, len(labels) - 1)
    x = np.arange(len(labels))
    for off, t, col in ((-0.2, conf.tau, "tab:orange"), (0.2, conf.tau_strict, "tab:purple")):
        share = [100.0 * np.mean(pl[idx == i] >= t) if (idx == i).any() else 0.0 for i in range(len(labels))]
        b.bar(x + off, share, width=0.4, color=col, label=f"lg NFA >= {t:g}")
    counts = [int((idx == i).sum()) for i in range(len(labels))]
    for xi, c in zip(x, counts):
        b.text(xi, 101, str(c), ha="center", fontsize=6, color="grey")
    b.set_xticks(x)
    b.set_xticklabels(labels, rotation=45, fontsize=7)
    b.set_ylim(0, 108)
    b.set_xlabel("localization error bin (m), positive references; grey: count")
    b.set_ylabel("rejected (%)")
    b.set_title("(b) share of rejected results per 2-m bin")
    b.legend(fontsize=7)
    return _png(fig)


def _used_null(meta):
    from slicecli.nullmodel import BackgroundModel

    p = ((meta or {}).get("settings") or {}).get("null")
    if p:
        try:
            return BackgroundModel.load(p), f"Q used ({Path(p).name})"
        except SlicecliError:
            return BackgroundModel.default(), f"Q default (could not read {p})"
    return BackgroundModel.default(), "Q used (SPEC 4 reference)"


def plot_theta_hist(thetas, meta) -> tuple:
    """(png bytes, note). Stacked inlier/outlier histogram of all slices, the wrong references'
    thetas as a step line, the used Q density and a fit to the wrong-reference thetas.
    ``thetas``: :func:`slice_thetas`'s arrays (None: no slices file)."""
    from slicecli.calibrate import fit

    fig, (a,) = _fig(7, 4.2)
    note = None
    edges = np.arange(0, 182, 2.0)
    if thetas is None or not len(thetas[0]):
        a.text(0.5, 0.5, "no LOC.slices.csv", ha="center", transform=a.transAxes)
        return _png(fig), "LOC.slices.csv not found: empty theta histogram."
    th, inl, tw = thetas
    w = np.full(len(th), 1.0 / (len(th) * 2.0))
    heights = np.histogram(th, bins=edges)[0] / (len(th) * 2.0)
    a.hist([th[inl], th[~inl]], bins=edges, weights=[w[inl], w[~inl]], stacked=True,
           color=["tab:green", "tab:gray"], label=["inliers (all pairs)", "outliers (all pairs)"])
    if len(tw):
        a.hist(tw, bins=edges, density=True, histtype="step", color="tab:red", lw=1.2,
               label=f"wrong references ({len(tw)} slices, 2 per pair dropped)")
    t = np.linspace(0, 180, 721)
    used, label = _used_null(meta)
    a.plot(t, used.pdf(t), color="k", lw=1.5, label=label)
    if len(tw) >= 100:
        try:
            f = fit(tw)
            a.plot(t, f.model.pdf(t), color="tab:red", ls="--", lw=1.2,
                   label=f"fit to wrong refs (x1={f.model.x1:.1f}, x0={f.model.x0:.1f}; KS {f.ks:.3f}; "
                         f"used Q: KS {_ks(tw, used):.3f})")
        except SlicecliError as exc:
            note = f"theta fit skipped: {exc}"
    else:
        note = f"only {len(tw)} wrong-reference slice errors: no fitted Q in theta_hist.png."
    top = 1.4 * max(float(heights[1:].max()) if len(heights) > 1 else 0.0, float(used.pdf(t).max()))
    if heights.max() > top:  # the near-zero errors of the camera-defining slices: clip, say so
        a.set_ylim(0, top)
        a.text(1, top * 0.97, f"first bin {heights[0]:.3f} (clipped)", fontsize=7, va="top")
    a.set_xlabel("theta (deg)")
    a.set_ylabel("density (1/deg)")
    a.set_xlim(0, 180)
    a.set_title("Slice geometric error theta at the final camera")
    a.legend(fontsize=7)
    return _png(fig), note


def _ks(t, model):
    from slicecli.calibrate import ks_distance

    return ks_distance(t, model)


def plot_recall(retq, n_tiles=None) -> bytes:
    """PNG bytes of the retrieval's recall@k (%) against k (log axis) from RET.queries.csv's
    ``pos_rank`` (0 = the positive first), k up to ``n_tiles`` (or the largest rank)."""
    fig, (a,) = _fig(6, 4)
    r = retq["pos_rank"].to_numpy(float)
    kmax = int(max(n_tiles or 0, np.nanmax(r) + 1 if len(r) else 1))
    k = np.arange(1, kmax + 1)
    rec = 100.0 * (r[None, :] < k[:, None]).mean(axis=1)
    a.plot(k, rec, color="tab:blue")
    for kk in (1, 5, 10):
        if kk <= kmax:
            a.plot(kk, rec[kk - 1], "o", color="tab:blue")
            a.annotate(f"R@{kk} {rec[kk - 1]:.1f}", (kk, rec[kk - 1]), textcoords="offset points", xytext=(4, -10),
                       fontsize=7)
    a.set_xscale("log")
    a.set_xlabel("k")
    a.set_ylabel("recall@k (%)")
    a.set_ylim(0, 102)
    a.set_title(f"Retrieval recall@k ({len(r)} queries)")
    a.grid(alpha=0.3)
    return _png(fig)


def plot_precision_share(rows) -> bytes:
    """PNG bytes of :func:`precision_share_figure`."""
    return _png(precision_share_figure(rows))


def precision_share_figure(rows):
    """The matplotlib Figure of precision (% right among the accepted) against accepted share
    (% of all queries) for each validation row (dicts of :func:`slicecli.report.studies.validation`) with a
    ``"_curve"`` (:func:`slicecli.report.metrics.selection_metrics`): one line over the
    thresholds of its score (lg NFA for top-1 validation, the posterior for a re-ranker's rows),
    its operating point (the row's own threshold) marked; an ``oracle@K`` row as the point
    (SR@1, 100 %) with a dotted line at its share: no selection accepts more right ones."""
    import math

    fig, (a,) = _fig(6.5, 4.2)
    curves = [r for r in rows if "_curve" in r]
    colors = ["tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink"]
    for i, r in enumerate(curves):
        c, col = r["_curve"], colors[i % len(colors)]
        what = "lg NFA" if c["score"] == "lg_nfa" else c["score"]
        a.plot(c["share"], c["precision"], color=col, lw=1.2, label=f"{r['method']} ({what} threshold)")
        s_, p_ = c["point"]
        if math.isfinite(s_) and math.isfinite(p_):
            a.plot(s_, p_, "o", color=col, ms=6)
            a.annotate(f"{s_:.1f} %, {p_:.1f} %", (s_, p_), textcoords="offset points", xytext=(4, -10),
                       fontsize=7, color=col)
    for r in rows:
        if str(r["method"]).startswith("oracle@") and math.isfinite(r.get("SR@1", math.nan)):
            k = str(r["method"]).split("@", 1)[1]
            a.axvline(r["SR@1"], color="k", lw=0.8, ls=":")
            a.plot(r["SR@1"], 100.0, "*", color="k", ms=10, label=f"{r['method']}: positive in the top {k}")
    if not curves:
        a.text(0.5, 0.5, "no scores to sweep", ha="center", transform=a.transAxes)
    _frame(a, (0, 102), (0, 104), "accepted (% of all queries)", "precision: right among accepted (%)",
           "Precision against accepted share", "lower left")
    return fig


def _frame(a, xlim, ylim, xlabel, ylabel, title, legend_loc):
    """The axes' limits, labels, title, grid and (where it has entries) legend."""
    a.set_xlim(*xlim)
    a.set_ylim(*ylim)
    a.set_xlabel(xlabel)
    a.set_ylabel(ylabel)
    a.set_title(title)
    a.grid(alpha=0.3)
    if a.get_legend_handles_labels()[0]:
        a.legend(fontsize=7, loc=legend_loc)


def plot_reliability(rows) -> bytes:
    """PNG bytes of :func:`reliability_figure`."""
    return _png(reliability_figure(rows))


def reliability_figure(rows):
    """The reliability diagram of each validation row with a probability score (``"_reliability"``:
    the re-ranked posterior@K rows): per bin of the claimed posterior, the share of the selections
    that are right against the bin's mean posterior (marker area ~ its count), the diagonal
    where the two agree; the legend gives each row's ECE, the ECE a calibrated posterior would show on
    as many selections by chance, and the Brier score."""
    fig, (a,) = _fig(5.2, 4.6)
    rel = [r for r in rows if r.get("_reliability")]
    colors = ["tab:purple", "tab:green", "tab:orange", "tab:blue"]
    a.plot([0, 1], [0, 1], color="k", lw=0.8, ls=":", label="calibrated")
    for i, r in enumerate(rel):
        b, col = r["_reliability"], colors[i % len(colors)]
        n = sum(x["n"] for x in b)
        a.plot([x["mean_p"] for x in b], [x["right"] for x in b], "-", color=col, lw=1.0,
               label=f"{r['method']} (ECE {r['ECE']:.3f}, by chance {r['ECE_chance']:.3f}; "
                     f"Brier {r['Brier']:.3f})")
        a.scatter([x["mean_p"] for x in b], [x["right"] for x in b], s=[max(8.0, 400.0 * x["n"] / n) for x in b],
                  color=col, alpha=0.7, zorder=3)
    if not rel:
        a.text(0.5, 0.5, "no probability scores (localize --rerank-model)", ha="center", transform=a.transAxes)
    _frame(a, (0, 1), (0, 1.02), "posterior of the selection (bin mean)", "right (share of the bin)",
           "Reliability of the re-ranked posterior", "upper left")
    return fig

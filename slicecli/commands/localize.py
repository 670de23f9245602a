from __future__ import annotations

import click

from slicecli.commands.options import LAYOUT_CHOICES, estimator_options, execution_options


@click.command()
@click.option("--slice-poses", "slice_poses", type=click.Path(dir_okay=False), default=None,
              help="Slice-pose CSV: query_id,slice,x,y,heading[,ref_id,score] (tile px, deg). "
                   "Runs OSA-CVL only.")
@click.option("--root", type=click.Path(file_okay=False), default=None,
              help="Dataset root (VIGOR, DReSS-D or table layout, detected; --layout forces it).")
@click.option("--layout", type=click.Choice(LAYOUT_CHOICES), default=None, help="Dataset layout [default: detected].")
@click.option("--city", default=None, help="City folder under --root.")
@click.option("--split", "split", default="same_area_test", show_default=True,
              help="same_area_test | same_area_train | cross_area | a split file.")
@click.option("--pairs", type=click.Path(dir_okay=False), default=None,
              help="query_id,ref_id[,rank,score] pairs (a retrieval CSV works); default: each query "
                   "with its positive tile.")
@click.option("--retrieval", type=click.Path(dir_okay=False), default=None,
              help="Alias of --pairs for a retrieval CSV (query_id,rank,ref_id,score).")
@click.option("--topk", type=int, default=None, help="With --pairs/--retrieval: the first K ranks only.")
@estimator_options
@click.option("--rotation-noise", type=float, default=45.0, show_default=True,
              help="Orientation prior error +-deg (seeded roll per query, as CCVPE).")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--single-shot/--no-single-shot", default=True, show_default=True,
              help="Also run the single-shot baseline (OUT.single.csv).")
@click.option("--batch", type=click.IntRange(min=1), default=None,
              help="Pairs per worker call [default: whole queries, up to 32 pairs, for bev, bev-net and slice-loc "
                   "(they share a query's work between its tiles); else 8 on a GPU for ccvpe, 1]. slice-loc runs "
                   "forward passes of 8 pairs on a GPU, 1 on the CPU, inside a call; ccvpe one pass per call.")
@click.option("--resume", is_flag=True, help="Skip pairs already in OUT.journal.jsonl.")
@click.option("--limit", type=int, default=None, help="Only the first N pairs.")
@click.option("--out", type=click.Path(dir_okay=False), required=True,
              help="Localization CSV to write; per-slice diagnostics go to OUT.slices.csv.")
@click.option("--filter", "filter_", is_flag=True, help="Write only accepted results.")
@click.option("--rerank", is_flag=True,
              help="With several references per query: also write OUT.rerank.csv, per query the re-ranked "
                   "candidate (--rerank-mode) with its evidence columns.")
@click.option("--rerank-model", "rerank_model", type=click.Path(dir_okay=False), default=None,
              help="Re-ranking model JSON from `slicecli calibrate --rerank` (implies --rerank).")
@click.option("--rerank-mode", "rerank_mode", type=click.Choice(["nfa", "posterior"]), default=None,
              help="nfa: lowest meaningful lg NFA, else rank 1; posterior: the model's most probable candidate, "
                   "rank 1 unless another beats it by the calibrated margin [default: posterior with a model].")
@click.option("--min-posterior", "min_posterior", type=float, default=None,
              help="Posterior mode: accept the selection iff its posterior >= this [default: the model's].")
@click.option("--heading-from", type=click.Choice(["all", "inliers"]), default="all", show_default=True,
              help="Slices averaged for the camera heading.")
@click.option("--skip-bad", is_flag=True, help="Skip and count malformed queries instead of stopping.")
@click.option("--no-progress", is_flag=True, help="No progress bar (logs, batch jobs).")
@click.option("--backend", type=click.Choice(["auto", "numpy", "numba"]), default="auto", show_default=True,
              hidden=True)
@execution_options
def localize(slice_poses, root, layout, city, split, pairs, retrieval, topk, estimator, estimator_set, slices, pitch,
             rotation_noise, seed, single_shot, execution, batch, resume, limit, out, tau, filter_, rerank, null, heading_from,
             skip_bad, no_progress, backend, rerank_model=None, rerank_mode=None, min_posterior=None):
    """Camera pose and lg NFA per query: OSA-CVL over per-slice poses.

    Either from a slice-pose CSV (--slice-poses), or from images (--root, --city): slice each
    panorama, estimate every slice's pose against its tile, then OSA-CVL.
    """
    from rich.console import Console

    from slicecli.errors import SlicecliError

    con = Console(stderr=True, highlight=False, soft_wrap=True)
    if slice_poses and (root or city):
        raise SlicecliError("give either --slice-poses or --root/--city, not both")
    if pairs and retrieval:
        raise SlicecliError("give either --pairs or --retrieval, not both")
    pairs = pairs or retrieval
    if slice_poses:
        from slicecli.localize import LocalizeConf, localize_poses

        if rerank or rerank_model or rerank_mode:
            raise SlicecliError("--rerank needs image localization with --retrieval (ranks per reference)")
        if execution["executor"] != "local" or execution["workers"] > 1:
            raise SlicecliError("--slice-poses runs OSA-CVL in this process (it uses every core); --executor and "
                                "--workers are for localization from images")
        conf = LocalizeConf(tau=tau, filter=filter_, null=null, heading_from=heading_from,
                            skip_bad=skip_bad, backend=backend)
        st = localize_poses(conf, slice_poses, out)
        _report_skipped(con, st.skipped)
        share = 100.0 * st.accepted / max(st.queries, 1)
        con.print(f"{st.queries} queries localized in {st.seconds:.2f} s; "
                  f"{st.accepted} accepted ({share:.1f} %) at lg NFA < {tau:g}"
                  + (f"; {len(st.skipped)} skipped" if st.skipped else ""))
        if filter_:
            con.print(f"--filter: kept {st.accepted}, dropped {st.queries - st.accepted}")
        con.print(f"wrote {st.out} and {st.slices_out}")
        return
    if not (root and city):
        raise SlicecliError("give --slice-poses, or --root and --city for images")
    from slicecli.config import parse_kv
    from slicecli.localize import ImageLocalizeConf, run

    conf = ImageLocalizeConf.from_dict(dict(
        estimator=estimator, estimator_conf=parse_kv(estimator_set, "--estimator-set"), slices=slices, pitch=pitch,
        rotation_noise=rotation_noise, seed=seed, single_shot=single_shot, batch=batch, **execution, skip_bad=skip_bad,
        resume=resume, tau=tau, filter=filter_, null=null, heading_from=heading_from, limit=limit, rerank=rerank,
        layout=layout, **{k: v for k, v in (("rerank_model", rerank_model), ("rerank_mode", rerank_mode),
                                            ("min_posterior", min_posterior)) if v is not None}))
    if conf.rerank_model:
        from slicecli.rerank import RerankModel

        RerankModel.load(conf.rerank_model)  # a bad model fails now, not after every pair ran
    res = run(conf, root, city, split, out, pairs=pairs, topk=topk, console=con, progress=not no_progress)
    s = res["summary"]
    _report_skipped(con, res["skipped"])
    con.print(f"{s['pairs']} pairs localized ({s['seconds']:.1f} s, median {1e3 * s['seconds_per_pair_median']:.0f} ms "
              f"per pair); {s['accepted']} accepted ({100.0 * s['accepted'] / s['pairs']:.1f} %) at lg NFA < {tau:g}; "
              f"median error {s['loc_err_m_median']:.2f} m" + (f"; {len(res['skipped'])} skipped" if res["skipped"] else ""))
    if filter_:
        con.print(f"--filter: kept {s['accepted']}, dropped {s['pairs'] - s['accepted']}")
    if conf.rerank:
        con.print(f"--rerank ({s['rerank_mode']}): {s['rerank_picks']} queries, {s['rerank_accepted']} accepted, "
                  f"picks in {res['rerank']}")
    con.print(f"wrote {res['loc']} (+ .slices.csv, .poses.csv, .single.csv, .meta.json, .journal.jsonl)")


def _report_skipped(con, skipped):
    for msg in skipped[:10]:
        con.print(f"[yellow]skipped[/]: {msg}")
    if len(skipped) > 10:
        con.print(f"[yellow]... and {len(skipped) - 10} more skipped[/]")

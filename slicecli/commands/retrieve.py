"""``slicecli retrieve``: rank a city's aerial tiles for every panorama of a split."""

from __future__ import annotations

import click

from slicecli.commands.options import execution_options, layout_option


def _parse_opts(items):
    """``key=value`` pairs -> dict; values parsed as int, float, true/false, else kept as text."""
    from slicecli.errors import SlicecliError

    out = {}
    for it in items:
        if "=" not in it:
            raise SlicecliError(f"--encoder-opt expects KEY=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        low = v.strip().lower()
        if low in ("true", "false"):
            val = low == "true"
        else:
            try:
                val = int(v)
            except ValueError:
                try:
                    val = float(v)
                except ValueError:
                    val = v
        out[k.strip()] = val
    return out


@click.command("retrieve")
@click.option("--root", type=click.Path(file_okay=False), required=True, help="Dataset root (VIGOR, DReSS-D or table layout).")
@click.option("--city", required=True, help="City directory name, e.g. Chicago or SynthA.")
@click.option("--split", default="same_area_test", show_default=True,
              help="same_area_train | same_area_test | cross_area, a file name under splits/<City>/, or a path.")
@click.option("--encoder", type=click.Choice(["polar", "precomputed", "sample4geo", "learned"]), default=None,
              help="Image encoder [default: learned with a shipped model's --weights, else polar].")
@click.option("--weights", default=None,
              help="precomputed: DIR with queries.npy, query_ids.txt, tiles.npy, tile_ids.txt; "
                   "sample4geo: the checkpoint (.pth); learned: a checkpoint of slicecli train retrieval (.pt) "
                   "or a shipped model's name (retrieval_polar_tiny; slicecli models lists them).")
@click.option("--encoder-opt", "encoder_opt", multiple=True, metavar="KEY=VALUE",
              help="Encoder setting (repeatable), e.g. polar n_azimuths=32; sample4geo batch_size=64; learned threads=1.")
@click.option("--index", "index", type=click.Path(dir_okay=False), default=None,
              help="FAISS index file (+ IDX.json sidecar): reused when built by the same encoder, else created.")
@click.option("--index-type", type=click.Choice(["flat", "ivf", "hnsw"]), default="flat", show_default=True,
              help="flat = exact inner product; ivf / hnsw = approximate, for large databases.")
@click.option("--nprobe", type=int, default=16, show_default=True, help="IVF lists searched.")
@click.option("--topk", type=int, default=10, show_default=True, help="Tiles kept per query.")
@click.option("--chunk", type=int, default=0, show_default=True, help="Queries per search chunk (0 = auto).")
@click.option("--gps", "gps_csv", type=click.Path(dir_okay=False), default=None,
              help="GPS fixes per query: CSV query_id,lat,lon.")
@click.option("--gps-noise-m", type=float, default=None,
              help="Simulate GPS fixes: truth + Gaussian noise of this std (m, per axis).")
@click.option("--gps-seed", type=int, default=0, show_default=True, help="Seed of the simulated GPS noise.")
@click.option("--gps-radius-m", type=float, default=1000.0, show_default=True, help="GPS gating radius (m).")
@click.option("--gps-mode", type=click.Choice(["reject", "restrict"]), default="reject", show_default=True,
              help="reject: flag retrieved tiles beyond the radius (the paper); restrict: search only within it.")
@click.option("--neighbour-weight", type=float, default=0.0, show_default=True,
              help="Lift each tile's score by the mean of its best grid neighbours' scores, with this weight "
                   "(0 = the plain score; the recipes' value is chosen on validation cities: docs/retrieval_training.md).")
@click.option("--neighbour-top", type=int, default=2, show_default=True,
              help="How many of a tile's 8 grid neighbours the lift averages (their best scores).")
@click.option("--skip-bad", is_flag=True, help="Skip (and count) bad split lines instead of stopping.")
@click.option("--no-progress", is_flag=True, help="No progress bars.")
@click.option("--out", type=click.Path(dir_okay=False), required=True,
              help="RET.csv to write (+ RET.queries.csv, RET.metrics.json).")
@layout_option
@execution_options
def retrieve(root, city, split, encoder, weights, encoder_opt, index, index_type, nprobe, topk, chunk, gps_csv,
             gps_noise_m, gps_seed, gps_radius_m, gps_mode, neighbour_weight, neighbour_top, skip_bad, no_progress, out,
             execution):
    """Top-k aerial tiles per panorama, with R@1/5/10/1% and hit rate (SPEC section 6)."""
    from rich.console import Console

    from slicecli.retrieval import RetrieveConf, retrieve as run, write_outputs

    if encoder is None:
        from slicecli.models import retrieval_encoder_for

        encoder = retrieval_encoder_for(weights)
    conf = RetrieveConf.from_dict(dict(
        encoder=encoder, weights=weights, encoder_opts=_parse_opts(encoder_opt), index=index,
        index_type=index_type, nprobe=nprobe, topk=topk, chunk=chunk, gps_csv=gps_csv, gps_noise_m=gps_noise_m,
        gps_seed=gps_seed, gps_radius_m=gps_radius_m, gps_mode=gps_mode, neighbour_weight=neighbour_weight,
        neighbour_top=neighbour_top, skip_bad=skip_bad,
        progress=not no_progress, **execution))
    res = run(conf, root, city, split)
    paths = write_outputs(res, out)
    con = Console(stderr=True, highlight=False, soft_wrap=True)
    m = res.metrics
    for line, why in res.skipped[:5]:
        con.print(f"[yellow]skipped[/] line {line}: {why}")
    if len(res.skipped) > 5:
        con.print(f"[yellow]... and {len(res.skipped) - 5} more skipped lines[/]")
    if conf.index:
        con.print(f"index {conf.index}: {'reused' if res.index_reused else 'built and saved'}")
    where = " (restricted to tiles within the GPS radius)" if res.gps and conf.gps_mode == "restrict" else ""
    if conf.neighbour_weight > 0:
        where += f", scores lifted by the best {conf.neighbour_top} grid neighbours (weight {conf.neighbour_weight:g})"
    con.print(f"{m['queries']} queries x {m['tiles']} tiles, encoder {encoder} (dim {m['dim']}){where}: "
              f"R@1 {m['R@1']:.2f}  R@5 {m['R@5']:.2f}  R@10 {m['R@10']:.2f}  "
              f"R@1% {m['R@1%']:.2f} (k={m['R@1%_k']})  hit rate {m['hit_rate']:.2f}")
    if res.gps:
        g = m["gps"]
        con.print(f"GPS {g['mode']} {g['radius_m']:g} m ({g['source']}; fix error median "
                  f"{g['fix_error_m_median']:.1f} m): top-1 rejected {g['rejected_top1']}, "
                  f"TP {g['TP']} FP {g['FP']} TN {g['TN']} FN {g['FN']}"
                  + (f", R@1 after gating {g['R@1_after_gating']:.2f}" if g["TP"] + g["FP"] else ""))
    con.print(f"wrote {', '.join(str(p) for p in paths)}")

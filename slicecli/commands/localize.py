from __future__ import annotations

import click


@click.command()
@click.option("--slice-poses", "slice_poses", type=click.Path(dir_okay=False), required=True,
              help="Slice-pose CSV: query_id,slice,x,y,heading[,ref_id,score] (tile px, deg).")
@click.option("--out", type=click.Path(dir_okay=False), required=True,
              help="Localization CSV to write; per-slice diagnostics go to OUT.slices.csv.")
@click.option("--tau", type=float, default=0.0, show_default=True,
              help="Accept a result iff lg NFA < tau (0: 1-meaningful).")
@click.option("--filter", "filter_", is_flag=True, help="Write only accepted results.")
@click.option("--null", "null", type=click.Path(dir_okay=False), default=None,
              help="Background-model JSON (from `slicecli calibrate`); default: reference constants.")
@click.option("--heading-from", type=click.Choice(["all", "inliers"]), default="all", show_default=True,
              help="Slices averaged for the camera heading.")
@click.option("--skip-bad", is_flag=True, help="Skip and count malformed queries instead of stopping.")
@click.option("--backend", type=click.Choice(["auto", "numpy", "numba"]), default="auto", show_default=True,
              hidden=True)
def localize(slice_poses, out, tau, filter_, null, heading_from, skip_bad, backend):
    """Camera pose and lg NFA per query from per-slice poses (OSA-CVL)."""
    from rich.console import Console

    from slicecli.localize import LocalizeConf, localize_poses

    conf = LocalizeConf(tau=tau, filter=filter_, null=null, heading_from=heading_from,
                        skip_bad=skip_bad, backend=backend)
    st = localize_poses(conf, slice_poses, out)
    con = Console(stderr=True, highlight=False, soft_wrap=True)
    for msg in st.skipped[:10]:
        con.print(f"[yellow]skipped[/]: {msg}")
    if len(st.skipped) > 10:
        con.print(f"[yellow]... and {len(st.skipped) - 10} more skipped[/]")
    share = 100.0 * st.accepted / max(st.queries, 1)
    con.print(f"{st.queries} queries localized in {st.seconds:.2f} s; "
              f"{st.accepted} accepted ({share:.1f} %) at lg NFA < {tau:g}"
              + (f"; {len(st.skipped)} skipped" if st.skipped else ""))
    if filter_:
        con.print(f"--filter: kept {st.accepted}, dropped {st.queries - st.accepted}")
    con.print(f"wrote {st.out} and {st.slices_out}")

"""``slicecli inspect``: read a VIGOR split and write its ground truth, one row per panorama."""

from __future__ import annotations

import click

from slicecli.commands.options import LAYOUT_CHOICES


@click.command("inspect")
@click.option("--root", type=click.Path(file_okay=False), required=True,
              help="Dataset root (VIGOR, DReSS-D or table layout, detected; --layout forces it).")
@click.option("--layout", type=click.Choice(LAYOUT_CHOICES), default=None, help="Dataset layout [default: detected].")
@click.option("--city", required=True, help="City directory name, e.g. Chicago or SynthA.")
@click.option("--split", "split", default="same_area_test", show_default=True,
              help="same_area_train | same_area_test | cross_area, a file name under splits/<City>/, or a path.")
@click.option("--out", "out", type=click.Path(dir_okay=False), help="Write the ground-truth CSV here.")
@click.option("--skip-bad", is_flag=True, help="Skip (and count) malformed lines and missing or truncated files.")
@click.option("--no-image-check", is_flag=True, help="Only check that files exist, not that they are complete.")
def inspect(root, city, split, out, skip_bad, no_image_check, layout):
    """Ground truth per panorama (query_id,pano,positive,gt_x,gt_y,lat,lon) and a summary."""
    from slicecli.datasets import read_split, tile_ids
    from slicecli.datasets import write_ground_truth

    sp = read_split(root, city, split, skip_bad=skip_bad, check_images=not no_image_check, layout=layout)
    if out:
        write_ground_truth(sp, out)
    info = sp.info
    tiles = {t.name for q in sp.queries for t in q.tiles}
    try:
        listed = len(tile_ids(root, city, layout)[0])
    except Exception:  # the list is optional for inspection
        listed = None
    n_depth = sum(q.depth_path is not None for q in sp.queries)
    click.echo(f"{info.city}: {sp.path}")
    click.echo(f"  panoramas      {len(sp.queries)}" + (f" (skipped {len(sp.skipped)} bad lines)" if sp.skipped else ""))
    click.echo(f"  tiles          {len(tiles)} referenced" + (f", {listed} in the city" if listed is not None else ""))
    click.echo(f"  tile size      {info.tile_size} px")
    click.echo(f"  m/px           {info.meters_per_pixel:.6f} ({info.mpp_source})")
    click.echo(f"  depth maps     {n_depth}/{len(sp.queries)}")
    click.echo(f"  missing files  panoramas {sp.missing_panoramas}, tiles {sp.missing_tiles}; "
               f"bad images {sp.bad_images}; malformed lines {sp.malformed_lines}")
    for line, why in sp.skipped[:5]:
        click.echo(f"  skipped line {line}: {why}")
    if out:
        click.echo(f"  wrote {out}")

from __future__ import annotations

import click


@click.command("import-poses")
@click.argument("src_dir", type=click.Path(file_okay=False))
@click.option("--format", "fmt", type=click.Choice(["slice-loc-npy"]), default="slice-loc-npy", show_default=True,
              help="slice-loc-npy: Pose3DoF/<flag>.npy arrays (n x 4: x, y, cos, sin) of the public code.")
@click.option("--out", type=click.Path(dir_okay=False), required=True, help="Slice-pose CSV to write.")
@click.option("--frame-size", type=float, default=512.0, show_default=True,
              help="Side of the rotated slice frame the arrays are expressed in (px).")
@click.option("--tile-size", type=float, default=None,
              help="Rescale positions to a tile of this side (px), e.g. 640 for VIGOR; default: keep.")
@click.option("--crop-size", type=float, default=None,
              help="With --tile-size: the frame shows the centre crop of this side (px; the public "
                   "dataset crops 640 from larger tiles); default: the whole tile.")
@click.option("--skip-bad", is_flag=True, help="Skip and count unreadable or malformed files.")
def import_poses(src_dir, fmt, out, frame_size, tile_size, crop_size, skip_bad):
    """Convert another tool's per-slice poses to a slice-pose CSV (query_id = file stem).

    Slices are relabelled into this project's order (slice k looks along heading + 360 k/n; the
    public code's slice 0 looks backwards), so headings compare with the panorama's heading."""
    from rich.console import Console

    from slicecli.interop import ImportConf, import_dir

    conf = ImportConf(format=fmt, frame_size=frame_size, tile_size=tile_size, crop=crop_size,
                        skip_bad=skip_bad)
    path, count, skipped = import_dir(conf, src_dir, out)
    con = Console(stderr=True, highlight=False, soft_wrap=True)
    for msg in skipped[:10]:
        con.print(f"[yellow]skipped[/]: {msg}")
    con.print(f"imported {count} queries" + (f", skipped {len(skipped)}" if skipped else "") + f"; wrote {path}")

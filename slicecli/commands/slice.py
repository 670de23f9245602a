"""``slicecli slice``: one panorama's perspective slices as images (a thin layer over
:func:`slicecli.export_slices.main`)."""

from __future__ import annotations

import click


@click.command("slice")
@click.option("--pano", "pano", type=click.Path(dir_okay=False), required=True, help="Equirectangular panorama (2:1).")
@click.option("--preset", type=click.Choice(["slice-loc", "default"]), default="slice-loc", show_default=True,
              help="slice-loc: the public Slice-Loc preprocessing (12 x 512 px, FoV 90, 30 deg down, slice 0 on "
                   "column 0); default: this project's slicing (slice 0 along the heading).")
@click.option("--slices", "n", type=int, default=None, help="Number of slices [default: the preset's, 12].")
@click.option("--size", type=int, default=None, help="Slice side in px [default: the preset's, 512].")
@click.option("--rotation", type=float, default=0.0, show_default=True,
              help="slice-loc only: slice 0's offset from column 0 (deg, clockwise), as the public code's orientation noise.")
@click.option("--heading", type=float, default=0.0, show_default=True,
              help="Azimuth the panorama's centre column faces (deg; 0 = north-aligned VIGOR / DReSS-D), for slices.json.")
@click.option("--depth", "depth", type=click.Path(dir_okay=False), default=None,
              help="Depth map of the panorama (16-bit PNG or .npy, range along each ray): adds each slice's mean "
                   "ground offset of the scene to slices.json.")
@click.option("--depth-unit-m", type=float, default=0.01, show_default=True, help="Metres per unit of a 16-bit PNG depth map.")
@click.option("--out", "out", type=click.Path(file_okay=False), required=True, help="Folder for 0.png .. n-1.png and slices.json.")
def slice_(pano, preset, n, size, rotation, heading, depth, depth_unit_m, out):
    """Cut a panorama into slices (lossless PNGs) and describe them in slices.json."""
    from slicecli.export_slices import SliceExportConf, main

    conf = SliceExportConf(preset=preset, n=n, size=size, rotation=rotation, heading=heading, depth_unit_m=depth_unit_m)
    path = main(conf, pano, out, depth)
    import json

    n_written = len(json.loads(path.read_text())["slices"])
    click.echo(f"wrote {n_written} slices and {path}", err=True)

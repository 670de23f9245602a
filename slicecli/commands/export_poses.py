"""``slicecli export-poses``: slice poses -> another tool's per-slice files (the inverse of
``import-poses``; a thin layer over :func:`slicecli.interop.export_dir`)."""

from __future__ import annotations

import click


@click.command("export-poses")
@click.option("--format", "fmt", type=click.Choice(["slice-loc-npy"]), default="slice-loc-npy", show_default=True,
              help="slice-loc-npy: the public code's Pose3DoF/<flag>.npy arrays (n x 4: x, y, cos, sin).")
@click.option("--poses", "poses", type=click.Path(dir_okay=False), required=True,
              help="Slice-pose CSV (SPEC 5.2), e.g. LOC.poses.csv of a positives run.")
@click.option("--out", "out", type=click.Path(file_okay=False), required=True, help="Folder for <query_id>.npy.")
@click.option("--frame-size", type=float, default=512.0, show_default=True, help="Side of the public rotated frame (px).")
@click.option("--tile-size", type=float, default=None,
              help="Side of the tile the poses are in (px), e.g. 640 for VIGOR; default: already frame px.")
@click.option("--crop-size", type=float, default=None,
              help="With --tile-size: the frame shows the centre crop of this side (the public 640); default: all of it.")
def export_poses(fmt, poses, out, frame_size, tile_size, crop_size):
    """Write slice poses in the public Slice-Loc layout (import-poses reads them back unchanged)."""
    from rich.console import Console

    from slicecli.interop import export_dir

    path, count = export_dir(poses, out, frame_size=frame_size, tile_size=tile_size, crop=crop_size)
    Console(stderr=True, highlight=False, soft_wrap=True).print(f"exported {count} queries to {path}")

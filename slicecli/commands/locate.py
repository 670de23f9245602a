"""``slicecli locate``: one panorama and one aerial tile from loose files -> camera position,
heading, lg NFA and verdict (:mod:`slicecli.locate`)."""

from __future__ import annotations

import click

from slicecli.commands.options import estimator_options, execution_options


def _numbers(text, n, flag):
    """``"a,b"`` -> a tuple of ``n`` floats (a one-line error naming the flag otherwise)."""
    from slicecli.errors import SlicecliError

    if text is None:
        return None
    parts = [p.strip() for p in text.split(",")]
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise SlicecliError(f"{flag}: expected {n} comma-separated numbers, got {text!r}") from None
    if len(vals) != n:
        raise SlicecliError(f"{flag}: expected {n} comma-separated numbers, got {len(vals)}")
    return vals


@click.command("locate")
@click.option("--pano", type=click.Path(dir_okay=False), required=True,
              help="Equirectangular panorama (2:1); its centre column faces --heading-prior.")
@click.option("--tile", type=click.Path(dir_okay=False), required=True, help="North-up square aerial tile.")
@click.option("--mpp", type=float, default=None, help="The tile's metres per pixel [default: from --tile-corners].")
@click.option("--tile-center", default=None, metavar="LAT,LON", help="Tile centre (deg): lat/lon out.")
@click.option("--tile-corners", default=None, metavar="TL_LAT,TL_LON,BR_LAT,BR_LON",
              help="Outer corners of the tile (deg), instead of --tile-center.")
@click.option("--heading-prior", type=float, default=None,
              help="Azimuth the panorama's centre column faces (deg clockwise from north) [default: 0].")
@click.option("--heading-window", type=float, default=None,
              help="Camera heading searched within +- this of the prior (deg) [default: 45 with a prior, 180 without].")
@click.option("--camera", default=None, metavar="LAT,LON",
              help="The camera's known position (deg): errors are measured against it.")
@click.option("--camera-height", type=float, default=2.5, show_default=True, help="Camera above the ground (m).")
@click.option("--depth", type=click.Path(dir_okay=False), default=None,
              help="Depth map of the panorama (with --camera: per-slice scene-point truth).")
@click.option("--depth-unit", type=float, default=0.01, show_default=True, help="Metres per unit of a 16-bit depth PNG.")
@estimator_options(default=None, default_help="bev-net where torch is installed, else bev")
@click.option("--out", type=click.Path(file_okay=False), default=None,
              help="Folder for localize's files (locate-<estimator>.csv + sidecars) and the show figure.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object (LOC.csv's columns) instead of the table.")
@execution_options
def locate(pano, tile, mpp, tile_center, tile_corners, heading_prior, heading_window, camera, camera_height, depth,
           depth_unit, estimator, estimator_set, slices, pitch, tau, null, out, as_json, execution):
    """Camera position and heading of one panorama in one aerial tile, with its lg NFA."""
    import json

    from slicecli.config import parse_kv
    from slicecli.locate import LocateConf, LocateInputs, run
    from slicecli.localize import ImageLocalizeConf

    why = None
    if estimator is None:
        from slicecli.models import default_estimator

        estimator, why = default_estimator()
    lconf = ImageLocalizeConf.from_dict(dict(
        estimator=estimator, estimator_conf=parse_kv(estimator_set, "--estimator-set"), slices=slices, pitch=pitch,
        tau=tau, null=null, **execution))
    conf = LocateConf(lconf, mpp, _numbers(tile_center, 2, "--tile-center"), _numbers(tile_corners, 4, "--tile-corners"),
                      heading_prior, heading_window, _numbers(camera, 2, "--camera"), camera_height, depth_unit)
    conf.check()  # bad settings: one line, before anything else is said
    if why:
        click.echo(f"estimator {why}", err=True)
    res = run(conf, LocateInputs(pano, tile, depth), out)
    if as_json:
        click.echo(json.dumps(res["json"], allow_nan=False))
    else:
        _print_table(res)
    if out:
        click.echo(f"wrote {res['loc']} (+ sidecars) and {res['figure']}", err=True)


def verdict(accepted: bool, tau: float) -> str:
    """The verdict line: the condition that held (1-meaningful: lg NFA < tau; else >=)."""
    return f"[green]meaningful[/] (lg NFA < {tau:g})" if accepted else f"[red]not meaningful[/] (lg NFA >= {tau:g})"


def _print_table(res):
    from rich.console import Console
    from rich.table import Table

    r, j = res["row"], res["json"]
    t = Table(title=f"{r['query_id']} in {r['ref_id']}", show_header=False)
    t.add_column("", style="bold")
    t.add_column("")
    t.add_row("camera in the tile", f"x {float(r['x']):.1f}, y {float(r['y']):.1f} px "
              f"(tile {res['tile_size']} px, {res['meters_per_pixel']:g} m/px)")
    t.add_row("from the tile centre", f"{res['east_m']:+.2f} m east, {res['north_m']:+.2f} m north")
    if res["geography"]:
        t.add_row("lat, lon", f"{float(r['lat']):.7f}, {float(r['lon']):.7f}")
    t.add_row("heading", f"{float(r['heading']):.1f}° (clockwise from north)")
    t.add_row("lg NFA", f"{float(r['lg_nfa']):.2f}")
    t.add_row("inliers", f"{r['n_inliers']}/{res['slices']} slices" + (f" ({r['inliers']})" if r["inliers"] else ""))
    ok = j["accepted"]
    t.add_row("verdict", verdict(ok, res["tau"]))
    if j.get("loc_err_m") is not None:
        t.add_row("error", f"{j['loc_err_m']:.2f} m, {j['ori_err_deg']:.1f}°")
    Console(highlight=False).print(t)

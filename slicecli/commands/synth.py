"""``slicecli synth``: write a synthetic city dataset in the VIGOR layout."""

from __future__ import annotations

import click


@click.command("synth")
@click.option("--preset", type=click.Choice(["sample", "small", "city"]), default="small",
              show_default=True, help="World size: sample ~0.5 km (small tiles), small ~1 km, city ~2.2 km.")
@click.option("--difficulty", type=click.Choice(["easy", "medium", "hard"]), default="medium",
              show_default=True, help="Appearance change, occlusion and repetition knobs.")
@click.option("--seed", type=int, default=0, show_default=True, help="Master seed.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False), required=True,
              help="Dataset root (VIGOR layout: <out>/<City>/..., <out>/splits/<City>/...).")
@click.option("--config", "config_file", type=click.Path(dir_okay=False),
              help="JSON object of parameter overrides (see docs/synth.md); unknown keys are errors.")
@click.option("--set", "sets", multiple=True, metavar="KEY=JSON",
              help="Override one parameter, e.g. --set panos_per_city=10 --set 'cities=[\"A\"]'.")
@click.option("--layout", type=click.Choice(["vigor", "dress-d"]), default="vigor", show_default=True,
              help="Dataset layout: VIGOR's, or DReSS-D's as the public Slice-Loc code reads it.")
@click.option("--overwrite", is_flag=True, help="Replace cities that already exist under --out.")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def synth(preset, difficulty, seed, out_dir, config_file, sets, layout, overwrite, no_progress):
    """Generate a procedural city (tiles, panoramas, depth, splits) in the real VIGOR layout."""
    import json

    from slicecli.errors import SlicecliError
    from slicecli.synth import main
    from slicecli.synth.config import load_overrides, make_config

    overrides = load_overrides(config_file) if config_file else {}
    for item in sets:
        key, sep, value = item.partition("=")
        if not sep:
            raise SlicecliError(f"--set expects KEY=VALUE, got {item!r}")
        try:
            overrides[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            overrides[key.strip()] = value  # a bare string, e.g. --set season=autumn
    overrides["seed"] = seed
    conf = make_config(preset, difficulty, overrides, source=config_file)
    out = main(conf, out_dir, overwrite=overwrite, progress=not no_progress, layout=layout)
    click.echo(f"wrote {len(conf.cities)} cities ({', '.join(conf.cities)}) under {out}")

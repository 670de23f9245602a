"""``slicecli synth``: every city of a config generated and written, resumably."""

from __future__ import annotations

from pathlib import Path

from slicecli.synth.config import SynthConfig


def main(conf: SynthConfig, out_dir, *, overwrite: bool = False, progress: bool = True, layout: str = "vigor") -> Path:
    """Generate every city of ``conf`` under ``out_dir``; returns ``out_dir`` as a Path.

    Identical ``conf`` gives identical bytes. Resumable: cities already complete with this
    config are kept, a city an interrupted run left half-written is redone. Refuses to write
    into another dataset's (or config's) city unless ``overwrite`` (then it is replaced).
    """
    from slicecli.synth.writer import prepare_out, write_city

    if layout not in ("vigor", "dress-d"):
        from slicecli.errors import SlicecliError

        raise SlicecliError(f"unknown synth layout {layout!r}; known: vigor, dress-d")
    if layout == "dress-d":
        from slicecli.synth.dress_writer import write_city_dress as write_city  # noqa: F811
    out = Path(out_dir)
    todo = prepare_out(conf, out, overwrite, layout)
    if not progress:
        for i in todo:
            write_city(conf, i, out, None)
        return out
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    cols = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn())
    with Progress(*cols, console=Console(stderr=True)) as bar:
        for i in todo:
            write_city(conf, i, out, bar)
    return out

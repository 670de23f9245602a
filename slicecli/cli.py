"""The ``slicecli`` command line: a thin layer over the stage functions.

Subcommands live in :mod:`slicecli.commands` and are imported only when invoked (or when their
help is shown), so ``slicecli --help`` never imports numpy-heavy stacks, torch or faiss.
"""

from __future__ import annotations

import importlib
import os
import sys

import click

# name -> "module:attribute". One line per subcommand; keep alphabetical.
COMMANDS = {
    "calibrate": "slicecli.commands.calibrate:calibrate",
    "dataset": "slicecli.commands.dataset:dataset",
    "doctor": "slicecli.commands.doctor:doctor",
    "export-poses": "slicecli.commands.export_poses:export_poses",
    "import-poses": "slicecli.commands.import_poses:import_poses",
    "inspect": "slicecli.commands.inspect:inspect",
    "localize": "slicecli.commands.localize:localize",
    "locate": "slicecli.commands.locate:locate",
    "make-pairs": "slicecli.commands.make_pairs:make_pairs",
    "models": "slicecli.commands.models:models",
    "report": "slicecli.commands.report:report",
    "retrieve": "slicecli.commands.retrieve:retrieve",
    "run": "slicecli.commands.run:run",
    "show": "slicecli.commands.show:show",
    "slice": "slicecli.commands.slice:slice_",
    "summary": "slicecli.commands.summary:summary",
    "synth": "slicecli.commands.synth:synth",
    "train": "slicecli.commands.train:train",
}


class LazyGroup(click.Group):
    def list_commands(self, ctx):
        return sorted(COMMANDS)

    def get_command(self, ctx, name):
        target = COMMANDS.get(name)
        if target is None:
            return None
        module, attr = target.split(":")
        try:
            return getattr(importlib.import_module(module), attr)
        except ImportError as exc:  # e.g. an optional dependency is missing: say so, keep --help working
            return _unavailable(name, exc)


def _unavailable(name, exc):
    from slicecli.errors import SlicecliError

    def callback(**_):
        raise SlicecliError(f"command '{name}' is unavailable: {exc}")

    return click.Command(name, callback=callback, help=f"(unavailable: {exc})",
                         context_settings={"ignore_unknown_options": True, "allow_extra_args": True})


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="slicecli")
def cli():
    """Slice-Loc cross-view localization: retrieve, localize, validate, report.

    Add --debug anywhere on the command line to see full tracebacks.
    """


def main(argv=None):
    """Console entry point: one-line errors, exit codes, ``--debug`` accepted anywhere."""
    from slicecli.errors import SlicecliError

    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv or os.environ.get("SLICECLI_DEBUG") == "1"
    argv = [a for a in argv if a != "--debug"]
    try:
        cli.main(args=argv, prog_name="slicecli", standalone_mode=False)
    except click.exceptions.Abort:
        click.echo("error: aborted", err=True)
        sys.exit(130)
    except click.ClickException as exc:  # usage errors: click's own one-line message
        if debug:
            raise
        exc.show()
        sys.exit(exc.exit_code)
    except SlicecliError as exc:
        if debug:
            raise
        click.echo(f"error: {exc}", err=True)
        if exc.hard_exit:  # nothing may be torn down after this error (SlicecliError.hard_exit)
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(exc.exit_code)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        click.echo("error: interrupted", err=True)
        sys.exit(130)
    except Exception as exc:  # a bug, not bad input: still one line, the traceback on request
        if debug:
            raise
        msg = str(exc).splitlines()[0] if str(exc) else ""
        click.echo(f"error: internal error {type(exc).__name__}: {msg} (rerun with --debug)", err=True)
        sys.exit(1)


if __name__ == "__main__":  # pragma: no cover
    main()

"""Click options that several commands share."""

# slicecli.datasets.LAYOUTS, written out so that the CLI starts without importing numpy (the
# datasets package does); tests/commands/test_options.py checks that the two agree
LAYOUT_CHOICES = ("vigor", "dress-d", "table")


def layout_option(f):
    """``--layout vigor|dress-d`` for a command that reads ``--root``: every reader inside the
    command takes it (default: detected from the folder)."""
    import functools

    import click

    @click.option("--layout", type=click.Choice(LAYOUT_CHOICES), default=None,
                  help="Dataset layout of --root [default: detected].")
    @functools.wraps(f)
    def wrapper(*args, layout=None, **kw):
        from slicecli.datasets import forced_layout

        with forced_layout(layout):
            return f(*args, **kw)

    return wrapper


def execution_options(f=None, *, workers=1, workers_help="Worker processes (local) or actors (ray)."):
    """``--executor local|ray``, ``--workers``, ``--ray-address``, ``--gpus-per-worker``
    (:mod:`slicecli.execution`); the command receives them as one dict ``execution``.
    ``@execution_options(workers=None, workers_help=...)``: another ``--workers`` default."""
    import functools

    import click

    if f is None:
        return functools.partial(execution_options, workers=workers, workers_help=workers_help)

    @click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True,
                  help="Where the heavy work runs: local processes, or Ray actors (pip install 'slicecli[ray]').")
    @click.option("--workers", type=click.IntRange(min=1), default=workers, show_default=workers is not None,
                  help=workers_help)
    @click.option("--ray-address", default=None,
                  help="ray: join this running cluster (auto | HOST:PORT) [default: start a local Ray for the run].")
    @click.option("--gpus-per-worker", type=click.FloatRange(min=0), default=0.0, show_default=True,
                  help="ray: GPUs each actor reserves (fractions share a GPU).")
    @functools.wraps(f)
    def wrapper(*args, executor="local", workers=1, ray_address=None, gpus_per_worker=0.0, **kw):
        return f(*args, execution={"executor": executor, "workers": workers, "ray_address": ray_address,
                                   "gpus_per_worker": gpus_per_worker}, **kw)

    return wrapper


def estimator_options(f=None, *, default="bev", default_help=None):
    """The per-pair localization settings of ``localize`` and ``locate``: ``--estimator``,
    ``--estimator-set``, ``--slices``, ``--pitch``, ``--tau``, ``--null`` (one definition, one
    help text; the command receives them under these names). ``--estimator``'s names come from
    the estimator registry; ``@estimator_options(default=None, default_help=...)``: a command
    that picks its estimator itself when none is given."""
    import functools

    import click

    if f is None:
        return functools.partial(estimator_options, default=default, default_help=default_help)
    est_help = ("{names} (the published Slice-Loc model: slice-loc --estimator-set weights=model.pt)"
                + (f" [default: {default_help}]" if default_help else ""))
    for opt in reversed([
        click.option("--estimator", cls=registry_help_option(), default=default, show_default=default is not None,
                     help=est_help),
        click.option("--estimator-set", "estimator_set", multiple=True, metavar="KEY=VALUE",
                     help="Estimator setting, repeatable (e.g. range_m=25, path=POSES.csv, weights=model.pt or a "
                          "shipped model's name: weights=bev_net; slicecli models lists them)."),
        click.option("--slices", type=int, default=12, show_default=True, help="Number of slices n."),
        click.option("--pitch", type=float, default=30.0, show_default=True, help="Slice pitch below the horizon (deg)."),
        click.option("--tau", type=float, default=0.0, show_default=True,
                     help="Accept a result iff lg NFA < tau (0: 1-meaningful)."),
        click.option("--null", "null", type=click.Path(dir_okay=False), default=None,
                     help="Background-model JSON (from `slicecli calibrate`); default: reference constants."),
    ]):
        f = opt(f)
    return f


def registry_help_option():
    """A click option class whose help text's ``{names}`` becomes the estimator registry's names
    when the help is shown: the names have one source, and ``slicecli --help`` (which builds every
    command) imports no estimator package (it pulls numpy in)."""
    import click

    class RegistryHelpOption(click.Option):
        def get_help_record(self, ctx):
            from slicecli.estimators.registry import estimator_names

            if self.help and "{names}" in self.help:
                self.help = self.help.replace("{names}", estimator_names())
            return super().get_help_record(ctx)

    return RegistryHelpOption

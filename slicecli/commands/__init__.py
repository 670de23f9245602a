"""Click commands; each is a thin layer over one stage module's ``main``."""


def layout_option(f):
    """``--layout vigor|dress-d`` for a command that reads ``--root``: every reader inside the
    command takes it (default: detected from the folder)."""
    import functools

    import click

    @click.option("--layout", type=click.Choice(["vigor", "dress-d"]), default=None,
                  help="Dataset layout of --root [default: detected].")
    @functools.wraps(f)
    def wrapper(*args, layout=None, **kw):
        from slicecli.datasets import forced_layout

        with forced_layout(layout):
            return f(*args, **kw)

    return wrapper

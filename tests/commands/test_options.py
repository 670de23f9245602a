"""The shared click options."""
from slicecli.commands.options import LAYOUT_CHOICES


def test_layout_choices_are_the_datasets_layouts():
    """The CLI's --layout list is written out (no numpy at start-up); a layout added to
    slicecli.datasets.LAYOUTS without it would be refused by every --layout."""
    from slicecli.datasets import LAYOUTS

    assert tuple(LAYOUT_CHOICES) == tuple(LAYOUTS)


def test_localize_and_locate_share_the_estimator_options():
    """localize and locate take --estimator, --estimator-set, --slices, --pitch, --tau and --null
    from one decorator: the same flags, defaults and help texts (they had drifted apart), but for
    --estimator's default: localize's is bev (its results must not depend on what is installed),
    locate's is picked at run time (bev-net where torch is installed, else bev: issue 33)."""
    from slicecli.commands.locate import locate
    from slicecli.commands.localize import localize

    names = ("estimator", "estimator_set", "slices", "pitch", "tau", "null")

    def opts(cmd):
        by = {p.name: p for p in cmd.params}
        return [(p.opts, p.default, p.multiple, p.type.name) + (() if n == "estimator" else (p.help,))
                for n, p in ((n, by[n]) for n in names)]

    lz, lc = opts(localize), opts(locate)
    assert lz[1:] == lc[1:] and lz[0][0] == lc[0][0] == ["--estimator"]
    assert lz[0][1] == "bev" and lc[0][1] is None and lc[4][:2] == (["--tau"], 0.0)


def test_estimator_help_lists_the_registry():
    """Every help text that names the estimators lists the registry's names (bev-net was missing
    from a hand-written list)."""
    import click

    from slicecli.commands.locate import locate
    from slicecli.commands.localize import localize
    from slicecli.estimators.registry import REGISTRY

    for cmd in (localize, locate):
        opt = next(p for p in cmd.params if p.name == "estimator")
        text = opt.get_help_record(click.Context(cmd))[1]
        assert " | ".join(sorted(REGISTRY)) in text, (cmd.name, text)

"""The shared click options."""
from slicecli.commands.options import LAYOUT_CHOICES


def test_layout_choices_are_the_datasets_layouts():
    """The CLI's --layout list is written out (no numpy at start-up); a layout added to
    slicecli.datasets.LAYOUTS without it would be refused by every --layout."""
    from slicecli.datasets import LAYOUTS

    assert tuple(LAYOUT_CHOICES) == tuple(LAYOUTS)


def test_localize_and_locate_share_the_estimator_options():
    """localize and locate take --estimator, --estimator-set, --slices, --pitch, --tau and --null
    from one decorator: the same flags, defaults and help texts (they had drifted apart)."""
    from slicecli.commands.locate import locate
    from slicecli.commands.localize import localize

    names = ("estimator", "estimator_set", "slices", "pitch", "tau", "null")

    def opts(cmd):
        by = {p.name: p for p in cmd.params}
        return [(p.opts, p.default, p.help, p.multiple, p.type.name) for p in (by[n] for n in names)]

    assert opts(localize) == opts(locate)
    assert opts(locate)[0][:2] == (["--estimator"], "bev") and opts(locate)[4][:2] == (["--tau"], 0.0)

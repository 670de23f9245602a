"""The shared click options."""
from slicecli.commands.options import LAYOUT_CHOICES


def test_layout_choices_are_the_datasets_layouts():
    """The CLI's --layout list is written out (no numpy at start-up); a layout added to
    slicecli.datasets.LAYOUTS without it would be refused by every --layout."""
    from slicecli.datasets import LAYOUTS

    assert tuple(LAYOUT_CHOICES) == tuple(LAYOUTS)

"""dataset convert's reading of the source tree: which split read errors mean "this tree has
no such split" (skipped) and which are errors in the data (stop, naming the file)."""
from pathlib import Path

import pytest

from slicecli.datasets import table_tools
from slicecli.datasets.types import read_lines
from slicecli.errors import SlicecliError


class _Layout:
    """A layout whose splits raise what ``errors`` says (None: the split file is absent, read
    through the real split-file reader)."""

    def __init__(self, tmp_path, errors):
        self.tmp_path, self.errors = tmp_path, errors

    def read_split(self, root, city, split, **kw):
        err = self.errors.get(split)
        if err is None:
            read_lines(Path(self.tmp_path) / f"{split}.txt")  # no such file
        raise err


def test_only_a_missing_split_file_is_skipped(tmp_path, monkeypatch):
    """A DReSS-D split whose panorama is missing says "panorama ... not found": before, convert
    matched "not found" in the message and dropped the whole split silently; now only the
    split-file reader's own error (SplitFileMissing) skips a split."""
    import slicecli.datasets.layouts as layouts

    bad = SlicecliError("panorama p1,0,0,0,0,0.jpg not found", path=tmp_path / "test.txt", line=3)
    monkeypatch.setattr(layouts, "get_layout", lambda name: _Layout(tmp_path, {"same_area_test": bad}))
    with pytest.raises(SlicecliError, match="panorama p1.* not found") as exc:
        table_tools.convert(tmp_path, tmp_path / "out", layout="dress-d", cities=["C"])
    assert exc.value is bad, "a missing panorama must stop convert, not skip its split"
    assert not (tmp_path / "out").exists(), "nothing is written on an error"
    monkeypatch.setattr(layouts, "get_layout", lambda name: _Layout(tmp_path, {}))
    with pytest.raises(SlicecliError, match="city C: no split file found"):
        table_tools.convert(tmp_path, tmp_path / "out", layout="dress-d", cities=["C"])

"""The journal of image localization, ``LOC.journal.jsonl``: a settings line, then one JSON
line per finished pair keyed by (query_id, ref_id), written and flushed whole. ``--resume``
skips the pairs already there; a torn last line (an interrupted write) is discarded; the
outputs are written from it (:mod:`slicecli.localize.outputs`).
"""

from __future__ import annotations

import json
from pathlib import Path

from slicecli.errors import SlicecliError


# settings that change what a pair's record holds; the rest (tau, null, filter, ...) only
# change the OSA-CVL pass and the outputs, which every run recomputes from the journal
RECORD_SETTINGS = ("estimator", "estimator_conf", "slices", "hfov", "vfov", "pitch", "slice_size",
                   "scene_window_m", "rotation_noise", "heading_margin", "seed", "single_shot", "camera_height_m")


def journal_header(path: Path):
    """The settings line a journal starts with (None for an empty or headerless journal)."""
    if not path.exists():
        return None
    with open(path, "rb") as fh:
        first = fh.readline()
    try:
        rec = json.loads(first)
    except json.JSONDecodeError:
        return None
    return rec.get("journal_settings") if isinstance(rec, dict) else None


def index_journal(path: Path) -> dict:
    """Where each finished pair's record is: {(query_id, ref_id): (byte offset, length)}; the
    first record of a pair wins, error records are not finished pairs. A torn last line
    (interrupted write) is cut off so appends stay line-aligned. Records stay on disk: the
    journal is the store, memory holds only this index."""
    index = {}
    if not path.exists():
        return index
    with open(path, "r+b") as fh:
        pos, keep = 0, 0
        for raw in fh:
            if not raw.endswith(b"\n"):
                break
            n = len(raw)
            try:
                rec = json.loads(raw)
            except json.JSONDecodeError:
                rec = None
            if isinstance(rec, dict) and isinstance(rec.get("query_id"), str) and isinstance(rec.get("ref_id"), str) \
                    and "error" not in rec:
                index.setdefault((rec.get("query_id"), rec.get("ref_id")), (pos, n))
            pos += n
            keep = pos
        if keep < path.stat().st_size:
            fh.truncate(keep)
    return index


def read_records(fh, index, keys) -> list:
    """The journal records of ``keys`` (in that order) from the open binary journal ``fh``."""
    out = []
    for k in keys:
        off, n = index[k]
        fh.seek(off)
        out.append(json.loads(fh.read(n)))
    return out


def read_journal(path: Path) -> dict:
    """Every finished record keyed by (query_id, ref_id) (small journals, tests)."""
    index = index_journal(path)
    if not index:
        return {}
    with open(path, "rb") as fh:
        return dict(zip(index, read_records(fh, index, list(index))))


def settings_line(conf, root, city, split) -> dict:
    """The journal's settings line of a run: dataset and :data:`RECORD_SETTINGS`, as JSON holds
    them (what a resumed run must match)."""
    from slicecli.config import computed_settings

    flat = conf.to_dict()
    flat["estimator_conf"] = computed_settings(flat["estimator_conf"])  # where an export is cached is no setting
    header = {"root": str(Path(root).resolve()), "city": city, "split": str(split),
              **{k: flat[k] for k in RECORD_SETTINGS}}
    return json.loads(json.dumps(header, default=str))


class JournalWriter:
    """Appends finished records to the journal ``path`` and indexes them (:attr:`index`:
    {(query_id, ref_id): (byte offset, length)}). With ``resume`` an existing journal must have
    been written with the same ``header`` (else SlicecliError naming the settings that
    differ) and its finished pairs are kept; without, a new journal replaces it. The file is
    opened at the first record: a run that fails before (a bad setting, a checkpoint that does
    not fit) writes nothing and leaves an earlier journal as it was."""

    def __init__(self, path: Path, header: dict, resume: bool):
        self.path, self.header = Path(path), header
        old = journal_header(self.path) if resume else None
        if resume and self.path.exists() and self.path.stat().st_size and old != header:
            diff = sorted(k for k in header if (old or {}).get(k) != header[k]) if old else ["(no settings line)"]
            raise SlicecliError(f"cannot resume: the journal was written with other settings ({', '.join(diff)}); "
                                "rerun without --resume to start over", path=self.path)
        self.fresh = not (resume and self.path.exists() and self.path.stat().st_size)
        self.index = {} if self.fresh else index_journal(self.path)
        self._fh = None

    def append(self, rec: dict):
        if self._fh is None:
            self._fh = open(self.path, "wb" if self.fresh else "ab")
            if self.fresh:
                self._fh.write((json.dumps({"journal_settings": self.header}) + "\n").encode())
        line = (json.dumps(rec) + "\n").encode()
        self.index[(rec["query_id"], rec["ref_id"])] = (self._fh.tell(), len(line))
        self._fh.write(line)
        self._fh.flush()

    def close(self):
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

"""Atomic output files: write to a temporary sibling, then rename over the target.

A crash or an input error half-way never leaves a truncated output, and never clobbers the
previous complete output.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _mkstemp_like_open(path: Path, suffix: str) -> Path:
    """A temporary sibling with the permissions a plain ``open(path, 'w')`` would give
    (mkstemp makes 0600 files, which would surprise users sharing results)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    os.chmod(tmp, 0o666 & ~_umask())
    return Path(tmp)


@contextlib.contextmanager
def atomic_path(path, suffix: str | None = None):
    """Yield a temporary path next to ``path``; on success it is renamed to ``path``.

    On any exception the temporary file is removed and ``path`` is left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _mkstemp_like_open(path, suffix or ".tmp")
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


@contextlib.contextmanager
def atomic_open(path, mode: str = "w", **kwargs):
    """Open a temporary sibling of ``path`` for writing; rename it to ``path`` on success."""
    with atomic_path(path) as tmp:
        with open(tmp, mode, **kwargs) as fh:
            yield fh


@contextlib.contextmanager
def atomic_group(paths):
    """Write several outputs that only make sense together (e.g. LOC.csv and LOC.slices.csv).

    Yields a list of temporary paths; all are renamed into place only after the block succeeds,
    so a failure leaves none of the new files behind.
    """
    paths = [Path(p) for p in paths]
    tmps = []
    try:
        for p in paths:
            p.parent.mkdir(parents=True, exist_ok=True)
            tmps.append(_mkstemp_like_open(p, ".tmp"))
        yield tmps
        for tmp, p in zip(tmps, paths):
            os.replace(tmp, p)
    except BaseException:
        for tmp in tmps:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
        raise


@contextlib.contextmanager
def atomic_dir(path):
    """Yield a temporary sibling folder of ``path``; on success it replaces ``path`` (an existing
    folder is swapped out and removed, so a rerun leaves no stale files). On any exception the
    temporary folder is removed and ``path`` is left as it was."""
    import shutil

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())
        old = None
        if path.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{path.name}.old.", dir=path.parent))
            os.replace(path, old / "d")
        os.replace(tmp, path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


@contextlib.contextmanager
def output_lock(path, what: str, wait: bool = False):
    """Hold an exclusive claim on an output while a run writes it.

    ``path`` is a lock file beside the output holding the owner's pid. The claim is a kernel
    ``flock`` on it, released when the process ends however it ends: a lock file left by a
    killed run is stale and taken over without asking; one held by a live process makes the
    second run refuse in one line naming that pid (``wait``: block until it is released
    instead). (POSIX; elsewhere no lock is taken.)
    """
    from slicecli.errors import SlicecliError

    try:
        import fcntl
    except ImportError:  # not POSIX
        yield
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fh = open(path, "a+", encoding="utf-8")
    try:
        try:
            fcntl.flock(fh.fileno(), fcntl.LOCK_EX if wait else fcntl.LOCK_EX | fcntl.LOCK_NB)
        except (BlockingIOError, PermissionError):
            fh.seek(0)
            owner = fh.read().strip().split(" ")[0] or "?"
            raise SlicecliError(f"another slicecli {what} (pid {owner}) is writing this output; wait for it to "
                                "finish (the lock goes with that process)", path=path) from None
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()} {what}\n")
        fh.flush()
        try:
            yield
        finally:
            with contextlib.suppress(FileNotFoundError):
                path.unlink()  # still ours: we hold the flock
    finally:
        fh.close()

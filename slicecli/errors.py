"""User-facing errors.

Every problem caused by the user's input is raised as :class:`SlicecliError` with a message that
names the file (and line or query) and the problem; the CLI prints it on one line and exits
non-zero, without a traceback unless ``--debug`` is given.
"""

from __future__ import annotations


class SlicecliError(Exception):
    """An error in the user's input or environment, reported on one line."""

    exit_code = 2
    # True: the process leaves right after the error line, skipping the interpreter's teardown
    # (slicecli.learned.distributed.RankLost: a broken process group aborts when destroyed)
    hard_exit = False

    def __init__(self, message: str, *, path=None, line: int | None = None, query=None):
        where = []
        if path is not None:
            where.append(str(path))
        if line is not None:
            where.append(f"line {line}")
        if query is not None:
            where.append(f"query {query}")
        prefix = ": ".join([", ".join(where)]) if where else ""
        self.message = message
        self.path = path
        self.line = line
        self.query = query
        super().__init__(f"{prefix}: {message}" if prefix else message)


def first_line(exc) -> str:
    """An exception's message as one line (its first; the type's name where it has none): what a
    one-line error quotes of a library's exception."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__

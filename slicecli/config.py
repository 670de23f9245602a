"""Named configs: dataclasses whose defaults a user's recipe or flags override; unknown keys
are errors (a typo must never fall back to a default silently)."""

from __future__ import annotations

from dataclasses import fields


def check_keys(cls, d: dict, what: str, extra=()) -> dict:
    """Raise SlicecliError naming ``what`` if ``d`` has keys that are not fields of ``cls``."""
    from slicecli.errors import SlicecliError

    d = dict(d or {})
    known = {f.name for f in fields(cls)} | set(extra)
    unknown = sorted(set(d) - known)
    if unknown:
        raise SlicecliError(f"unknown {what} setting(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    return d


def parse_kv(items, flag: str) -> dict:
    """``KEY=VALUE`` strings (repeatable CLI flags) -> dict; values as JSON literals where they
    parse (numbers, true/false, lists, quoted strings), else kept as text."""
    import json

    from slicecli.errors import SlicecliError

    out = {}
    for item in items or ():
        if "=" not in item:
            raise SlicecliError(f"{flag} expects KEY=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
    return out

"""Named configs: dataclasses whose defaults a user's recipe or flags override; unknown keys
are errors (a typo must never fall back to a default silently)."""

from __future__ import annotations

from dataclasses import fields, is_dataclass


def check_keys(cls, d: dict, what: str, extra=(), *, noun: str = "setting", path=None) -> dict:
    """Raise SlicecliError ``"unknown <what> <noun>(s) ...; known: ..."`` (at ``path``, if given)
    if ``d`` has keys that are not fields of ``cls`` (a dataclass, or the collection of the names
    a table of settings knows) or ``extra``; returns a copy of ``d``."""
    from slicecli.errors import SlicecliError

    d = dict(d or {})
    known = ({f.name for f in fields(cls)} if is_dataclass(cls) else set(cls)) | set(extra)
    unknown = sorted(set(d) - known)
    if unknown:
        raise SlicecliError(f"unknown {what + ' ' if what else ''}{noun}(s) {', '.join(unknown)}; "
                            f"known: {', '.join(sorted(known))}", path=path)
    return d


_TYPES = {"int": (int,), "float": (int, float), "bool": (bool,), "str": (str,), "dict": (dict,),
          "list": (list, tuple), "tuple": (list, tuple)}


def check_types(obj, what: str):
    """Raise SlicecliError naming ``what`` and the field if a dataclass instance holds a value
    of the wrong type (a recipe's ``slices = "twelve"``): ints for int fields (not bools),
    numbers for floats, ``None`` only where the field is optional."""
    for f in fields(obj):
        check_value(getattr(obj, f.name), str(f.type), f"{what} setting {f.name}")


def check_value(v, annotation: str, label: str):
    """Raise SlicecliError ``"<label>: expected <type>, got <v>"`` if ``v`` does not fit the
    annotation text (``"int"``, ``"float | None"``; types this check does not know pass)."""
    from slicecli.errors import SlicecliError

    names = annotation.replace(" ", "").split("|")
    allowed = tuple(t for n in names for t in _TYPES.get(n, ()))
    if not allowed:
        return  # a type this check does not know (objects, paths)
    if v is None and "None" in names:
        return
    if v is None or (isinstance(v, bool) and bool not in allowed) or not isinstance(v, allowed):
        want = " or ".join(n for n in names if n in _TYPES) + (" or none" if "None" in names else "")
        raise SlicecliError(f"{label}: expected {want}, got {v!r}")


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


#: settings that place a cache (where an ONNX export is kept), not what is computed: left out of
#: stage names and of a journal's resume check, so moving the cache folder recomputes nothing
PLACEMENT_KEYS = ("export_dir",)


def computed_settings(d):
    """An estimator's or encoder's settings dict without :data:`PLACEMENT_KEYS` (anything but a
    dict is returned as it is)."""
    if not isinstance(d, dict):
        return d
    return {k: v for k, v in d.items() if k not in PLACEMENT_KEYS}

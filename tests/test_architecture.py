"""The package's shape, checked from its source with ``ast`` (nothing is imported):

* no import circle among slicecli modules, imports inside functions included (a circle held
  together by a function-level import still ties two rooms into one and breaks when the import
  moves to the top);
* no ``_private`` name of one slicecli module imported or read as an attribute by another;
* no module over 600 lines;
* a package's ``__init__.py`` holds a docstring and re-exports, no code of its own.

Each checker is also run on a small fabricated package that breaks its rule, so a checker that
cannot fail would fail here.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "slicecli"
MAX_LINES = 600


def modules(root: Path) -> dict:
    """``{dotted name: (path, is_package)}`` for every ``.py`` file under ``root``."""
    out = {}
    for p in sorted(root.rglob("*.py")):
        parts = list(p.relative_to(root.parent).with_suffix("").parts)
        pkg = parts[-1] == "__init__"
        out[".".join(parts[:-1] if pkg else parts)] = (p, pkg)
    return out


def is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def imports(mods: dict, top: str):
    """``(edges, private)``: ``edges[m]`` the modules ``m`` imports (anywhere in its body);
    ``private`` the ``(module, target, name)`` uses of another module's ``_private`` names."""
    edges, private = {}, []
    for m, (path, pkg) in mods.items():
        tree = ast.parse(path.read_text(), str(path))
        here = m.split(".") if pkg else m.split(".")[:-1]
        out, aliases = set(), {}
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.split(".")[0] == top:
                        out.add(a.name)
                        aliases[a.asname or a.name.split(".")[0]] = a.name if a.asname else top
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    base = ".".join(here[: len(here) - node.level + 1] + ([node.module] if node.module else []))
                if base.split(".")[0] != top:
                    continue
                for a in node.names:
                    full = f"{base}.{a.name}"
                    if full in mods:
                        out.add(full)
                        aliases[a.asname or a.name] = full
                    else:
                        out.add(base)
                        if is_private(a.name) and base != m:
                            private.append((m, base, a.name))
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.value.id in aliases and is_private(node.attr)):
                target = aliases[node.value.id]
                if f"{target}.{node.attr}" not in mods and target != m:
                    private.append((m, target, node.attr))
        edges[m] = {t for t in out if t in mods and t != m}
    return edges, private


def cycles(edges: dict) -> list:
    """The strongly connected components with more than one module (Tarjan, iterative)."""
    index, low, stack, on, found, counter = {}, {}, [], set(), [], [0]
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, it = work[-1]
            w = next(it, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(edges.get(w, ())))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    x = stack.pop()
                    on.discard(x)
                    comp.append(x)
                    if x == v:
                        break
                if len(comp) > 1:
                    found.append(sorted(comp))
    return found


def init_code(mods: dict) -> list:
    """``(package, line, what)`` for each statement of an ``__init__.py`` that is not its
    docstring, an import, ``__all__`` or a plain name binding of re-exported objects."""
    bad = []
    for m, (path, pkg) in mods.items():
        if not pkg:
            continue
        body = ast.parse(path.read_text()).body
        for i, node in enumerate(body):
            if i == 0 and isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant):
                continue
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                continue
            if isinstance(node, ast.Assign) and all(isinstance(t, ast.Name) for t in node.targets):
                if isinstance(node.value, (ast.Name, ast.Attribute, ast.List, ast.Tuple, ast.Constant)):
                    continue
            bad.append((m, node.lineno, type(node).__name__))
    return bad


def long_modules(mods: dict) -> list:
    return [(m, n) for m, (path, _) in mods.items() if (n := len(path.read_text().splitlines())) > MAX_LINES]


@pytest.fixture(scope="module")
def package():
    mods = modules(PACKAGE)
    return mods, *imports(mods, "slicecli")


def test_no_import_circle(package):
    mods, edges, _ = package
    assert cycles(edges) == []


def test_no_private_name_crosses_a_module(package):
    _, _, private = package
    assert private == []


def test_no_module_over_600_lines(package):
    assert long_modules(package[0]) == []


def test_package_inits_only_re_export(package):
    assert init_code(package[0]) == []


# (lower room, room above it): a pipeline stage does not import the commands that sit on top of
# it (calibrate reads localization outputs; localize importing calibrate made the two one room)
UPWARD = [("slicecli.localize", "slicecli.calibrate")]


def climbing(edges: dict, rules) -> list:
    """``(module, target)`` imports of a room above from a room below (``rules``: pairs of
    dotted prefixes)."""
    def inside(m, room):
        return m == room or m.startswith(room + ".")

    return sorted((m, t) for m, ts in edges.items() for t in ts for low, high in rules
                  if inside(m, low) and inside(t, high))


def test_no_stage_imports_a_room_above_it(package):
    _, edges, _ = package
    assert climbing(edges, UPWARD) == []


def test_the_climbing_checker_catches_an_upward_import():
    edges = {"slicecli.localize.outputs": {"slicecli.calibrate"}, "slicecli.calibrate": {"slicecli.localize"}}
    assert climbing(edges, UPWARD) == [("slicecli.localize.outputs", "slicecli.calibrate")]


def _fabricate(tmp_path, files: dict) -> dict:
    for rel, text in files.items():
        p = tmp_path / "pkg" / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return modules(tmp_path / "pkg")


def test_the_checkers_catch_what_they_forbid(tmp_path):
    mods = _fabricate(tmp_path, {
        "__init__.py": '"""doc"""\nfrom pkg.a import f\n\ndef helper():\n    return 1\n',
        "a.py": "from pkg.b import g\n\ndef f():\n    return g()\n",
        # the circle closes only through an import inside a function, via a relative import
        "b.py": "def g():\n    from .a import f\n    return f\n",
        "c.py": "from pkg.b import _hidden\nimport pkg.a as a\nx = a._secret\n" + "y = 1\n" * MAX_LINES,
    })
    edges, private = imports(mods, "pkg")
    assert cycles(edges) == [["pkg.a", "pkg.b"]]
    assert sorted(private) == [("pkg.c", "pkg.a", "_secret"), ("pkg.c", "pkg.b", "_hidden")]
    assert long_modules(mods) == [("pkg.c", MAX_LINES + 3)]
    assert init_code(mods) == [("pkg", 4, "FunctionDef")]

"""The package's layout: no import cycle, and no module imports from a floor above
its own (imports inside functions included), parsed from the source with ``ast``.

Floors, bottom up (STYLE.md §1): types, schema, sampling, geometry; scenes,
termination; estimators; stats; config, plugins, rows, io, render, distributed;
runner, studies; cli.  A package's ``__init__`` may import its own modules.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import mcrender

ROOT = Path(mcrender.__file__).resolve().parent

#: module name prefix -> floor (the longest matching prefix wins)
FLOORS = {
    "mcrender": 1,
    "mcrender.types": 1,
    "mcrender.schema": 1,
    "mcrender.limits": 1,
    "mcrender.sampling": 1,
    "mcrender.geometry": 1,
    "mcrender.scenes": 2,
    "mcrender.termination": 2,
    "mcrender.estimators": 3,
    "mcrender.stats": 4,
    "mcrender.config": 5,
    "mcrender.plugins": 5,
    "mcrender.rows": 5,
    "mcrender.io": 5,
    "mcrender.render": 5,
    "mcrender.distributed": 5,
    "mcrender.runner": 6,
    "mcrender.studies": 6,
    "mcrender.cli": 7,
}


def _modules() -> dict[str, Path]:
    out = {}
    for path in ROOT.rglob("*.py"):
        parts = path.relative_to(ROOT.parent).with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def floor(module: str) -> int:
    best = max((p for p in FLOORS if module == p or module.startswith(p + ".")),
               key=len)  # fmt: skip
    return FLOORS[best]


def _resolve(name: str) -> str | None:
    """The most specific mcrender module that ``name`` names (None: not ours)."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def imports(module: str) -> set[str]:
    """Every mcrender module that ``module`` imports, at any depth of its code.

    ``from x import y`` is an import of the module ``x.y`` where that is a module,
    else of ``x`` (y is a name defined there).
    """
    path = MODULES[module]
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        targets: list[str | None] = []
        if isinstance(node, ast.Import):
            targets = [_resolve(a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            for alias in node.names:
                full = f"{base}.{alias.name}"
                targets.append(full if full in MODULES else _resolve(base))
        out.update(t for t in targets if t and t.startswith("mcrender") and t != module)
    return out


def _graph() -> dict[str, set[str]]:
    """module -> the modules it imports; a module importing a name of its own
    package's ``__init__`` (a parent) is not an edge: Python has run it already."""
    return {
        module: {t for t in imports(module) if not module.startswith(t + ".")}
        for module in MODULES
    }


def test_every_module_has_a_floor() -> None:
    assert all(floor(m) >= 1 for m in MODULES)
    assert "mcrender.cli" in MODULES and floor("mcrender.cli") == 7


def test_no_module_imports_from_a_floor_above_its_own() -> None:
    upward = sorted(
        f"{m} (floor {floor(m)}) imports {t} (floor {floor(t)})"
        for m, targets in _graph().items()
        for t in targets
        if floor(t) > floor(m)
    )
    assert not upward, "\n".join(upward)


def test_no_import_cycle() -> None:
    graph = _graph()
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles: list[list[str]] = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)
    assert not cycles, "\n".join(" -> ".join(c) for c in cycles)


def test_the_checks_can_fail(tmp_path, monkeypatch) -> None:
    """Negative controls: an upward import and a cycle planted in the graph are
    found."""
    graph = _graph()
    planted = {**graph, "mcrender.types": graph["mcrender.types"] | {"mcrender.cli"}}
    monkeypatch.setattr(__import__(__name__), "_graph", lambda: planted)
    with pytest.raises(AssertionError, match="mcrender.types"):
        test_no_module_imports_from_a_floor_above_its_own()
    with pytest.raises(AssertionError, match="->"):
        test_no_import_cycle()


def test_trimesh_matplotlib_and_openexr_stay_in_their_modules() -> None:
    """Only scene loaders import trimesh; only io and the studies (which own their
    plots) import matplotlib; only io imports OpenEXR; only the chains and the fit
    import emcee (STYLE.md §1)."""
    allowed = {
        "trimesh": ("mcrender.scenes",),
        "matplotlib": ("mcrender.io", "mcrender.studies"),
        "OpenEXR": ("mcrender.io",),
        "emcee": ("mcrender.stats.chains", "mcrender.stats.fit"),
    }
    bad = []
    for module, path in MODULES.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                names = [node.module]
            else:
                continue
            for name in names:
                top = name.split(".")[0]
                if top in allowed and not module.startswith(allowed[top]):
                    bad.append(f"{module} imports {name}")
    assert not bad, "\n".join(bad)

"""The package's layers (docs/architecture.md §2): every import points down, never up; the three
services never import each other; nothing imports the role folders by their top-level names (they
install as ``pac.workers``, ``pac.fusion``, ``pac.plant``, ``pac.deploy``); no import cycles.

Reference: the layer table of docs/architecture.md §2, repeated here as ``LAYERS``; the imports
are read from the source with :mod:`ast` (every ``import``, at module level or in a function).
"""

from __future__ import annotations

import ast
import functools
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PAC = ROOT / "pac"

#: Bottom to top. A module may import its own layer and the layers below.
LAYERS: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("files", ("pac.files",)),
    ("core", ("pac.core",)),
    ("engine", ("pac.engine",)),
    ("protocol", ("pac.wire",)),
    ("bus", ("pac.bus",)),
    ("services", ("pac.runtime", "pac.workers", "pac.fusion", "pac.plant")),
    ("observing", ("pac.observe",)),
    ("operations", ("pac.deploy",)),
    ("cli", ("pac.cli",)),
)
SERVICES = ("pac.workers", "pac.fusion", "pac.plant")
TOP_LEVEL_ROLES = ("workers", "fusion", "plant", "deploy")


def _package_of(module: str) -> str | None:
    for _, packages in LAYERS:
        for pkg in packages:
            if module == pkg or module.startswith(pkg + "."):
                return pkg
    return None


def _layer_of(module: str) -> int | None:
    for i, (_, packages) in enumerate(LAYERS):
        if any(module == p or module.startswith(p + ".") for p in packages):
            return i
    return None


def _modules() -> dict[str, Path]:
    """Every module of the installed package, by dotted name (the role links followed)."""
    out: dict[str, Path] = {}
    files = [Path(d, f) for d, _, names in os.walk(PAC, followlinks=True) for f in names]
    for path in sorted(f for f in files if f.suffix == ".py"):
        rel = path.relative_to(PAC).with_suffix("")
        parts = ("pac", *rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


@functools.cache
def _imports(module: str, path: Path) -> list[tuple[str, int, bool]]:
    """(imported module, line, at module level) for every import in the file, parsed once
    per session (every test here reads the same files)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    top = set(map(id, tree.body))
    found: list[tuple[str, int, bool]] = []
    is_package = path.name == "__init__.py"
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, node.lineno, id(node) in top) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = module.split(".")
                anchor = anchor[: len(anchor) - node.level + (1 if is_package else 0)]
                base = ".".join([*anchor, base] if base else anchor)
            found.append((base, node.lineno, id(node) in top))
            # ``from pac import wire`` imports the module pac.wire
            found += [(f"{base}.{a.name}", node.lineno, id(node) in top) for a in node.names]
    return found


MODULES = _modules()


def test_every_module_has_a_layer() -> None:
    """Reference: LAYERS. A new top-level module or package must be given its place."""
    lost = [m for m in MODULES if m != "pac" and _layer_of(m) is None]
    assert lost == [], f"modules outside every layer: {lost}"


@pytest.mark.parametrize("module", sorted(MODULES))
def test_imports_point_down(module: str) -> None:
    mine = _layer_of(module)
    bad: list[str] = []
    for target, line, _ in _imports(module, MODULES[module]):
        root = target.split(".")[0]
        if root in TOP_LEVEL_ROLES:
            bad.append(f"line {line}: {target} (import it as pac.{target})")
            continue
        theirs = _layer_of(target)
        if mine is None or theirs is None:
            continue
        if theirs > mine:
            bad.append(f"line {line}: {target} is in layer {LAYERS[theirs][0]!r}, above "
                       f"{LAYERS[mine][0]!r}")
        mine_pkg, their_pkg = _package_of(module), _package_of(target)
        if mine_pkg in SERVICES and their_pkg in SERVICES and mine_pkg != their_pkg:
            bad.append(f"line {line}: {target}: one service imports another")
    assert bad == [], f"{module}:\n  " + "\n  ".join(bad)


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """An import cycle of ``graph`` (module -> the modules it imports), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                return [*stack[stack.index(n):], n]
            if n not in state and (cycle := visit(n)):
                return cycle
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (cycle := visit(m)):
            return cycle
    return None


#: The imports inside functions that still close a cycle, each with why it is not broken yet.
#: A new cycle fails the test; so does an entry whose import is gone (delete the entry).
CYCLE_EXCEPTIONS: dict[tuple[str, str], str] = {
    ("pac.core.scenario", "pac.core.family"):
        "scenario.from_dict hands a file of another model to family.from_dict, which reads its "
        "tables with scenario's field readers: the reading of scenario files belongs in one "
        "module above both",
}


@pytest.mark.parametrize("where", ["module level", "anywhere"])
def test_no_import_cycles(where: str) -> None:
    """pac's modules import one another in no cycle: neither by their module-level imports
    (a cycle there fails at import time or depends on the order) nor counting the imports
    inside functions (done only when they run: a cycle there is two modules that need each
    other, one job split in two), but for CYCLE_EXCEPTIONS."""
    graph: dict[str, set[str]] = {}
    for module, path in MODULES.items():
        graph[module] = {t for t, _, top in _imports(module, path)
                         if (top or where == "anywhere") and t in MODULES
                         and t != module and not module.startswith(t + ".")}
    if where == "anywhere":
        for a, b in CYCLE_EXCEPTIONS:
            assert b in graph[a], f"{a} no longer imports {b}: delete its CYCLE_EXCEPTIONS entry"
            graph[a].discard(b)
    cycle = _cycle(graph)
    assert cycle is None, f"import cycle ({where}): " + " -> ".join(cycle or [])


def test_the_installed_package_is_pac_alone() -> None:
    """The role folders are reached through pac/<role> links, so the wheel holds only ``pac``
    (pyproject's package list) and ``pac.workers`` is the very file workers/service.py."""
    for role in TOP_LEVEL_ROLES:
        link = PAC / role
        assert link.is_dir(), f"pac/{role} is missing"
        assert link.resolve() == (ROOT / role).resolve(), f"pac/{role} is not the {role}/ folder"
    import pac.workers.service

    assert Path(pac.workers.service.__file__).resolve() == (ROOT / "workers/service.py").resolve()

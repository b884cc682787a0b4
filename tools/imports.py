#!/usr/bin/env python3
"""The package's import graph drawn as a house: floors, circles and upward imports.

A module's floor is one above the highest floor of the modules it imports (floor 0 imports
nothing of companion), computed on the module graph with its circles (strongly connected
components, Tarjan 1972) condensed. The packages' intended order is declared in ``HOUSE``: an
import whose target package sits on the same or a higher declared floor than the importer's is
an *upward* import, whether it is made at the top of a module or lazily inside a function.
Also reported: lazy exports (a module-level ``__getattr__``, PEP 562, the usual way to hide a
circle) and pure packages (``PURE``) that import an I/O package or library.

    python tools/imports.py            # the house, then any violations (exit 1 if there are)
    python tools/imports.py --packages # packages only
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

# Declared floors of the packages (a package may import only packages on lower floors).
HOUSE: dict[str, int] = {
    "companion": 0, "companion.types": 0, "companion.config": 0, "companion.shipped": 0,
    "companion.nav": 1,
    "companion.vision": 2,
    "companion.sim": 3, "companion.mavlink": 3, "companion.telemetry": 3, "companion.core": 3,
    "companion.logs": 4, "companion.recorder": 4,
    "companion.replay": 5,
    "companion.service": 6, "companion.monitor": 6,
    "companion.loopback": 7,
    "companion.cli": 8,
    "companion.__main__": 9,
}
# Packages of pure maths / simulation, and what they may not import.
PURE = ("companion.nav", "companion.vision", "companion.sim")
IO_PACKAGES = ("companion.mavlink", "companion.service", "companion.telemetry",
               "companion.recorder", "companion.replay", "companion.logs", "companion.cli",
               "companion.monitor", "companion.loopback")
IO_LIBRARIES = ("socket", "asyncio", "aiomqtt", "pymavlink", "serial", "mavsdk", "http",
                "urllib", "threading", "subprocess", "argparse")


@dataclass(frozen=True)
class Import:
    source: str
    target: str
    line: int
    lazy: bool  # inside a function or method


@dataclass
class Report:
    modules: list[str]
    imports: list[Import]
    floors: dict[str, int]
    circles: list[list[str]]
    upward: list[Import] = field(default_factory=list)
    lazy_exports: list[str] = field(default_factory=list)
    impure: list[tuple[str, str, int]] = field(default_factory=list)
    undeclared: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not (self.circles or self.upward or self.lazy_exports or self.impure
                    or self.undeclared)


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def package_of(module: str) -> str:
    """The package a module belongs to: ``companion.nav.aiding.gnss`` -> ``companion.nav``."""
    return ".".join(module.split(".")[:2])


def _function_nodes(tree: ast.AST) -> set[int]:
    """ids of the nodes inside any function body (their imports run lazily)."""
    inside: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.Lambda):
            inside.update(id(n) for n in ast.walk(node) if n is not node)
    return inside


def _resolve(name: str, symbol: str | None, modules: set[str]) -> str | None:
    """The module an import refers to: ``from a.b import c`` is ``a.b.c`` if that is a module."""
    if symbol is not None and f"{name}.{symbol}" in modules:
        return f"{name}.{symbol}"
    return name if name in modules else None


def scan(root: Path) -> tuple[dict[str, ast.Module], list[Import], list[tuple[str, str, int]]]:
    """Parse every module under ``root``: its tree, its imports of the package, and of others."""
    trees = {module_name(root, p): ast.parse(p.read_text(), str(p))
             for p in sorted(root.rglob("*.py"))}
    modules = set(trees)
    internal: list[Import] = []
    external: list[tuple[str, str, int]] = []
    top = root.name
    for mod, tree in trees.items():
        lazy_ids = _function_nodes(tree)
        for node in ast.walk(tree):
            targets: list[tuple[str, str | None]] = []
            if isinstance(node, ast.Import):
                targets = [(a.name, None) for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [(node.module, a.name) for a in node.names]
            for name, symbol in targets:
                if name == top or name.startswith(top + "."):
                    target = _resolve(name, symbol, modules)
                    if target is not None and target != mod:
                        internal.append(Import(mod, target, node.lineno, id(node) in lazy_ids))
                else:
                    external.append((mod, name, node.lineno))
    return trees, sorted(set(internal), key=lambda i: (i.source, i.line, i.target)), external


def strongly_connected(nodes: list[str], edges: dict[str, set[str]]) -> list[list[str]]:
    """Tarjan's algorithm: the graph's strongly connected components."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            out.append(sorted(comp))

    sys.setrecursionlimit(max(1000, 4 * len(nodes)))
    for v in nodes:
        if v not in index:
            visit(v)
    return out


def floors(nodes: list[str], edges: dict[str, set[str]]) -> tuple[dict[str, int], list[list[str]]]:
    """Each node's floor (a circle shares one floor) and the circles of more than one node."""
    comps = strongly_connected(nodes, edges)  # Tarjan emits components in reverse topological order
    comp_of = {v: k for k, comp in enumerate(comps) for v in comp}
    level: dict[int, int] = {}
    for k, comp in enumerate(comps):
        below = [level[comp_of[w]] for v in comp for w in edges.get(v, ()) if comp_of[w] != k]
        level[k] = 1 + max(below) if below else 0
    return {v: level[comp_of[v]] for v in nodes}, [c for c in comps if len(c) > 1]


def analyse(root: Path, house: dict[str, int] = HOUSE) -> Report:
    """Everything ``main`` prints, for the package whose folder is ``root``."""
    trees, imports, external = scan(root)
    modules = sorted(trees)
    edges: dict[str, set[str]] = defaultdict(set)
    for imp in imports:
        edges[imp.source].add(imp.target)
    level, circles = floors(modules, edges)
    report = Report(modules, imports, level, circles)
    report.undeclared = sorted({package_of(m) for m in modules} - set(house))
    for imp in imports:
        src, dst = package_of(imp.source), package_of(imp.target)
        if src != dst and src in house and dst in house and house[dst] >= house[src]:
            report.upward.append(imp)
        if src in PURE and dst in IO_PACKAGES:
            report.impure.append((imp.source, imp.target, imp.line))
    for mod, tree in trees.items():
        if any(isinstance(n, ast.FunctionDef) and n.name == "__getattr__" for n in tree.body):
            report.lazy_exports.append(mod)
    report.impure += [(m, lib, line) for m, lib, line in external
                      if package_of(m) in PURE and lib.split(".")[0] in IO_LIBRARIES]
    return report


def package_floors(report: Report) -> tuple[dict[str, int], list[list[str]]]:
    """The same drawing one level up: packages instead of modules."""
    packages = sorted({package_of(m) for m in report.modules})
    edges: dict[str, set[str]] = defaultdict(set)
    for imp in report.imports:
        src, dst = package_of(imp.source), package_of(imp.target)
        if src != dst:
            edges[src].add(dst)
    return floors(packages, edges)


def _print_floors(level: dict[str, int], title: str) -> None:
    print(title)
    by_floor: dict[int, list[str]] = defaultdict(list)
    for name, k in level.items():
        by_floor[k].append(name.removeprefix("companion.") or "companion")
    for k in sorted(by_floor, reverse=True):
        print(f"  floor {k:2d}: {', '.join(sorted(by_floor[k]))}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1] / "companion")
    ap.add_argument("--packages", action="store_true", help="print the package floors only")
    args = ap.parse_args(argv)
    report = analyse(args.root)
    pkg_level, pkg_circles = package_floors(report)
    _print_floors(pkg_level, "packages (a package above everything it imports):")
    if not args.packages:
        _print_floors(report.floors, "modules:")
    problems = [
        *(f"circle of modules: {' -> '.join(c)}" for c in report.circles),
        *(f"circle of packages: {' -> '.join(c)}" for c in pkg_circles),
        *(f"upward import: {i.source}:{i.line} -> {i.target}{' (lazy)' if i.lazy else ''}"
          for i in report.upward),
        *(f"lazy export (module __getattr__): {m}" for m in report.lazy_exports),
        *(f"pure package imports I/O: {m}:{line} -> {t}" for m, t, line in report.impure),
        *(f"package not in HOUSE: {p}" for p in report.undeclared),
    ]
    lazy = sum(i.lazy for i in report.imports)
    print(f"{len(report.modules)} modules, {len(report.imports)} imports ({lazy} inside "
          f"functions), {len(problems)} problems")
    for line in problems:
        print("  " + line)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())

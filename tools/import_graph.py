"""Import graph of ``src/potmap``, parsed with :mod:`ast`.

Every ``import`` / ``from ... import`` statement counts, including the ones
inside functions, methods and ``if TYPE_CHECKING:`` blocks.  Relative imports
are resolved against the importing module's package.  ``from pkg import name``
is an edge to ``pkg.name`` when that is a module, otherwise to ``pkg``.

Two graphs are built:

* the **module graph**: an edge ``a -> b`` when module ``a`` imports ``b``;
  importing ``pkg.sub`` also executes ``pkg/__init__.py``, but that implicit
  edge is *not* added (a submodule importing a sibling does not create a cycle
  through its own package), while an explicit ``import pkg`` / ``from pkg import
  x`` (where ``x`` is not a submodule) is an edge to ``pkg``;
* the **package graph**: every module is collapsed onto its top-level package
  (``potmap.transport.sinkhorn`` -> ``potmap.transport``,
  ``potmap.models.abhm.regions`` -> ``potmap.models``; top-level modules such as
  ``potmap.api`` stay themselves), self-edges dropped.

Cycles are the strongly connected components with more than one node.

Usage::

    python tools/import_graph.py            # print cycles, exit 1 if any
    python tools/import_graph.py --edges    # also print every edge
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections.abc import Iterable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "src"
PACKAGE = "potmap"


def module_files(root: Path = ROOT, package: str = PACKAGE) -> dict[str, Path]:
    """Map dotted module names to their files (packages by ``__init__.py``)."""
    out: dict[str, Path] = {}
    for path in sorted((root / package).rglob("*.py")):
        rel = path.relative_to(root).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _is_package(name: str, files: dict[str, Path]) -> bool:
    return name in files and files[name].name == "__init__.py"


def _resolve(name: str, level: int, current: str, files: dict[str, Path]) -> str:
    if level == 0:
        return name
    base = current.split(".")
    if not _is_package(current, files):
        base = base[:-1]
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def _nearest_module(name: str, files: dict[str, Path]) -> str | None:
    parts = name.split(".")
    while parts:
        cand = ".".join(parts)
        if cand in files:
            return cand
        parts.pop()
    return None


def imports_of(module: str, files: dict[str, Path], package: str = PACKAGE) -> set[str]:
    """Modules of ``package`` that ``module`` imports anywhere in its source."""
    tree = ast.parse(files[module].read_text(encoding="utf-8"), filename=str(files[module]))
    out: set[str] = set()
    for node in ast.walk(tree):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(node.module or "", node.level, module, files)
            for alias in node.names:
                sub = f"{base}.{alias.name}"
                targets.append(sub if sub in files else base)
        for t in targets:
            if t != package and not t.startswith(package + "."):
                continue
            hit = _nearest_module(t, files)
            if hit is not None and hit != module:
                out.add(hit)
    return out


def module_graph(root: Path = ROOT, package: str = PACKAGE) -> dict[str, set[str]]:
    """Edges ``module -> imported modules`` for every module of ``package``."""
    files = module_files(root, package)
    return {m: imports_of(m, files, package) for m in files}


def package_of(module: str, files: dict[str, Path] | None = None) -> str:
    """The top-level package of ``potmap`` a module belongs to.

    ``potmap.models.abhm.estimator`` -> ``potmap.models``; a top-level module such as
    ``potmap.api`` is its own package, and ``potmap`` itself stays ``potmap``.
    """
    parts = module.split(".")
    return ".".join(parts[:2])


def package_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """Collapse ``graph`` onto packages; top-level modules stay themselves."""
    out: dict[str, set[str]] = {}
    for a, targets in graph.items():
        pa = package_of(a)
        out.setdefault(pa, set())
        for b in targets:
            pb = package_of(b)
            if pb != pa:
                out[pa].add(pb)
    return out


def cycles(graph: dict[str, set[str]]) -> list[tuple[str, ...]]:
    """Strongly connected components with more than one node (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[tuple[str, ...]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(tuple(sorted(comp)))

    sys.setrecursionlimit(max(10_000, sys.getrecursionlimit()))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def cycle_edges(graph: dict[str, set[str]], comp: Iterable[str]) -> list[tuple[str, str]]:
    """The edges of ``graph`` inside one strongly connected component."""
    nodes = set(comp)
    return sorted((a, b) for a in nodes for b in graph.get(a, ()) if b in nodes)


def line_counts(root: Path = ROOT, package: str = PACKAGE) -> dict[str, int]:
    """Number of lines of every source file, keyed by path relative to ``root`` (``src``)."""
    return {
        p.relative_to(root).as_posix(): len(p.read_text(encoding="utf-8").splitlines())
        for p in sorted((root / package).rglob("*.py"))
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--edges", action="store_true", help="print every edge")
    args = parser.parse_args(argv)
    graph = module_graph()
    if args.edges:
        for a in sorted(graph):
            for b in sorted(graph[a]):
                print(f"{a} -> {b}")
    found = False
    for label, g in (("module", graph), ("package", package_graph(graph))):
        for comp in cycles(g):
            found = True
            print(f"{label} cycle: {' , '.join(comp)}")
            for a, b in cycle_edges(g, comp):
                print(f"    {a} -> {b}")
    return 1 if found else 0


if __name__ == "__main__":
    raise SystemExit(main())

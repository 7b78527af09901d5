"""The import rule of ``docs/architecture.md``: no import cycle in ``src/potmap``, small files.

Imports inside functions and under ``if TYPE_CHECKING:`` count (``tools/import_graph.py``
parses every module with :mod:`ast`).
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _load_tool():
    spec = importlib.util.spec_from_file_location("_import_graph", ROOT / "tools" / "import_graph.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


ig = _load_tool()

#: cycles that are known and owned elsewhere; every other cycle fails the test. An entry may
#: shrink (a cycle that is a subset of an entry passes) and should be deleted once it is gone.
ALLOWED_MODULE_CYCLES: list[frozenset] = []
ALLOWED_PACKAGE_CYCLES: list[frozenset] = []

#: modules of potmap that cli.py may import besides potmap.api and potmap.errors: its own
#: progress display (presentation only, no library code)
ALLOWED_CLI_IMPORTS: set[str] = {"potmap._steps"}

#: the layers of docs/architecture.md, bottom first: a package may import its own layer and
#: the layers below it, never a layer above (every top-level package must be listed)
LAYERS = [
    {"potmap.errors", "potmap._validation", "potmap._threads", "potmap._memory", "potmap._base",
     "potmap._config"},
    {"potmap.data"},
    {"potmap.io", "potmap.sim"},
    {"potmap.features"},
    {"potmap.models"},
    {"potmap.transport"},
    {"potmap.mapping"},
    {"potmap.evaluation", "potmap.plotting", "potmap.export", "potmap.rerun_log"},
    {"potmap.experiments", "potmap.demo"},
    {"potmap.api"},
    {"potmap.cli", "potmap._steps"},
    {"potmap"},
]
#: known upward imports (module -> module); every other one fails the test
ALLOWED_UPWARD: set[tuple[str, str]] = set()

MAX_LINES = 700
#: files allowed over MAX_LINES (path relative to src/)
ALLOWED_LONG_FILES: set[str] = set()


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return ig.module_graph()


def _unexpected(found, allowed) -> list[tuple[str, ...]]:
    return [c for c in found if not any(set(c) <= a for a in allowed)]


def test_the_graph_sees_imports_inside_functions(graph):
    # a known import made inside a function body (the tile store's area query)
    assert "potmap.data.raster" in graph["potmap.mapping.tiles"]
    # relative imports resolve: ``from .world import World`` in sim/route.py
    assert "potmap.sim.world" in graph["potmap.sim.route"]
    assert all(m.startswith("potmap") for deps in graph.values() for m in deps)


def test_cycle_finder_finds_a_planted_cycle():
    g = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert ig.cycles(g) == [("a", "b", "c")]
    assert ig.cycles({"a": {"b"}, "b": set()}) == []


def test_no_module_import_cycles(graph):
    bad = _unexpected(ig.cycles(graph), ALLOWED_MODULE_CYCLES)
    detail = {c: ig.cycle_edges(graph, c) for c in bad}
    assert not bad, f"import cycles between modules: {detail}"


def test_no_package_import_cycles(graph):
    pg = ig.package_graph(graph)
    bad = _unexpected(ig.cycles(pg), ALLOWED_PACKAGE_CYCLES)
    detail = {c: ig.cycle_edges(pg, c) for c in bad}
    assert not bad, f"import cycles between packages: {detail}"


def test_every_package_has_a_layer(graph):
    layered = set().union(*LAYERS)
    missing = {ig.package_of(m) for m in graph} - layered
    assert not missing, f"add {sorted(missing)} to LAYERS here and to docs/architecture.md"


def test_layers_only_point_down(graph):
    rank = {pkg: i for i, layer in enumerate(LAYERS) for pkg in layer}
    up = sorted((a, b) for a, deps in graph.items() for b in deps
                if rank[ig.package_of(b)] > rank[ig.package_of(a)]
                and (a, b) not in ALLOWED_UPWARD)
    assert not up, f"imports from a lower layer into a higher one: {up}"


def test_cli_imports_only_the_api(graph):
    extra = graph["potmap.cli"] - {"potmap.api", "potmap.errors"} - ALLOWED_CLI_IMPORTS
    assert not extra, f"cli.py imports {sorted(extra)}; go through potmap.api"


def test_no_source_file_over_700_lines():
    long = {p: n for p, n in ig.line_counts().items()
            if n > MAX_LINES and p not in ALLOWED_LONG_FILES}
    assert not long, f"files over {MAX_LINES} lines: {long}"


def _private_imports_across_packages(root: Path) -> list[str]:
    """``module: name`` for every private name (one leading underscore, not a dunder) that a
    module imports from another package of ``root`` (a top-level module counts as its own
    package; private *modules* such as ``_validation`` are shared infrastructure, the rule is
    about names)."""
    import ast

    found = []
    for f in sorted(root.rglob("*.py")):
        rel = f.relative_to(root).parts
        own = rel[0] if len(rel) > 1 else rel[0].removesuffix(".py")
        for node in ast.walk(ast.parse(f.read_text())):
            if not isinstance(node, ast.ImportFrom):
                continue
            mod = (node.module or "").split(".") if node.module else []
            if node.level:
                base = list(rel[:-1])[:len(rel) - node.level] if node.level > 1 else list(rel[:-1])
                full = base + mod
            elif mod and mod[0] == root.name:
                full = mod[1:]
            else:
                continue
            if not full:
                continue
            target = full[0].removesuffix(".py")
            for alias in node.names:
                n = alias.name
                if n.startswith("_") and not n.startswith("__") and target != own:
                    found.append(f"{'/'.join(rel)}: {n} from {'.'.join(full)}")
    return found


def test_no_private_name_crosses_a_package(tmp_path):
    found = _private_imports_across_packages(ROOT / "src" / "potmap")
    assert not found, f"private names imported across packages: {found}"
    # the check finds one when it is there
    pkg = tmp_path / "potmap"
    (pkg / "a").mkdir(parents=True)
    (pkg / "b").mkdir()
    (pkg / "a" / "x.py").write_text("def _secret():\n    return 1\n")
    (pkg / "b" / "y.py").write_text("from ..a.x import _secret\nfrom . import _z\n")
    assert _private_imports_across_packages(pkg) == ["b/y.py: _secret from a.x"]


def test_every_estimator_shares_the_parameter_protocol():
    """``ParamsMixin`` (get_params / set_params from the constructor) is shared by every
    estimator: each potmap model and the transport's classes that are fitted."""
    from potmap._base import ParamsMixin
    from potmap.models import BayesianHilbertMap
    from potmap.models.abhm import AutomorphingHilbertMap, TiledABHM
    from potmap.models.knn import KNNVote
    from potmap.models.octomap import OctoMapBaseline
    from potmap.models.repot import RePOT
    from potmap.transport import OnlineRePOT, ParameterTransport, SinkhornTransport

    for cls in (BayesianHilbertMap, AutomorphingHilbertMap, TiledABHM, KNNVote, OctoMapBaseline,
                RePOT, OnlineRePOT, ParameterTransport, SinkhornTransport):
        assert issubclass(cls, ParamsMixin), cls.__name__
        assert cls._param_names(), cls.__name__


def _walk_here(node):
    """The nodes of ``node``'s own body, not those of functions defined in it (a hook that a
    loop hands to the driver is not a loop of its own)."""
    import ast

    todo = [node]
    while todo:
        n = todo.pop()
        yield n
        todo.extend(c for c in ast.iter_child_nodes(n)
                    if not isinstance(c, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)))


def test_scan_stream_loops_are_the_three_named(graph):
    """At most three places in src/ drive models over a scan stream: the scan driver, a Dask
    batch and its in-order reduction (``docs/architecture.md``, "One pipeline"). A loop that
    calls ``partial_fit`` or transports scan by scan anywhere else fails this test."""
    import ast

    allowed = {("models/driver.py", "_Feeder.__call__"),
               ("transport/target.py", "transport_batch"),
               ("transport/target.py", "TargetTransfer.reduce_batch")}
    src = Path(__file__).resolve().parents[1] / "src" / "potmap"
    found = set()
    for path in src.rglob("*.py"):
        tree = ast.parse(path.read_text())
        rel = path.relative_to(src).as_posix()

        def visit(node, where, rel=rel):
            for child in ast.iter_child_nodes(node):
                name = where
                if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                    name = f"{where}.{child.name}" if where else child.name
                if isinstance(child, ast.For):
                    calls = {n.func.attr for n in _walk_here(child) if isinstance(n, ast.Call)
                             and isinstance(n.func, ast.Attribute)}
                    if calls & {"partial_fit", "transfer_scan", "reduce", "absorb"}:
                        found.add((rel, name))
                visit(child, name, rel)

        visit(tree, "")
    assert found <= allowed, sorted(found - allowed)

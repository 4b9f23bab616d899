"""The shape of the code, checked from its source: no import cycle between modules, drivers/,
detectors/ and sim/ use only edge's vocabulary modules, no package imports research/, only the
CLI and the service import edge.app, no module grows past its size limit, and no test module
imports another.

Imports are read with ``ast`` from every module, at any level: module level, inside functions,
under ``try`` or ``if TYPE_CHECKING``. ``from . import x`` and other relative imports are resolved
against the importing module's package, and ``from pkg import name`` counts as an import of the
module ``pkg.name`` when there is one (of ``pkg`` otherwise). The checker is tested on small
module trees written to a temporary folder, so each check is known to be able to fail."""

from __future__ import annotations

import ast
from dataclasses import dataclass, field
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("edge", "drivers", "detectors", "sim", "research")  # the ones that exist are read
LOWER = ("drivers", "detectors", "sim")  # below edge: they may import only its vocabulary
VOCABULARY = ("edge.types", "edge.errors", "edge.camera_model", "edge.metrics", "edge.lazy", "edge.urls",
              "edge.sysinfo", "edge.progress")
APP = "edge.app"
APP_USERS = ("edge.cli", "edge.cli_*", "edge.commands", "edge.commands.*", "edge.service")
SIZED = ("edge", "drivers", "detectors")
MAX_LINES = 600
MAX_LINES_OF = {"edge.pipeline": 500}


@dataclass(frozen=True)
class Import:
    src: str  # importing module
    dst: str  # imported module (one of the tree's)
    path: Path
    line: int

    def where(self, root: Path) -> str:
        return f"{self.path.relative_to(root).as_posix()}:{self.line}"


@dataclass(repr=False)
class Tree:
    root: Path
    modules: dict[str, Path] = field(default_factory=dict)  # dotted name -> file
    packages: set[str] = field(default_factory=set)  # names whose file is an __init__.py
    imports: list[Import] = field(default_factory=list)

    def __repr__(self) -> str:
        return f"Tree({self.root}: {len(self.modules)} modules, {len(self.imports)} imports)"


def module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(tree: Tree, name: str) -> str | None:
    """``name`` if it is one of the tree's modules, else the longest of its prefixes that is one."""
    parts = name.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ".".join(parts[:n])
        if candidate in tree.modules:
            return candidate
    return None


def _imported(tree: Tree, module: str, node: ast.Import | ast.ImportFrom) -> list[str]:
    """The tree's modules one import statement of ``module`` imports."""
    if isinstance(node, ast.Import):
        return [m for m in (_resolve(tree, alias.name) for alias in node.names) if m]
    if node.level:
        package = module if module in tree.packages else module.rpartition(".")[0]
        parts = package.split(".") if package else []
        if node.level - 1 >= len(parts):
            return []  # above the top-level package: not one of the tree's modules
        base_parts = parts[: len(parts) - (node.level - 1)]
        base = ".".join(base_parts + ([node.module] if node.module else []))
    else:
        base = node.module or ""
    out = []
    for alias in node.names:
        sub = f"{base}.{alias.name}" if base else alias.name
        target = sub if sub in tree.modules else _resolve(tree, base) if base else None
        if target:
            out.append(target)
    return out


def scan(root: Path, packages=PACKAGES) -> Tree:
    """Every module of the named packages under ``root`` (a missing one is skipped), with the
    imports between them."""
    tree = Tree(root)
    files = [p for pkg in packages if (root / pkg).is_dir() for p in sorted((root / pkg).rglob("*.py"))]
    for path in files:
        name = module_name(root, path)
        tree.modules[name] = path
        if path.name == "__init__.py":
            tree.packages.add(name)
    for name, path in tree.modules.items():
        syntax = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(syntax):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                for dst in dict.fromkeys(_imported(tree, name, node)):
                    if dst != name:
                        tree.imports.append(Import(name, dst, path, node.lineno))
    return tree


def cycles(tree: Tree) -> list[tuple[list[str], list[str]]]:
    """For each group of modules that import each other round in a circle (a strongly connected
    component of the import graph): one cycle ``[a, b, ..., a]`` (the shortest through the group's
    first module in name order) and the group's other modules, on other cycles through it."""
    graph: dict[str, list[str]] = {m: [] for m in tree.modules}
    for imp in sorted(tree.imports, key=lambda i: (i.src, i.dst)):
        if imp.dst not in graph[imp.src]:
            graph[imp.src].append(imp.dst)
    out = []
    for comp in _components(graph):
        chain = _shortest_cycle(graph, comp)
        out.append((chain, [m for m in comp if m not in chain]))
    return out


def _components(graph: dict[str, list[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan's algorithm, with an
    explicit stack so a deep import chain cannot hit the recursion limit)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for root in sorted(graph):
        if root in index:
            continue
        work = [(root, iter(graph[root]))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            node, edges = work[-1]
            for w in edges:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(graph[w])))
                    break
                if w in on_stack:
                    low[node] = min(low[node], index[w])
            else:
                work.pop()
                if work:
                    parent = work[-1][0]
                    low[parent] = min(low[parent], low[node])
                if low[node] == index[node]:
                    comp = []
                    while True:
                        w = stack.pop()
                        on_stack.discard(w)
                        comp.append(w)
                        if w == node:
                            break
                    if len(comp) > 1:
                        found.append(sorted(comp))
    return sorted(found)


def _shortest_cycle(graph: dict[str, list[str]], comp: list[str]) -> list[str]:
    members, start = set(comp), comp[0]
    came_from: dict[str, str] = {}
    frontier = [start]
    while frontier:  # breadth first from start until an import leads back to it
        nxt = []
        for node in frontier:
            for w in graph[node]:
                if w == start:
                    chain = [node]
                    while chain[-1] != start:
                        chain.append(came_from[chain[-1]])
                    return chain[::-1] + [start]
                if w in members and w not in came_from and w != start:
                    came_from[w] = node
                    nxt.append(w)
        frontier = nxt
    raise AssertionError(f"no cycle through {start} in its component {comp}")


def cycle_report(tree: Tree) -> list[str]:
    """One entry per cycle: the chain, then where each of its imports is written."""
    first: dict[tuple[str, str], Import] = {}
    for imp in tree.imports:
        first.setdefault((imp.src, imp.dst), imp)
    out = []
    for chain, others in cycles(tree):
        lines = [" -> ".join(chain) + (f"  (and, on other cycles with them: {', '.join(others)})" if others else "")]
        lines += [f"      {first[a, b].where(tree.root)} imports {b}" for a, b in zip(chain, chain[1:])]
        out.append("\n".join(lines))
    return out


def _is(name: str, patterns) -> bool:
    """``name`` is one of ``patterns``: ``x.*`` a module under x, ``x_*`` a module named x_...
    beside x, anything else that name itself."""
    for p in patterns:
        if p.endswith(".*") and name.startswith(p[:-1]):
            return True
        if p.endswith("_*") and name.startswith(p[:-1]) and "." not in name[len(p) - 1:]:
            return True
        if name == p:
            return True
    return False


def layering_report(tree: Tree) -> list[str]:
    """Imports from drivers/, detectors/ or sim/ of edge modules outside the vocabulary, and
    imports of research/ (outside the wheel) by the packages."""
    allowed = VOCABULARY + tuple(v + ".*" for v in VOCABULARY)

    def wrong(src: str, dst: str) -> bool:
        top_src, top_dst = src.split(".")[0], dst.split(".")[0]
        if top_dst == "research":
            return top_src != "research"
        return top_src in LOWER and top_dst == "edge" and not _is(dst, allowed)

    return [f"{imp.where(tree.root)}: {imp.src} imports {imp.dst}" for imp in tree.imports if wrong(imp.src, imp.dst)]


def app_report(tree: Tree) -> list[str]:
    """Imports of edge.app (or a module under it) by modules other than the CLI and the service."""
    app = (APP, APP + ".*")
    return [f"{imp.where(tree.root)}: {imp.src} imports {imp.dst}" for imp in tree.imports
            if _is(imp.dst, app) and not _is(imp.src, app + APP_USERS)]


def size_report(tree: Tree) -> list[str]:
    """Modules of edge/, drivers/ and detectors/ longer than their limit."""
    out = []
    for name, path in sorted(tree.modules.items()):
        limit = MAX_LINES_OF.get(name, MAX_LINES if name.split(".")[0] in SIZED else None)
        n = len(path.read_text(encoding="utf-8").splitlines())
        if limit is not None and n > limit:
            out.append(f"{path.relative_to(tree.root).as_posix()}: {n} lines (limit {limit})")
    return out


def imports_of_test_modules(tests_dir: Path) -> list[str]:
    """Imports of one test module (test_*.py) by another. A bare ``test_x`` is one wherever it
    is (pytest puts every test folder on sys.path); ``tests.a.test_x`` names its file."""
    root = tests_dir.parent
    out = []
    for path in sorted(tests_dir.rglob("test_*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                names = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
            else:
                continue
            hits: set[Path] = set()
            for parts in (name.split(".") for name in names):
                if parts[0] == tests_dir.name:
                    hits.add(root.joinpath(*parts).with_suffix(".py"))
                elif parts[0].startswith("test_"):
                    hits.update(tests_dir.rglob(parts[0] + ".py"))
            out += [f"{path.relative_to(root).as_posix()}:{node.lineno} imports {h.relative_to(root).as_posix()}"
                    for h in sorted(hits) if h.is_file() and h.name.startswith("test_") and h != path]
    return out


def _failure(title: str, offenders: list[str]) -> str:
    return f"{len(offenders)} {title}:\n  " + "\n  ".join(offenders)


# ----- the real tree ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tree() -> Tree:
    return scan(REPO)


def test_the_packages_hold_modules_and_imports(tree: Tree) -> None:
    assert {"edge.app", "edge.types", "drivers.camera", "detectors.yolo"} <= tree.modules.keys()
    assert any(i.src == "edge.cli" and i.dst == "edge.app" for i in tree.imports)


def test_no_import_cycle_between_modules(tree: Tree) -> None:
    found = cycle_report(tree)
    assert not found, _failure("import cycles (function-level imports included)", found)


def test_drivers_detectors_and_sim_import_only_the_vocabulary_of_edge(tree: Tree) -> None:
    found = layering_report(tree)
    assert not found, _failure(f"imports into edge/ beyond {', '.join(VOCABULARY)}, or of research/", found)


def test_only_the_cli_and_the_service_import_edge_app(tree: Tree) -> None:
    found = app_report(tree)
    assert not found, _failure("imports of edge.app outside edge.cli, edge/cli_*.py, edge.commands, edge.service",
                               found)


def test_no_module_over_its_size_limit(tree: Tree) -> None:
    found = size_report(tree)
    assert not found, _failure("modules over their size limit", found)


def test_no_test_module_imports_another() -> None:
    found = imports_of_test_modules(REPO / "tests")
    assert not found, _failure("imports of a test module (move what they share into a helper module)", found)


# ----- the checker on small trees ---------------------------------------------------------------
def files(text: str) -> dict[str, str]:
    """Module files from one text: each starts with a line ``== path`` and runs to the next."""
    out: dict[str, list[str]] = {}
    for line in text.strip("\n").splitlines():
        if line.startswith("== "):
            current = out.setdefault(line[3:].strip(), [])
        else:
            current.append(line + "\n")
    return {path: "".join(lines) for path, lines in out.items()}


def write_tree(root: Path, tree_files: dict[str, str]) -> Path:
    for rel, text in tree_files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    return root


CLEAN = files("""
== edge/__init__.py
== edge/types.py
import numpy as np
== edge/errors.py
== edge/camera_model.py
== edge/app.py
from edge import types
from .types import np
== edge/cli.py
def main():
    from edge.app import run
== edge/cli_bench.py
import edge.app
== edge/service.py
from . import app
== edge/ranging/__init__.py
from .known import KnownSize
== edge/ranging/known.py
from ..types import np
from edge.errors import X
== drivers/__init__.py
== drivers/camera.py
from edge.types import Frame
from edge.errors import CameraError
== detectors/yolo.py
from edge import camera_model
""")


def clean_tree_with(root: Path, text: str = "", **long_files: int) -> Tree:
    """The clean tree with the files of ``text`` added or replaced, and ``long_files`` (path with
    ``/`` written ``__``: number of lines) written as that many lines of code; scanned."""
    extra = {path.replace("__", "/") + ".py": "x = 1\n" * n for path, n in long_files.items()}
    return scan(write_tree(root, {**CLEAN, **files(text), **extra}))


def test_a_clean_tree_passes(tmp_path: Path) -> None:
    t = clean_tree_with(tmp_path)
    assert not any(m.startswith("sim") for m in t.modules)  # a package that is not there is skipped
    assert cycle_report(t) == layering_report(t) == app_report(t) == size_report(t) == []


def test_relative_and_from_package_imports_are_resolved(tmp_path: Path) -> None:
    t = clean_tree_with(tmp_path)
    edges = {(i.src, i.dst) for i in t.imports}
    assert ("edge.ranging.known", "edge.types") in edges  # from ..types import np
    assert ("edge.ranging", "edge.ranging.known") in edges  # from .known import KnownSize (in __init__)
    assert ("edge.service", "edge.app") in edges  # from . import app: the module, not the package
    assert ("edge.app", "edge.types") in edges and ("edge.app", "edge") not in edges  # from edge import types
    assert ("edge.cli", "edge.app") in edges  # function level
    assert ("edge.ranging.known", "edge.errors") in edges and not any(i.dst == "numpy" for i in t.imports)


def test_a_cycle_through_a_function_level_import_is_found_and_named(tmp_path: Path) -> None:
    t = clean_tree_with(tmp_path, """
== drivers/camera.py
def open_sim():
    from drivers import sim
== drivers/sim.py
def gt():
    from edge.evaluation import truth_to_gt
== edge/evaluation.py
def run():
    from .app import build
== edge/app.py
try:
    from drivers.camera import open_source
except ImportError:
    pass
""")
    report = cycle_report(t)
    assert len(report) == 1
    assert report[0].splitlines()[0] == "drivers.camera -> drivers.sim -> edge.evaluation -> edge.app -> drivers.camera"
    assert "drivers/sim.py:2 imports edge.evaluation" in report[0]
    assert layering_report(t) == ["drivers/sim.py:2: drivers.sim imports edge.evaluation"]
    assert app_report(t) == ["edge/evaluation.py:2: edge.evaluation imports edge.app"]


def test_two_separate_cycles_are_both_reported(tmp_path: Path) -> None:
    t = clean_tree_with(tmp_path, """
== sim/__init__.py
== sim/a.py
from sim.b import x
== sim/b.py
import sim.a
== edge/x.py
from edge import y
== edge/y.py
from edge.z import q
== edge/z.py
from . import x
""")
    assert [r.splitlines()[0] for r in cycle_report(t)] == ["edge.x -> edge.y -> edge.z -> edge.x", "sim.a -> sim.b -> sim.a"]


def test_modules_on_other_cycles_of_the_same_group_are_named(tmp_path: Path) -> None:
    t = clean_tree_with(tmp_path, """
== edge/x.py
from edge import y
== edge/y.py
from edge import x, z
== edge/z.py
def f():
    import edge.y
""")
    assert [r.splitlines()[0] for r in cycle_report(t)] == ["edge.x -> edge.y -> edge.x  (and, on other cycles with them: edge.z)"]


def test_layering_app_and_size_offenders_are_each_listed(tmp_path: Path) -> None:
    t = clean_tree_with(tmp_path, """
== edge/metrics/__init__.py
== edge/metrics/iou.py
== edge/commands/run.py
from edge.app import App
== detectors/training/train.py
import edge.bench
from edge.metrics.iou import iou
== sim/render.py
from edge.app import App
== research/prune.py
def f():
    import edge.app
    from research import long
== edge/bench.py
from research.long import x
""", edge__pipeline=501, drivers__big=601, research__long=900, edge__tracking=600)
    assert sorted(layering_report(t)) == ["detectors/training/train.py:1: detectors.training.train imports edge.bench",
                                  "edge/bench.py:1: edge.bench imports research.long",
                                  "sim/render.py:1: sim.render imports edge.app"]
    assert sorted(app_report(t)) == ["research/prune.py:2: research.prune imports edge.app",
                                     "sim/render.py:1: sim.render imports edge.app"]
    assert size_report(t) == ["drivers/big.py: 601 lines (limit 600)", "edge/pipeline.py: 501 lines (limit 500)"]


def test_a_test_module_importing_another_is_found(tmp_path: Path) -> None:
    tests_dir = write_tree(tmp_path, files("""
== tests/fakes.py
== tests/edge/test_a.py
from test_b import helper
from tests.fakes import wait_for
== tests/edge/test_b.py
from tests.edge import test_c
== tests/edge/test_c.py
import os
""")) / "tests"
    assert imports_of_test_modules(tests_dir) == ["tests/edge/test_a.py:1 imports tests/edge/test_b.py",
                                                  "tests/edge/test_b.py:1 imports tests/edge/test_c.py"]

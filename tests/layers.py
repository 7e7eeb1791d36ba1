"""The import graph of torchsga, read from the source (AST), against its layer order.

Every module of ``torchsga/`` and of ``envs/`` (installed as ``torchsga.envs``: ``envs/X.py`` is the
module ``torchsga.envs.X``) is parsed, and every ``import`` and ``from ... import`` in it, at module
level or inside a function or class, relative ones resolved, becomes an edge to the project module
it names:

- ``import a.b.c`` is an edge to ``a.b.c``;
- ``from P import n`` is an edge to ``P`` (its ``__init__`` is read for ``n``), and also to ``P.n``
  where that is a module. So a package whose ``__init__`` imports a submodule that does
  ``from <the package> import x`` is a cycle, as it is at import time.

The parent packages that Python imports implicitly on the way (``a`` and ``a.b`` for ``import a.b.c``)
are not edges: every submodule would otherwise be in a cycle with a package that imports it.

:data:`LAYERS` is the order, bottom to top; a module may import its own package, any lower layer, and,
within its own layer, only what :data:`SIDEWAYS` allows. ``python -m tests.layers`` (from the
repository root) prints the cycles, the upward and sideways imports, the folders' shares of the lines
and the imports of project modules made inside functions.
"""

from __future__ import annotations

import ast
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# source folder -> the dotted name of the package it holds
SOURCES = {ROOT / "torchsga": "torchsga", ROOT / "envs": "torchsga.envs"}

# Bottom to top. A module belongs to the entry that is its name or the longest dotted prefix of it;
# ``torchsga`` itself (the package's __init__) is matched by its exact name only, so a new module left
# out of this table is reported, not silently given a layer.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("torchsga._primitives", "torchsga._per_agent", "torchsga.stats", "torchsga.checks", "torchsga._atomic",
     "torchsga._native"),
    ("torchsga", "torchsga.optim", "torchsga.policies", "torchsga.func", "torchsga.envs", "torchsga.plots",
     "torchsga.logging"),
    ("torchsga.learners",),
    ("torchsga.fast",),
    ("torchsga.experiment",),
    ("torchsga.studies",),
    ("torchsga.cli",),
)
# Imports between two different entries of the same layer that are allowed (importer, imported).
# Anything else sideways is reported: e.g. the environments import nothing of torchsga but layer 0.
# The package ``torchsga`` itself may import any entry of layers 0 and 1.
SIDEWAYS = frozenset({
    ("torchsga._per_agent", "torchsga._primitives"),
    ("torchsga._per_agent", "torchsga.checks"),
    ("torchsga._primitives", "torchsga.checks"),
    ("torchsga._native", "torchsga._atomic"),
    ("torchsga.func", "torchsga.policies"),
    ("torchsga.logging", "torchsga.plots"),
})
MAX_FOLDER_SHARE = 0.30


@dataclass(frozen=True)
class Import:
    importer: str
    imported: str
    path: Path
    line: int
    in_function: bool

    def where(self) -> str:
        return f"{self.path.relative_to(ROOT)}:{self.line}"


def module_files() -> dict[str, Path]:
    """Dotted module name -> source file, for every module of the project."""
    found = {}
    for folder, package in SOURCES.items():
        for path in sorted(folder.rglob("*.py")):
            parts = path.relative_to(folder).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join((package, *parts))] = path
    return found


def _is_package(path: Path) -> bool:
    return path.name == "__init__.py"


class _Reader(ast.NodeVisitor):
    """Collects the import statements of one module, noting which are inside a function."""

    def __init__(self):
        self.found: list[tuple[ast.AST, bool]] = []
        self.depth = 0

    def _function(self, node):
        self.depth += 1
        self.generic_visit(node)
        self.depth -= 1

    visit_FunctionDef = visit_AsyncFunctionDef = visit_Lambda = _function

    def visit_Import(self, node):
        self.found.append((node, self.depth > 0))

    def visit_ImportFrom(self, node):
        self.found.append((node, self.depth > 0))


def _project_target(name: str, modules: dict[str, Path]) -> str | None:
    """The project module that the dotted name ``name`` denotes (itself, or its longest module prefix)."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def imports(modules: dict[str, Path] | None = None) -> list[Import]:
    """Every import of a project module by a project module (one entry per edge per statement)."""
    modules = module_files() if modules is None else modules
    found = []
    for importer, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        reader = _Reader()
        reader.visit(tree)
        package = importer if _is_package(path) else importer.rpartition(".")[0]
        for node, in_function in reader.found:
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            else:
                if node.level:
                    base = package.split(".")
                    base = base[: len(base) - (node.level - 1)]
                    source = ".".join(base + ([node.module] if node.module else []))
                else:
                    source = node.module or ""
                names = [source] + [f"{source}.{alias.name}" for alias in node.names
                                    if f"{source}.{alias.name}" in modules]
            for name in names:
                target = _project_target(name, modules)
                if target is not None and target != importer:
                    found.append(Import(importer, target, path, node.lineno, in_function))
    return found


def layer_entry(module: str) -> str | None:
    """The :data:`LAYERS` entry a module belongs to (None where the table has none)."""
    best = None
    for layer in LAYERS:
        for entry in layer:
            if module == entry or (entry != "torchsga" and module.startswith(entry + ".")):
                if best is None or len(entry) > len(best):
                    best = entry
    return best


def layer_of(module: str) -> int | None:
    entry = layer_entry(module)
    return None if entry is None else next(i for i, layer in enumerate(LAYERS) if entry in layer)


def unplaced(modules: dict[str, Path] | None = None) -> list[str]:
    """Modules that no :data:`LAYERS` entry covers."""
    modules = module_files() if modules is None else modules
    return sorted(m for m in modules if layer_entry(m) is None)


def against_layers(edges: list[Import]) -> tuple[list[Import], list[Import]]:
    """(upward, sideways): imports of a higher layer, and of another entry of the same layer that
    :data:`SIDEWAYS` does not allow."""
    upward, sideways = [], []
    for edge in edges:
        a, b = layer_of(edge.importer), layer_of(edge.imported)
        if a is None or b is None:
            continue
        ea, eb = layer_entry(edge.importer), layer_entry(edge.imported)
        if b > a:
            upward.append(edge)
        elif b == a and ea != eb and ea != "torchsga" and (ea, eb) not in SIDEWAYS:
            sideways.append(edge)
    return upward, sideways


def cycles(edges: list[Import], exempt: frozenset[frozenset[str]] = frozenset()) -> list[list[str]]:
    """The strongly connected components of more than one module (each a cycle or several), with the
    edges between the two modules of each pair in ``exempt`` left out. Sorted, each sorted."""
    graph: dict[str, set[str]] = {}
    for edge in edges:
        if frozenset((edge.importer, edge.imported)) in exempt:
            continue
        graph.setdefault(edge.importer, set()).add(edge.imported)
        graph.setdefault(edge.imported, set())
    # Tarjan's algorithm, iterative (no recursion limit on deep graphs)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return sorted(found)


def cycle_edges(edges: list[Import], component: list[str]) -> list[Import]:
    """The imports between the modules of one strongly connected component."""
    members = set(component)
    return [e for e in edges if e.importer in members and e.imported in members]


def folder_shares(modules: dict[str, Path] | None = None) -> list[tuple[str, int, float]]:
    """(folder relative to the repository root, non-blank Python lines directly in it, share of all),
    largest first. A folder's subfolders are counted as folders of their own."""
    modules = module_files() if modules is None else modules
    lines: Counter[str] = Counter()
    for path in modules.values():
        text = path.read_text(encoding="utf-8")
        lines[str(path.parent.relative_to(ROOT))] += sum(1 for line in text.splitlines() if line.strip())
    total = sum(lines.values())
    return sorted(((folder, n, n / total) for folder, n in lines.items()), key=lambda row: -row[1])


def package_lines(modules: dict[str, Path] | None = None) -> list[tuple[str, int]]:
    """Non-blank Python lines per top-level package (torchsga.<name>, subpackages included)."""
    modules = module_files() if modules is None else modules
    lines: Counter[str] = Counter()
    for name, path in modules.items():
        parts = name.split(".")
        key = ".".join(parts[:2]) if len(parts) > 1 and _is_package(path) or len(parts) > 2 else name
        lines[key] += sum(1 for line in path.read_text(encoding="utf-8").splitlines() if line.strip())
    return sorted(lines.items(), key=lambda row: -row[1])


def report(out=sys.stdout) -> None:
    """Print the graph's findings: the figures for a before/after comparison."""
    modules = module_files()
    edges = imports(modules)
    upward, sideways = against_layers(edges)
    found = cycles(edges)
    project_in_functions = [e for e in edges if e.in_function]
    statements = {(e.path, e.line) for e in project_in_functions}
    p = lambda *a: print(*a, file=out)  # noqa: E731
    p(f"modules: {len(modules)}, imports of project modules: {len(edges)} edges")
    p(f"import cycles (strongly connected components): {len(found)}")
    for component in found:
        p("  " + " <-> ".join(component))
        for e in cycle_edges(edges, component):
            p(f"      {e.importer} -> {e.imported}  ({e.where()})")
    p(f"upward imports: {len(upward)}")
    for e in upward:
        p(f"  {e.importer} (layer {layer_of(e.importer)}) -> {e.imported} (layer {layer_of(e.imported)})  ({e.where()})")
    p(f"sideways imports not allowed: {len(sideways)}")
    for e in sideways:
        p(f"  {e.importer} -> {e.imported}  ({e.where()})")
    p(f"modules outside the layer table: {unplaced(modules) or 'none'}")
    p(f"imports of project modules inside functions: {len(statements)} statements "
      f"({len({(e.importer, e.imported) for e in project_in_functions})} distinct edges)")
    per_statement = {(e.importer, e.path, e.line) for e in project_in_functions}
    for importer, n in Counter(importer for importer, _, _ in per_statement).most_common():
        p(f"  {importer}: {n}")
    p(f"folders' shares of the non-blank Python lines (limit {MAX_FOLDER_SHARE:.0%}):")
    for folder, n, share in folder_shares(modules):
        p(f"  {folder:<28} {n:>6} {share:6.1%}")
    p("non-blank lines per top-level package:")
    for name, n in package_lines(modules):
        p(f"  {name:<28} {n:>6}")


if __name__ == "__main__":
    report()

"""The package's structure (issue 22, "Done when"), read from the source with ``ast`` (nothing
is imported, so these run in a second):

- no import circle among the modules of a2si_core, a2si_ros and bags. Every import counts,
  module-level or inside a function: a lazy import hides a circle from Python, not from a
  reader, so it is no way around one (the failure names each import of the circle and says
  which sit inside a function). Only ``if TYPE_CHECKING:`` blocks are left out: they never
  run;
- no module over 400 lines without a reason in its docstring: a sentence that states its
  size and why ("Over 400 lines on purpose: ...", "One module of about 500 lines for ...");
- every public function, class and method (no leading underscore; methods of public classes)
  has a docstring.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("a2si_core", "a2si_ros", "bags")
MAX_LINES = 400
# The docstring sentence giving the reason states the size: "over / about / longer than N lines".
REASON = re.compile(r"\b(over|about|longer than|more than) \d{3,} lines\b", re.IGNORECASE)

# Exceptions ("path::name"), each with its reason; none today.
MISSING_DOCSTRING_ALLOWED: set[str] = set()
LONG_MODULE_ALLOWED: set[str] = set()


def _modules() -> dict[str, Path]:
    """Dotted module name -> source file, for every .py file of the three packages."""
    found = {}
    for package in PACKAGES:
        for path in sorted((REPO / package).rglob("*.py")):
            parts = list(path.relative_to(REPO).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join(parts)] = path
    return found


MODULES = _modules()


def _is_package(name: str) -> bool:
    return MODULES[name].name == "__init__.py"


def _resolve(module: str, node: ast.ImportFrom) -> str | None:
    """The absolute module a ``from ... import`` names (relative levels resolved)."""
    if not node.level:
        return node.module
    base = module.split(".")
    if not _is_package(module):
        base = base[:-1]                        # a plain module's package is its parent
    if node.level > 1:
        base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _targets(module: str, node: ast.Import | ast.ImportFrom) -> set[str]:
    """Our modules an import statement depends on: the module it names; for ``from package
    import name``, the submodule ``package.name`` where there is one, else the package itself
    (its ``__init__`` defines the name). Parent packages that Python loads on the way are left
    out: ours are empty or only re-export, and counting them would make every sibling import a
    circle. Other packages are not ours to check."""
    if isinstance(node, ast.Import):
        names = [alias.name for alias in node.names]
    else:
        source = _resolve(module, node)
        names = []
        for alias in node.names:
            sub = f"{source}.{alias.name}"
            names.append(sub if sub in MODULES else source)
    return {name for name in names if name in MODULES and name != module}


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _imports(tree: ast.Module):
    """(import node, inside a function?) for every import that can run."""
    def walk(node, in_function):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child.test):
                for grandchild in child.orelse:
                    yield from walk(ast.Module(body=[grandchild], type_ignores=[]), in_function)
                continue
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                yield child, in_function
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef,
                                                      ast.Lambda))
            yield from walk(child, inner)
    yield from walk(tree, False)


Edge = tuple[str, int, bool]                    # (file, line, inside a function?)


def _graph() -> dict[str, dict[str, Edge]]:
    """Module -> {imported module: where the (first) import of it is}."""
    graph = {}
    for module, path in MODULES.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        edges: dict[str, Edge] = {}
        for node, in_function in _imports(tree):
            for target in _targets(module, node):
                edges.setdefault(target, (str(path.relative_to(REPO)), node.lineno, in_function))
        graph[module] = edges
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import circle as [a, b, ..., a], or None (depth-first search, sorted for a
    reproducible answer)."""
    state: dict[str, int] = {}                  # 1: on the current path, 2: finished
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state:
                found = visit(nxt)
                if found:
                    return found
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state:
            found = visit(start)
            if found:
                return found
    return None


def test_cycle_finder_finds_a_circle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert find_cycle(graph) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_relative_imports_resolve():
    tree = ast.parse("from . import readers\nfrom ..model import a2si\nfrom .prepare import x\n")
    got = [_targets("a2si_core.data.novel_views", node) for node in tree.body]
    assert got == [{"a2si_core.data.readers"}, {"a2si_core.model.a2si"},
                   {"a2si_core.data.prepare"}]


def test_graph_reaches_every_package():
    graph = _graph()
    imported = set().union(*graph.values())
    for package in PACKAGES:
        assert any(name.startswith(package + ".") for name in imported), package


def _describe(cycle: list[str], graph: dict[str, dict[str, Edge]]) -> str:
    """The circle, one import a line: where it is and whether it sits in a function."""
    lines = []
    for a, b in zip(cycle, cycle[1:]):
        path, lineno, lazy = graph[a][b]
        lines.append(f"  {a} -> {b}   ({path}:{lineno}{', inside a function' if lazy else ''})")
    return "\n".join(lines)


def test_no_import_circle():
    graph = _graph()
    cycle = find_cycle(graph)
    assert cycle is None, "import circle:\n" + _describe(cycle, graph)


def test_long_modules_say_why():
    offenders = []
    for module, path in MODULES.items():
        source = path.read_text()
        lines = source.count("\n")
        rel = str(path.relative_to(REPO))
        if lines <= MAX_LINES or rel in LONG_MODULE_ALLOWED:
            continue
        doc = ast.get_docstring(ast.parse(source)) or ""
        if not REASON.search(" ".join(doc.split())):
            offenders.append(f"{rel} ({lines} lines)")
    assert not offenders, (f"modules over {MAX_LINES} lines need a reason in their docstring "
                           "('Over 400 lines on purpose: ...'):\n" + "\n".join(offenders))


def _is_stub(node) -> bool:
    """A ``typing.overload`` signature or a property's setter/deleter: documented by the
    definition it belongs to."""
    for dec in getattr(node, "decorator_list", []):
        if isinstance(dec, ast.Name) and dec.id == "overload":
            return True
        if isinstance(dec, ast.Attribute) and dec.attr in ("overload", "setter", "deleter"):
            return True
    return False


def _public_definitions(tree: ast.Module):
    """(qualified name, node) for public module-level functions and classes, and the public
    methods of public classes (a property's setter/deleter shares the getter's docstring)."""
    defs = (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)
    for node in tree.body:
        if not isinstance(node, defs) or node.name.startswith("_") or _is_stub(node):
            continue
        yield node.name, node
        if isinstance(node, ast.ClassDef):
            for item in node.body:
                if not isinstance(item, defs) or item.name.startswith("_"):
                    continue
                if _is_stub(item):
                    continue
                yield f"{node.name}.{item.name}", item


def test_public_definitions_have_docstrings():
    offenders = []
    for module, path in MODULES.items():
        rel = str(path.relative_to(REPO))
        tree = ast.parse(path.read_text())
        for name, node in _public_definitions(tree):
            if ast.get_docstring(node) is None and f"{rel}::{name}" not in \
                    MISSING_DOCSTRING_ALLOWED:
                offenders.append(f"{rel}:{node.lineno}: {name}")
    assert not offenders, "public definitions without a docstring:\n" + "\n".join(offenders)

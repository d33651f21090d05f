"""The package's modules import each other without circles, and the layers point one way: metrics score
flows and never load or run a model (deltaflow.metrics imports nothing of deltaflow.models or
deltaflow.inference).

The graphs are read from the source with ``ast``. ``from deltaflow.x import y`` where ``y`` is a
submodule of the package ``deltaflow.x`` counts as an import of that submodule, and importing a module
imports its packages' ``__init__`` too (except the module's own packages, which Python has imported
before the module runs). Two graphs: the module-level imports (what runs at import time) of every module,
and every import, late ones inside functions included, of the library (everything but the command line,
deltaflow.cli): a late import keeps ``import deltaflow`` light, but it is no licence for a circle."""
from __future__ import annotations

import ast
from pathlib import Path

from tests.conftest import REPO

PACKAGE = REPO / "deltaflow"
NO_MODELS = ("deltaflow.models", "deltaflow.inference")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def package_modules() -> dict[str, Path]:
    return {module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def is_library(name: str) -> bool:
    return not (name == "deltaflow.cli" or name.startswith("deltaflow.cli."))


def module_level_imports(tree: ast.Module):
    """Import statements that run at import time: top level, and inside top-level if/try/with blocks
    (``if TYPE_CHECKING:`` excepted)."""
    stack = list(tree.body)
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
        elif isinstance(node, ast.If):
            if not (isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING"):
                stack += node.body + node.orelse
        elif isinstance(node, ast.Try):
            stack += node.body + node.orelse + node.finalbody + [s for h in node.handlers for s in h.body]
        elif isinstance(node, ast.With):
            stack += node.body


def all_imports(tree: ast.Module):
    return (n for n in ast.walk(tree) if isinstance(n, (ast.Import, ast.ImportFrom)))


def imported_modules(name: str, path: Path, modules: dict[str, Path], late: bool) -> set[str]:
    """The package's modules that ``name`` imports directly (at import time, or also late)."""
    is_package = path.name == "__init__.py"
    tree = ast.parse(path.read_text(), str(path))
    out: set[str] = set()

    def add(target: str) -> None:
        parts = target.split(".")
        for i in range(1, len(parts) + 1):   # importing a.b.c runs a, a.b and a.b.c
            prefix = ".".join(parts[:i])
            if prefix in modules and prefix != name and not name.startswith(prefix + "."):
                out.add(prefix)

    for node in (all_imports(tree) if late else module_level_imports(tree)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "deltaflow":
                    add(alias.name)
            continue
        if node.level:   # relative import
            base = name.split(".") if is_package else name.split(".")[:-1]
            base = base[:len(base) - (node.level - 1)]
            source = ".".join(base + ([node.module] if node.module else []))
        else:
            source = node.module or ""
        if source.split(".")[0] != "deltaflow":
            continue
        add(source)
        for alias in node.names:
            if f"{source}.{alias.name}" in modules:
                add(f"{source}.{alias.name}")
    return out


def import_graph(late: bool = False, only=lambda name: True) -> dict[str, set[str]]:
    modules = package_modules()
    return {name: {m for m in imported_modules(name, path, modules, late) if only(m)}
            for name, path in modules.items() if only(name)}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One circle of ``graph`` as [a, b, …, a], or None."""
    state: dict[str, int] = {}   # 1 = on the current path, 2 = done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        path.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def test_the_graph_is_read_from_the_source():
    graph = import_graph()
    assert "deltaflow.models.registry" in graph["deltaflow.models"]
    assert "deltaflow.geometry" in graph["deltaflow.models.base"]
    assert "deltaflow.losses.chamfer" in graph["deltaflow.losses.seflow"]
    assert "deltaflow.models" not in graph["deltaflow.models.registry"]        # its own package: no edge
    late = import_graph(late=True)
    assert "deltaflow.losses.selfsupervised" in late["deltaflow.losses.build"]   # inside build_loss
    assert "deltaflow.losses.selfsupervised" not in graph["deltaflow.losses.build"]


def test_find_cycle_finds_a_circle_and_only_a_circle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b", "c"}, "b": {"c"}, "c": set()}) is None


def test_no_module_imports_itself_back_at_import_time():
    cycle = find_cycle(import_graph())
    assert cycle is None, "import-time circle: " + " → ".join(cycle)


def test_library_modules_import_no_circle_even_late():
    cycle = find_cycle(import_graph(late=True, only=is_library))
    assert cycle is None, "import circle between library modules (late imports included): " + " → ".join(cycle)


def test_metrics_neither_import_nor_load_models():
    modules = package_modules()
    graph = import_graph(late=True)
    for name in (m for m in modules if m == "deltaflow.metrics" or m.startswith("deltaflow.metrics.")):
        bad = sorted(m for m in graph[name] if m.startswith(NO_MODELS))
        assert not bad, f"{name} imports {', '.join(bad)}: metrics only score; running a model is inference's"
        for node in ast.walk(ast.parse(modules[name].read_text())):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "deltaflow":
                assert node.attr not in ("load", "FlowStream", "models", "inference"), \
                    f"{name} line {node.lineno}: deltaflow.{node.attr}: metrics must not load or run a model"

"""The package's layout rules: no import circle (module or function level), a CLI that stays a dispatcher."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "cinedub_diffusers"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(p): p for p in PACKAGE.rglob("*.py")}


def _runtime_imports(tree: ast.AST):
    """Every import node that runs (module or function level), skipping `if TYPE_CHECKING:` blocks."""
    for node in ast.iter_child_nodes(tree):
        if isinstance(node, ast.If) and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING":
            yield from (n for child in node.orelse for n in _runtime_imports(child))
            continue
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        yield from _runtime_imports(node)


def _targets(module: str, node: ast.Import | ast.ImportFrom) -> set[str]:
    """The package modules an import node loads (a dotted name also loads its parents, except the importer's own
    ancestors, which are already loading)."""
    if isinstance(node, ast.Import):
        names = [alias.name for alias in node.names]
    else:
        if node.level:
            anchor = module.split(".") if MODULES[module].name == "__init__.py" else module.split(".")[:-1]
            base = ".".join(anchor[: len(anchor) - node.level + 1] + ([node.module] if node.module else []))
        else:
            base = node.module or ""
        names = [f"{base}.{alias.name}" if f"{base}.{alias.name}" in MODULES else base for alias in node.names]
    targets = set()
    for name in names:
        parts = name.split(".")
        for i in range(1, len(parts) + 1):
            prefix = ".".join(parts[:i])
            if prefix in MODULES and prefix != module and not module.startswith(prefix + "."):
                targets.add(prefix)
    return targets


def import_graph() -> dict[str, set[str]]:
    graph = {}
    for module, path in MODULES.items():
        nodes = _runtime_imports(ast.parse(path.read_text()))
        graph[module] = set().union(set(), *(_targets(module, node) for node in nodes))
    return graph


def import_circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan)."""
    index, low, stack, on_stack, circles = {}, {}, [], set(), []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for v in graph:
        if v not in index:
            visit(v)
    return circles


def test_the_package_has_no_import_circle_at_module_or_function_level():
    assert import_circles(import_graph()) == []


def test_the_circle_detector_finds_a_circle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert import_circles(graph) == [["a", "b", "c"]]


def test_the_import_graph_sees_function_level_imports():
    graph = import_graph()
    assert "cinedub_diffusers.pipelines.loading" in graph["cinedub_diffusers.commands.dub"]  # imported inside run()


def test_every_subcommand_is_a_module_of_commands_with_register_and_run():
    from cinedub_diffusers.cli import COMMANDS, build_parser

    for name in COMMANDS:
        assert (PACKAGE / "commands" / f"{name}.py").is_file()
    assert set(build_parser()._subparsers._group_actions[0].choices) == set(COMMANDS)


def test_cinedub_help_imports_neither_torch_nor_diffusers():
    code = "import sys\nfrom cinedub_diffusers.cli import build_parser\nbuild_parser()\n" + (
        "print(sorted(m for m in ('torch', 'diffusers', 'transformers', 'numpy') if m in sys.modules))"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"

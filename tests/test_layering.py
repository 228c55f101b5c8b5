"""The package's import graph: ``datasets`` and ``common`` never import upwards, and no module circle exists."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "sb3_dcrl"
#: Layers that must not import ``envs``, ``benchmark``, ``wrappers`` or an algorithm.
LOW_LAYERS = ("sb3_dcrl.datasets", "sb3_dcrl.common")
HIGH_LAYERS = ("sb3_dcrl.envs", "sb3_dcrl.benchmark", "sb3_dcrl.dcrl_dfg", "sb3_dcrl.dcrl_dfi", "sb3_dcrl.wrappers")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path, modules: set[str]) -> set[str]:
    """Package modules that ``path`` imports anywhere in its body (function-local imports included)."""
    name = module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else []))
            targets = [base] + [f"{base}.{alias.name}" for alias in node.names]
        else:
            continue
        found.update(target for target in targets if target in modules)
    found.discard(name)
    return found


def import_graph() -> dict[str, set[str]]:
    paths = [p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts]
    modules = {module_name(p) for p in paths}
    return {module_name(p): imports_of(p, modules) for p in paths}


def in_layer(module: str, layers: tuple[str, ...]) -> bool:
    return any(module == layer or module.startswith(layer + ".") for layer in layers)


def test_the_graph_is_read() -> None:
    graph = import_graph()
    assert "sb3_dcrl.datasets.registry" in graph["sb3_dcrl.datasets"]
    assert "sb3_dcrl.datasets.registry" in graph["sb3_dcrl.envs.toy_car.datasets"]


def test_datasets_and_common_import_nothing_above_them() -> None:
    upward = sorted(
        (module, target)
        for module, targets in import_graph().items()
        if in_layer(module, LOW_LAYERS)
        for target in targets
        if in_layer(target, HIGH_LAYERS)
    )
    assert upward == [], f"imports from datasets/common up into envs, benchmark, wrappers or an algorithm: {upward}"


def test_no_import_circle() -> None:
    """Module-level circles only: the parent-package edge a submodule's import implies is left out,
    since ``import a.b`` running ``a/__init__`` first is not a circle through ``a``'s code."""
    graph = import_graph()
    edges = {module: {t for t in targets if not module.startswith(t + ".")} for module, targets in graph.items()}
    state: dict[str, int] = {}
    stack: list[str] = []
    circles: list[list[str]] = []

    def visit(module: str) -> None:
        state[module] = 1
        stack.append(module)
        for target in sorted(edges.get(module, ())):
            if state.get(target) == 1:
                circles.append([*stack[stack.index(target) :], target])
            elif target not in state:
                visit(target)
        stack.pop()
        state[module] = 2

    for module in sorted(edges):
        if module not in state:
            visit(module)
    assert circles == [], f"import circles: {circles[:5]}"

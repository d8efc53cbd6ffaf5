"""The package's layout rules (issue #12): no import cycles, no module over the size limit, and the
rooms import only the floors below them."""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "regomech"
MAX_LINES = 620  # "no package module over about 600 lines"

#: The pipeline's floors, bottom first: a room may import its own floor and the ones below.
FLOORS: dict[str, int] = {
    "errors": 0, "util": 0, "__init__": 0,
    "io": 1, "analysis": 1,
    "study": 2,
    "engine": 3,
    "experiments": 4,
    "execution": 5,
    "calibration": 6, "testing": 7,
    "cli": 8,
}
#: Modules that sit below their room: the registry is declarative (names, files, stress scales,
#: no regomech imports), and the study models validate ``steps`` against it.
MODULE_FLOORS: dict[str, int] = {"regomech.experiments.registry": 2}


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        name = ".".join(rel.parts)
        out[name.removesuffix(".__init__")] = path
    return out


def _top_level_imports(path: Path, name: str) -> set[str]:
    """Imports of regomech modules executed at import time (not in functions, not under TYPE_CHECKING)."""
    tree = ast.parse(path.read_text())
    found: set[str] = set()
    for node in tree.body:
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            continue
        for sub in ast.walk(node) if isinstance(node, (ast.Import, ast.ImportFrom, ast.If, ast.Try)) else ():
            if isinstance(sub, ast.Import):
                found |= {a.name for a in sub.names if a.name.startswith("regomech")}
            elif isinstance(sub, ast.ImportFrom) and sub.module and sub.module.startswith("regomech"):
                mods = _modules()
                for a in sub.names:
                    full = f"{sub.module}.{a.name}"
                    found.add(full if full in mods else sub.module)
    return {f for f in found if f != name}


def _graph() -> dict[str, set[str]]:
    mods = _modules()
    return {name: {d for d in _top_level_imports(path, name) if d in mods} for name, path in mods.items()}


def _room(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def _floor(module: str) -> int:
    return MODULE_FLOORS.get(module, FLOORS[_room(module)])


def test_no_import_cycles() -> None:
    graph = _graph()
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for dep in sorted(graph[node]):
            if state.get(dep) == 1:
                cycles.append(stack[stack.index(dep):] + [dep] if dep in stack else [node, dep])
            elif dep not in state:
                visit(dep, stack + [dep])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    assert not cycles, f"import cycles: {cycles}"


@pytest.mark.parametrize("name", sorted(_modules()))
def test_module_size(name: str) -> None:
    lines = len(_modules()[name].read_text().splitlines())
    assert lines <= MAX_LINES, f"{name} has {lines} lines (limit {MAX_LINES}): split it along its jobs"


def test_rooms_import_only_lower_floors() -> None:
    upward = []
    for module, deps in _graph().items():
        room = _room(module)
        for dep in deps:
            if _room(dep) != room and _floor(dep) > _floor(module):
                upward.append(f"{module} -> {dep}")
    assert not upward, "imports that go up the pipeline:\n" + "\n".join(sorted(upward))


def test_every_room_has_a_floor() -> None:
    assert {_room(m) for m in _modules()} <= set(FLOORS)

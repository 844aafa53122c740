"""The import graph of the project's modules: no circle, and every import points down the floors
tasks -> agents -> curriculum (one run) -> curriculum.experiments (many runs) -> curriculum.cli.

Imports are read from the source with ``ast``, wherever they stand: at the top, inside a function
(the lazy imports of optional extras) or under ``if TYPE_CHECKING``; a circle through lazy
imports still ties the modules together.
"""

from __future__ import annotations

import ast
from functools import cache
from pathlib import Path
from typing import NamedTuple

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("tasks", "agents", "curriculum")
FLOORS = ("tasks", "agents", "curriculum", "curriculum.experiments", "curriculum.cli")
"""Bottom to top: a module may import its own floor and those below, never one above."""


class Import(NamedTuple):
    target: str
    """The project module imported (a package's ``__init__`` under the package's name)."""
    line: int


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


@cache
def modules() -> dict[str, Path]:
    """Every module of the project's packages: {dotted name: source file}."""
    return {
        _module_name(p): p for package in PACKAGES for p in sorted((ROOT / package).rglob("*.py"))
    }


def _project_module(name: str) -> str | None:
    """The project module ``name`` is or lies in (``curriculum.run_dir.RunDir`` ->
    ``curriculum.run_dir``); None outside the project."""
    parts = name.split(".")
    for end in range(len(parts), 0, -1):
        candidate = ".".join(parts[:end])
        if candidate in modules():
            return candidate
    return None


@cache
def imports(module: str) -> tuple[Import, ...]:
    """The project modules ``module`` imports, each with the line of its import statement."""
    path = modules()[module]
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from . import x, from ..y import z
                anchor = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*anchor, base] if base else anchor)
            # ``from pkg import mod`` imports the module pkg.mod; ``from mod import name`` mod.
            names = [f"{base}.{alias.name}" for alias in node.names]
        else:
            continue
        for name in names:
            target = _project_module(name)
            if target is not None and target != module:
                found.append(Import(target, node.lineno))
    return tuple(sorted(set(found), key=lambda i: (i.line, i.target)))


def floor(module: str) -> int:
    """The index in FLOORS of the deepest floor ``module`` lies on."""
    return max(i for i, f in enumerate(FLOORS) if module == f or module.startswith(f + "."))


def _where(module: str, imp: Import) -> str:
    return f"{modules()[module].relative_to(ROOT)}:{imp.line}"


def cycle_through(module: str) -> list[str] | None:
    """The shortest import circle from ``module`` back to it (breadth first), or None."""
    paths = {module: [module]}
    frontier = [module]
    while frontier:
        nxt = []
        for m in frontier:
            for imp in imports(m):
                if imp.target == module:
                    return [*paths[m], module]
                if imp.target not in paths:
                    paths[imp.target] = [*paths[m], imp.target]
                    nxt.append(imp.target)
        frontier = nxt
    return None


def test_the_project_has_modules_on_every_floor():
    names = modules()
    for f in FLOORS:
        assert any(floor(m) == FLOORS.index(f) for m in names), f"no module on floor {f}"
    assert "curriculum.experiments.sweep" in names and "tasks" in names


def test_imports_are_read_wherever_they_stand():
    """Top-level, function-level and TYPE_CHECKING imports all count."""

    def targets(module: str) -> set[str]:
        return {i.target for i in imports(module)}

    assert "curriculum.config" in targets("curriculum.cli")  # at the top
    assert "curriculum.runner" in targets("curriculum.experiments.sweep_task")  # in a function
    assert "curriculum.evaluate" in targets("curriculum.video")  # under TYPE_CHECKING
    # ``from package import module`` is the module, ``from module import name`` the module.
    assert "curriculum.experiments.sweep_plan" in targets("curriculum.experiments.sweep")


@pytest.mark.parametrize("module", sorted(modules()))
def test_no_import_circle(module):
    circle = cycle_through(module)
    if circle is not None:
        steps = []
        for a, b in zip(circle, circle[1:], strict=False):
            imp = next(i for i in imports(a) if i.target == b)
            steps.append(f"{a} imports {b} ({_where(a, imp)})")
        pytest.fail(f"{module} is on an import circle: " + "; ".join(steps))


@pytest.mark.parametrize("module", sorted(modules()))
def test_imports_point_down_the_floors(module):
    up = [
        f"{module} (floor {FLOORS[floor(module)]}) imports {imp.target} "
        f"(floor {FLOORS[floor(imp.target)]}) at {_where(module, imp)}"
        for imp in imports(module)
        if floor(imp.target) > floor(module)
    ]
    assert not up, "an import runs up the floors:\n" + "\n".join(up)

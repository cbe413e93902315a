"""The package's layers, checked from the source (no import is executed).

core/ (the math) <- record/ (the format) <- analysis/ <- campaign/ (batch runs, no rclpy) <-
stack/ (everything rclpy) <- cli/:
a module imports only from its own layer and the layers below it, nothing outside stack/
imports rclpy or a ROS message package, no module takes another module's private names, and
no two modules import each other, directly or around a circle. docs/development.md explains the
layout.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "hyst_adaptive"
ORDER = ["core", "record", "analysis", "campaign", "stack", "cli"]
ROS = {"rclpy", "rcl_interfaces", "std_msgs", "sensor_msgs", "diagnostic_msgs",
       "builtin_interfaces", "rosgraph_msgs", "std_srvs", "rosidl_runtime_py"}


def _modules() -> dict[str, Path]:
    out = {}
    for p in ROOT.rglob("*.py"):
        rel = p.relative_to(ROOT.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


MODULES = _modules()


def _imports(path: Path):
    """(module imported, names taken from it, line) for every import in the file."""
    tree = ast.parse(path.read_text(), str(path))
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, [], node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                raise AssertionError(f"{path}:{node.lineno}: relative import (use absolute)")
            yield node.module, [a.name for a in node.names], node.lineno


def _layer(module: str) -> str | None:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[0] == "hyst_adaptive" and parts[1] in ORDER \
        else None


def _target(module: str, names: list[str]) -> list[str]:
    """The hyst_adaptive modules an import uses (a name may itself be a submodule)."""
    out = []
    for n in names or [None]:
        sub = f"{module}.{n}" if n else module
        out.append(sub if sub in MODULES else module)
    return out


def test_every_module_is_in_a_layer():
    stray = [m for m, p in MODULES.items() if m != "hyst_adaptive" and _layer(m) is None]
    assert stray == [], f"modules outside core/record/analysis/campaign/stack/cli: {stray}"


@pytest.mark.parametrize("module", sorted(m for m in MODULES if _layer(m)))
def test_imports_go_down_only(module):
    here = ORDER.index(_layer(module))
    for imported, names, line in _imports(MODULES[module]):
        top = imported.split(".")[0]
        if top in ROS:
            assert _layer(module) == "stack", f"{module}:{line} imports {imported} (ROS) " \
                                              f"outside stack/"
        if top == "importlib":
            raise AssertionError(f"{module}:{line}: importlib hides a dependency")
        if top != "hyst_adaptive":
            continue
        for target in _target(imported, names):
            layer = _layer(target)
            if layer is None:                       # the package itself (__version__)
                continue
            assert ORDER.index(layer) <= here, (f"{module}:{line} imports {target}: "
                                                f"{_layer(module)}/ must not use {layer}/")
        private = [n for n in names if n.startswith("_") and n != "__version__"]
        assert not private, f"{module}:{line} takes private name(s) {private} of {imported}"


def test_no_import_cycles():
    graph = {m: set() for m in MODULES}
    for m, p in MODULES.items():
        for imported, names, _line in _imports(p):
            if imported.split(".")[0] == "hyst_adaptive":
                graph[m].update(t for t in _target(imported, names)
                                if t in MODULES and t != m and not m.startswith(t + "."))
    # a package's __init__ re-exporting its submodules is not a cycle of theirs
    for m in graph:
        graph[m] = {t for t in graph[m] if not (MODULES[t].name == "__init__.py"
                                                and m.startswith(t + "."))}
    state, stack, cycles = {}, [], []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycles.append(stack[stack.index(t):] + [t])
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = 2
    for m in sorted(graph):
        if m not in state:
            visit(m)
    assert cycles == [], "import cycles: " + "; ".join(" -> ".join(c) for c in cycles)


def test_core_needs_only_math():
    allowed = {"numpy", "sympy", "math", "dataclasses", "typing", "__future__", "ast", "re",
               "heapq", "copy", "pathlib", "yaml", "time", "functools", "itertools",
               "collections", "hyst_adaptive"}
    for m, p in MODULES.items():
        if _layer(m) != "core":
            continue
        for imported, _names, line in _imports(p):
            assert imported.split(".")[0] in allowed, f"{m}:{line} imports {imported}"

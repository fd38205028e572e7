"""The import graph: imports point downward only (docs/architecture.md).

Every ``import`` in the four packages, at module level or inside a function, is an edge
from the importing module to the imported one. Layers, bottom to top:

* base: ``spider_deploy`` less ``viz``, ``commands`` and ``cli``;
* stages: ``retarget`` and ``hardware`` (never each other), ``calibration`` (may use
  ``hardware``, never ``retarget``);
* views: ``spider_deploy.viz`` (reads the base's files and models only);
* commands: ``spider_deploy.commands`` and ``spider_deploy.cli`` (may import anything).

A module of a lower layer importing a higher one, or a stage importing a sibling, is a
forbidden edge; so is any import cycle between modules. Module sizes are capped too:
:data:`MAX_MODULE_LINES` for every module, the aim ~600. Above 600 today (2026-12-24):

* ``hardware.safety`` (676), the Allegro firmware twin (636) and protocol codec (633),
  ``calibration.identify`` (628): one job each, a little over.

``retarget.kinematic`` (1,259) and ``retarget.pipeline`` (909) were split on 2026-12-24:
the robot model (``retarget.kinematics_model``), the IK (``retarget.ik``), the hand mapping
(``retarget.hand_mapping``), the pipeline's config and records
(``retarget.pipeline_config``) and its report (``retarget.report``) are modules of their own.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("spider_deploy", "retarget", "hardware", "calibration")
MAX_MODULE_LINES = 680  # the aim is ~600 (see the module docstring for those above it)
#: modules with a cap of their own, until they are split (the docstring says why); none now
OVER_CAP: dict[str, int] = {}


def _modules() -> dict[str, pathlib.Path]:
    out = {}
    for pkg in PACKAGES:
        for p in (ROOT / pkg).rglob("*.py"):
            parts = p.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = p
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The project module ``name`` refers to (a module, or the package holding a name)."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def _edges() -> list[tuple[str, str, int]]:
    edges = []
    for mod, path in MODULES.items():
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:
                    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    stem = ".".join(base + ([node.module] if node.module else []))
                else:
                    stem = node.module or ""
                targets = [f"{stem}.{a.name}" for a in node.names] + [stem]
            seen = set()
            for t in targets:
                r = _resolve(t)
                if r is not None and r != mod and r not in seen:
                    seen.add(r)
                    edges.append((mod, r, node.lineno))
    return edges


EDGES = _edges()


def layer(mod: str) -> str:
    if mod == "spider_deploy.cli" or mod.startswith("spider_deploy.commands"):
        return "commands"
    if mod.startswith("spider_deploy.viz"):
        return "viz"
    if mod.startswith("spider_deploy"):
        return "base"
    return mod.split(".")[0]


#: layer -> the layers it may import (itself always allowed)
ALLOWED = {
    "base": set(),
    "retarget": {"base"},
    "hardware": {"base"},
    "calibration": {"base", "hardware"},
    "viz": {"base"},
    "commands": {"base", "retarget", "hardware", "calibration", "viz"},
}


def test_the_graph_is_not_empty():
    # the walk finds the edges it should (a broken walk would pass every rule below)
    assert ("retarget.pipeline", "spider_deploy.scene") in {(a, b) for a, b, _ in EDGES}
    assert layer("spider_deploy.commands.hw") == "commands"
    assert layer("spider_deploy.viz.exec_log") == "viz"
    assert layer("hardware.twin.twin") == "hardware"


def test_no_import_points_up_or_sideways():
    bad = [f"{MODULES[a].relative_to(ROOT)}:{line}: {a} ({layer(a)}) imports {b} ({layer(b)})"
           for a, b, line in EDGES
           if layer(a) != layer(b) and layer(b) not in ALLOWED[layer(a)]]
    assert not bad, "forbidden imports:\n" + "\n".join(sorted(bad))


def test_no_import_cycles():
    graph: dict[str, set[str]] = {}
    for a, b, _ in EDGES:
        # a package's __init__ re-exporting its own modules is not a cycle of the code
        if b.startswith(a + "."):
            continue
        graph.setdefault(a, set()).add(b)
    cycles, state = [], {}

    def visit(n: str, stack: list[str]) -> None:
        state[n] = 1
        stack.append(n)
        for m in sorted(graph.get(n, ())):
            if state.get(m) == 1:
                cycles.append(" -> ".join(stack[stack.index(m):] + [m]))
            elif m not in state:
                visit(m, stack)
        stack.pop()
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n, [])
    assert not cycles, "import cycles:\n" + "\n".join(cycles)


@pytest.mark.parametrize("mod", sorted(MODULES))
def test_module_size(mod):
    n = len(MODULES[mod].read_text().splitlines())
    cap = OVER_CAP.get(mod, MAX_MODULE_LINES)
    assert n <= cap, f"{mod}: {n} lines > {cap}; split it"


def test_over_cap_names_modules():
    assert set(OVER_CAP) <= set(MODULES), "OVER_CAP names a module that does not exist"

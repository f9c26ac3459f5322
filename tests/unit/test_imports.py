"""The package boundaries: who may import whom, read from the source (every import, lazy or not)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("protocol", "drho_world", "drho_agent")

# The one deliberate crossing: the perception bench synthesises scans with the world's LiDAR.
ALLOWED_CROSSINGS = {
    ("drho_agent.bench.perception", "drho_world.sim.lidar"),
    ("drho_agent.bench.perception", "drho_world.sim.physics"),
}
# Wire-format modules stay free of the transport and the file format.
PURE_PROTOCOL = (
    "codec",
    "errors",
    "fields",
    "keys",
    "messages",
    "schemas",
    "trajectory",
    "geometry",
    "models",
    "scenario",
)


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in (ROOT / pkg).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = path
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> set[str]:
    """Absolute names this module imports, resolved to the project module that defines them."""
    tree = ast.parse(path.read_text(), filename=str(path))
    pkg = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = pkg.split(".")[: len(pkg.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
    out = set()
    for target in found:
        while target and target not in MODULES and "." in target:
            target = target.rpartition(".")[0]
        if target in MODULES or target.split(".")[0] in ("zenoh", "mcap"):
            out.add(target)
    out.discard(name)
    return out


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def _side(name: str) -> str:
    return name.split(".")[0]


def test_world_and_agent_do_not_import_each_other():
    crossings = {
        (a, b)
        for a, deps in GRAPH.items()
        for b in deps
        if {_side(a), _side(b)} == {"drho_world", "drho_agent"}
    }
    assert crossings - ALLOWED_CROSSINGS == set()
    assert ALLOWED_CROSSINGS <= crossings, "an allowed crossing is gone: drop it from the list"


def test_protocol_imports_neither_side():
    bad = {
        (a, b)
        for a, deps in GRAPH.items()
        if _side(a) == "protocol"
        for b in deps
        if _side(b) in ("drho_world", "drho_agent")
    }
    assert bad == set()


@pytest.mark.parametrize("leaf", PURE_PROTOCOL)
def test_wire_modules_reach_neither_zenoh_nor_mcap(leaf):
    seen, todo = set(), [f"protocol.{leaf}"]
    while todo:
        mod = todo.pop()
        if mod in seen:
            continue
        seen.add(mod)
        todo.extend(GRAPH.get(mod, ()))
    assert not {m for m in seen if _side(m) in ("zenoh", "mcap")}


def test_no_import_cycles():
    # Parent packages are imported implicitly; only module-to-module edges count.
    state: dict[str, int] = {}
    cycles = []

    def visit(node, stack):
        state[node] = 1
        stack.append(node)
        for dep in GRAPH.get(node, ()):
            if dep not in MODULES or MODULES[dep].name == "__init__.py":
                continue
            if state.get(dep) == 1:
                cycles.append(stack[stack.index(dep) :] + [dep])
            elif dep not in state:
                visit(dep, stack)
        stack.pop()
        state[node] = 2

    for name in sorted(GRAPH):
        if name not in state:
            visit(name, [])
    assert cycles == []


def test_the_graph_sees_imports():
    # The checks above mean something only if the parser finds real edges, lazy ones included.
    assert "drho_agent.planning.planner" in GRAPH["drho_agent.runtime"]
    assert "zenoh" in GRAPH["protocol.transport"]

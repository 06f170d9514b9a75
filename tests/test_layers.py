"""The import layering of ``scarf_service`` (read from the source with ``ast``, nothing imported).

Imports point down the picture of docs/architecture.md: entry points (CLI, HTTP, worker, benchmarks)
-> composition root -> jobs -> engine / io / datasets -> geometry -> errors; storage imports no engine;
and no module imports itself back through others (no circle), late imports inside functions included.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "scarf_service"

#: What each part may import besides itself. A part is a subpackage or a top-level module of scarf_service;
#: ``jobs.kinds`` (the job-kind names, a module that imports nothing) is its own part so that the settings
#: and the metrics can name job kinds without depending on the job layer.
ALLOWED: dict[str, set[str]] = {
    "errors": set(),
    "logs": set(),
    "process": set(),
    "jobs.kinds": set(),
    "geometry": {"errors"},
    "engine": {"geometry", "errors"},  # the core: no storage, no jobs, no HTTP, no settings
    "io": {"geometry", "errors"},
    "sim": {"errors"},
    "storage": {"errors"},  # storage knows no engine type
    "config": {"errors", "jobs.kinds"},
    "metrics": {"jobs.kinds"},
    "schemas": {"geometry"},
    "datasets": {"engine", "errors", "geometry", "io", "sim"},
    "eval": {"datasets", "errors", "geometry", "io"},
    "jobs": {"config", "engine", "errors", "geometry", "io", "jobs.kinds", "logs", "metrics", "process", "schemas",
             "storage"},
    "client": {"datasets", "errors", "geometry", "io", "schemas"},  # datasets: a type only (no import at run time)
    "compose": {"config", "jobs", "jobs.kinds", "storage"},
    "http": {"__init__", "compose", "config", "errors", "geometry", "io", "jobs", "jobs.kinds", "logs", "metrics",
             "schemas", "storage"},
    "worker": {"compose", "config", "jobs", "jobs.kinds", "metrics"},
    "offline": {"client", "compose", "config", "datasets", "io", "replay", "schemas"},
    "replay": {"client", "config", "datasets", "errors", "eval", "geometry", "http", "io", "logs"},
    "openapi": {"config", "http"},
    "bench": {"client", "compose", "config", "datasets", "engine", "errors", "eval", "geometry", "io", "jobs",
              "jobs.kinds", "schemas", "sim", "storage"},
    "cli": {"__init__", "bench", "client", "config", "errors", "eval", "http", "logs", "offline", "openapi", "process",
            "replay", "worker"},
    "__init__": set(),
}


def _module_name(path: Path) -> str:
    rel = path.relative_to(PACKAGE.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__" and len(parts) > 1:
        parts.pop()
    return ".".join(parts)


def _imports(path: Path) -> Iterator[str]:
    """Every scarf_service module ``path`` imports (module level, late and TYPE_CHECKING imports alike)."""
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("scarf_service"):
            yield node.module
        elif isinstance(node, ast.Import):
            yield from (a.name for a in node.names if a.name.startswith("scarf_service"))


def _part(module: str) -> str:
    parts = module.split(".")[1:]
    if not parts:
        return "__init__"
    if parts[:2] == ["jobs", "kinds"]:
        return "jobs.kinds"
    return parts[0]


def _graph() -> dict[str, set[str]]:
    mods = {_module_name(p): p for p in PACKAGE.rglob("*.py")}
    return {m: {i for i in _imports(p) if i in mods} for m, p in mods.items()}


def test_every_part_is_listed() -> None:
    assert {_part(m) for m in _graph()} <= set(ALLOWED)


def test_imports_point_down() -> None:
    bad = sorted(f"{m} imports {i}" for m, deps in _graph().items() for i in deps
                 if _part(i) != _part(m) and _part(i) not in ALLOWED[_part(m)])
    assert not bad, "upward or sideways imports:\n" + "\n".join(bad)


def test_engine_imports_only_geometry_and_errors() -> None:
    assert ALLOWED["engine"] == {"geometry", "errors"}
    assert "engine" not in ALLOWED["storage"]


def test_no_import_circle() -> None:
    graph = _graph()
    state: dict[str, int] = {}  # 1 on the stack, 2 done
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                return [*stack[stack.index(d):], d]
            if d not in state and (cycle := visit(d)) is not None:
                return cycle
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state:
            cycle = visit(m)
            assert cycle is None, "import circle: " + " -> ".join(cycle)

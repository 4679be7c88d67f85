"""The mock's modules import each other one way: no cycle, counting the imports made
only for type checking (``if TYPE_CHECKING:``) and those inside functions."""

from __future__ import annotations

import ast
from pathlib import Path

import mock_autopilot

PACKAGE = "mock_autopilot"


def import_graph(package_dir: Path) -> dict[str, set[str]]:
    """Module name (without the package) -> the package's modules it imports."""
    modules = {p.stem for p in package_dir.glob("*.py")}
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for mod in modules:
        tree = ast.parse((package_dir / f"{mod}.py").read_text(), filename=f"{mod}.py")
        for node in ast.walk(tree):  # every import, at any depth (TYPE_CHECKING blocks too)
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: from . import x / from .x import y
                    base = node.module or ""
                    names = [f"{PACKAGE}.{base}".rstrip(".")]
                    if not base:
                        names = [f"{PACKAGE}.{a.name}" for a in node.names]
                elif node.module == PACKAGE:  # from mock_autopilot import physics
                    names = [f"{PACKAGE}.{a.name}" for a in node.names]
                elif node.module is not None:
                    names = [node.module]
            for name in names:
                parts = name.split(".")
                inside = parts[0] == PACKAGE and len(parts) > 1 and parts[1] in modules
                if inside and parts[1] != mod:
                    graph[mod].add(parts[1])
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle (a list of modules, the first repeated at the end), or None."""
    done: set[str] = set()
    path: list[str] = []
    on_path: set[str] = set()

    def visit(node: str) -> list[str] | None:
        path.append(node)
        on_path.add(node)
        for nxt in sorted(graph[node]):
            if nxt in on_path:
                return [*path[path.index(nxt) :], nxt]
            if nxt not in done:
                found = visit(nxt)
                if found is not None:
                    return found
        path.pop()
        on_path.discard(node)
        done.add(node)
        return None

    for start in sorted(graph):
        if start not in done:
            found = visit(start)
            if found is not None:
                return found
    return None


def test_cycle_finder_finds_a_type_checking_cycle(tmp_path: Path) -> None:
    (tmp_path / "a.py").write_text("from mock_autopilot import b\n")
    (tmp_path / "b.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from mock_autopilot.a import X\n"
    )
    (tmp_path / "c.py").write_text("import mock_autopilot.a\n")
    graph = import_graph(tmp_path)
    assert graph == {"a": {"b"}, "b": {"a"}, "c": {"a"}}
    assert find_cycle(graph) == ["a", "b", "a"]
    assert find_cycle({"a": {"b"}, "b": set(), "c": {"a", "b"}}) is None


def test_mock_autopilot_imports_are_acyclic() -> None:
    graph = import_graph(Path(mock_autopilot.__file__).parent)
    # The graph is really read: the per-tick module uses its parts.
    assert {"commands", "gcs_protocol", "telemetry"} <= graph["vehicle"]
    assert find_cycle(graph) is None, f"import cycle: {' -> '.join(find_cycle(graph) or [])}"


def test_the_parts_never_import_the_vehicle() -> None:
    graph = import_graph(Path(mock_autopilot.__file__).parent)
    parts = ("commands", "gcs_protocol", "telemetry", "setpoints", "flight", "failsafes")
    assert {p for p in parts if "vehicle" in graph.get(p, set())} == set()
    # and the state types import none of the parts
    assert graph["state"].isdisjoint({"vehicle", *parts})

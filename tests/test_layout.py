"""The tree's shape, as the design card fixes it: stages as packages, no cycles, unique names, short docs.

These read the source with ``ast`` (nothing is imported), so they hold for code paths that no
other test happens to import.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("runtime", "operators")


def sources() -> list[Path]:
    return sorted(p for pkg in PACKAGES for p in (ROOT / pkg).rglob("*.py"))


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(path: Path) -> set[str]:
    """Every module a file imports, at any depth (an import inside a function is a dependency too)."""
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{alias.name}" for alias in node.names)
    return found


def unit(module: str) -> str | None:
    """The package a module belongs to for the cycle check: ``runtime``, or ``operators.<stage>``."""
    parts = module.split(".")
    if parts[0] == "runtime":
        return "runtime"
    if parts[0] == "operators" and len(parts) > 1:
        return f"operators.{parts[1]}"
    return None


def package_graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = defaultdict(set)
    for path in sources():
        here = unit(module_name(path))
        if here is None:
            continue
        for name in imported_modules(path):
            there = unit(name)
            if there is not None and there != here:
                graph[here].add(there)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}  # 1: on the stack, 2: done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_operators_holds_only_stage_packages():
    flat = sorted(p.name for p in (ROOT / "operators").glob("*.py"))
    assert flat == ["__init__.py", "messages.py"]
    for folder in (ROOT / "operators").iterdir():
        if folder.is_dir() and folder.name != "__pycache__":
            assert (folder / "__init__.py").exists(), f"{folder.name} is a folder, not a package"


def test_runtime_knows_nothing_of_operators():
    offenders = [
        f"{path.relative_to(ROOT)} imports {name}"
        for path in sources()
        if module_name(path).startswith("runtime")
        for name in imported_modules(path)
        if name.split(".")[0] == "operators"
    ]
    assert offenders == []


def test_no_import_cycle_between_packages():
    graph = package_graph()
    assert graph["operators.mapping"], "the import graph was not read"
    assert find_cycle(graph) is None, " -> ".join(find_cycle(graph) or [])


def test_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": {"c"}}) is None


def test_public_class_names_are_unique():
    where: dict[str, list[str]] = defaultdict(list)
    for path in sources():
        for node in ast.parse(path.read_text(encoding="utf-8")).body:
            if isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
                where[node.name].append(str(path.relative_to(ROOT)))
    assert len(where) > 50, "the classes were not read"
    assert {name: files for name, files in where.items() if len(files) > 1} == {}


def test_readme_and_docs_stay_short():
    """A README a newcomer reads in one go; docs that describe the design, not its history."""
    assert len((ROOT / "README.md").read_text().splitlines()) <= 200
    long = {p.name: n for p in (ROOT / "docs").glob("*.md") if (n := len(p.read_text().splitlines())) > 600}
    assert not long, f"docs over 600 lines: {long}"

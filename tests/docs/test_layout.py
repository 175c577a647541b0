"""The layout the README's "Layout" section shows: which package may import which, and no circle.

Every import counts, at the top of a module, inside a function or under ``TYPE_CHECKING``: a
reader follows each of them. ``from package import name`` is an arrow to ``package.name`` when
that is a module of ours, else to the package itself.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

#: What each package may import (besides the standard library and third-party packages): its own
#: modules and the rooms below it (README "Layout"). ladder knows no bus; drivers know neither the
#: runtime nor a cart; the bench knows drivers and ladder; carts know the bench, drivers and ladder.
MAY_IMPORT = {
    "ladder": {"ladder"},
    "drivers": {"drivers"},
    "bench": {"bench", "drivers", "ladder"},
    "carts": {"carts", "bench", "drivers", "ladder"},
}


def modules(root: Path) -> dict[str, Path]:
    """Every module of the project's packages under ``root``, by dotted name."""
    found: dict[str, Path] = {}
    for package in MAY_IMPORT:
        for path in sorted((root / package).rglob("*.py")) if (root / package).is_dir() else ():
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


def imports_of(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The modules of ours that module ``name`` (at ``path``) imports."""
    is_package = path.name == "__init__.py"
    targets: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name in known:
                    targets.add(alias.name)
                elif alias.name.split(".")[0] in MAY_IMPORT:
                    targets.add(_nearest(alias.name, known))
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                package = name if is_package else name.rpartition(".")[0]
                for _ in range(node.level - 1):
                    package = package.rpartition(".")[0]
                base = f"{package}.{base}" if base else package
            if base.split(".")[0] not in MAY_IMPORT:
                continue
            for alias in node.names:
                submodule = f"{base}.{alias.name}"
                targets.add(submodule if submodule in known else _nearest(base, known))
    targets.discard(name)
    return targets


def _nearest(dotted: str, known: dict[str, Path]) -> str:
    while dotted and dotted not in known:
        dotted = dotted.rpartition(".")[0]
    return dotted or "?"


def import_graph(root: Path) -> dict[str, set[str]]:
    known = modules(root)
    return {name: imports_of(name, path, known) for name, path in known.items()}


def upward_arrows(graph: dict[str, set[str]]) -> list[str]:
    problems = []
    for source, targets in sorted(graph.items()):
        room = source.split(".")[0]
        for target in sorted(targets):
            if target.split(".")[0] not in MAY_IMPORT[room]:
                problems.append(f"{source} imports {target}: {room} may import only {sorted(MAY_IMPORT[room])}")
    return problems


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The groups of modules that import each other in a circle (Tarjan's strongly connected components)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0

    def visit(node: str) -> None:
        nonlocal counter
        index[node] = low[node] = counter
        counter += 1
        stack.append(node)
        on_stack.add(node)
        for target in sorted(graph.get(node, ())):
            if target not in index:
                visit(target)
                low[node] = min(low[node], low[target])
            elif target in on_stack:
                low[node] = min(low[node], index[target])
        if low[node] == index[node]:
            group = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                group.append(member)
                if member == node:
                    break
            if len(group) > 1:
                found.append(sorted(group))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def test_every_package_imports_only_the_rooms_below_it() -> None:
    graph = import_graph(REPO)
    assert {name.split(".")[0] for name in graph} >= {"ladder", "drivers", "carts"}
    problems = upward_arrows(graph)
    assert not problems, "\n".join(problems)


def test_no_modules_import_each_other_in_a_circle() -> None:
    found = circles(import_graph(REPO))
    assert not found, "\n".join(" <-> ".join(group) for group in found)


@pytest.fixture
def tree(tmp_path: Path) -> Path:
    for package in ("ladder", "drivers", "carts"):
        (tmp_path / package).mkdir()
        (tmp_path / package / "__init__.py").write_text("")
    return tmp_path


def test_the_checks_see_a_function_level_and_a_type_checking_circle(tree: Path) -> None:
    (tree / "ladder" / "a.py").write_text("def f():\n    from ladder.b import g\n")
    (tree / "ladder" / "b.py").write_text(
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from . import a\n"
    )
    assert circles(import_graph(tree)) == [["ladder.a", "ladder.b"]]


def test_the_checks_see_an_upward_arrow(tree: Path) -> None:
    (tree / "drivers" / "drive.py").write_text("import carts.cart\n")
    (tree / "carts" / "cart.py").write_text("from drivers import drive\n")
    (tree / "ladder" / "host.py").write_text("from drivers.drive import Drive\n")
    assert upward_arrows(import_graph(tree)) == [
        "drivers.drive imports carts.cart: drivers may import only ['drivers']",
        "ladder.host imports drivers.drive: ladder may import only ['ladder']",
    ]

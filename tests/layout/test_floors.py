"""The house has floors: core ``tagvio`` <- ``services.<name>`` <- ``apps`` (and ``bench``), never up.

Every import in every module is read with ``ast`` (function-local ones too, and
``importlib.import_module("literal")``), so a lazy import cannot hide an arrow that points
up. A service imports the core and itself only, never another service. The graph of
module-level imports has no cycle.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("tagvio", "services", "apps", "bench")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _modules() -> dict[str, Path]:
    out: dict[str, Path] = {}
    for pkg in PACKAGES:
        for path in sorted((REPO / pkg).rglob("*.py")):
            out[_module_name(path)] = path
    return out


def _imports(path: Path, module: str, *, top_level_only: bool = False) -> Iterator[tuple[int, str]]:
    """(line, imported module) of every import in the file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    for node in nodes:
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = module.split(".")
                base = base if is_pkg else base[:-1]
                base = base[: len(base) - (node.level - 1)]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            yield node.lineno, target
            for alias in node.names:  # ``from tagvio import keys`` imports tagvio.keys
                yield node.lineno, f"{target}.{alias.name}"
        elif (
            not top_level_only
            and isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            yield node.lineno, node.args[0].value


def _floor(module: str) -> tuple[int, str]:
    """(floor, owner): 0 core, 1 a service (owner = its name), 2 the programs, 3 the benchmarks."""
    parts = module.split(".")
    if parts[0] == "tagvio":
        return 0, "tagvio"
    if parts[0] == "services":
        return 1, parts[1] if len(parts) > 1 else ""
    return (2, "apps") if parts[0] == "apps" else (3, "bench")


def arrows_up(modules: dict[str, Path]) -> list[str]:
    """Every import from a lower floor to a higher one, and from one service into another."""
    bad = []
    for module, path in modules.items():
        floor, owner = _floor(module)
        for line, target in _imports(path, module):
            if target.split(".")[0] not in PACKAGES or target == "services":
                continue
            t_floor, t_owner = _floor(target)
            if t_floor > floor or (floor == t_floor == 1 and t_owner not in (owner, "")):
                bad.append(f"{path.relative_to(REPO)}:{line} imports {target}")
    return sorted(set(bad))


def cycles(modules: dict[str, Path]) -> list[list[str]]:
    """Cycles in the graph of module-level imports between our modules (Tarjan's SCCs)."""
    graph: dict[str, set[str]] = {m: set() for m in modules}
    for module, path in modules.items():
        for _, target in _imports(path, module, top_level_only=True):
            if target in modules and target != module:
                graph[module].add(target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            # a package and the submodule it re-exports are one unit, not a cycle
            if len(comp) > 1 and not all(c.startswith(min(comp, key=len)) for c in comp):
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_no_import_points_up_a_floor_or_into_another_service() -> None:
    bad = arrows_up(_modules())
    assert not bad, "imports against the floors (core <- services <- apps <- bench):\n" + "\n".join(bad)


def test_no_import_cycle() -> None:
    assert cycles(_modules()) == []


@pytest.mark.parametrize(
    ("source", "where", "expected"),
    [
        ("from services.sim import dynamics\n", "tagvio/x.py", ["tagvio/x.py:1 imports services.sim"]),
        ("def f():\n    import apps.cli\n", "services/sim/x.py", ["services/sim/x.py:2 imports apps.cli"]),
        (
            "from services.detector.core import A\n",
            "services/estimator/x.py",
            ["x.py:1 imports services.detector"],
        ),
        (
            "import importlib\nimportlib.import_module('apps.up')\n",
            "tagvio/x.py",
            ["tagvio/x.py:2 imports apps.up"],
        ),
        ("from tagvio import geometry\nfrom services.sim import ekf\n", "services/sim/x.py", []),
        ("from .core import Thing\n", "services/sim/x.py", []),
        ("from ..detector import core\n", "services/sim/x.py", ["x.py:1 imports services.detector"]),
        ("from services.sim import ekf\nimport tagvio\n", "apps/x.py", []),
    ],
)
def test_the_checker_sees_each_kind_of_arrow(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, source: str, where: str, expected: list[str]
) -> None:
    """Steps: write one module with the import into a scratch tree; check it. Result: named or not."""
    monkeypatch.setattr(__import__(__name__, fromlist=["REPO"]), "REPO", tmp_path)
    path = tmp_path / where
    path.parent.mkdir(parents=True)
    path.write_text(source)
    bad = arrows_up({_module_name(path): path})
    assert bool(bad) == bool(expected), bad
    for e in expected:
        assert any(e in b for b in bad), (e, bad)


def test_the_cycle_finder_sees_a_cycle(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(__import__(__name__, fromlist=["REPO"]), "REPO", tmp_path)
    (tmp_path / "tagvio").mkdir()
    a, b = tmp_path / "tagvio" / "a.py", tmp_path / "tagvio" / "b.py"
    a.write_text("from tagvio import b\n")
    b.write_text("import tagvio.a\n")
    assert cycles({"tagvio.a": a, "tagvio.b": b}) == [["tagvio.a", "tagvio.b"]]

"""No function of the code is longer than 80 lines (issue 15): long ones hide their steps.

Counted with ``ast`` from the ``def`` line to the last line of the body, docstring included,
over the packages (tests are held to their own readability, not to this number).
"""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
LIMIT = 80


def long_functions(root: Path, packages: tuple[str, ...]) -> list[str]:
    """``path:line name (N lines)`` of every function over LIMIT lines."""
    out = []
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
                if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                    n = (node.end_lineno or node.lineno) - node.lineno + 1
                    if n > LIMIT:
                        out.append(f"{path.relative_to(root)}:{node.lineno} {node.name} ({n} lines)")
    return out


def test_no_function_over_80_lines() -> None:
    bad = long_functions(REPO, ("tagvio", "services", "apps", "bench"))
    assert not bad, "functions over 80 lines:\n" + "\n".join(bad)


def test_the_counter_sees_a_long_function(tmp_path: Path) -> None:
    (tmp_path / "pkg").mkdir()
    body = "\n".join(f"    x{i} = {i}" for i in range(LIMIT))
    (tmp_path / "pkg" / "m.py").write_text(f"def short():\n    return 1\n\n\ndef long():\n{body}\n")
    assert long_functions(tmp_path, ("pkg",)) == [f"pkg/m.py:5 long ({LIMIT + 1} lines)"]

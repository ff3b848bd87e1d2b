"""The package's size limits: no plain Python function over 80 lines, no module over 700.

Compiled kernels (``numba.njit``) are exempt from the function limit: splitting one costs
calls in its inner loop. ``python tests/test_code_size.py`` prints the longest functions.
"""

from __future__ import annotations

import ast
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "hybrid_mesher"
MAX_FUNCTION_LINES = 80
MAX_MODULE_LINES = 700


def _compiled(node: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    """Whether ``node`` is decorated with ``numba.njit`` (or ``njit``), called or not."""
    for d in node.decorator_list:
        target = d.func if isinstance(d, ast.Call) else d
        name = target.attr if isinstance(target, ast.Attribute) else getattr(target, "id", "")
        if name == "njit":
            return True
    return False


def function_lengths(package: Path = PACKAGE) -> list[tuple[int, str]]:
    """(lines, "module.py:line name") of every plain Python function of ``package``,
    counted from its ``def`` line to the last line of its body, longest first."""
    found = []
    for path in sorted(package.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and not _compiled(node):
                lines = node.end_lineno - node.lineno + 1
                found.append((lines, f"{path.relative_to(package)}:{node.lineno} {node.name}"))
    return sorted(found, key=lambda row: (-row[0], row[1]))


def module_lengths(package: Path = PACKAGE) -> list[tuple[int, str]]:
    """(lines, "module.py") of every module of ``package``, longest first."""
    rows = [(len(p.read_text(encoding="utf-8").splitlines()), str(p.relative_to(package)))
            for p in package.rglob("*.py")]
    return sorted(rows, key=lambda row: (-row[0], row[1]))


def test_no_plain_function_is_over_the_limit():
    assert [row for row in function_lengths() if row[0] > MAX_FUNCTION_LINES] == []


def test_no_module_is_over_the_limit():
    assert [row for row in module_lengths() if row[0] > MAX_MODULE_LINES] == []


def test_a_long_function_is_found(tmp_path):
    body = "\n".join(f"    x{i} = {i}" for i in range(MAX_FUNCTION_LINES))
    (tmp_path / "long.py").write_text(f"def long():\n{body}\n\n\n@numba.njit\ndef kernel():\n{body}\n")
    assert function_lengths(tmp_path) == [(MAX_FUNCTION_LINES + 1, "long.py:1 long")]


if __name__ == "__main__":
    top = int(sys.argv[1]) if len(sys.argv) > 1 else 10
    for lines, where in function_lengths()[:top]:
        print(f"{lines:4d}  {where}")
    over = [row for row in function_lengths() if row[0] > MAX_FUNCTION_LINES]
    print(f"{len(over)} plain function(s) over {MAX_FUNCTION_LINES} lines")
    print("longest modules:", ", ".join(f"{where} {lines}" for lines, where in module_lengths()[:3]))

"""The size rules of issue 14 (ARCHITECTURE.md, "Packages"), read off the source with ast:

- no function (method, nested function) under services/ is longer than 60 lines, counted from
  its first decorator or ``def`` to its last line, docstring included;
- each process module's shell is at most 30 lines. The shell is the code that makes the
  module a process rather than a node: ``main()``, the module's functions ``main()`` reaches
  (by name, transitively) and the module-level statements that run on import, apart from the
  docstring, imports, constants, class definitions (the node and its types) and the
  ``if __name__ == "__main__"`` line. ``build_parser`` is left out of the count: it is one
  ``add_argument`` per flag, so its length is the size of the command's interface (its
  --help), not logic; it is still held to the 60-line limit of every function.

Both checks are run on a made-up module too, so that a test shows they catch what they forbid.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SERVICES = ROOT / "services"
PROCESS_MODULES = (
    "world", "vehicle_world", "estimator", "navigator", "logger", "renderer", "mavlink_bridge",
)  # fmt: skip
MAX_FUNCTION_LINES = 60
MAX_SHELL_LINES = 30

Def = ast.FunctionDef | ast.AsyncFunctionDef


def _span(node: ast.stmt) -> int:
    """Lines of a statement, from its first decorator to its last line."""
    decorators: list[ast.expr] = getattr(node, "decorator_list", [])
    first = min([node.lineno] + [d.lineno for d in decorators])
    assert node.end_lineno is not None
    return node.end_lineno - first + 1


def long_functions(source: str, limit: int = MAX_FUNCTION_LINES) -> list[tuple[str, int, int]]:
    """(qualified name, line, length) of every function longer than ``limit`` lines."""
    found: list[tuple[str, int, int]] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = f"{prefix}{child.name}"
                if not isinstance(child, ast.ClassDef) and _span(child) > limit:
                    found.append((name, child.lineno, _span(child)))
                visit(child, name + ".")
            else:
                visit(child, prefix)

    visit(ast.parse(source), "")
    return found


def _is_docstring(node: ast.stmt) -> bool:
    return isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)


def _is_constant(node: ast.stmt) -> bool:
    """``NAME = <literal>`` (or annotated): numbers, strings, tuples of them, None."""
    value = node.value if isinstance(node, (ast.Assign, ast.AnnAssign)) else None
    if value is None:
        return False
    try:
        ast.literal_eval(value)
    except ValueError:
        return False
    return True


def _is_main_guard(node: ast.stmt) -> bool:
    return isinstance(node, ast.If) and "__main__" in ast.unparse(node.test)


def shell_lines(source: str) -> dict[str, int]:
    """The shell of a process module, part by part: name -> lines (module doc)."""
    tree = ast.parse(source)
    functions: dict[str, Def] = {
        n.name: n for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))
    }
    reached: set[str] = set()
    todo = ["main"] if "main" in functions else []
    while todo:
        name = todo.pop()
        if name in reached:
            continue
        reached.add(name)
        for node in ast.walk(functions[name]):
            if isinstance(node, ast.Name) and node.id in functions:
                todo.append(node.id)
    parts = {name: _span(functions[name]) for name in reached - {"build_parser"}}
    for node in tree.body:
        if isinstance(node, (ast.Import, ast.ImportFrom, ast.ClassDef, ast.FunctionDef,
                             ast.AsyncFunctionDef)):  # fmt: skip
            continue
        if _is_docstring(node) or _is_constant(node) or _is_main_guard(node):
            continue
        parts[f"line {node.lineno}"] = _span(node)
    return parts


def _services_files() -> list[Path]:
    return sorted(p for p in SERVICES.rglob("*.py") if "__pycache__" not in p.parts)


def test_no_function_under_services_is_longer_than_60_lines() -> None:
    too_long = [
        f"{path.relative_to(ROOT)}:{line} {name} is {n} lines"
        for path in _services_files()
        for name, line, n in long_functions(path.read_text(encoding="utf-8"))
    ]
    assert not too_long, "split these into helpers (<= 60 lines each):\n" + "\n".join(too_long)


@pytest.mark.parametrize(
    "module",
    PROCESS_MODULES)
def test_process_module_shell_is_at_most_30_lines(module: str) -> None:
    parts = shell_lines((SERVICES / f"{module}.py").read_text(encoding="utf-8"))
    assert "main" in parts, f"services/{module}.py has no main()"
    total = sum(parts.values())
    assert total <= MAX_SHELL_LINES, (
        f"services/{module}.py: the shell is {total} lines ({parts}); move the logic into the "
        f"node (or a module of its package) and keep main() to parsing and handing over"
    )


def test_every_process_module_is_there() -> None:
    for module in PROCESS_MODULES:
        assert (SERVICES / f"{module}.py").is_file(), module


# --- the checks themselves catch what they forbid -------------------------------------------


def _function(name: str, body_lines: int, indent: str = "") -> str:
    body = "".join(f"{indent}    x{i} = {i}\n" for i in range(body_lines))
    return f"{indent}def {name}() -> None:\n{body}"


def test_a_61_line_function_is_caught_and_a_60_line_one_is_not() -> None:
    source = _function("ok", 59) + "\n\nclass C:\n" + _function("too_long", 60, "    ")
    assert long_functions(source) == [("C.too_long", 64, 61)]  # ok is 60 lines
    # nested: the outer one holds the inner one's lines, and each is checked
    nested = "def outer() -> None:\n" + _function("inner", 60, "    ")
    assert [name for name, _, _ in long_functions(nested)] == ["outer", "outer.inner"]


def test_decorators_count_towards_a_function() -> None:
    source = "@staticmethod\n@staticmethod\n" + _function("f", 58)
    assert long_functions(source) == [("f", 3, 61)]


def test_a_fat_shell_is_caught() -> None:
    source = (
        '"""doc"""\nimport os\nRATE_HZ = 20.0\n\n'
        "class Node:\n    def step(self) -> None:\n" + "".join(f"        y{i} = {i}\n"
                                                            for i in range(40))
        + _function("build_parser", 20)
        + _function("helper", 20)
        + "def main() -> int:\n    build_parser()\n    helper()\n    return 0\n"
        + "SESSION = os.environ.get('X')\n"
        + "if __name__ == '__main__':\n    raise SystemExit(main())\n"
    )
    parts = shell_lines(source)
    # main (4) + helper (21) + the statement run on import (1); not the class, the constant,
    # build_parser or the main guard
    assert parts == {"main": 4, "helper": 21, "line 93": 1}
    assert sum(parts.values()) == 26
    fatter = source.replace(_function("helper", 20), _function("helper", 25))
    assert sum(shell_lines(fatter).values()) == 31 > MAX_SHELL_LINES

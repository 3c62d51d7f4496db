"""The package's shape (docs/design.md, "Layers"): command modules stay thin, and every module name
says where it lives.

Both tests read the source with ``ast`` and the file tree only: they import nothing.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "genls_cli"
COMMANDS = PKG / "commands"
MAX_BODY = 40  # lines of a function body in genls_cli/commands/, signature and docstring not counted


def body_lines(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> int:
    """Lines from the first statement after the docstring to the end of the function."""
    body = fn.body
    if (
        body
        and isinstance(body[0], ast.Expr)
        and isinstance(body[0].value, ast.Constant)
        and isinstance(body[0].value.value, str)
    ):
        body = body[1:]
    return body[-1].end_lineno - body[0].lineno + 1 if body else 0


def test_body_lines_counts_from_the_first_statement_after_the_docstring():
    src = 'def f(\n    a: int = 1,\n) -> None:\n    """Doc\n\n    more."""\n    x = 1\n\n    return (\n        x)\n'
    (fn,) = ast.parse(src).body
    assert body_lines(fn) == 4
    (g,) = ast.parse("def g():\n    '''only a docstring'''\n").body
    assert body_lines(g) == 0


def test_command_functions_are_thin():
    offenders = []
    for path in sorted(COMMANDS.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and body_lines(node) > MAX_BODY:
                offenders.append(f"commands/{path.name}:{node.lineno} {node.name}: {body_lines(node)} lines")
    assert not offenders, (
        f"function bodies in genls_cli/commands/ over {MAX_BODY} lines (move the logic into "
        'the library, docs/design.md "Layers"):\n' + "\n".join(offenders)
    )


def _names() -> dict[str, set[str]]:
    """Module name -> the files (and, for packages outside commands/, folders 'x/') bearing it."""
    names: dict[str, set[str]] = defaultdict(set)
    for path in PKG.rglob("*.py"):
        rel = path.relative_to(PKG)
        if "__pycache__" in rel.parts or path.stem in ("__init__", "__main__"):
            continue
        names[path.stem].add(rel.as_posix())
    for init in PKG.rglob("__init__.py"):
        pkg = init.parent.relative_to(PKG)
        if pkg.parts:
            names[pkg.name].add(pkg.as_posix() + "/")
    return names


def test_module_names_are_unique():
    clashes = {}
    for name, where in _names().items():
        modules = {w for w in where if not w.endswith("/")}
        outside_commands = {w for w in modules if not w.startswith("commands/")}
        packages = {w for w in where if w.endswith("/")}
        # a command module may be named like the package it drives (commands/query.py, query/)
        clash = modules if len(modules) > 1 else set()
        if packages and outside_commands:
            clash = clash | outside_commands | packages
        elif len(packages) > 1:
            clash = clash | packages
        if clash:
            clashes[name] = clash
    assert not clashes, f"module names used twice in genls_cli (rename one of each): {clashes}"

"""The package's shape (docs/design.md, "Layers"): command modules stay thin, every module name
says where it lives, and imports run one way (no loop between folders, no cycle inside one).

The tests read the source with ``ast`` and the file tree only: they import nothing.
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


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Module -> the genls_cli modules it imports, at module level or inside a function (an
    ``import`` in a function is a dependency all the same; only its timing differs). ``from
    genls_cli.x import y`` is the module ``x.y`` when that is a module, else ``x``."""
    modules = {_module_name(p): p for p in PKG.rglob("*.py") if "__pycache__" not in p.parts}

    def known(name: str) -> str:
        while name not in modules:
            name = name.rpartition(".")[0]
        return name

    graph: dict[str, set[str]] = {m: set() for m in modules}
    for mod, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [f"{node.module}.{a.name}" for a in node.names]
            else:
                continue
            graph[mod] |= {known(n) for n in names if n.split(".")[0] == "genls_cli"} - {mod}
    return graph


def folder(module: str) -> str:
    """genls_cli.query.cache -> 'query'; a module at the package root is a folder of its own."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while not comp or comp[-1] != v:
                comp.append(stack.pop())
            if len(comp) > 1:
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_cycles_finds_loops_and_only_loops():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set(), "c": {"b"}}) == []


def test_the_import_graph_sees_function_level_imports():
    graph = import_graph()
    assert "genls_cli.fitting.rgb_run" in graph["genls_cli.commands.fit_rgb"]  # imported inside fit_rgb()
    assert "genls_cli.query.map_filters" in graph["genls_cli.evaluation.lerf"]


def test_no_import_loop_between_folders():
    graph = import_graph()
    folders: dict[str, set[str]] = defaultdict(set)
    for mod, deps in graph.items():
        folders[folder(mod)] |= {folder(d) for d in deps} - {folder(mod), "genls_cli"}
    loops = cycles(folders)
    why = [
        f"{a} -> {b}"
        for loop in loops
        for a in graph
        for b in graph[a]
        if folder(a) in loop and folder(b) in loop and folder(a) != folder(b)
    ]
    assert not loops, (
        f"folders that import each other (move the shared part into a layer both import): {loops}\n"
        + "\n".join(sorted(why))
    )


def test_no_import_cycle_inside_a_folder():
    graph = import_graph()
    inside = {m: {d for d in deps if folder(d) == folder(m)} for m, deps in graph.items()}
    assert not cycles(inside), f"modules of one folder that import each other: {cycles(inside)}"

"""docs/design.md names only what exists: every module, ``module.symbol``, ``Class.member`` and
repository path it writes in backticks resolves in this tree.

Modules of genls_cli are read with ``ast`` (nothing of the package is imported; its module names
are unique, tests/test_architecture.py, so ``selection.plan_levels`` names one module); other
modules (``numpy.lib.format``, ``os.utime``) are imported; a dotted name that is neither (a
tensor or metadata key, a file name) is data, not code. Paths are checked when their first
part is a folder of the repository or of genls_cli; data layouts (``label/<scene>/...``,
``sparse/``) are not paths of this tree, and a bare file name counts only when genls_cli has it
(``gaussian_model.py`` is LangSplatV2's).
"""

from __future__ import annotations

import ast
import importlib
import re
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "genls_cli"
DOC = ROOT / "docs" / "design.md"
DOTTED = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)+$")
PLACEHOLDER = re.compile(r"[<>*~$…{}]")


@cache
def modules() -> dict[str, Path]:
    """Module or package name -> its file (a package's __init__.py), for every module of genls_cli."""
    out = {"genls_cli": PKG / "__init__.py"}
    for path in PKG.rglob("*.py"):
        if "__pycache__" not in path.parts and path.stem != "__main__":
            out.setdefault(path.parent.name if path.stem == "__init__" else path.stem, path)
    return out


def _defined(body: list[ast.stmt]) -> set[str]:
    """Names a module or class body binds (defs, classes, assignments, imports, also under if/try)."""
    names: set[str] = set()
    for node in body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, ast.Assign):
            names |= {n.id for t in node.targets for n in ast.walk(t) if isinstance(n, ast.Name)}
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            names.add(node.target.id)
        elif isinstance(node, (ast.Import, ast.ImportFrom)):
            names |= {(a.asname or a.name).split(".")[0] for a in node.names}
        elif isinstance(node, (ast.If, ast.Try, ast.With)):
            inner = [*node.body, *getattr(node, "orelse", []), *getattr(node, "finalbody", [])]
            names |= _defined(inner + [s for h in getattr(node, "handlers", []) for s in h.body])
    return names


@cache
def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(encoding="utf-8"))


def _classes() -> dict[str, list[ast.ClassDef]]:
    out: dict[str, list[ast.ClassDef]] = {}
    for path in set(modules().values()):
        for node in ast.walk(_tree(path)):
            if isinstance(node, ast.ClassDef):
                out.setdefault(node.name, []).append(node)
    return out


def _in_module(path: Path, rest: list[str]) -> bool:
    """Whether ``rest`` (symbol, then members or submodules) exists in the module at ``path``."""
    if not rest:
        return True
    if path.name == "__init__.py":
        sub = path.parent / rest[0]
        for candidate in (sub.with_suffix(".py"), sub / "__init__.py"):
            if candidate.is_file():
                return _in_module(candidate, rest[1:])
    tree = _tree(path)
    if rest[0] not in _defined(tree.body):
        return False
    if len(rest) == 1:
        return True
    cls = next((n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == rest[0]), None)
    return cls is not None and len(rest) == 2 and rest[1] in _defined(cls.body)


def resolves(name: str) -> bool | None:
    """Whether a dotted name the doc writes exists (see the module docstring); None for one that
    names no module of genls_cli, no class of it and no importable module (a tensor or metadata
    key such as ``stats.mean``, a file name such as ``AE.safetensors``)."""
    first, *rest = name.split(".")
    if first == "genls_cli" and rest and rest[0] in modules():
        first, *rest = rest
    if first in modules():
        return _in_module(modules()[first], rest)
    if first[0].isupper():  # Class.member of a genls_cli class
        classes = _classes().get(first)
        return any(len(rest) == 1 and rest[0] in _defined(c.body) for c in classes) if classes else None
    try:
        obj = importlib.import_module(first)
    except ImportError:
        return None
    for part in rest:
        if not hasattr(obj, part):
            try:
                obj = importlib.import_module(f"{obj.__name__}.{part}")
                continue
            except (ImportError, AttributeError):
                return False
        obj = getattr(obj, part)
    return True


def path_exists(text: str) -> bool | None:
    """True or False for a path of this tree, None for one that is not (a data layout, a pattern)."""
    if PLACEHOLDER.search(text) or text.startswith("."):
        return None
    rel = text.rstrip("/")
    if "/" not in rel:  # a bare file name: genls_cli's (unique, like its modules), else another project's
        return True if rel.endswith((".py", ".h", ".cpp", ".cu")) and any(PKG.rglob(rel)) else None
    top = rel.split("/")[0]
    if (ROOT / top).exists():
        return (ROOT / rel).exists()
    if (PKG / top).is_dir():
        return (PKG / rel).exists()
    return None


def named_in_doc() -> list[str]:
    spans = re.findall(r"`([^`\n]+)`", DOC.read_text(encoding="utf-8"))
    return [word.strip(",;:()") for span in spans for word in span.split()]


def test_every_name_in_the_design_doc_exists():
    missing, checked = [], 0
    for word in named_in_doc():
        if "/" in word or word.endswith((".py", ".h")):
            ok = path_exists(word)
        elif DOTTED.match(word):
            ok = resolves(word)
        else:
            continue
        if ok is not None:
            checked += 1
            if not ok:
                missing.append(word)
    assert not missing, f"docs/design.md names what does not exist (rename or rewrite): {sorted(set(missing))}"
    assert checked > 50, checked  # the doc names about 90; far fewer means the extraction broke


def test_the_resolver_refuses_what_does_not_exist():
    assert resolves("genls_cli.output_guard.check_outputs") and resolves("selection.plan_levels")
    assert resolves("Gaussians.keep") and resolves("numpy.lib.format") and resolves("ops.check_inputs")
    assert not resolves("genls_cli.outputs.check_outputs")  # the name the doc had before output_guard.py
    assert not resolves("query.field.no_such_function") and not resolves("Gaussians.no_such_member")
    assert not resolves("numpy.no_such_function") and not resolves("os.no_such_call")
    assert resolves("stats.mean") is None and resolves("AE.safetensors") is None  # data, not code
    assert path_exists("formats/images.py") and path_exists("tests/test_architecture.py")
    assert path_exists("formats/no_such.py") is False and path_exists("output_guard.py")
    assert path_exists("gaussian_model.py") is None  # a file of another project, named bare
    assert path_exists("label/<scene>/frame_XXXXX.json") is None and path_exists("sparse/") is None


def test_formats_images_is_the_one_png_writer():
    """The doc's claim that `formats/images.py` writes every PNG: no other module encodes or saves
    an image itself (cv2.imwrite / cv2.imencode, matplotlib's savefig, PIL's save)."""
    writers = re.compile(r"\bimwrite\(|\bimencode\(|\.savefig\(|\bImage\.fromarray\(.*\)\.save\(")
    offenders = [
        f"{path.relative_to(ROOT)}:{i}"
        for path in sorted(PKG.rglob("*.py"))
        if path != PKG / "formats" / "images.py"
        for i, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1)
        if writers.search(line)
    ]
    assert not offenders, f"write PNGs through genls_cli/formats/images.py (write_png, figure_pixels): {offenders}"

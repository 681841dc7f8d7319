"""What a stage's results depend on besides its inputs: its code and its libraries.

``code_digest(module)`` hashes the code of a stage module and of every ``focal_prep`` module
it imports, transitively (found by reading the import statements, not by importing; imports
under ``if TYPE_CHECKING:`` do not count): editing ``math/coverage.py`` changes the
fingerprints of the stages that use it, editing ``cli.py`` changes none. What is hashed is the
module's token stream without comments and docstrings, so a reworded comment changes nothing.
``library_versions(names)`` gives the installed versions of the libraries a stage and its
backend declare, so that a new OpenCV or torch never silently reuses results computed with
the old one.
"""

from __future__ import annotations

import ast
import hashlib
import io
import tokenize
from functools import lru_cache
from importlib import metadata
from pathlib import Path

PACKAGE = "focal_prep"
ROOT = Path(__file__).resolve().parents[1]  # the focal_prep package folder
# orchestration, not computation: how units are scheduled never changes what they compute
# (a change of a unit's record format bumps the stage's ``version``)
# (config defaults enter fingerprints as resolved parameters; errors and the CLI say things)
# (the component registries' plumbing, like the config, only says which backend runs)
NOT_CODE = (f"{PACKAGE}.engine", PACKAGE, f"{PACKAGE}.config", f"{PACKAGE}.components", f"{PACKAGE}.errors", f"{PACKAGE}.cli")


def _module_file(name: str) -> Path | None:
    rel = Path(*name.split(".")[1:])
    for cand in (ROOT / rel / "__init__.py", (ROOT / rel).with_suffix(".py")):
        if cand.is_file():
            return cand
    return None


def _is_type_checking(test: ast.expr) -> bool:
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _runtime_nodes(tree: ast.AST):
    """Every node, except the bodies of ``if TYPE_CHECKING:`` (imports for annotations only)."""
    todo = [tree]
    while todo:
        node = todo.pop()
        yield node
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _is_type_checking(child.test):
                todo.extend(child.orelse)
                continue
            todo.append(child)


def _imports(name: str, path: Path) -> set[str]:
    tree = ast.parse(path.read_bytes(), filename=str(path))
    is_pkg = path.name == "__init__.py"
    base = name.split(".") if is_pkg else name.split(".")[:-1]
    out: set[str] = set()
    for node in _runtime_nodes(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == PACKAGE}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parent = base[: len(base) - (node.level - 1)] if node.level > 1 else base
                mod = ".".join(parent + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.split(".")[0] != PACKAGE:
                continue
            out.add(mod)
            out |= {f"{mod}.{a.name}" for a in node.names}  # `from .x import y` may import module x.y
    return out


@lru_cache(maxsize=None)
def module_closure(name: str) -> tuple[str, ...]:
    """Every focal_prep module ``name`` imports, transitively (itself and parent packages included)."""
    seen: set[str] = set()
    todo = [name]
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        path = _module_file(m)
        if path is None or m in NOT_CODE or m.startswith(f"{PACKAGE}.engine."):
            continue
        seen.add(m)
        parts = m.split(".")
        todo += [".".join(parts[:i]) for i in range(1, len(parts))]  # importing a.b.c runs a and a.b
        todo += sorted(_imports(m, path))
    return tuple(sorted(seen))


def _docstring_starts(tree: ast.AST) -> set[tuple[int, int]]:
    """(line, column) of every docstring: the first statement of a module, class or function
    when it is a plain string."""
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
                out.add((first.lineno, first.col_offset))
    return out


def normalized_code(source: bytes) -> bytes:
    """The module's tokens without comments, blank lines and docstrings: what runs. Two
    sources that differ only in comments, docstrings or blank lines give the same bytes."""
    docs = _docstring_starts(ast.parse(source))
    out = []
    skip = {tokenize.COMMENT, tokenize.NL, tokenize.ENCODING, tokenize.ENDMARKER}
    after_doc = False
    for tok in tokenize.tokenize(io.BytesIO(source).readline):
        if tok.type in skip:
            continue
        if tok.type == tokenize.STRING and tok.start in docs:
            after_doc = True  # and the end of its statement
            continue
        if after_doc and tok.type == tokenize.NEWLINE:
            after_doc = False
            continue
        after_doc = False
        out.append(f"{tok.type}:{tok.string}")
    return "\n".join(out).encode()


@lru_cache(maxsize=None)
def _module_code_digest(path: Path) -> bytes:
    return hashlib.sha256(normalized_code(path.read_bytes())).digest()


@lru_cache(maxsize=None)
def code_digest(modules: tuple[str, ...]) -> str:
    """SHA-256 of the code of ``modules`` and everything they import from focal_prep."""
    h = hashlib.sha256()
    for m in sorted(set().union(*(module_closure(x) for x in modules))):
        h.update(m.encode() + b"\0" + _module_code_digest(_module_file(m)) + b"\0")  # type: ignore[arg-type]
    return h.hexdigest()


@lru_cache(maxsize=None)
def library_versions(names: tuple[str, ...]) -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for n in names:
        if n == "cv2":  # opencv-python and -headless can both be installed: the one imported counts
            try:
                import cv2

                out[n] = cv2.__version__
            except ImportError:
                out[n] = None
            continue
        try:
            out[n] = metadata.version(n)
        except metadata.PackageNotFoundError:
            out[n] = None
    return out

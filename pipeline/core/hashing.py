"""Content hashes of files, directories, source code and library versions."""

from __future__ import annotations

import ast
import hashlib
import importlib
import importlib.metadata
import importlib.util
from functools import cache
from pathlib import Path

CHUNK = 1 << 20


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(CHUNK):
            h.update(block)
    return h.hexdigest()


# sha256 of each source file as this process first read it (see snapshot_sources).
_SEEN_SOURCES: dict[str, str] = {}


def source_hash(path: Path) -> str:
    """sha256 of a source file as this process first saw it (a key describes the code the process loaded)."""
    key = str(Path(path).resolve())
    if key not in _SEEN_SOURCES:
        _SEEN_SOURCES[key] = sha256_file(Path(path))
    return _SEEN_SOURCES[key]


def snapshot_sources(packages: tuple[str, ...]) -> None:
    """Record the hash of every source file of ``packages`` now, before the stages import them lazily.

    Stage functions import their helpers when they first run, which can be long after the process started
    (a worker of a sweep lives for hours). The cache key of a stage uses these first-seen hashes, so it
    describes the code the process loaded; :func:`changed_since` then catches any file edited since, whether
    it was imported before or after the edit. Without the snapshot, a module imported before an edit ran under
    a key hashed after it (an artefact cached under the key of code that did not run).

    Args:
        packages: top-level package names (``pipeline`` and plugin packages); unknown ones are skipped.
    """
    for name in packages:
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError):
            continue
        if spec is None or spec.origin is None or not spec.submodule_search_locations:
            if spec is not None and spec.origin and spec.origin.endswith(".py"):
                source_hash(Path(spec.origin))
            continue
        for loc in spec.submodule_search_locations:
            for f in sorted(Path(loc).rglob("*.py")):
                source_hash(f)


def tree_files(root: Path, exclude: tuple[str, ...] = ()) -> dict[str, dict[str, int | str]]:
    """``{relative posix path: {"sha256", "bytes"}}`` for every regular file under ``root``."""
    out: dict[str, dict[str, int | str]] = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if p.is_file() and rel not in exclude:
            out[rel] = {"sha256": sha256_file(p), "bytes": p.stat().st_size}
    return out


def digest_of_files(files: dict[str, dict[str, int | str]]) -> str:
    """One digest for a set of files (names and contents)."""
    h = hashlib.sha256()
    for rel in sorted(files):
        h.update(rel.encode())
        h.update(b"\0")
        h.update(str(files[rel]["sha256"]).encode())
        h.update(b"\n")
    return h.hexdigest()


# The runner itself: how artefacts are produced and cached, not what they contain.
CLOSURE_EXCLUDE = ("pipeline.core", "pipeline.cli", "pipeline.__main__")
# ... except what the runner executes around every stage and that changes results: the thread state it settles
# before each stage (numba's OpenMP layer resets torch's thread count, which changes float reduction order).
CLOSURE_ALWAYS = ("pipeline.core.threads",)


@cache
def _module_file(name: str) -> tuple[Path, bool] | None:
    """``(source file, is package)`` of an importable module with Python source, else None."""
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):  # a parent is not a package, or the name is not a module
        return None
    if spec is None or spec.origin is None or not spec.origin.endswith(".py"):
        return None
    origin = Path(spec.origin)
    return origin, origin.name == "__init__.py"


def _is_type_checking(test: ast.expr) -> bool:
    """``TYPE_CHECKING`` or ``typing.TYPE_CHECKING`` (the guard of imports only a type checker runs)."""
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


class _DropTypeChecking(ast.NodeTransformer):
    """Remove ``if TYPE_CHECKING:`` bodies (keeping any ``else``): their imports never run."""

    def visit_If(self, node: ast.If) -> ast.AST | list[ast.stmt]:
        self.generic_visit(node)
        return node.orelse if _is_type_checking(node.test) else node


@cache
def _parse(path: Path) -> ast.Module:
    """The module's AST without its ``if TYPE_CHECKING:`` blocks."""
    tree = _DropTypeChecking().visit(ast.parse(path.read_bytes(), filename=str(path)))
    assert isinstance(tree, ast.Module)
    return tree


def _absolute(node: ast.ImportFrom, package: str) -> str:
    if not node.level:
        return node.module or ""
    parts = package.split(".")
    parts = parts[: len(parts) - (node.level - 1)]
    return ".".join(parts + ([node.module] if node.module else []))


def _names_in(nodes: list[ast.AST]) -> set[str]:
    return {n.id for node in nodes for n in ast.walk(node) if isinstance(n, ast.Name)}


def _import_bindings(node: ast.Import | ast.ImportFrom, package: str) -> list[tuple[str, str, frozenset[str] | None]]:
    """``(bound name, module, names or None)`` per alias of an import statement."""
    if isinstance(node, ast.Import):
        return [(a.asname or a.name.split(".")[0], a.name, None) for a in node.names]
    base = _absolute(node, package)
    return [(a.asname or a.name, base, None if a.name == "*" else frozenset([a.name])) for a in node.names]


@cache
def _used_imports(path: Path, module: str, is_package: bool,
                  names: frozenset[str] | None) -> tuple[tuple[str, frozenset[str] | None], ...]:
    """``(module, names or None)`` for the imports a user of ``names`` from ``module`` can execute.

    ``names`` None (the whole module is used): every import, inside functions too. Otherwise the used code is the
    top-level functions and classes in ``names`` plus the top-level definitions they mention, transitively, and
    the statements that run on import; an import counts when that code mentions the name it binds, or when it
    sits inside a used definition. A name that is not a top-level function or class (a constant, a re-export)
    makes the whole module count.
    """
    package = module if is_package else module.rpartition(".")[0]
    tree = _parse(path)
    defs = {n.name: n for n in tree.body if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))}
    if names is None or any(n not in defs for n in names):
        return tuple((mod, used) for node in ast.walk(tree) if isinstance(node, (ast.Import, ast.ImportFrom))
                     for _, mod, used in _import_bindings(node, package))
    todo, used_defs = list(names), set()
    while todo:
        name = todo.pop()
        if name not in used_defs:
            used_defs.add(name)
            todo.extend(n for n in _names_in([defs[name]]) if n in defs and n not in used_defs)
    refs = _names_in([defs[n] for n in used_defs])
    top_imports: list[ast.Import | ast.ImportFrom] = []
    for node in tree.body:
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            top_imports.append(node)
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            if node.name not in used_defs:
                refs |= _names_in(list(node.decorator_list))
        elif isinstance(node, ast.ClassDef):
            if node.name not in used_defs:
                refs |= _names_in([*node.decorator_list, *node.bases, *node.keywords])
        else:  # if/try blocks, assignments, calls: run on import
            top_imports.extend(n for n in ast.walk(node) if isinstance(n, (ast.Import, ast.ImportFrom)))
            refs |= _names_in([node])
    out = [(mod, used) for node in top_imports for bound, mod, used in _import_bindings(node, package)
           if bound in refs]
    out += [(mod, used) for name in sorted(used_defs) for node in ast.walk(defs[name])
            if isinstance(node, (ast.Import, ast.ImportFrom)) for _, mod, used in _import_bindings(node, package)]
    return tuple(out)


@cache
def code_closure(roots: tuple[str, ...]) -> dict[str, str]:
    """Source hashes of ``roots`` and of the modules they use, transitively, within their own top-level packages
    and ``pipeline``: a stage's key changes when any helper it can execute changes.

    A root counts whole (a package: all of its modules). A module reached through ``from m import f`` counts
    with what runs on import plus the imports inside ``f`` and the top-level definitions ``f`` mentions; each
    module counted contributes the hash of its whole file. Imports under ``if TYPE_CHECKING:`` never run and do not
    count. Dynamic imports are not seen: declare such modules
    in the stage's ``code`` (or ``code_for``). The runner (:data:`CLOSURE_EXCLUDE`) is left out: it decides how
    artefacts are stored, not what they contain; but :data:`CLOSURE_ALWAYS`, which it runs around every stage
    and which changes results, is in every closure of ``pipeline`` code.

    Args:
        roots: dotted module or package names (a stage's own module and its declared ``code``).

    Returns:
        ``{module name: sha256 of its source}``, sorted by name.

    Raises:
        ModuleNotFoundError: a root is not importable.
    """
    tops = {"pipeline"} | {r.split(".")[0] for r in roots}
    todo: list[tuple[str, frozenset[str] | None]] = []
    for root in roots:
        found = _module_file(root)
        if found is None:
            raise ModuleNotFoundError(root)
        origin, is_package = found
        todo.append((root, None))
        if is_package:
            for p in sorted(origin.parent.rglob("*.py")):
                rel = p.relative_to(origin.parent).with_suffix("").parts
                rel = rel[:-1] if rel[-1] == "__init__" else rel
                todo.append((".".join((root, *rel)), None))
    hashes: dict[str, str] = {}
    for name in CLOSURE_ALWAYS if "pipeline" in {r.split(".")[0] for r in roots} else ():
        found = _module_file(name)
        if found is not None:
            hashes[name] = source_hash(found[0])
    demanded: dict[str, frozenset[str] | None] = {}
    while todo:
        name, names = todo.pop()
        if name.split(".")[0] not in tops or any(name == ex or name.startswith(ex + ".") for ex in CLOSURE_EXCLUDE):
            continue
        found = _module_file(name)
        if found is None:
            continue
        origin, is_package = found
        if name in demanded:
            old = demanded[name]
            if old is None or (names is not None and names <= old):
                continue
            names = None if names is None else names | old
        demanded[name] = names
        hashes[name] = source_hash(origin)
        parts = name.split(".")
        todo.extend((".".join(parts[:i]), frozenset()) for i in range(1, len(parts)))  # their __init__ runs first
        for mod, used in _used_imports(origin, name, is_package, names):
            subs = frozenset() if used is None else frozenset(n for n in used if _module_file(f"{mod}.{n}"))
            todo.extend((f"{mod}.{n}", None) for n in subs)
            todo.append((mod, None if used is None else used - subs))
    return dict(sorted(hashes.items()))


def changed_since(code: dict[str, str]) -> list[str]:
    """The source files of ``code`` (a :func:`code_closure` result) whose contents differ from it now.

    A key describes the sources as the process first saw them (:func:`snapshot_sources`, at start-up). A
    file edited after that may have been imported before the edit or be imported (lazily, inside a stage
    function) after it; either way the key may not describe what ran, so the runner checks this after each
    stage and refuses to cache such an artefact.

    Returns:
        The paths (as strings) of the modules whose file changed or vanished, sorted.
    """
    out = []
    for name, digest in code.items():
        found = _module_file(name)
        if found is None or not found[0].is_file() or sha256_file(found[0]) != digest:
            out.append(str(found[0]) if found else name)
    return sorted(out)


# Distributions that provide the same import under different names.
_ALIASES = {"open3d": ("open3d", "open3d-cpu")}


@cache
def library_version(name: str) -> str:
    """Installed version of a distribution (``"absent"`` when not installed)."""
    for dist in _ALIASES.get(name, (name,)):
        try:
            return importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
    return "absent"

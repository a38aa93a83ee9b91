"""Content hashes of files, directories, source code and library versions."""

from __future__ import annotations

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


@cache
def source_hash(module: str) -> str:
    """Hash of the Python source of a module, or of every ``.py`` file of a package (recursively)."""
    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        raise ModuleNotFoundError(module)
    origin = Path(spec.origin)
    files = sorted(origin.parent.rglob("*.py")) if origin.name == "__init__.py" else [origin]
    h = hashlib.sha256()
    for p in files:
        h.update(p.relative_to(origin.parent).as_posix().encode())
        h.update(b"\0")
        h.update(p.read_bytes())
    return h.hexdigest()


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

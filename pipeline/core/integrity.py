"""Verify-on-read: a published artefact's files against its manifest.

Every file of a published entry (``objects/<k>/<key>/``) is listed in its ``manifest.json`` with its size and
sha256. Checking means hashing, so a memo keeps it cheap: ``verified/<key>.json`` records the size and mtime of
each file when it last hashed correctly (written at publication and by every full check). A file whose size and
mtime match the memo passes without being read; any other file is hashed (and the memo refreshed when it
matches). ``full=True`` (``pipeline verify``, ``pipeline run --verify``) hashes everything regardless.

A change that keeps size and mtime (bit rot under the file system) is not caught here: the MCAP reader's chunk,
summary and data-section CRCs catch it when the file is read, and ``pipeline verify`` hashes everything.
"""

from __future__ import annotations

import json
import os
import secrets
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pipeline.core.hashing import sha256_file

MANIFEST = "manifest.json"
MEMO_DIR = "verified"


def _memo_path(obj_dir: Path) -> Path | None:
    """``<root>/verified/<key>.json`` for ``<root>/objects/<k>/<key>``, or None outside that layout."""
    if obj_dir.parent.parent.name != "objects":
        return None
    return obj_dir.parent.parent.parent / MEMO_DIR / f"{obj_dir.name}.json"


def _stat(p: Path) -> tuple[int, int] | None:
    try:
        st = p.stat()
    except OSError:
        return None
    return int(st.st_size), int(st.st_mtime_ns)


def _read_memo(path: Path | None) -> dict[str, list[int]]:
    if path is None or not path.is_file():
        return {}
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return doc if isinstance(doc, dict) else {}


def _write_memo(path: Path | None, memo: Mapping[str, tuple[int, int] | list[int]]) -> None:
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}")
    tmp.write_text(json.dumps({k: list(v) for k, v in sorted(memo.items())}))
    os.replace(tmp, path)


def forget(obj_dir: Path) -> None:
    """Drop the memo of an entry (it was removed or quarantined)."""
    p = _memo_path(obj_dir)
    if p is not None:
        p.unlink(missing_ok=True)


def remember(obj_dir: Path, files: Mapping[str, Any]) -> None:
    """Record the current size and mtime of ``files`` (just hashed, e.g. at publication) as verified."""
    memo = {rel: s for rel in files if (s := _stat(obj_dir / rel)) is not None}
    _write_memo(_memo_path(obj_dir), memo)


def check_files(obj_dir: Path, files: Mapping[str, Any], full: bool = False) -> str | None:
    """The first problem of an entry's files against their manifest records, or None when they verify.

    Args:
        obj_dir: the entry's folder.
        files: the manifest's ``files`` (``{relative path: {"sha256", "bytes"}}``).
        full: hash every file, ignoring the memo.

    Returns:
        e.g. ``"explore.mcap does not match its manifest (sha256)"``.
    """
    memo_path = _memo_path(obj_dir)
    memo = {} if full else _read_memo(memo_path)
    changed = False
    for rel in sorted(files):
        rec = files[rel]
        p = obj_dir / rel
        st = _stat(p)
        if st is None:
            return f"{rel} is missing"
        if st[0] != int(rec["bytes"]):
            return f"{rel} does not match its manifest (size {st[0]} B, manifest {rec['bytes']} B)"
        if not full and list(st) == memo.get(rel):
            continue
        if sha256_file(p) != rec["sha256"]:
            return f"{rel} does not match its manifest (sha256)"
        memo[rel] = list(st)
        changed = True
    if changed:
        try:
            _write_memo(memo_path, memo)
        except OSError:
            pass  # a read-only cache still verifies; it only hashes again next time
    return None


def manifest_of(path: Path) -> dict[str, Any] | None:
    """The manifest of the published entry holding ``path`` (None when the file is not in one)."""
    mf = path.parent / MANIFEST
    if not mf.is_file():
        return None
    try:
        doc = json.loads(mf.read_text())
    except (OSError, ValueError):
        return {"files": {}}
    return doc if isinstance(doc, dict) else {"files": {}}


def check_path(path: Path, full: bool = False) -> str | None:
    """Verify the published entry a file sits in (all its files: the MCAP and its sidecars); None when it
    verifies or the file is not in an entry."""
    man = manifest_of(path)
    if man is None:
        return None
    files = man.get("files")
    if not isinstance(files, dict) or path.name not in files:
        return f"{path.name}: its entry's manifest is unreadable or does not list it"
    return check_files(path.parent, files, full=full)

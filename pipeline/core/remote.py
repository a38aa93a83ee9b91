"""Push and pull cached artefacts to and from a folder (a cache remote, in DVC's manner).

A remote folder has the cache's own layout for what it holds::

    objects/<key[:2]>/<key>/      an artefact's files and its manifest.json, as in the cache
    recipes/<rk[:2]>/<rk>         the key each recipe key made (see :func:`pipeline.core.runner.recipe_key`)
    index.csv                     one line per artefact: stage, key, recipe key, commit, bytes, config

``pipeline push TARGET DIR --stage evaluate`` copies the cached artefacts of a target's graph there (e.g. each
finished cell of a sweep, committed with the repository under ``datasets/results/``); ``pipeline pull DIR`` brings
them into another machine's cache. A pulled artefact is found by its recipe key, so the runner uses it without
computing anything upstream of it: a sweep resumed on a fresh machine at the same code runs only the cells
that are not in the folder. Every pulled file is hashed against its manifest first; one bad entry fails the
pull (one line naming the file) before anything is imported.
"""

from __future__ import annotations

import csv
import json
import os
import secrets
import shutil
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.core import integrity
from pipeline.core.cache import MANIFEST, Cache, write_recipe_record
from pipeline.core.runner import PlanItem
from pipeline.errors import InputError

INDEX = "index.csv"
INDEX_FIELDS = ("stage", "key", "recipe", "commit", "dirty", "bytes", "config")


@dataclass(frozen=True)
class Entry:
    """One artefact in a remote folder."""

    stage: str
    key: str
    recipe: str
    commit: str
    bytes: int

    def line(self) -> str:
        return f"{self.stage:10s} {self.key[:12]}  {self.bytes / 1e6:8.2f} MB  commit {self.commit[:12]}"


def _copy_tree(src: Path, dst: Path) -> None:
    """Copy a folder to ``dst`` through a temporary sibling and one rename (``dst`` appears whole or not at all)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.parent / f".{dst.name}.{os.getpid()}.{secrets.token_hex(4)}"
    try:
        shutil.copytree(src, tmp, ignore=shutil.ignore_patterns(".*"))
        os.rename(tmp, dst)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def read_index(root: Path) -> dict[str, dict[str, str]]:
    """``index.csv`` of a remote folder by key (empty when there is none)."""
    p = root / INDEX
    if not p.is_file():
        return {}
    with open(p, newline="") as f:
        return {row["key"]: row for row in csv.DictReader(f)}


def _write_index(root: Path, rows: dict[str, dict[str, str]]) -> None:
    tmp = root / f".{INDEX}.{os.getpid()}"
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=INDEX_FIELDS)
        w.writeheader()
        for key in sorted(rows, key=lambda k: (rows[k]["stage"], rows[k]["config"], k)):
            w.writerow({k: rows[key].get(k, "") for k in INDEX_FIELDS})
    os.replace(tmp, root / INDEX)


def push(cache: Cache, plan: Iterable[PlanItem], dest: Path, stages: set[str] | None = None) -> list[Entry]:
    """Copy the cached artefacts of a plan (all stages, or those named) into ``dest``.

    Args:
        plan: a plan of the target's whole graph (``Runner(..., skip_upstream=False).plan``); a node is found by its
            recipe key first, else by the plan's key.

    Artefacts already there are left alone. Nodes that are not cached are skipped (push after an interrupted
    sweep copies the cells that finished).

    Returns:
        The entries pushed or already present, in plan order.

    Raises:
        InputError: a cached entry does not match its manifest (named); nothing of it is copied.
    """
    from pipeline.core.runner import recipe_key

    dest.mkdir(parents=True, exist_ok=True)
    index = read_index(dest)
    out: list[Entry] = []
    memo: dict[int, str] = {}
    for item in plan:
        if stages is not None and item.node.name not in stages:
            continue
        key = cache.lookup_recipe(recipe_key(item.node, memo)) or item.key  # pulled: known by its recipe only
        if key is None:
            continue
        art, why = cache.lookup_verified(key, full=True)
        if why is not None:
            raise InputError(why)
        if art is None:
            continue  # not computed (yet)
        recipe = recipe_key(item.node, memo)
        target = dest / "objects" / art.key[:2] / art.key
        if not (target / MANIFEST).is_file():
            _copy_tree(art.dir, target)
        write_recipe_record(dest, recipe, art.key)
        git = art.manifest.get("git") or {}
        entry = Entry(art.stage, art.key, recipe, str(git.get("commit", "unknown")), int(art.manifest.get("bytes", 0)))
        index[art.key] = {"stage": entry.stage, "key": entry.key, "recipe": recipe, "commit": entry.commit,
                          "dirty": str(bool(git.get("dirty", False))).lower(), "bytes": str(entry.bytes),
                          "config": json.dumps(art.manifest.get("components", {}).get("config", {}),
                                               sort_keys=True)}
        out.append(entry)
    _write_index(dest, index)
    return out


def pull(cache: Cache, src: Path) -> tuple[list[Entry], int]:
    """Import every artefact of the folder ``src`` into the cache, with its recipe keys.

    Returns:
        (the entries, how many of them were new to the cache).

    Raises:
        InputError: ``src`` is not a remote folder, or an entry's manifest or files are damaged (the first one
            found is named; nothing is imported).
    """
    if not (src / "objects").is_dir():
        raise InputError(f"{src}: not a pipeline remote (no objects/ folder)")
    entries: list[tuple[Path, dict[str, Any]]] = []
    for mf in sorted((src / "objects").glob(f"*/*/{MANIFEST}")):
        try:
            manifest = json.loads(mf.read_text())
            files = manifest["files"]
            if manifest["key"] != mf.parent.name:
                raise KeyError("key")
        except (OSError, ValueError, KeyError, TypeError):
            raise InputError(f"{mf}: unreadable or incomplete manifest") from None
        why = integrity.check_files(mf.parent, files, full=True)
        if why is not None:
            raise InputError(f"{mf.parent}: {why}")
        entries.append((mf.parent, manifest))
    recipes: dict[str, str] = {}
    for p in sorted((src / "recipes").glob("*/*")) if (src / "recipes").is_dir() else []:
        if p.name.startswith("."):
            continue
        key = p.read_text().strip()
        if len(key) != 64:
            raise InputError(f"{p}: not a recipe record (expected one 64-hex key)")
        recipes[p.name] = key
    out: list[Entry] = []
    new = 0
    for d, manifest in entries:
        key = str(manifest["key"])
        if cache.lookup(key) is None:
            staging = cache.new_staging(key)
            try:
                shutil.rmtree(staging)
                shutil.copytree(d, staging, ignore=shutil.ignore_patterns(".*"))
                os.remove(staging / MANIFEST)
                cache.publish(staging, key, dict(manifest))
            except BaseException:
                cache.discard(staging)
                raise
            new += 1
        git = manifest.get("git") or {}
        out.append(Entry(str(manifest["stage"]), key, str(manifest.get("recipe", "")),
                         str(git.get("commit", "unknown")) if isinstance(git, dict) else "unknown",
                         int(manifest.get("bytes", 0))))
    for recipe, key in recipes.items():
        if cache.lookup(key) is not None:
            cache.write_recipe(recipe, key)
    return out, new

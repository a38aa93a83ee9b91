"""Content-addressed artefact cache with atomic publication and per-key locks.

Layout under the cache root (default ``.pipeline/``, or ``--cache DIR`` / ``GSPLATVNM_CACHE``)::

    objects/<key[:2]>/<key>/      one published artefact: its files + manifest.json (written last)
    staging/<key>.<pid>.<rand>/   work in progress; never read; removed on failure, swept by ``gc``
    locks/<key>.lock              per-key file lock (a concurrent run of the same stage waits)
    refs/<stage>.json             key components of the latest run of each stage (for ``--dry-run`` reasons)
    recipes/<rk[:2]>/<rk>         the key of the artefact a recipe key made (``runner.recipe_key``): a node found
                                  here is used without computing its inputs
    verified/<key>.json           size and mtime of each file when it last matched its manifest (verify-on-read)
    quarantine/<key>.<time>/      entries that failed verification, moved aside with a ``reason.txt``

An artefact directory becomes visible only by an atomic ``rename`` of a complete staging directory whose
manifest is already inside, so a killed process never leaves a visible half-written artefact. An entry is
checked against its manifest whenever it is used (:meth:`Cache.lookup_verified`); one that fails is quarantined
and the runner computes it again.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from filelock import FileLock

from pipeline.core import integrity
from pipeline.core.stage import Artefact

MANIFEST = integrity.MANIFEST
CACHE_ENV = "GSPLATVNM_CACHE"


def default_root() -> Path:
    return Path(os.environ.get(CACHE_ENV, ".pipeline"))


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class Cache:
    """The artefact store."""

    def __init__(self, root: Path | None = None) -> None:
        self.root = Path(root) if root is not None else default_root()
        self.objects = self.root / "objects"
        self.staging_root = self.root / "staging"
        self.locks = self.root / "locks"
        self.refs = self.root / "refs"
        self.quarantine_root = self.root / "quarantine"
        for d in (self.objects, self.staging_root, self.locks, self.refs):
            d.mkdir(parents=True, exist_ok=True)

    def object_dir(self, key: str) -> Path:
        return self.objects / key[:2] / key

    def lookup(self, key: str) -> Artefact | None:
        """The published artefact of ``key``, or None."""
        d = self.object_dir(key)
        mf = d / MANIFEST
        if not mf.is_file():
            return None
        try:
            manifest = json.loads(mf.read_text())
            return Artefact(stage=manifest["stage"], key=key, dir=d, manifest=manifest)
        except (OSError, ValueError, KeyError, TypeError):
            return Artefact(stage="?", key=key, dir=d, manifest={"files": None})

    def problem(self, art: Artefact, full: bool = False) -> str | None:
        """Why a published entry cannot be used (its files against its manifest), or None when it verifies."""
        files = art.manifest.get("files")
        if not isinstance(files, dict) or "artefact_name" not in art.manifest:
            return "manifest.json is unreadable or incomplete"
        return integrity.check_files(art.dir, files, full=full)

    def lookup_verified(self, key: str, full: bool = False) -> tuple[Artefact | None, str | None]:
        """The published artefact of ``key`` if it verifies; a failing one is quarantined.

        Returns:
            ``(artefact, None)``, ``(None, None)`` when not cached, or ``(None, message)`` when the entry was
            corrupt and has been moved to ``quarantine/`` (the message says which file and where it went).
        """
        art = self.lookup(key)
        if art is None:
            return None, None
        why = self.problem(art, full=full)
        if why is None:
            return art, None
        dest = self.quarantine(key, why)
        return None, f"cache entry {art.stage} {key[:12]} is corrupt ({why}); quarantined to {dest}"

    def quarantine(self, key: str, reason: str) -> Path:
        """Move a published entry aside (``quarantine/<key>.<time>/`` with ``reason.txt``); returns where."""
        d = self.object_dir(key)
        self.quarantine_root.mkdir(parents=True, exist_ok=True)
        dest = self.quarantine_root / f"{key}.{time.strftime('%Y%m%dT%H%M%S')}.{secrets.token_hex(2)}"
        try:
            os.rename(d, dest)
        except FileNotFoundError:  # another process quarantined or replaced it first
            return dest
        integrity.forget(d)
        (dest / "reason.txt").write_text(reason + "\n")
        _fsync_dir(d.parent)
        return dest

    def quarantined(self) -> list[Path]:
        """Quarantined entries, oldest first."""
        if not self.quarantine_root.is_dir():
            return []
        return sorted((p for p in self.quarantine_root.iterdir() if p.is_dir()), key=lambda p: p.stat().st_mtime)

    def lock(self, key: str) -> FileLock:
        return FileLock(str(self.locks / f"{key}.lock"))

    def new_staging(self, key: str) -> Path:
        d = self.staging_root / f"{key}.{os.getpid()}.{secrets.token_hex(4)}"
        d.mkdir(parents=True)
        return d

    def publish(self, staging: Path, key: str, manifest: dict[str, Any]) -> Artefact:
        """Write the manifest into ``staging`` and move it into place atomically (replacing an old copy)."""
        mf = staging / MANIFEST
        with open(mf, "w") as f:
            json.dump(manifest, f, indent=2, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        _fsync_dir(staging)
        final = self.object_dir(key)
        final.parent.mkdir(parents=True, exist_ok=True)
        if final.exists():  # --force: move the old copy out of the way first
            trash = self.staging_root / f"trash.{key}.{secrets.token_hex(4)}"
            os.rename(final, trash)
            shutil.rmtree(trash, ignore_errors=True)
        os.rename(staging, final)
        _fsync_dir(final.parent)
        integrity.remember(final, manifest.get("files", {}))
        return Artefact(stage=manifest["stage"], key=key, dir=final, manifest=manifest)

    def discard(self, staging: Path) -> None:
        shutil.rmtree(staging, ignore_errors=True)

    def iter_artefacts(self) -> Iterator[Artefact]:
        for mf in sorted(self.objects.glob(f"*/*/{MANIFEST}")):
            art = self.lookup(mf.parent.name)
            if art is not None:
                yield art

    def write_ref(self, stage: str, components: dict[str, Any]) -> None:
        tmp = self.refs / f".{stage}.{os.getpid()}.{secrets.token_hex(4)}"
        tmp.write_text(json.dumps(components, sort_keys=True, indent=1))
        os.replace(tmp, self.refs / f"{stage}.json")

    def read_ref(self, stage: str) -> dict[str, Any] | None:
        p = self.refs / f"{stage}.json"
        return json.loads(p.read_text()) if p.is_file() else None

    def write_recipe(self, recipe: str, key: str) -> None:
        """File the artefact ``key`` under the recipe key that made it (atomic; the last writer wins)."""
        write_recipe_record(self.root, recipe, key)

    def lookup_recipe(self, recipe: str) -> str | None:
        """The key filed under ``recipe`` whose artefact is published, else None."""
        p = self.root / "recipes" / recipe[:2] / recipe
        try:
            key = p.read_text().strip()
        except OSError:
            return None
        return key if len(key) == 64 and (self.object_dir(key) / MANIFEST).is_file() else None

    def prune_recipes(self, dry_run: bool = False) -> int:
        """Remove recipe records whose artefact is no longer published; returns how many (would be) removed."""
        n = 0
        for p in sorted((self.root / "recipes").glob("*/*")):
            try:
                key = p.read_text().strip()
            except OSError:
                continue
            if not (self.object_dir(key) / MANIFEST).is_file():
                n += 1
                if not dry_run:
                    p.unlink(missing_ok=True)
        return n

    def remove(self, key: str) -> None:
        d = self.object_dir(key)
        integrity.forget(d)
        if d.exists():
            trash = self.staging_root / f"trash.{key}.{secrets.token_hex(4)}"
            os.rename(d, trash)
            shutil.rmtree(trash, ignore_errors=True)

    def stale_staging(self) -> list[Path]:
        """Staging folders whose writer process is gone (left by a crash or SIGKILL)."""
        out = []
        for d in self.staging_root.iterdir():
            parts = d.name.split(".")
            pid = int(parts[1]) if len(parts) >= 3 and parts[1].isdigit() else None
            if pid is None or not _alive(pid):
                out.append(d)
        return out


def write_recipe_record(root: Path, recipe: str, key: str) -> None:
    """``root/recipes/<rk[:2]>/<rk>`` = ``key``, written atomically (a cache's or a remote folder's record)."""
    d = root / "recipes" / recipe[:2]
    d.mkdir(parents=True, exist_ok=True)
    tmp = d / f".{recipe}.{os.getpid()}.{secrets.token_hex(4)}"
    tmp.write_text(key + "\n")
    os.replace(tmp, d / recipe)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def dir_size(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())

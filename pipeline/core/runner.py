"""Execute a node graph against the cache: cache hits, locking, atomic publication, failure handling.

:func:`execute_job` is the unit of work every executor runs (in-process, in a process pool or on Ray). It
recomputes the cache key from the stage, its config and its inputs' digests, takes the key's lock, and either
returns the cached artefact or runs the stage into a staging folder and publishes it. A failing stage caches
nothing.
"""

from __future__ import annotations

import hashlib
import os
import platform
import socket
import time
import traceback
from collections.abc import Mapping
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.config import canonical_json, config_from_dict, config_to_dict
from pipeline.core import isa
from pipeline.core.cache import Cache
from pipeline.core.graph import Node, downstream, topo_order
from pipeline.core.hashing import changed_since, code_closure, digest_of_files, library_version, tree_files
from pipeline.core.progress import log
from pipeline.core.stage import Artefact, StageContext, StageSpec, get_stage, load_stages
from pipeline.core.threads import settle_threads
from pipeline.errors import InputError, PipelineError, StageFailed

KEY_FORMAT = "2"  # 2: "code" is the closure of imported modules, one hash per module


def _components(spec: StageSpec, cfg: Any, inputs: Mapping[str, str]) -> dict[str, Any]:
    comps: dict[str, Any] = {
        "format": KEY_FORMAT,
        "stage": spec.name,
        "version": spec.version,
        "code": code_closure(spec.code_modules(cfg)),
        "config": spec.key_config(cfg),
        "inputs": {name: inputs[name] for name in sorted(inputs)},
        "libs": {lib: library_version(lib) for lib in sorted(set(spec.libs))},
    }
    if spec.external is not None:
        comps["external"] = dict(spec.external(cfg))
    return comps


def key_components(spec: StageSpec, cfg: Any, inputs: Mapping[str, Artefact]) -> dict[str, Any]:
    """Everything the cache key depends on (see README, "Caching"): the stage's code, config, libraries and
    external files, and its inputs' content digests."""
    return _components(spec, cfg, {name: art.digest for name, art in inputs.items()})


def recipe_key(node: Node, memo: dict[int, str] | None = None) -> str:
    """The key of what a node would compute, from recipes alone: :func:`key_components` with each input's
    digest replaced by that input's recipe key (so it is known before anything upstream has run).

    Stages are deterministic (same code, config, libraries and external files give the same artefact), so a
    published artefact filed under a recipe key (``Cache.write_recipe``) stands for its whole upstream chain: the
    runner uses it without computing the chain, and ``pipeline pull`` brings such artefacts from another machine.
    """
    memo = {} if memo is None else memo
    if id(node) not in memo:
        inputs = {name: recipe_key(child, memo) for name, child in node.inputs.items()}
        memo[id(node)] = cache_key({**_components(node.spec, node.config, inputs), "recipe": True})
    return memo[id(node)]


def git_state(root: Path | None = None) -> dict[str, Any]:
    """The code version a stage ran at: the checkout's commit and whether ``pipeline/`` had uncommitted changes
    (``{"commit": "unknown"}`` outside a git checkout). Provenance only: never part of a key."""
    import subprocess

    where = root or Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "-C", str(where), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(where), "status", "--porcelain", "--", "pipeline"],
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {"commit": "unknown"}
    return {"commit": commit or "unknown", "dirty": bool(dirty)}


def cache_key(components: Mapping[str, Any]) -> str:
    return hashlib.sha256(canonical_json(dict(components)).encode()).hexdigest()


def explain_change(old: Mapping[str, Any] | None, new: Mapping[str, Any]) -> str:
    """Human-readable reason why the key differs from the stage's previous run."""
    if old is None:
        return "never run"
    reasons: list[str] = []
    oc, nc = old.get("config", {}), new.get("config", {})
    for k in sorted(set(oc) | set(nc)):
        if oc.get(k) != nc.get(k):
            reasons.append(f"config {k}: {oc.get(k)!r} -> {nc.get(k)!r}")
    for k in sorted(set(old.get("inputs", {})) | set(new.get("inputs", {}))):
        if old.get("inputs", {}).get(k) != new.get("inputs", {}).get(k):
            reasons.append(f"input '{k}' changed")
    for k in sorted(set(old.get("code", {})) | set(new.get("code", {}))):
        if old.get("code", {}).get(k) != new.get("code", {}).get(k):
            reasons.append(f"code of {k} changed")
    for k in sorted(set(old.get("libs", {})) | set(new.get("libs", {}))):
        if old.get("libs", {}).get(k) != new.get("libs", {}).get(k):
            reasons.append(f"library {k}: {old.get('libs', {}).get(k)} -> {new.get('libs', {}).get(k)}")
    if old.get("external") != new.get("external"):
        reasons.append("an external input file changed")
    if old.get("version") != new.get("version"):
        reasons.append(f"stage version {old.get('version')} -> {new.get('version')}")
    return "; ".join(reasons) if reasons else "artefact missing from the cache"


def execute_job(job: Mapping[str, Any]) -> dict[str, Any]:
    """Run (or fetch from the cache) one stage. Never raises: errors come back as a dict.

    Args:
        job: ``{"cache", "stage", "config", "inputs": {name: key}, "force", "plugins", "verify", "resources"}``.

    Returns:
        ``{"ok": True, "key", "hit", "seconds"}`` or ``{"ok": False, "error", "exit_code", "traceback"}``.
    """
    inputs: dict[str, Artefact] = {}
    cache: Cache | None = None
    try:
        load_stages(tuple(job.get("plugins", ())))
        cache = Cache(job["cache"])
        spec = get_stage(job["stage"])
        cfg = config_from_dict(spec.config, job["config"], spec.name)
        full = bool(job.get("verify"))
        for name, key in job["inputs"].items():
            art, why = cache.lookup_verified(key, full=full)
            if why is not None:
                log(f"warning: {why}")
                return {"ok": False, "error": f"stage '{job['stage']}': input '{name}': {why}", "exit_code": 2,
                        "requeue": [name], "traceback": ""}
            if art is None:
                raise InputError(f"input '{name}' ({key[:12]}) vanished from the cache {cache.root}")
            inputs[name] = art
        comps = key_components(spec, cfg, inputs)
        key = cache_key(comps)
        with cache.lock(key):
            if not job.get("force"):
                hit, why = cache.lookup_verified(key, full=full)
                if why is not None:
                    log(f"warning: {why}; computing it again")
                if hit is not None:
                    if job.get("recipe"):
                        cache.write_recipe(job["recipe"], key)
                    return {"ok": True, "key": key, "hit": True, "seconds": 0.0}
            t0 = time.time()
            staging = cache.new_staging(key)
            try:
                meta = {
                    "stage": spec.name,
                    "key": key,
                    "config": canonical_json(comps["config"]),
                    "code_version": {"pipeline": __version__, "stage": spec.version, "code": comps["code"]},
                    "inputs": comps["inputs"],
                    "libs": comps["libs"],
                }
                ctx = StageContext(spec, cfg, inputs, staging, meta)
                settle_threads()  # same torch/numba thread state whatever this process ran before
                spec.fn(ctx, cfg)
                stale = changed_since(comps["code"])
                if stale:
                    raise PipelineError(
                        f"source changed while the run was going on: {', '.join(stale)}; the artefact would be "
                        "cached under the key of other code, so it is not (run again)")
                main = staging / spec.artefact_name
                if not main.is_file():
                    raise RuntimeError(f"stage wrote no {spec.artefact_name}")
                try:
                    from pipeline.io.mcap_io import McapReader

                    McapReader(main, spec.topics).close()
                except InputError as e:
                    raise RuntimeError(f"its own output is invalid: {e}") from None
                files = tree_files(staging)
                t1 = time.time()
                manifest = {
                    "key": key,
                    "stage": spec.name,
                    "description": spec.description,
                    "artefact_name": spec.artefact_name,
                    "topics": dict(spec.topics),
                    "components": comps,
                    "inputs": {n: {"stage": a.stage, "key": a.key, "digest": a.digest} for n, a in inputs.items()},
                    "files": files,
                    "digest": digest_of_files(files),
                    "bytes": sum(int(f["bytes"]) for f in files.values()),
                    "timings": {"started": t0, "finished": t1, "seconds": round(t1 - t0, 3), "stage": ctx.timings},
                    "host": {"hostname": socket.gethostname(), "pid": os.getpid(), "python": platform.python_version(),
                             "cpu": isa.effective_isa()},
                    "pipeline_version": __version__,
                    "git": git_state(),
                }
                if job.get("recipe"):
                    manifest["recipe"] = job["recipe"]
                cache.publish(staging, key, manifest)
            except BaseException:
                cache.discard(staging)
                raise
            cache.write_ref(spec.name, comps)
            if job.get("recipe"):
                cache.write_recipe(job["recipe"], key)
            return {"ok": True, "key": key, "hit": False, "seconds": round(time.time() - t0, 3)}
    except PipelineError as e:
        code = e.exit_code
        msg = str(e) if isinstance(e, StageFailed) else f"stage '{job['stage']}': {e}"
        out = {"ok": False, "error": msg, "exit_code": code, "traceback": traceback.format_exc()}
        if isinstance(e, InputError):
            bad = _corrupt_inputs(cache, inputs, str(e))
            if bad:
                out["requeue"] = bad
        return out
    except ValueError as e:
        # Our libraries raise ValueError subclasses for bad input or impossible settings: exit code 2.
        own = type(e).__module__.startswith("pipeline.")
        return {
            "ok": False,
            "error": f"stage '{job['stage']}': {e}" if own else str(StageFailed(str(job["stage"]), e)),
            "exit_code": 2 if own else 1,
            "traceback": traceback.format_exc(),
        }
    except Exception as e:  # noqa: BLE001 - any stage error becomes a failed stage, nothing cached
        return {
            "ok": False,
            "error": str(StageFailed(str(job["stage"]), e)),
            "exit_code": 1,
            "traceback": traceback.format_exc(),
        }


def _corrupt_inputs(cache: Cache | None, inputs: Mapping[str, Artefact], error: str) -> list[str]:
    """Inputs named in a stage's read error whose files no longer match their manifests (bit rot that kept size
    and mtime: the reader's CRCs caught it); they are quarantined so that the runner recomputes them."""
    bad = []
    for name, art in inputs.items():
        if cache is None or not (str(art.dir) in error or art.key in error):
            continue
        why = cache.problem(art, full=True)  # one full hash of the input
        if why is not None:
            log(f"warning: input '{name}' {art.stage} {art.key[:12]} is corrupt ({why}); quarantined to "
                f"{cache.quarantine(art.key, why)}")
            bad.append(name)
    return bad


@dataclass
class PlanItem:
    node: Node
    action: str  # "cached" | "run"
    reason: str
    key: str | None


@dataclass
class RunReport:
    artefacts: dict[int, Artefact] = field(default_factory=dict)
    executed: list[str] = field(default_factory=list)
    hits: list[str] = field(default_factory=list)
    failures: list[tuple[str, str, int]] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)

    @property
    def exit_code(self) -> int:
        return self.failures[0][2] if self.failures else 0


class Runner:
    """Schedules a node graph on an executor; the cache is the single source of truth.

    Args:
        cache: the artefact store.
        executor: an object with ``submit(fn, job) -> Future`` (see :mod:`pipeline.core.executors`).
        force: stage names to recompute even when cached.
        keep_going: after a failure, go on with the branches that do not depend on it.
        plugins: plugin modules the workers must import.
        verify: hash every file of every entry used (instead of trusting the size+mtime memo).
        skip_upstream: a node whose artefact is filed under its recipe key (:func:`recipe_key`) is used without
            computing its inputs (which are then left out of the run and of ``RunReport.artefacts``); False
            materialises every node of the graph.
    """

    def __init__(
        self,
        cache: Cache,
        executor: Any,
        force: set[str] | None = None,
        keep_going: bool = False,
        plugins: tuple[str, ...] = (),
        verbose: bool = True,
        verify: bool = False,
        skip_upstream: bool = True,
    ) -> None:
        self.verify = verify
        self.skip_upstream = skip_upstream
        self._recipes: dict[int, str] = {}
        self.cache = cache
        self.executor = executor
        self.force = set(force or ())
        self.keep_going = keep_going
        self.plugins = plugins
        self.verbose = verbose

    def _job(self, node: Node, done: Mapping[int, Artefact]) -> dict[str, Any]:
        return {
            "cache": str(Path(self.cache.root).resolve()),  # absolute: a cluster's workers run elsewhere
            "stage": node.name,
            "config": config_to_dict(node.config),
            "inputs": {name: done[id(child)].key for name, child in node.inputs.items()},
            "force": node.name in self.force,
            "plugins": list(self.plugins),
            "verify": self.verify,
            "resources": dict(node.spec.resources(node.config)) if node.spec.resources is not None else {},
            "recipe": recipe_key(node, self._recipes),
        }

    def _by_recipe(self, order: list[Node]) -> tuple[dict[int, Artefact], set[int]]:
        """Nodes taken from the cache by their recipe key, and the nodes that must still be resolved (by their
        inputs' digests, running them where not cached): the root, and the inputs of every node that must be.
        A node with a forced node (``--force``) in its sub-graph is never taken by recipe."""
        forced: set[int] = set()
        for n in order:  # inputs first
            if n.name in self.force or any(id(c) in forced for c in n.inputs.values()):
                forced.add(id(n))
        by_recipe: dict[int, Artefact] = {}
        needed: set[int] = set()
        stack = [order[-1]]
        while stack:
            n = stack.pop()
            if id(n) in needed or id(n) in by_recipe:
                continue
            if self.skip_upstream and id(n) not in forced:
                key = self.cache.lookup_recipe(recipe_key(n, self._recipes))
                if key is not None:
                    art, why = self.cache.lookup_verified(key, full=self.verify)
                    if why is not None:
                        log(f"warning: {why}; computing it again")
                    if art is not None:
                        by_recipe[id(n)] = art
                        continue
            needed.add(id(n))
            stack.extend(n.inputs.values())
        return by_recipe, needed

    def plan(self, root: Node) -> list[PlanItem]:
        """What ``run`` would do, and why, without running anything."""
        items: list[PlanItem] = []
        known: dict[int, Artefact | None] = {}
        rerun: dict[int, str] = {}
        order = topo_order(root)
        by_recipe, needed = self._by_recipe(order)
        for node in order:
            if id(node) in by_recipe:
                known[id(node)] = by_recipe[id(node)]
                items.append(PlanItem(node, "cached", "up to date (by recipe: its inputs are not needed)",
                                      by_recipe[id(node)].key))
                continue
            if id(node) not in needed:
                items.append(PlanItem(node, "skip", "not needed: what uses it is cached", None))
                continue
            changed = [n for n, c in node.inputs.items() if id(c) in rerun]
            if changed:
                items.append(PlanItem(node, "run", f"input {', '.join(repr(c) for c in changed)} will be recomputed",
                                      None))
                rerun[id(node)] = "input"
                known[id(node)] = None
                continue
            inputs = {n: known[id(c)] for n, c in node.inputs.items()}
            comps = key_components(node.spec, node.config, inputs)  # type: ignore[arg-type]
            key = cache_key(comps)
            art = self.cache.lookup(key)
            if node.name in self.force:
                items.append(PlanItem(node, "run", "forced (--force)", key))
                rerun[id(node)] = "forced"
            elif art is None:
                items.append(PlanItem(node, "run", explain_change(self.cache.read_ref(node.name), comps), key))
                rerun[id(node)] = "changed"
            else:
                items.append(PlanItem(node, "cached", "up to date", key))
            known[id(node)] = art
        return items

    def run(self, root: Node) -> RunReport:
        """Run the graph; returns what happened. Failed stages are in ``report.failures``."""
        order = topo_order(root)
        report = RunReport()
        done = report.artefacts
        by_recipe, needed = self._by_recipe(order)
        for node in order:
            if id(node) in by_recipe:
                done[id(node)] = by_recipe[id(node)]
                report.hits.append(node.name)
                self._say(f"[cached] {node.name} {by_recipe[id(node)].key[:12]} (by recipe)")
        # Depth first: ``order`` is a post-order from the root over inputs in declared order (a sweep's cells in
        # config order), and at most ``executor.slots`` jobs are in flight, so the ready node earliest in that
        # order goes next: an interrupted sweep leaves whole cells behind, not one stage of every cell.
        slots = getattr(self.executor, "slots", None)
        pending = [n for n in order if id(n) in needed]
        running: dict[Future[dict[str, Any]], Node] = {}
        blocked: set[int] = set()
        requeued: set[int] = set()
        while pending or running:
            for node in list(pending):
                if slots is not None and len(running) >= slots:
                    break
                if id(node) in blocked:
                    pending.remove(node)
                    report.skipped.append(node.label())
                    continue
                if all(id(c) in done for c in node.inputs.values()):
                    pending.remove(node)
                    running[self.executor.submit(execute_job, self._job(node, done))] = node
            if not running:
                break
            finished, _ = wait(list(running), return_when=FIRST_COMPLETED)
            for fut in finished:
                node = running.pop(fut)
                res = fut.result()
                if res["ok"]:
                    art = self.cache.lookup(res["key"])
                    assert art is not None
                    done[id(node)] = art
                    if res["hit"]:
                        report.hits.append(node.name)
                        self._say(f"[cached] {node.name} {res['key'][:12]}")
                    else:
                        report.executed.append(node.name)
                        self._say(f"[done]   {node.name} {res['key'][:12]} ({res['seconds']:.1f} s)")
                elif res.get("requeue") and id(node) not in requeued:
                    # A corrupt input was quarantined: compute it again, then this node.
                    requeued.add(id(node))
                    for name in res["requeue"]:
                        child = node.inputs[name]
                        done.pop(id(child), None)
                        # with its own inputs where it was taken by recipe and they were never resolved
                        for n in reversed([m for m in topo_order(child) if id(m) not in done]):
                            if all(p is not n for p in pending):
                                pending.insert(0, n)
                    pending.append(node)
                else:
                    report.failures.append((node.name, res["error"], int(res["exit_code"])))
                    if os.environ.get("GSPLATVNM_TRACEBACK"):
                        log(res.get("traceback", ""))
                    for n in downstream(order, node):
                        blocked.add(id(n))
                    if not self.keep_going:
                        for n in pending:
                            report.skipped.append(n.label())
                        pending.clear()
        return report

    def _say(self, msg: str) -> None:
        if self.verbose:
            log(msg)

"""The ``pipeline`` command line: run, show, status, ls, gc, stages (and diff, replay, export, push, pull).

Errors are one line on stderr; exit code 2 for bad usage or bad input, 1 when a stage failed.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.config import GLOBAL_KEYS, load_config_file, parameters, parse_assignments
from pipeline.core.cache import CACHE_ENV, Cache, dir_size
from pipeline.core.executors import make_executor
from pipeline.core.graph import resolve, topo_order
from pipeline.core.progress import log
from pipeline.core.runner import Runner
from pipeline.core.stage import get_stage, iter_specs, load_stages
from pipeline.errors import PipelineError, UsageError


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cache", type=Path, default=None, help=f"cache folder (default ${CACHE_ENV} or .pipeline/)")
    p.add_argument("--plugin", action="append", default=[], help="import a module that registers extra stages")


def _params(p: argparse.ArgumentParser, target_help: str = "stage to build (see `pipeline stages`)") -> None:
    p.add_argument("target", help=target_help)
    p.add_argument("-p", "--param", action="append", default=[], metavar="KEY=VALUE",
                   help="a global KEY (`pipeline params`) for every stage that has it, else STAGE.KEY or "
                        "STAGE.LIB.KEY (`pipeline params STAGE`)")
    p.add_argument("--config", type=Path, default=None,
                   help="TOML file of parameters (global keys at the top, [stage] and [stage.lib] tables)")


def executor_choice(executor: str | None, jobs: int | None) -> tuple[str, int]:
    """The executor and its worker count from ``--executor`` and ``-j`` (as ``make -j``: ``-j N`` with N > 1 alone
    runs independent stages in N worker processes; neither: one stage at a time in this process).

    Raises:
        UsageError: ``-j`` below 1.
    """
    if jobs is not None and jobs < 1:
        raise UsageError(f"-j/--jobs must be >= 1, got {jobs}")
    kind = executor or ("process" if jobs is not None and jobs > 1 else "local")
    return kind, 2 if jobs is None else jobs


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="pipeline", description="gsplatvnm: GSplatVNM as a cached MCAP pipeline")
    ap.add_argument("--version", action="version", version=f"gsplatvnm {__version__}")
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("run", help="build a target and everything it needs")
    _params(p)
    _common(p)
    p.add_argument("--force", action="append", default=[], metavar="STAGE", help="recompute STAGE even if cached")
    p.add_argument("--keep-going", action="store_true", help="go on with independent stages after a failure")
    p.add_argument("--dry-run", "-n", action="store_true", help="print what would run and why")
    p.add_argument("--executor", choices=("local", "process", "ray"), default=None,
                   help="where stages run: local (one at a time, in this process; the default), process (a pool of "
                        "worker processes; the default with -j N > 1) or ray")
    p.add_argument("-j", "--jobs", type=int, default=None,
                   help="stages run at once (as make -j): N > 1 alone selects the process executor; workers of the "
                        "process/ray executor (default 2)")
    p.add_argument("--address", default=None, help="Ray cluster address (with --executor ray)")
    p.add_argument("--verify", action="store_true",
                   help="hash every cached file used instead of trusting its size+mtime memo")

    p = sub.add_parser("show", help="print the manifest of a cached target")
    _params(p)
    _common(p)
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("status", help="summary of the cache")
    _common(p)

    p = sub.add_parser("verify", help="hash every cache entry against its manifest (like git fsck); exit 1 on damage")
    _common(p)
    p.add_argument("--repair", action="store_true",
                   help="quarantine damaged entries (the next run recomputes them) and remove leftover staging")

    p = sub.add_parser("ls", help="list cached artefacts")
    _common(p)
    p.add_argument("--stage", default=None)
    p.add_argument("--json", action="store_true")

    p = sub.add_parser("gc", help="remove leftovers of interrupted runs (and, with --stage, artefacts)")
    _common(p)
    p.add_argument("--stage", action="append", default=[], help="also delete every artefact of STAGE")
    p.add_argument("--dry-run", "-n", action="store_true")

    p = sub.add_parser("diff", help="compare two MCAP artefacts (files or targets); exit 1 when they differ")
    p.add_argument("a", help="an .mcap file or a target name (its cached artefact)")
    p.add_argument("b", help="an .mcap file or a target name")
    p.add_argument("-p", "--param", action="append", default=[], metavar="KEY=VALUE", help="params of both targets")
    p.add_argument("--pa", action="append", default=[], metavar="KEY=VALUE", help="params of target A only")
    p.add_argument("--pb", action="append", default=[], metavar="KEY=VALUE", help="params of target B only")
    p.add_argument("--config", type=Path, default=None)
    p.add_argument("--atol", type=float, default=1e-6)
    p.add_argument("--rtol", type=float, default=1e-5)
    p.add_argument("--pose-m", type=float, default=1e-3, help="pose translation tolerance (m)")
    p.add_argument("--pose-deg", type=float, default=0.1, help="pose rotation tolerance (deg)")
    p.add_argument("--psnr", type=float, default=40.0, help="images with PSNR >= this (dB) count as equal")
    p.add_argument("--max-messages", type=int, default=None, help="compare at most N messages per topic")
    p.add_argument("--md", default=None, metavar="FILE", help="write a Markdown report (- for stdout)")
    p.add_argument("--json", action="store_true", help="print the per-topic table as JSON")
    _common(p)

    p = sub.add_parser("replay", help="Rerun recording of a target (and its inputs) or of MCAP files")
    p.add_argument("target", nargs="+", help="a target name or one or more .mcap files")
    p.add_argument("-p", "--param", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--config", type=Path, default=None)
    p.add_argument("--save", type=Path, default=None, help="write the .rrd here (default: <target>.rrd)")
    p.add_argument("--spawn", action="store_true", help="open the native Rerun viewer on it")
    p.add_argument("--serve", action="store_true", help="serve it to the Rerun web viewer (port 9090)")
    p.add_argument("--bind", default="127.0.0.1", metavar="ADDR",
                   help="address --serve listens on (default 127.0.0.1: this machine only; 0.0.0.0 for all)")
    p.add_argument("--port", type=int, default=9090, help="web viewer port of --serve (its data port: +1)")
    p.add_argument("--no-inputs", action="store_true", help="only the target's own artefact")
    _common(p)

    p = sub.add_parser("export", help="copy a cached target out of the cache: report, splat PLY, COLMAP model + "
                                      "images, rollout videos, .rrd (computes nothing)")
    _params(p, "cached target to export (a stage name, resolved as `show` resolves it)")
    p.add_argument("dir", type=Path, help="folder to write into (created if missing)")
    _common(p)
    p.add_argument("--y-up", action="store_true",
                   help="splat: write splat-y-up.ply, turned (x, y, z) -> (x, z, -y) for y-up viewers")
    p.add_argument("--rrd", action="store_true", help="also write <stage>.rrd, the Rerun recording (as replay)")
    p.add_argument("--no-inputs", action="store_true", help="with --rrd: only the target's own artefact")
    p.add_argument("--force", action="store_true", help="overwrite files that exist in DIR")

    p = sub.add_parser("push", help="copy a target's cached artefacts into a remote folder (e.g. a sweep's "
                                    "finished cells, to commit under datasets/results/)")
    _params(p, "target whose graph is pushed (resolved as `run` resolves it)")
    p.add_argument("dir", type=Path, help="remote folder (created if missing)")
    p.add_argument("--stage", action="append", default=[], metavar="STAGE",
                   help="push only the artefacts of this stage (repeatable; default: every cached node)")
    _common(p)

    p = sub.add_parser("pull", help="import a remote folder's artefacts into the cache (a run then uses them "
                                    "without computing what is upstream of them)")
    p.add_argument("dir", type=Path, help="remote folder written by `pipeline push`")
    _common(p)

    p = sub.add_parser("stages", help="list the registered stages and their inputs")
    _common(p)

    p = sub.add_parser("params", help="every parameter of STAGE (nested ones by their full key) with its type, "
                                      "default and doc; without STAGE the global keys")
    p.add_argument("stage", nargs="?", default=None, help="a stage name (see `pipeline stages`)")
    p.add_argument("--plugin", action="append", default=[], help="import a module that registers extra stages")
    return ap


def _gather_params(args: argparse.Namespace) -> dict[str, Any]:
    params: dict[str, Any] = {}
    if args.config is not None:
        params.update(load_config_file(args.config))
    params.update(parse_assignments(args.param))
    return params


def _cache(args: argparse.Namespace) -> Cache:
    return Cache(args.cache)


def cmd_run(args: argparse.Namespace) -> int:
    plugins = tuple(args.plugin)
    root = resolve(args.target, _gather_params(args))
    cache = _cache(args)
    for f in args.force:
        if f not in {n.name for n in topo_order(root)}:
            raise UsageError(f"--force {f}: not a stage of target '{args.target}'")
    if args.dry_run:
        runner = Runner(cache, None, force=set(args.force), plugins=plugins)
        plan = runner.plan(root)
        for item in plan:
            if item.action == "skip":
                continue
            key = item.key[:12] if item.key else "?" * 12
            print(f"{item.action:6s} {item.node.name:10s} {key}  {item.reason}")
        skipped = sum(item.action == "skip" for item in plan)
        if skipped:
            print(f"({skipped} upstream stages not needed: what uses them is cached by recipe)")
        return 0
    kind, jobs = executor_choice(args.executor, args.jobs)
    executor = make_executor(kind, jobs=jobs, address=args.address)
    t0 = time.time()
    try:
        runner = Runner(cache, executor, force=set(args.force), keep_going=args.keep_going, plugins=plugins,
                        verify=args.verify)
        report = runner.run(root)
    finally:
        executor.shutdown()
    for _name, err, _code in report.failures:
        log(f"error: {err}")
    if report.skipped and args.keep_going:
        log(f"skipped (inputs failed): {', '.join(report.skipped)}")
    if report.failures:
        return report.exit_code
    art = report.artefacts[id(root)]
    log(f"{args.target}: {art.mcap}  ({len(report.executed)} ran, {len(report.hits)} cached, "
        f"{time.time() - t0:.1f} s)")
    from pipeline.export import report_sidecar

    md = report_sidecar(root.name, art)
    if md is not None:
        log(f"report: {md}")
        log(f"copy it out: {_export_command(args)}")
    return 0


def _export_command(args: argparse.Namespace) -> str:
    """The ``pipeline export TARGET DIR`` command that resolves the same target as ``args``."""
    import shlex

    cmd = ["pipeline", "export", args.target, "DIR"]
    for p in args.param:
        cmd += ["-p", p]
    if args.config is not None:
        cmd += ["--config", str(args.config)]
    if args.cache is not None:
        cmd += ["--cache", str(args.cache)]
    for plugin in args.plugin:
        cmd += ["--plugin", plugin]
    return shlex.join(cmd)


def cmd_show(args: argparse.Namespace) -> int:
    root = resolve(args.target, _gather_params(args))
    cache = _cache(args)
    plan = Runner(cache, None).plan(root)
    item = plan[-1]
    art = cache.lookup(item.key) if item.key else None
    if art is None:
        raise UsageError(f"target '{args.target}' is not cached ({item.reason}); run `pipeline run {args.target}`")
    out = dict(art.manifest)
    out["artefact"] = str(art.mcap.resolve())
    out["dir"] = str(art.dir.resolve())
    if args.json:
        print(json.dumps(out, indent=2, sort_keys=True))
    else:
        print(f"target    {args.target}")
        print(f"artefact  {out['artefact']}")
        print(f"key       {art.key}")
        print(f"digest    {art.digest}")
        print(f"bytes     {out['bytes']}")
        print(f"seconds   {out['timings']['seconds']}")
        print("config    " + json.dumps(out["components"]["config"], sort_keys=True))
        for name, inp in out["inputs"].items():
            print(f"input     {name}: {inp['stage']} {inp['key'][:12]}")
        for rel, f in sorted(out["files"].items()):
            print(f"file      {rel}  {f['bytes']} B  sha256 {str(f['sha256'])[:12]}")
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    cache = _cache(args)
    per: dict[str, list[int]] = {}
    for art in cache.iter_artefacts():
        c = per.setdefault(art.stage, [0, 0])
        c[0] += 1
        c[1] += int(art.manifest.get("bytes", 0))
    print(f"cache {cache.root.resolve()}")
    for stage_name in sorted(per):
        n, b = per[stage_name]
        print(f"  {stage_name:10s} {n:4d} artefacts {b / 1e6:10.1f} MB")
    stale = cache.stale_staging()
    print(f"  {len(stale)} leftover staging folders (interrupted runs){'; run `pipeline gc`' if stale else ''}")
    quarantined = cache.quarantined()
    where = f" in {cache.quarantine_root}" if quarantined else ""
    print(f"  {len(quarantined)} quarantined entries (failed verification){where}")
    return 0


def cmd_verify(args: argparse.Namespace) -> int:
    """Hash every file of every entry against its manifest; with --repair, quarantine the damaged ones."""
    import shutil

    cache = _cache(args)
    n = damaged = 0
    for mf in sorted(cache.objects.glob("*/*/manifest.json")):
        key = mf.parent.name
        art = cache.lookup(key)
        if art is None:
            continue
        n += 1
        why = cache.problem(art, full=True)
        if why is None:
            continue
        damaged += 1
        if args.repair:
            print(f"quarantined {art.stage} {key[:12]}: {why} -> {cache.quarantine(key, why)}")
        else:
            print(f"damaged {art.stage} {key[:12]}: {why}")
    for d in cache.objects.glob("*/*"):  # a folder without a manifest is never used, but say so
        if d.is_dir() and not (d / "manifest.json").is_file():
            damaged += 1
            if args.repair:
                print(f"quarantined {d.name[:12]}: no manifest.json -> {cache.quarantine(d.name, 'no manifest')}")
            else:
                print(f"damaged {d.name[:12]}: no manifest.json")
    stale = cache.stale_staging()
    if args.repair:
        for d in stale:
            shutil.rmtree(d, ignore_errors=True)
    q = len(cache.quarantined())
    print(f"{n} entries verified, {damaged} damaged{' (quarantined)' if args.repair and damaged else ''}, "
          f"{len(stale)} leftover staging folders{' removed' if args.repair and stale else ''}, "
          f"{q} in quarantine")
    return 0 if damaged == 0 or args.repair else 1


def cmd_ls(args: argparse.Namespace) -> int:
    cache = _cache(args)
    rows = []
    for art in cache.iter_artefacts():
        if args.stage and art.stage != args.stage:
            continue
        rows.append({
            "stage": art.stage, "key": art.key, "bytes": art.manifest.get("bytes", 0),
            "created": art.manifest.get("timings", {}).get("finished", 0),
            "config": art.manifest.get("components", {}).get("config", {}), "artefact": str(art.mcap),
        })
    rows.sort(key=lambda r: (r["stage"], r["created"]))
    if args.json:
        print(json.dumps(rows, indent=2, sort_keys=True))
        return 0
    for r in rows:
        when = time.strftime("%Y-%m-%d %H:%M", time.localtime(r["created"]))
        cfg = " ".join(f"{k}={v}" for k, v in sorted(r["config"].items()))
        print(f"{r['stage']:10s} {r['key'][:12]} {when} {r['bytes'] / 1e6:8.2f} MB  {cfg[:80]}")
    return 0


def cmd_gc(args: argparse.Namespace) -> int:
    cache = _cache(args)
    import shutil

    stale = cache.stale_staging()
    for d in stale:
        print(f"{'would remove' if args.dry_run else 'removed'} staging {d.name} ({dir_size(d)} B)")
        if not args.dry_run:
            shutil.rmtree(d, ignore_errors=True)
    n = 0
    for art in list(cache.iter_artefacts()):
        if art.stage in args.stage:
            n += 1
            print(f"{'would remove' if args.dry_run else 'removed'} {art.stage} {art.key[:12]}")
            if not args.dry_run:
                cache.remove(art.key)
    for lock in cache.locks.glob("*.lock"):
        if not args.dry_run and not cache.object_dir(lock.stem).exists():
            lock.unlink(missing_ok=True)
    recipes = cache.prune_recipes(dry_run=args.dry_run)
    print(f"{len(stale)} staging folders, {n} artefacts, {recipes} recipe records of removed artefacts")
    return 0


def _artefact_path(spec: str, params: dict[str, Any], args: argparse.Namespace) -> Path:
    p = Path(spec)
    if p.suffix == ".mcap" or p.is_file():
        if not p.is_file():
            raise UsageError(f"{p}: file not found")
        return p
    root = resolve(spec, params)
    item = Runner(_cache(args), None).plan(root)[-1]
    art = _cache(args).lookup(item.key) if item.key else None
    if art is None:
        raise UsageError(f"target '{spec}' is not cached ({item.reason}); run `pipeline run {spec}` first")
    return art.mcap


def cmd_diff(args: argparse.Namespace) -> int:
    from pipeline.diff import Tolerance, diff_files

    common = _gather_params(args)
    pa = _artefact_path(args.a, {**common, **parse_assignments(args.pa)}, args)
    pb = _artefact_path(args.b, {**common, **parse_assignments(args.pb)}, args)
    tol = Tolerance(atol=args.atol, rtol=args.rtol, pose_m=args.pose_m, pose_deg=args.pose_deg, psnr_db=args.psnr)
    report = diff_files(pa, pb, tol, max_messages=args.max_messages)
    if args.json:
        print(json.dumps({"ok": report.ok, "topics": report.topics.to_dicts(), "sidecars": report.sidecars.to_dicts(),
                          "metadata": report.metadata.to_dicts()}, indent=2))
    elif args.md != "-":
        import polars as pl

        with pl.Config(tbl_rows=200, tbl_cols=20, fmt_str_lengths=60, tbl_width_chars=200,
                       tbl_hide_dataframe_shape=True):
            print(report.topics)
            if report.sidecars.height:
                print(report.sidecars)
            if report.metadata.height:
                print(f"{report.metadata.height} metadata differences (not failing); see --md")
        print("same (within tolerance)" if report.ok else "DIFFERENT")
    if args.md:
        md = report.to_markdown()
        if args.md == "-":
            print(md)
        else:
            Path(args.md).write_text(md)
    return 0 if report.ok else 1


def cmd_replay(args: argparse.Namespace) -> int:
    from pipeline.replay import build_recording, open_viewer

    items: list[tuple[str, Path]] = []
    files = [Path(t) for t in args.target if t.endswith(".mcap") or Path(t).is_file()]
    if files:
        if len(files) != len(args.target):
            raise UsageError("replay: give either one target or .mcap files, not both")
        for f in files:
            if not f.is_file():
                raise UsageError(f"{f}: file not found")
            items.append((f.stem, f))
        name = files[0].stem
    else:
        if len(args.target) != 1:
            raise UsageError("replay: give one target")
        name = args.target[0]
        root = resolve(name, _gather_params(args))
        cache = _cache(args)
        plan = Runner(cache, None).plan(root)
        if plan[-1].action != "cached":
            raise UsageError(f"target '{name}' is not cached ({plan[-1].reason}); run `pipeline run {name}` first")
        for item in plan[-1:] if args.no_inputs else plan:
            art = cache.lookup(item.key) if item.key else None
            if art is not None:
                items.append((item.node.name, art.mcap))
    out = args.save or Path(f"{name}.rrd")
    entities = build_recording(items, out)
    log(f"replay: {out} ({len(items)} artefacts, {len(entities)} entities)")
    if args.spawn or args.serve:
        return open_viewer(out, serve=args.serve, port=args.port, bind=args.bind)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """Export a cached target into DIR (pipeline/export.py); a target that is not cached is an error."""
    from pipeline.export import ExportOptions, ExportSource, check_exportable, export_target

    root = resolve(args.target, _gather_params(args))
    check_exportable(root.name, rrd=args.rrd, y_up=args.y_up)
    cache = _cache(args)
    plan = Runner(cache, None).plan(root)
    item = plan[-1]
    art = cache.lookup(item.key) if item.key else None
    if art is None:
        raise UsageError(f"target '{args.target}' is not cached ({item.reason}); run `pipeline run {args.target}` "
                         "first")
    rrd = None
    if args.rrd:
        rrd = []
        for it in plan[-1:] if args.no_inputs else plan:
            a = cache.lookup(it.key) if it.key else None
            if a is not None:
                rrd.append((it.node.name, a.mcap))
    written = export_target(ExportSource(root.name, art, cache), args.dir, ExportOptions(y_up=args.y_up), rrd=rrd,
                            force=args.force)
    for w in written:
        print(w.line())
    print(f"exported {args.target} to {args.dir.resolve()}")
    return 0


def cmd_push(args: argparse.Namespace) -> int:
    from pipeline.core.remote import push

    root = resolve(args.target, _gather_params(args))
    names = {n.name for n in topo_order(root)}
    for s in args.stage:
        if s not in names:
            raise UsageError(f"--stage {s}: not a stage of target '{args.target}'")
    cache = _cache(args)
    plan = Runner(cache, None, skip_upstream=False).plan(root)
    entries = push(cache, plan, args.dir, set(args.stage) or None)
    for e in entries:
        print(e.line())
    wanted = [it for it in plan if not args.stage or it.node.name in args.stage]
    missing = len(wanted) - len(entries)
    print(f"pushed {len(entries)} artefacts to {args.dir.resolve()}"
          + (f"; {missing} of the target's nodes are not cached (not pushed)" if missing else ""))
    return 0


def cmd_pull(args: argparse.Namespace) -> int:
    from pipeline.core.remote import pull

    if not args.dir.is_dir():
        raise UsageError(f"{args.dir}: no such folder")
    entries, new = pull(_cache(args), args.dir)
    for e in entries:
        print(e.line())
    print(f"pulled {len(entries)} artefacts from {args.dir.resolve()} ({new} new to the cache)")
    return 0


def cmd_stages(args: argparse.Namespace) -> int:
    for spec in iter_specs():
        fields = ", ".join(f.name for f in dataclasses.fields(spec.config))
        try:
            deps = ", ".join(f"{k}<-{d.stage}" for k, d in spec.deps(spec.config()).items())
        except TypeError:
            deps = "(depends on config)"
        print(f"{spec.name:10s} {spec.description}")
        print(f"{'':10s}   inputs: {deps or '-'}; params: {fields}")
    return 0


def _type_name(tp: Any) -> str:
    """A field type as written in the source: ``int``, ``float | None``, ``Literal['reach', 'stop']``."""
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def cmd_params(args: argparse.Namespace) -> int:
    """Print a stage's parameters (``stage.key  type = default  doc``) or, without a stage, the global keys."""
    if args.stage is None:
        width = max(map(len, GLOBAL_KEYS))
        print("global parameters (a bare key=value sets that field in every stage that has it):")
        for key, doc in GLOBAL_KEYS.items():
            users = [spec.name for spec in iter_specs()
                     if key in {f.name for f in dataclasses.fields(spec.config)}]
            print(f"  {key:{width}s}  {doc} [{', '.join(users)}]")
        print("every other parameter is STAGE.key or STAGE.lib.key: `pipeline params STAGE` lists them")
        return 0
    spec = get_stage(args.stage)
    rows = []
    for prm in parameters(spec.config):
        key = f"{spec.name}.{prm.key}"
        notes = []
        if "." not in prm.key and prm.key in GLOBAL_KEYS:
            notes.append(f"global: {prm.key}")
        if prm.aliases:
            notes.append(f"also {', '.join(prm.aliases)}")
        if prm.fixed:
            notes.append("set by the stage, not a parameter")
        note = f" [{'; '.join(notes)}]" if notes else ""
        rows.append((key, f"{_type_name(prm.type)} = {prm.default!r}", f"{prm.doc}{note}"))
    kw = max(len(r[0]) for r in rows) if rows else 0
    tw = max(len(r[1]) for r in rows) if rows else 0
    print(f"{spec.name}: {spec.description}")
    for key, td, doc in rows:
        print(f"  {key:{kw}s}  {td:{tw}s}  {doc}".rstrip())
    return 0


COMMANDS = {"run": cmd_run, "show": cmd_show, "status": cmd_status, "verify": cmd_verify, "ls": cmd_ls, "gc": cmd_gc,
            "diff": cmd_diff, "replay": cmd_replay, "export": cmd_export, "push": cmd_push, "pull": cmd_pull,
            "stages": cmd_stages, "params": cmd_params}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``pipeline`` console script."""
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    args = build_parser().parse_args(argv)
    try:
        load_stages(tuple(getattr(args, "plugin", ())))
        return COMMANDS[args.cmd](args)
    except PipelineError as e:
        print(f"error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        print("error: interrupted; the cache is consistent (partial work is in staging/, see `pipeline gc`)",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())

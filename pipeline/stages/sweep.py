"""``sweep`` and ``demo``: evaluation cells over envs x DB sizes x methods, and the report.

Each cell is an ``evaluate`` node (cached on its own, so an interrupted sweep resumes where it stopped, and
``--executor ray`` fans the cells out). A cell's artefact holds all the report reads (rows, start and goal poses,
driven paths), so ``pipeline push sweep DIR --stage evaluate`` saves the finished cells and, on a fresh machine
at the same code, ``pipeline pull DIR`` makes the sweep run only the cells that are missing. ``demo`` is the
same on the small env with one DB size and a few trials, end to end from a cold cache.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.core.stage import Dep, StageContext, stage
from pipeline.errors import ConfigError
from pipeline.io.schemas import pb
from pipeline.methods import method_names, paper_methods

SWEEP_TOPICS = {"/sweep/rows": "gsplatvnm.EvaluationRow"}


def parse_db_sizes(specs: tuple[str, ...], envs: tuple[str, ...], where: str) -> dict[str, list[int]]:
    """``("small:300/500", ...)`` -> ``{"small": [300, 500]}``; every env needs an entry.

    Raises:
        ConfigError: malformed entry or an env without DB sizes.
    """
    out: dict[str, list[int]] = {}
    for spec in specs:
        env, sep, sizes = spec.partition(":")
        try:
            out[env.strip()] = [int(s) for s in sizes.split("/") if s.strip()]
        except ValueError:
            raise ConfigError(f"{where}.db_sizes: {spec!r} is not env:size/size/...") from None
        if not sep or not out[env.strip()]:
            raise ConfigError(f"{where}.db_sizes: {spec!r} is not env:size/size/...")
    for env in envs:
        if env not in out:
            raise ConfigError(f"{where}.db_sizes: no DB sizes for env {env!r}")
    return out


@dataclass(frozen=True)
class SweepConfig:
    """Args:
    envs: environments.
    db_sizes: DB sizes per env as env:size/size/... (the paper's by default).
    methods: any of gsplatvnm, itg, no-itg, oracle, splat-oracle, gsplatvnm-replan (default: the first four).
    trials: episodes per cell.
    max_steps: control steps per episode.
    global_mapper_above: DBs with more images than this are mapped with the global mapper (GLOMAP; COLMAP's
        incremental mapper takes hours on 2000-3000 images); 0 keeps the sfm stage's own setting everywhere.
    """

    envs: tuple[str, ...] = ("small", "medium", "large")
    db_sizes: tuple[str, ...] = ("small:300/500/1000", "medium:500/800/1000", "large:300/1000/2000/3000")
    methods: tuple[str, ...] = paper_methods()
    trials: int = 20
    max_steps: int = 500
    global_mapper_above: int = 1500

    def __post_init__(self) -> None:
        parse_db_sizes(self.db_sizes, self.envs, "sweep")
        if self.global_mapper_above < 0:
            raise ConfigError(f"sweep.global_mapper_above: {self.global_mapper_above} is negative")
        for m in self.methods:
            if m not in method_names():
                raise ConfigError(f"sweep.methods: unknown method {m!r}; known: {', '.join(method_names())}")


def cells(cfg: SweepConfig, extra: dict[str, str] | None = None) -> dict[str, Dep]:
    """One ``evaluate`` input per cell (``<env>-<db>-<method>``) and one ``scene`` per env (``map:<env>``, the
    floor plan under the figures and the recording). A cell's ``evaluate`` artefact carries everything the report
    needs, so a sweep whose cells were pulled from a results folder (``pipeline pull``) runs nothing upstream."""
    sizes = parse_db_sizes(cfg.db_sizes, cfg.envs, "sweep")
    deps = {}
    for env in cfg.envs:
        for db in sizes[env]:
            for m in cfg.methods:
                params = {"env": env, "db_size": str(db), "method": m, "trials": str(cfg.trials),
                          "rollout.max_steps": str(cfg.max_steps), **(extra or {})}
                if 0 < cfg.global_mapper_above < db:
                    params["sfm.colmap.mapper"] = "global"
                deps[f"{env}-{db}-{m}"] = Dep("evaluate", params)
                deps[f"map:{env}"] = Dep("scene", params)
    return deps


def _cell_names(ctx: StageContext) -> list[str]:
    return sorted(n for n in ctx.inputs if ":" not in n)


def _collect(ctx: StageContext) -> list[pb.EvaluationRow]:
    rows: list[pb.EvaluationRow] = []
    for name in _cell_names(ctx):
        with ctx.open_input(name) as r:
            rows.extend(r.read_all("/evaluate/rows", pb.EvaluationRow))
    return rows


def _commits(ctx: StageContext) -> dict[str, str]:
    """The code commit each cell ran at (its manifest's ``git`` record), by cell name."""
    out = {}
    for name in _cell_names(ctx):
        git = ctx.input(name).manifest.get("git") or {}
        out[name] = str(git.get("commit", "unknown"))[:12] + ("+dirty" if git.get("dirty") else "")
    return out


def _trajectory_figures(ctx: StageContext, out_dir: Path) -> list[Path]:
    """``traj-<env>-<db>-<method>.png`` per cell (driven paths over the scene's occupancy map), listed in a
    "Trajectories" section appended to ``report.md``."""
    from foxglove_schemas_protobuf.Grid_pb2 import Grid

    from pipeline.io import messages as fx
    from pipeline.report import trajectory_figure

    maps = {}
    for name in sorted(n for n in ctx.inputs if n.startswith("map:")):
        with ctx.open_input(name) as r:
            maps[name[4:]] = fx.grid_to_numpy(r.first("/scene/occupancy", Grid))
    figures: list[Path] = []
    for name in _cell_names(ctx):
        with ctx.open_input(name) as r:
            row = r.first("/evaluate/rows", pb.EvaluationRow) if r.counts.get("/evaluate/rows") else None
            if row is None:
                continue
            starts = {int(e.index): e for e in r.read_all("/evaluate/episodes", pb.Episode)}
            drives = r.read_all("/evaluate/trajectory", pb.Plan)
            radius = float(r.first("/evaluate/summary", pb.Scalars).values.get("success_radius_m", math.nan))
        episodes = []
        for d in sorted(drives, key=lambda d: d.episode):
            xy = np.array([[q.x, q.y] for q in d.poses], dtype=np.float64).reshape(-1, 2)
            e = starts.get(int(d.episode))
            start = (e.start.x, e.start.y) if e is not None else (tuple(xy[0]) if len(xy) else None)
            goal = (e.goal.x, e.goal.y) if e is not None and math.isfinite(e.goal.x) else None
            episodes.append((xy, start, goal, bool(d.ok)))
        occ, origin, res = maps[row.env]
        figures.append(trajectory_figure(name, occ, origin, res, episodes, out_dir / f"traj-{name}.png",
                                         radius if np.isfinite(radius) else None))
    if figures:
        with open(out_dir / "report.md", "a") as f:
            f.write("\n## Trajectories\n\nDriven paths over the occupancy map, per cell (green: reached, red: "
                    "failed; circles: the success radius).\n\n")
            f.writelines(f"![{p.stem}]({p.name})\n" for p in figures)
    return figures


def _write(ctx: StageContext, cfg: SweepConfig, rows: list[pb.EvaluationRow], title: str, notes: str) -> None:
    from pipeline.replay import build_recording
    from pipeline.report import rows_frame, summary_table, write_report

    report_dir = ctx.path("report/x").parent
    paths = write_report(rows, report_dir, title, notes, commits=_commits(ctx))
    paths += _trajectory_figures(ctx, report_dir)
    # The recording: the first env's map, then its first DB size's cells, one colour per method.
    env = cfg.envs[0]
    db = parse_db_sizes(cfg.db_sizes, cfg.envs, "sweep")[env][0]
    arts = [(env, ctx.input(f"map:{env}").mcap)]
    arts += [(f"{env}-{db}-{m}", ctx.input(f"{env}-{db}-{m}").mcap) for m in cfg.methods]
    rrd = report_dir / "trajectories.rrd"
    # The scene's occupancy map goes in, its mesh does not: seen from above, the ceiling hides the paths.
    build_recording(arts, rrd, exclude_sidecars=("mesh.ply",))
    paths.append(rrd)
    with ctx.writer() as w:
        for i, row in enumerate(rows):
            w.write("/sweep/rows", row, i)
        for p in paths:
            media = {"md": "text/markdown", "png": "image/png", "csv": "text/csv",
                     "rrd": "application/x-rerun"}[p.suffix[1:]]
            w.add_sidecar(f"report/{p.name}", p, media)
    import polars as pl

    with pl.Config(tbl_rows=100, tbl_cols=12, tbl_hide_dataframe_shape=True):
        ctx.log("\n" + str(summary_table(rows_frame(rows))))


@stage("sweep", config=SweepConfig, deps=lambda cfg: cells(cfg), topics=SWEEP_TOPICS,
       code=("pipeline.report",), libs=("polars", "matplotlib"),
       description="envs x DB sizes x methods evaluation cells, report (tables, SPL plots, storage)")
def sweep_stage(ctx: StageContext, cfg: SweepConfig) -> None:
    _write(ctx, cfg, _collect(ctx), "GSplatVNM sweep", f"{cfg.trials} trials per cell, max {cfg.max_steps} steps.")


@dataclass(frozen=True)
class DemoConfig(SweepConfig):
    """The demo: the small env, one DB size, a few trials of every method (a cold cache runs in minutes).

    Four episodes at the paper's 500-step limit (they were 2 of 200 steps, where one episode each of oracle and
    gsplatvnm ran out of steps or stopped 0.52 m out, so "most goals" could not show); set by the cold run's
    cost, not by its outcome: ``pipeline run demo -j 2`` runs in 6 min 35 s cold on 2 cores
    (datasets/results/demo-2026-12-18).

    Args:
        iterations: splat training steps.
        gaussians: the splat's fixed Gaussian budget (the capacity rule off: ``splat.capacity.per_m2=0``), the
            default of 20,000 being the budget every map had before the rule, so a cold demo stays within
            minutes; 0 = the capacity rule as in a sweep.
        pairing: SfM pairing.
        opacity_reg: the splat's MCMC opacity regulariser: 0.01, the value the demo's measured map was trained
            with (the splat stage's default has been 0.003 since datasets/results/opacity-reg-2026-12-25, chosen
            for maps under the capacity rule), so the demo's map and outcome stay those measured.
    """

    envs: tuple[str, ...] = ("small",)
    db_sizes: tuple[str, ...] = ("small:300",)
    trials: int = 4
    max_steps: int = 500
    iterations: int = 1500
    gaussians: int = 20_000
    pairing: str = "sequential+odometry"
    opacity_reg: float = 0.01


def _demo_params(cfg: DemoConfig) -> dict[str, str]:
    p = {"splat.train.iterations": str(cfg.iterations), "sfm.colmap.pairing": cfg.pairing,
         "splat.train.opacity_reg": str(cfg.opacity_reg)}
    if cfg.gaussians > 0:
        p |= {"splat.capacity.per_m2": "0", "splat.train.cap_max": str(cfg.gaussians)}
    return p


@stage("demo", config=DemoConfig, deps=lambda cfg: cells(cfg, _demo_params(cfg)),
       topics=SWEEP_TOPICS, code=("pipeline.report",), libs=("polars", "matplotlib"),
       description="end-to-end demo on the small env: every method, a few trials, the report")
def demo_stage(ctx: StageContext, cfg: DemoConfig) -> None:
    _write(ctx, cfg, _collect(ctx), "GSplatVNM demo (small env)",
           f"{cfg.trials} trials per method, DB {cfg.db_sizes[0]}, max {cfg.max_steps} steps, "
           f"{cfg.iterations} splat iterations, "
           + (f"{cfg.gaussians} Gaussians." if cfg.gaussians > 0 else "Gaussians by the capacity rule."))

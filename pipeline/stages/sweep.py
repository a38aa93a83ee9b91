"""``sweep`` and ``demo``: evaluation cells over envs x DB sizes x methods, and the report.

Each cell is an ``evaluate`` node (cached on its own, so an interrupted sweep resumes where it stopped, and
``--executor ray`` fans the cells out). ``demo`` is the same on the small env with one DB size and a few
trials, end to end from a cold cache.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.core.stage import Dep, StageContext, stage
from pipeline.errors import ConfigError
from pipeline.io.schemas import pb
from pipeline.stages.targets import METHODS, PAPER_METHODS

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
    methods: tuple[str, ...] = PAPER_METHODS
    trials: int = 20
    max_steps: int = 500
    global_mapper_above: int = 1500

    def __post_init__(self) -> None:
        parse_db_sizes(self.db_sizes, self.envs, "sweep")
        if self.global_mapper_above < 0:
            raise ConfigError(f"sweep.global_mapper_above: {self.global_mapper_above} is negative")
        for m in self.methods:
            if m not in METHODS:
                raise ConfigError(f"sweep.methods: unknown method {m!r}; known: {', '.join(METHODS)}")


def cells(cfg: SweepConfig, extra: dict[str, str] | None = None) -> dict[str, Dep]:
    """One ``evaluate`` input per cell, plus the scene and rollouts of the first env and DB size (the recording)."""
    sizes = parse_db_sizes(cfg.db_sizes, cfg.envs, "sweep")
    deps = {}
    for env in cfg.envs:
        for db in sizes[env]:
            for m in cfg.methods:
                params = {"env": env, "db_size": str(db), "method": m, "trials": str(cfg.trials),
                          "max_steps": str(cfg.max_steps), **(extra or {})}
                if 0 < cfg.global_mapper_above < db:
                    params["sfm.mapper"] = "global"
                deps[f"{env}-{db}-{m}"] = Dep("evaluate", params)
                deps[f"traj:{env}|{db}|{m}"] = Dep("rollout", params)  # a trajectory figure per cell
                deps[f"map:{env}"] = Dep("scene", params)
                if env == cfg.envs[0] and db == sizes[env][0]:
                    deps[f"rollout:{env}-{db}-{m}"] = Dep("rollout", params)
                    deps[f"scene:{env}"] = Dep("scene", params)
    return deps


def _collect(ctx: StageContext) -> list[pb.EvaluationRow]:
    rows: list[pb.EvaluationRow] = []
    for name in sorted(n for n in ctx.inputs if ":" not in n):  # the evaluate cells
        with ctx.open_input(name) as r:
            rows.extend(r.read_all("/evaluate/rows", pb.EvaluationRow))
    return rows


def _trajectory_figures(ctx: StageContext, out_dir: Path) -> list[Path]:
    """``traj-<env>-<db>-<method>.png`` per cell (driven paths over the scene's occupancy map), listed in a
    "Trajectories" section appended to ``report.md``."""
    from foxglove_schemas_protobuf.Grid_pb2 import Grid
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    from pipeline.io import messages as fx
    from pipeline.report import trajectory_figure

    maps = {}
    for name in sorted(n for n in ctx.inputs if n.startswith("map:")):
        with ctx.open_input(name) as r:
            maps[name[4:]] = fx.grid_to_numpy(r.first("/scene/occupancy", Grid))
    figures: list[Path] = []
    for name in sorted(n for n in ctx.inputs if n.startswith("traj:")):
        env, db, method = name[5:].split("|")
        with ctx.open_input(name) as r:
            steps = r.read_all("/rollout/steps", pb.RolloutStep)
            outs = {o.episode: o for o in r.read_all("/rollout/outcome", pb.RolloutOutcome)}
            marks = {}
            if "/rollout/scene" in r.topics:
                for m in r.read_all("/rollout/scene", SceneUpdate):
                    for ent in m.entities:
                        arrows = [(a.pose.position.x, a.pose.position.y) for a in ent.arrows]
                        marks[int(ent.id.split("/")[1])] = arrows
            radius = float(r.metadata().get("gsplatvnm.rollout", {}).get("success_radius_m", "nan"))
        episodes = []
        for e in sorted(outs):
            xy = np.array([[s.pose_gt.x, s.pose_gt.y] for s in steps if s.episode == e], dtype=np.float64)
            arrows = marks.get(e, [])
            start = arrows[0] if len(arrows) == 2 else (tuple(xy[0]) if len(xy) else None)
            goal = arrows[1] if len(arrows) == 2 else None
            episodes.append((xy.reshape(-1, 2), start, goal, bool(outs[e].success)))
        occ, origin, res = maps[env]
        figures.append(trajectory_figure(f"{env}-{db}-{method}", occ, origin, res, episodes,
                                         out_dir / f"traj-{env}-{db}-{method}.png",
                                         radius if np.isfinite(radius) else None))
    if figures:
        with open(out_dir / "report.md", "a") as f:
            f.write("\n## Trajectories\n\nDriven paths over the occupancy map, per cell (green: reached, red: "
                    "failed; circles: the success radius).\n\n")
            f.writelines(f"![{p.stem}]({p.name})\n" for p in figures)
    return figures


def _write(ctx: StageContext, rows: list[pb.EvaluationRow], title: str, notes: str) -> None:
    from pipeline.replay import build_recording
    from pipeline.report import rows_frame, summary_table, write_report

    report_dir = ctx.path("report/x").parent
    paths = write_report(rows, report_dir, title, notes)
    rollouts = [(name.split(":", 1)[1], ctx.input(name).mcap) for name in sorted(ctx.inputs)
                if name.startswith("scene:")]  # the map first, then one colour per method
    rollouts += [(name.split(":", 1)[1], ctx.input(name).mcap) for name in sorted(ctx.inputs)
                 if name.startswith("rollout:")]
    paths += _trajectory_figures(ctx, report_dir)
    rrd = report_dir / "trajectories.rrd"
    # The scene's occupancy map goes in, its mesh does not: seen from above, the ceiling hides the paths.
    build_recording(rollouts, rrd, exclude_topics=("/rollout/observation", "/rollout/subgoal"),
                    exclude_sidecars=("mesh.ply",))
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
    _write(ctx, _collect(ctx), "GSplatVNM sweep", f"{cfg.trials} trials per cell, max {cfg.max_steps} steps.")


@dataclass(frozen=True)
class DemoConfig(SweepConfig):
    """The demo: the small env, one DB size, a few trials of every method (a cold cache runs in minutes).

    Args:
        iterations: splat training steps.
        pairing: SfM pairing.
    """

    envs: tuple[str, ...] = ("small",)
    db_sizes: tuple[str, ...] = ("small:300",)
    trials: int = 2
    max_steps: int = 200
    iterations: int = 1500
    pairing: str = "sequential+odometry"


@stage("demo", config=DemoConfig,
       deps=lambda cfg: cells(cfg, {"iterations": str(cfg.iterations), "pairing": cfg.pairing}),
       topics=SWEEP_TOPICS, code=("pipeline.report",), libs=("polars", "matplotlib"),
       description="end-to-end demo on the small env: every method, a few trials, the report")
def demo_stage(ctx: StageContext, cfg: DemoConfig) -> None:
    _write(ctx, _collect(ctx), "GSplatVNM demo (small env)",
           f"{cfg.trials} trials per method, DB {cfg.db_sizes[0]}, max {cfg.max_steps} steps, "
           f"{cfg.iterations} splat iterations.")

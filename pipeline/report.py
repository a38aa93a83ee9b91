"""The sweep report: Markdown tables and plots (SPL distributions like the paper's Fig. 3, SR / PE-SR / VF-SR like
Table I, storage like Table II), built with polars and matplotlib from evaluation rows."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import polars as pl
from numpy.typing import NDArray

from pipeline.io.schemas import pb

PAPER_GRID = {"small": (300, 500, 1000), "medium": (500, 800, 1000), "large": (300, 1000, 2000, 3000)}
PAPER: dict[tuple[str, str], tuple[float, float | None, float | None]] = {
    # GSplatVNM paper, Table I (SR / PE-SR / VF-SR), whole, for reference in the report. Our small / medium / large
    # stand for its Greigsville / Ribera / skokloster-castle.
    ("gsplatvnm", "small"): (0.55, 0.39, 0.38), ("gsplatvnm", "medium"): (0.40, 0.47, 0.33),
    ("gsplatvnm", "large"): (0.59, 0.62, 0.37),
    ("itg", "small"): (0.42, 0.27, 0.48), ("itg", "medium"): (0.27, 0.34, 0.51), ("itg", "large"): (0.39, 0.20, 0.59),
    ("no-itg", "small"): (0.47, 0.27, 0.22), ("no-itg", "medium"): (0.30, 0.34, 0.05),
    ("no-itg", "large"): (0.34, 0.20, 0.18),
}
PAPER_STORAGE_MB = {300: (322, 508), 1000: (840, 530), 2000: (2300, 442), 3000: (3400, 223)}
"""The paper's Table II (skokloster-castle, our ``large``): image DB size -> (ITG MB, 3DGS MB)."""


def rows_frame(rows: list[pb.EvaluationRow]) -> pl.DataFrame:
    return pl.DataFrame(
        [{"env": r.env, "db_size": r.db_size, "method": r.method, "episode": r.episode, "success": r.success,
          "spl": r.spl, "pe_success": r.pe_success, "vf_success": r.vf_success, "path_length_m": r.path_length_m,
          "steps": r.steps, "storage_bytes": r.storage_bytes, "final_distance_m": r.final_distance_m,
          "min_distance_m": r.min_distance_m, "outcome": outcome_class(r.success, r.reason)} for r in rows],
        schema={"env": pl.Utf8, "db_size": pl.Int64, "method": pl.Utf8, "episode": pl.Int64, "success": pl.Boolean,
                "spl": pl.Float64, "pe_success": pl.Boolean, "vf_success": pl.Boolean, "path_length_m": pl.Float64,
                "steps": pl.Int64, "storage_bytes": pl.Int64, "final_distance_m": pl.Float64,
                "min_distance_m": pl.Float64, "outcome": pl.Utf8})


OUTCOMES = ("reached", "reached, stopped", "reached at max_steps", "stopped early", "max_steps", "no targets")


def outcome_class(success: bool, reason: str) -> str:
    """How an episode ended, from the rollout's reason: one of :data:`OUTCOMES` (``""`` when unknown).

    ``reached``: the robot entered the success radius (``success_rule=reach``); ``stopped early``: the
    navigator's stop rule fired outside the success radius (a false arrival).
    """
    if not reason:
        return ""
    if reason.startswith("targets:"):
        return "no targets"
    if reason.startswith("reached"):
        return "reached"
    if reason.startswith("navigator"):
        return "reached, stopped" if success else "stopped early"
    return "reached at max_steps" if success else "max_steps"


def outcome_table(df: pl.DataFrame) -> pl.DataFrame:
    """Per env, DB size and method: how many episodes ended each way, and the median final and closest
    distances to the goal (m)."""
    return (df.group_by(["env", "db_size", "method"], maintain_order=True)
            .agg(pl.len().alias("n"), *[(pl.col("outcome") == o).sum().alias(o) for o in OUTCOMES],
                 pl.col("final_distance_m").median().alias("median final m"),
                 pl.col("min_distance_m").median().alias("median closest m"))
            .sort(["env", "db_size", "method"]))


def wilson_interval(successes: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a success rate (scipy's ``binomtest(...).proportion_ci``); ``(0, 1)`` when
    ``n == 0``.

    Args:
        successes: number of successes, ``0 <= successes <= n``.
        n: number of trials.
        level: confidence level of the two-sided interval.

    Returns:
        ``(low, high)`` in [0, 1].
    """
    from scipy.stats import binomtest

    if n <= 0:
        return 0.0, 1.0
    ci = binomtest(int(successes), int(n)).proportion_ci(confidence_level=level, method="wilson")
    return float(ci.low), float(ci.high)


def _sr_intervals(table: pl.DataFrame) -> list[tuple[float, float]]:
    """The Wilson interval of each row of a summary table (successes recovered from its SR and n)."""
    return [wilson_interval(round(sr * n), n) for sr, n in zip(table["SR"], table["n"], strict=True)]


def _with_interval(table: pl.DataFrame) -> pl.DataFrame:
    ci = _sr_intervals(table)
    return table.insert_column(table.columns.index("SR") + 1,
                               pl.Series("SR 95% CI", [f"{lo:.2f}-{hi:.2f}" for lo, hi in ci]))


def paired_table(df: pl.DataFrame, reference: str = "gsplatvnm") -> pl.DataFrame:
    """Per env, DB size and other method: episodes that only ``reference``, only the other, both or neither solved.

    The methods of one cell run the same episodes, so these counts compare them episode by episode.
    """
    ref = df.filter(pl.col("method") == reference).select("env", "db_size", "episode",
                                                          pl.col("success").alias("ref"))
    other = df.filter(pl.col("method") != reference).select("env", "db_size", "method", "episode", "success")
    joined = other.join(ref, on=["env", "db_size", "episode"], how="inner")
    table = (joined.group_by(["env", "db_size", "method"], maintain_order=True)
             .agg(pl.len().alias("n"), (pl.col("ref") & ~pl.col("success")).sum().alias(f"only {reference}"),
                  (~pl.col("ref") & pl.col("success")).sum().alias("only method"),
                  (pl.col("ref") & pl.col("success")).sum().alias("both"),
                  (~pl.col("ref") & ~pl.col("success")).sum().alias("neither"))
             .sort(["env", "db_size", "method"]))
    p = [mcnemar_p(int(a), int(b)) for a, b in zip(table[f"only {reference}"], table["only method"], strict=True)]
    return table.with_columns(pl.Series("McNemar p", p, dtype=pl.Float64).round(3))


def mcnemar_p(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p-value from the discordant pairs (a binomial test at 1/2; 1.0 without any)."""
    from scipy.stats import binomtest

    n = only_a + only_b
    return 1.0 if n == 0 else float(binomtest(min(only_a, only_b), n, 0.5).pvalue)


def missing_cells(df: pl.DataFrame) -> list[str]:
    """The (env, DB size) cells of the paper's grid that ``df`` has no rows for, as ``env/size``."""
    have = set(df.select("env", "db_size").unique().rows())
    return [f"{e}/{d}" for e, sizes in PAPER_GRID.items() for d in sizes if (e, d) not in have]


def _sr_plot(table: pl.DataFrame, path: Path) -> None:
    import matplotlib.pyplot as plt

    envs = table["env"].unique(maintain_order=True).to_list()
    fig, axes = plt.subplots(1, max(1, len(envs)), figsize=(6.2 * max(1, len(envs)), 3.4), squeeze=False)
    for ax, env in zip(axes[0], envs, strict=False):
        sub = table.filter(pl.col("env") == env)
        methods = sub["method"].unique(maintain_order=True).to_list()
        all_sizes = sorted(set(sub["db_size"].to_list()))
        step = 0.015 * max(all_sizes)  # methods side by side, so that tied SRs do not hide each other
        for j, method in enumerate(methods):
            m = sub.filter(pl.col("method") == method).sort("db_size")
            sizes, sr, ci = m["db_size"].to_list(), m["SR"].to_list(), _sr_intervals(m)
            err = [[s - lo for s, (lo, _) in zip(sr, ci, strict=True)],
                   [hi - s for s, (_, hi) in zip(sr, ci, strict=True)]]
            x = [d + (j - (len(methods) - 1) / 2) * step for d in sizes]
            line = ax.errorbar(x, sr, yerr=err, marker="o", capsize=3, label=method)
            ref = PAPER.get((method, env))
            if ref is not None:  # the paper's SR for this method and env (its Table I), dashed, same colour
                ax.axhline(ref[0], ls="--", lw=1, color=line[0].get_color(), label=f"{method}: paper")
        ax.set_xticks(all_sizes, [str(d) for d in all_sizes], rotation=30 if len(all_sizes) > 3 else 0)
        ax.set_title(f"SR vs DB size, {env} (95% Wilson)", fontsize=9)
        ax.set_xlabel("DB images")
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.05, 1.05)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")  # the legends sit outside the axes
    plt.close(fig)


def summary_table(df: pl.DataFrame) -> pl.DataFrame:
    return (df.group_by(["env", "db_size", "method"], maintain_order=True)
            .agg(pl.len().alias("n"), pl.col("success").mean().alias("SR"), pl.col("spl").mean().alias("SPL"),
                 pl.col("pe_success").mean().alias("PE-SR"), pl.col("vf_success").mean().alias("VF-SR"),
                 pl.col("path_length_m").mean().alias("path_m"), pl.col("steps").mean().alias("steps"),
                 (pl.col("storage_bytes").first() / 1e6).alias("storage_MB"))
            .sort(["env", "db_size", "method"]))


def _md(df: pl.DataFrame) -> str:
    cols = df.columns
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for row in df.iter_rows():
        lines.append("| " + " | ".join(f"{v:.2f}" if isinstance(v, float) else str(v) for v in row) + " |")
    return "\n".join(lines)


def write_report(rows: list[pb.EvaluationRow], out_dir: Path, title: str, notes: str = "",
                 commits: Mapping[str, str] | None = None) -> list[Path]:
    """Write ``report.md``, ``spl.png``, ``sr.png`` and ``rows.csv`` into ``out_dir``; returns the paths.

    Args:
        commits: the code commit each cell ran at, by ``<env>-<db_size>-<method>``: a ``commit`` column in
            ``rows.csv`` and a line in the report (which says so when the cells come from several commits).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    df = rows_frame(rows)
    table = summary_table(df)
    paths = []
    csv = out_dir / "rows.csv"
    code = ""
    if commits is not None:
        cell = pl.concat_str([pl.col("env"), pl.col("db_size").cast(pl.Utf8), pl.col("method")], separator="-")
        df_out = df.with_columns(cell.replace_strict(dict(commits), default="unknown").alias("commit"))
        used = sorted(set(df_out["commit"].to_list()))
        code = (f"Code: commit `{used[0]}` in every row." if len(used) == 1 else
                f"Code: **{len(used)} commits** among the rows ({', '.join(f'`{c}`' for c in used)}): not one "
                "code version; see the `commit` column of rows.csv.")
        df_out.write_csv(csv)
    else:
        df.write_csv(csv)
    paths.append(csv)
    envs = table["env"].unique(maintain_order=True).to_list()
    widest = max((df.filter(pl.col("env") == e).select(["db_size", "method"]).unique().height for e in envs),
                 default=1)
    panel_w = max(4.0, 0.55 * widest + 1.5)  # room for every box's label
    fig, axes = plt.subplots(1, max(1, len(envs)), figsize=(panel_w * max(1, len(envs)), 3.9), squeeze=False)
    for ax, env in zip(axes[0], envs, strict=False):
        sub = df.filter(pl.col("env") == env)
        keys = sub.select(["db_size", "method"]).unique(maintain_order=True).sort(["db_size", "method"]).rows()
        data = [sub.filter((pl.col("db_size") == d) & (pl.col("method") == m))["spl"].to_list() for d, m in keys]
        ax.boxplot(data, showmeans=True)
        ax.set_xticks(range(1, len(keys) + 1), [f"{m}\n{d}" for d, m in keys], fontsize=7, rotation=45,
                      ha="right", rotation_mode="anchor")
        ax.set_title(f"SPL, {env} (box: quartiles, triangle: mean)", fontsize=9)
        ax.set_xlabel("method, DB images")
        ax.set_ylabel("SPL")
        ax.set_ylim(-0.05, 1.05)
    fig.tight_layout()
    png = out_dir / "spl.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    paths.append(png)
    sr_png = out_dir / "sr.png"
    _sr_plot(table, sr_png)
    paths.append(sr_png)
    missing = missing_cells(df)
    coverage = (["All cells of the paper's grid (env x DB size) are in this report."] if not missing else
                [f"Cells of the paper's grid not in this report: {', '.join(missing)}."])
    paired = paired_table(df)
    storage = (table.select(["env", "db_size", "method", "storage_MB"]).sort(["env", "method", "db_size"]))
    paper = [f"| {m} | {e} | {v[0]} | {v[1] if v[1] is not None else '-'} | {v[2] if v[2] is not None else '-'} |"
             for (m, e), v in PAPER.items()]
    md = [f"# {title}", "", notes, *(["", code] if code else []), "", "## Success rates (like the paper's Table I)", "",
          _md(_with_interval(table)), "",
          "SR: reached within the success radius of the goal within the step limit (rollout.success_rule: "
          "`reach`, the paper's rule, ends the episode on entering the radius; `stop` asks the robot to stop "
          "inside it). SPL: success weighted by path length (geodesic "
          "shortest path from the simulator). PE-SR: start and goal poses both within the success radius and "
          "30 deg (checked automatically against ground truth). VF-SR: the robot came within the success radius "
          "of the last target view's pose (world frame: where the method's views end, not necessarily the goal); "
          "NoMaD's own \"arrived\" does not count. "
          "SR 95% CI: Wilson score interval over the cell's episodes.", "", *coverage, "",
          "![SR](sr.png)", "",
          "## How episodes ended", "",
          "`reached`: entered the success radius; `stopped early`: NoMaD's stop rule fired outside the success "
          "radius (a false arrival); `max_steps`: still driving at the step limit; `no targets`: the method had "
          "nothing to follow (e.g. no plan).", "",
          _md(outcome_table(df)), "",
          "## Episode by episode against gsplatvnm", "",
          "Every method of a cell runs the same episodes (same start, goal and goal image). McNemar p: the exact "
          "two-sided test on the discordant episodes; p >= 0.05 means the difference is noise at this sample "
          "size.", "",
          _md(paired) if paired.height else "(no gsplatvnm rows to pair with)", "",
          "## SPL distributions (like the paper's Fig. 3)", "", "![SPL](spl.png)", "",
          "## Storage (like the paper's Table II)", "", _md(storage), "",
          "The paper's Table II (skokloster-castle, our `large`):", "", "| images | ITG MB | 3DGS MB |",
          "|---|---|---|", *[f"| {n} | {itg} | {gs} |" for n, (itg, gs) in PAPER_STORAGE_MB.items()], "",
          "## The paper's numbers, for reference", "", "| method | env | SR | PE-SR | VF-SR |", "|---|---|---|---|---|",
          *paper, ""]
    mdp = out_dir / "report.md"
    mdp.write_text("\n".join(md))
    paths.append(mdp)
    return paths


def trajectory_figure(cell: str, occupancy: NDArray[np.uint8], origin: tuple[float, float], resolution: float,
                      episodes: list[tuple[NDArray[np.float64], tuple[float, float] | None,
                                           tuple[float, float] | None, bool]],
                      path: Path, radius: float | None = None) -> Path:
    """A top-down figure of one cell: every episode's driven path over the scene's occupancy map.

    Args:
        cell: its name (``env-db-method``), the title.
        occupancy: (H, W) uint8 grid, row 0 at ``origin`` y, 0 free (values > 0 occupied).
        origin: world (x, y) of cell (0, 0)'s corner (m).
        resolution: metres per cell.
        episodes: per episode ``(path (N, 2), start (x, y), goal (x, y), success)``.
        path: the PNG to write.
        radius: success radius drawn around each goal (m).

    Returns:
        ``path``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = occupancy.shape
    extent = (origin[0], origin[0] + w * resolution, origin[1], origin[1] + h * resolution)
    fig, ax = plt.subplots(figsize=(6.0, 6.0 * h / max(w, 1) + 0.6))
    ax.imshow(occupancy > 0, origin="lower", extent=extent, cmap="Greys", vmin=0, vmax=1.6, interpolation="nearest")
    labelled: set[bool] = set()  # one legend entry for reached, one for failed
    for i, (xy, start, goal, ok) in enumerate(episodes):
        color = "tab:green" if ok else "tab:red"
        if len(xy):
            ax.plot(xy[:, 0], xy[:, 1], "-", color=color, lw=1.2, alpha=0.8,
                    label=None if ok in labelled else ("reached" if ok else "failed"))
            labelled.add(ok)
        if start is not None:
            ax.plot(*start, "o", color="tab:blue", ms=4)
        if goal is not None:
            ax.plot(*goal, "*", color="black", ms=8)
            if radius:
                ax.add_patch(plt.Circle(goal, radius, fill=False, lw=0.6, color="black", alpha=0.6))
            ax.annotate(str(i), goal, textcoords="offset points", xytext=(3, 3), fontsize=6)
    ax.plot([], [], "o", color="tab:blue", ms=4, label="start")
    ax.plot([], [], "*", color="black", ms=8, label="goal (episode no.)")
    n_ok = sum(e[3] for e in episodes)
    ax.set_title(f"{cell}: {n_ok} / {len(episodes)} reached", fontsize=9)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path

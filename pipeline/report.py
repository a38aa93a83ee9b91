"""The sweep report: Markdown tables and plots (SPL distributions like the paper's Fig. 3, SR / PE-SR / VF-SR like
Table I, storage like Table II), built with polars and matplotlib from evaluation rows."""

from __future__ import annotations

from pathlib import Path

import polars as pl

from pipeline.io.schemas import pb

PAPER = {  # GSplatVNM paper, Table I (SR / PE-SR / VF-SR), for reference in the report
    ("gsplatvnm", "small"): (0.55, 0.39, 0.38), ("gsplatvnm", "medium"): (0.40, 0.47, 0.33),
    ("gsplatvnm", "large"): (0.59, 0.62, 0.37), ("itg", "small"): (0.42, None, None),
    ("itg", "medium"): (0.27, None, None), ("itg", "large"): (0.39, None, None),
}


def rows_frame(rows: list[pb.EvaluationRow]) -> pl.DataFrame:
    return pl.DataFrame(
        [{"env": r.env, "db_size": r.db_size, "method": r.method, "episode": r.episode, "success": r.success,
          "spl": r.spl, "pe_success": r.pe_success, "vf_success": r.vf_success, "path_length_m": r.path_length_m,
          "steps": r.steps, "storage_bytes": r.storage_bytes} for r in rows],
        schema={"env": pl.Utf8, "db_size": pl.Int64, "method": pl.Utf8, "episode": pl.Int64, "success": pl.Boolean,
                "spl": pl.Float64, "pe_success": pl.Boolean, "vf_success": pl.Boolean, "path_length_m": pl.Float64,
                "steps": pl.Int64, "storage_bytes": pl.Int64})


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


def write_report(rows: list[pb.EvaluationRow], out_dir: Path, title: str, notes: str = "") -> list[Path]:
    """Write ``report.md``, ``spl.png`` and ``rows.csv`` into ``out_dir``; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    df = rows_frame(rows)
    table = summary_table(df)
    paths = []
    csv = out_dir / "rows.csv"
    df.write_csv(csv)
    paths.append(csv)
    envs = table["env"].unique(maintain_order=True).to_list()
    fig, axes = plt.subplots(1, max(1, len(envs)), figsize=(5 * max(1, len(envs)), 3.6), squeeze=False)
    for ax, env in zip(axes[0], envs, strict=False):
        sub = df.filter(pl.col("env") == env)
        keys = sub.select(["db_size", "method"]).unique(maintain_order=True).sort(["db_size", "method"]).rows()
        data = [sub.filter((pl.col("db_size") == d) & (pl.col("method") == m))["spl"].to_list() for d, m in keys]
        ax.boxplot(data, showmeans=True)
        ax.set_xticks(range(1, len(keys) + 1), [f"{m}\n{d}" for d, m in keys], fontsize=7)
        ax.set_title(f"SPL, {env}")
        ax.set_ylim(-0.05, 1.05)
    fig.tight_layout()
    png = out_dir / "spl.png"
    fig.savefig(png, dpi=110)
    plt.close(fig)
    paths.append(png)
    storage = (table.select(["env", "db_size", "method", "storage_MB"]).sort(["env", "method", "db_size"]))
    paper = [f"| {m} | {e} | {v[0]} | {v[1] if v[1] is not None else '-'} | {v[2] if v[2] is not None else '-'} |"
             for (m, e), v in PAPER.items()]
    md = [f"# {title}", "", notes, "", "## Success rates (like the paper's Table I)", "", _md(table), "",
          "SR: reached within the success radius of the goal. SPL: success weighted by path length (geodesic "
          "shortest path from the simulator). PE-SR: start and goal poses both within the success radius and "
          "30 deg (checked automatically against ground truth). VF-SR: NoMaD reached the final target node.", "",
          "## SPL distributions (like the paper's Fig. 3)", "", "![SPL](spl.png)", "",
          "## Storage (like the paper's Table II)", "", _md(storage), "",
          "## The paper's numbers, for reference", "", "| method | env | SR | PE-SR | VF-SR |", "|---|---|---|---|---|",
          *paper, ""]
    mdp = out_dir / "report.md"
    mdp.write_text("\n".join(md))
    paths.append(mdp)
    return paths

"""Rules that combine the probe's PnP estimates with the splat search's, scored on the probe's CSVs (val only).

Run: ``python datasets/results/pnp-probe-2026-12-25/hybrid.py`` (reads the CSVs next to it).
"""

from __future__ import annotations

import csv
from collections.abc import Callable
from pathlib import Path

HERE = Path(__file__).parent
# Each cell's splat column is the localisation at the current defaults (4,000 iterations, box grown by 1.5 m):
# found 26 and 37, as in ../iterations-2026-12-25/val.md; val-wide-1's two columns found the same 6.
CELLS = {
    "val-0/300": ("val-0-300.csv", "splat_success_6ab621da"),
    "val-1/300": ("val-1-300.csv", "splat_success_9da47217"),
    "val-wide-1/300": ("val-wide-1-300.csv", "splat_success_b39551bc"),
}
Row = dict[str, str]


def score(name: str, pick: Callable[[Row, str], bool]) -> None:
    """One Markdown row: queries found per cell, in all, and episodes with both ends found."""
    parts, found, total, pe, n_ep = [], 0, 0, 0, 0
    for file, col in CELLS.values():
        rows = list(csv.DictReader((HERE / file).open()))
        ok = {(r["episode"], r["role"]): pick(r, col) for r in rows}
        episodes = {e for e, _ in ok}
        found += sum(ok.values())
        total += len(ok)
        pe += sum(ok[(e, "start")] and ok[(e, "goal")] for e in episodes)
        n_ep += len(episodes)
        parts.append(f"{sum(ok.values())}/{len(ok)}")
    print(f"| {name} | " + " | ".join(parts) + f" | {found}/{total} | {pe}/{n_ep} |")


def main() -> None:
    """Print the table."""
    print("| rule | " + " | ".join(CELLS) + " | queries | episodes with both found |")
    print("|---|" + "---|" * (len(CELLS) + 2))
    score("splat search (the stage today)", lambda r, c: r[c] == "1")
    score("PnP alone", lambda r, c: r["pnp_success"] == "1")
    score("either (an oracle's choice: the upper bound)", lambda r, c: r[c] == "1" or r["pnp_success"] == "1")
    for n in (10, 20, 30, 40, 60):
        score(f"PnP if it has >= {n} inliers, else the splat search",
              lambda r, c, n=n: (r["pnp_success"] == "1") if int(r["pnp_inliers"]) >= n else (r[c] == "1"))


if __name__ == "__main__":
    main()

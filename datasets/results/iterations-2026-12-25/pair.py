"""Pair two localisations of the same queries, query by query: found by each arm, PE-SR, discordant pairs, McNemar.

Usage::

    .venv/bin/python datasets/results/iterations-2026-12-25/pair.py CELL BASE.mcap VARIANT.mcap [CELL B V ...]

``BASE.mcap`` / ``VARIANT.mcap``: ``localize`` artefacts (``pipeline show localize -p ... --cache C`` prints the
path). Prints one Markdown row per cell and the pooled row. Reads artefacts only.
"""

from __future__ import annotations

import sys


def _found(path: str) -> dict[tuple[int, str], bool]:
    from pipeline.artefacts.localize import read_estimates
    from pipeline.io.mcap_io import McapReader

    with McapReader(path) as r:
        return {k: bool(e.pe_success) for k, e in read_estimates(r).items()}


def main(args: list[str]) -> int:
    from pipeline.report import mcnemar_p

    if not args or len(args) % 3:
        print(__doc__, file=sys.stderr)
        return 2
    print("| cell | found base → variant | PE-SR base → variant | only base / only variant | McNemar p |")
    print("|---|---|---|---|---|")
    tot = [0, 0, 0, 0, 0, 0, 0, 0]  # n, found a, found b, pe a, pe b, episodes, only a, only b
    for i in range(0, len(args), 3):
        cell, a, b = args[i], _found(args[i + 1]), _found(args[i + 2])
        if a.keys() != b.keys():
            print(f"pair.py: {cell}: the two artefacts hold different queries", file=sys.stderr)
            return 1
        eps = sorted({k[0] for k in a})
        pe_a = sum(a[(e, "start")] and a[(e, "goal")] for e in eps)
        pe_b = sum(b[(e, "start")] and b[(e, "goal")] for e in eps)
        only_a = sum(a[k] and not b[k] for k in a)
        only_b = sum(b[k] and not a[k] for k in a)
        fa, fb = sum(a.values()), sum(b.values())
        print(f"| {cell} | {fa} → {fb} / {len(a)} | {pe_a} → {pe_b} / {len(eps)} | {only_a} / {only_b} | "
              f"{mcnemar_p(only_a, only_b):.3f} |")
        for j, v in enumerate((len(a), fa, fb, pe_a, pe_b, len(eps), only_a, only_b)):
            tot[j] += v
    n, fa, fb, pa, pb, ne, oa, ob = tot
    print(f"| **all** | **{fa} → {fb} / {n}** | {pa} → {pb} / {ne} | {oa} / {ob} | {mcnemar_p(oa, ob):.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

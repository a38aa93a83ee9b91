"""How much code each stage's cache key covers: the modules of its code closure, per stage (default config) and
per targets method; ``--list STAGE[/METHOD]`` prints the modules.

Usage::

    python tools/key_width.py                       # one line per stage and per targets method
    python tools/key_width.py --list targets/oracle # the modules an oracle targets key covers

A narrow key reruns a stage only when code it can execute changes (``pipeline.core.hashing.code_closure``).
"""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--list", metavar="STAGE[/METHOD]", help="print the modules of one key")
    args = ap.parse_args(argv)

    from pipeline.core.hashing import code_closure
    from pipeline.core.stage import load_stages
    from pipeline.methods import method_names
    from pipeline.stages.targets import TargetsConfig

    specs = load_stages()
    closures = {name: code_closure(spec.code_modules(spec.config())) for name, spec in sorted(specs.items())}
    for m in method_names():
        closures[f"targets/{m}"] = code_closure(specs["targets"].code_modules(TargetsConfig(method=m)))
    if args.list:
        if args.list not in closures:
            print(f"error: unknown {args.list!r}; known: {', '.join(closures)}", file=sys.stderr)
            return 2
        print("\n".join(closures[args.list]))
        return 0
    for name, mods in closures.items():
        print(f"{name:24s} {len(mods):3d} modules")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Regenerate the Python classes in ``pipeline/_proto/`` from the ``.proto`` files in ``schemas/``.

Usage: ``python tools/gen_schemas.py``. The generated modules are committed; ``tests/core/test_schemas.py``
fails when they disagree with ``schemas/``.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.io.schemas import compile_schemas

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    out = ROOT / "pipeline" / "_proto"
    written = compile_schemas(ROOT / "schemas", out)
    for path in written:
        print(f"wrote {path.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

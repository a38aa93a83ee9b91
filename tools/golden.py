"""The golden dataset: a small, fully regenerated slice of the pipeline that CI diffs against committed copies.

Usage::

    python tools/golden.py check     # regenerate into a temporary cache and diff against datasets/golden/
    python tools/golden.py update    # after an intended change: regenerate and overwrite datasets/golden/

``check`` exits 1 when any artefact differs beyond the diff tolerances (``pipeline diff``; the CPU-dependent
``sfm`` and ``splat`` artefacts by their quality summaries, see ``SUMMARY_CHECKS``), and writes the Markdown report
to ``--report`` (default: ``golden-report.md`` in the working directory).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
from pathlib import Path
from typing import Any

from pipeline.core.cache import Cache
from pipeline.core.graph import resolve, topo_order
from pipeline.core.stage import load_stages
from pipeline.diff import Tolerance, diff_files

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "datasets" / "golden"

# target -> parameters; every artefact of each target's graph is part of the golden set.
TARGETS: dict[str, dict[str, str]] = {
    "explore": {"env": "tiny", "db_size": "16", "width": "64", "height": "36", "explore.depth": "true", "seed": "0"},
    "episodes": {"env": "tiny", "trials": "3", "width": "64", "height": "36", "seed": "0",
                 "episodes.min_geodesic": "1.5"},
    # A short splat: SfM on 40 frames, then 150 training steps. SfM single-threaded: with 2 extraction/matching
    # threads, one CI run of 2026-12-15 triangulated one point more than the golden copy (and the splat followed).
    "splat": {"env": "tiny", "db_size": "40", "explore.frontier.initial_spin": "false", "seed": "0",
              "splat.train.iterations": "150", "splat.train.cap_max": "2000", "sfm.colmap.num_threads": "1"},
}
TOLERANCE = Tolerance(atol=1e-5, rtol=1e-5, pose_m=1e-4, pose_deg=0.01, psnr_db=45.0)

# Artefacts whose bytes depend on the CPU: COLMAP's SIFT and matching round differently on different processors
# (pycolmap 4.2.1, the same explore artefact, one thread, each machine repeatable: an AMD EPYC of 2026-12-17
# triangulated 2 points more than the machine that wrote the copies, poses up to 6 mm apart), and the splat
# trains from those poses. They are compared by their quality summary, within about five times that spread
# (a broken mapper or trainer moves these by much more); every other artefact is compared at TOLERANCE.
# stage -> (topic, message type, {field: ("abs" | "rel", bound)})
SUMMARY_CHECKS: dict[str, tuple[str, Any, dict[str, tuple[str, float]]]] = {
    "sfm": ("/sfm/stats", "SfmStats", {
        "num_images": ("abs", 0), "num_registered": ("abs", 0), "num_points": ("rel", 0.05),
        "mean_reprojection_error_px": ("abs", 0.05), "ate_m": ("abs", 0.01), "rotation_error_deg": ("abs", 0.25),
        "scale_error_rel": ("abs", 0.01)}),
    "splat": ("/splat/info", "SplatInfo", {
        "num_gaussians": ("rel", 0.02), "iterations": ("abs", 0), "heldout_psnr": ("abs", 0.5),
        "heldout_ssim": ("abs", 0.01), "heldout_perceptual": ("abs", 0.02)}),
}


def summary_diff(stage: str, ref: Path, fresh: Path) -> tuple[bool, str]:
    """Compare the quality summary of a CPU-dependent artefact; returns (ok, Markdown section)."""
    from pipeline.io.mcap_io import McapReader
    from pipeline.io.schemas import pb

    topic, type_name, bounds = SUMMARY_CHECKS[stage]
    msg_type = getattr(pb, type_name)
    with McapReader(ref) as r:
        a = r.first(topic, msg_type)
    with McapReader(fresh) as r:
        b = r.first(topic, msg_type)
    rows, ok = [], True
    for name, (kind, bound) in bounds.items():
        va, vb = float(getattr(a, name)), float(getattr(b, name))
        d = abs(va - vb) if kind == "abs" else abs(va - vb) / max(abs(va), 1e-12)
        good = d <= bound
        ok &= good
        status = "same" if good else "CHANGED"
        rows.append(f"| `{name}` | {va:.6g} | {vb:.6g} | {kind} {d:.3g} <= {bound:g} | {status} |")
    md = [f"### Quality summary: `{ref.name}` vs `{fresh.name}` ({topic}; bytes depend on the CPU)", "",
          f"**{'within bounds' if ok else 'DIFFERENT'}**", "", "| field | golden | fresh | difference | status |",
          "|---|---|---|---|---|", *rows, ""]
    return ok, "\n".join(md)


def regenerate(cache_dir: Path) -> dict[str, Path]:
    """Run the golden targets into ``cache_dir``; returns ``{artefact name: mcap path}``."""
    from pipeline.core.executors import LocalExecutor
    from pipeline.core.runner import Runner

    load_stages()
    cache = Cache(cache_dir)
    out: dict[str, Path] = {}
    for target, params in TARGETS.items():
        root = resolve(target, params)
        report = Runner(cache, LocalExecutor(), verbose=False, skip_upstream=False).run(root)
        if report.failures:
            raise SystemExit(f"golden: {target} failed: {report.failures[0][1]}")
        for node in topo_order(root):
            art = report.artefacts[id(node)]
            out[f"{node.name}-{node.recipe[:8]}.mcap"] = art.mcap
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mode", choices=("check", "update"))
    ap.add_argument("--report", type=Path, default=Path("golden-report.md"))
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        fresh = regenerate(Path(tmp) / "cache")
        if args.mode == "update":
            GOLDEN.mkdir(parents=True, exist_ok=True)
            for old in GOLDEN.glob("*.mcap"):
                old.unlink()
            lines = ["# Golden dataset", "", "Regenerate with `python tools/golden.py update`; CI runs `check`.",
                     "", "| artefact | bytes | targets |", "|---|---|---|"]
            for name, path in sorted(fresh.items()):
                shutil.copyfile(path, GOLDEN / name)
                lines.append(f"| {name} | {path.stat().st_size} | "
                             f"{', '.join(f'{t} ({p})' for t, p in TARGETS.items())} |")
            (GOLDEN / "README.md").write_text("\n".join(lines) + "\n")
            print(f"golden: wrote {len(fresh)} artefacts to {GOLDEN}")
            return 0
        ok = True
        md = []
        for name, path in sorted(fresh.items()):
            ref = GOLDEN / name
            if not ref.is_file():
                print(f"golden: {name} is not in {GOLDEN} (run `python tools/golden.py update`)")
                ok = False
                continue
            stage = name.rsplit("-", 1)[0]
            if stage in SUMMARY_CHECKS:
                same, section = summary_diff(stage, ref, path)
                md.append(section)
                print(f"golden: {name}: {'within bounds' if same else 'DIFFERENT'} (quality summary)")
                if not same:
                    print(section)
                ok &= same
                continue
            rep = diff_files(ref, path, TOLERANCE)
            md.append(rep.to_markdown())
            print(f"golden: {name}: {'same' if rep.ok else 'DIFFERENT'}")
            if not rep.ok:
                print(rep.topics.filter(rep.topics["status"] != "same"))
                if rep.sidecars.height:
                    print(rep.sidecars.filter(rep.sidecars["status"] != "same"))
            ok &= rep.ok
        args.report.write_text("\n".join(md))
        return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

"""pycolmap worker, run in a subprocess by :func:`pipeline.sfm.run.run_sfm`.

Usage: ``python -m pipeline.sfm._worker JOB.json``. A native abort here (COLMAP ``CHECK`` failures raise
SIGABRT, which Python cannot catch) ends only this process; the parent turns it into
:class:`~pipeline.sfm.errors.SfmWorkerError`. Progress goes to stdout as JSON lines
``{"event": "progress", "stage": ..., "done": ..., "total": ...}``; the final line is
``{"event": "done", ...}`` or ``{"event": "error", "message": ...}``. COLMAP's own log goes to stderr.
"""

from __future__ import annotations

import json
import shutil
import sys
import time
import traceback
from pathlib import Path
from typing import Any


def _emit(obj: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def _set_all(obj: Any, field: str, value: Any, depth: int = 0) -> None:
    """Set ``field`` on a pycolmap options object and on every nested ``*Options`` member that has it."""
    if depth > 5:
        return
    if hasattr(obj, field):
        setattr(obj, field, value)
    for name in dir(obj):
        if name.startswith("_") or name == field:
            continue
        val = getattr(obj, name, None)
        if type(val).__name__.endswith("Options"):
            _set_all(val, field, value, depth + 1)


def run_job(job: dict[str, Any]) -> dict[str, Any]:
    """Extract, match and map as described by ``job`` (see :func:`pipeline.sfm.run.run_sfm`).

    Args:
        job: the JSON job written by the parent.

    Returns:
        Summary dict: timings, number of models, best model's registered count, pair counts.
    """
    import pycolmap

    seed = int(job["seed"])
    threads = int(job["num_threads"])
    map_threads = int(job["mapper_num_threads"])
    pycolmap.set_random_seed(seed)
    db = Path(job["database"])
    image_dir = Path(job["image_dir"])
    names: list[str] = list(job["image_names"])
    dev = pycolmap.Device.cpu

    _emit({"event": "progress", "stage": "extract", "done": 0, "total": len(names)})
    t0 = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = job["camera_model"]
    if job["camera_params"]:
        reader.camera_params = job["camera_params"]
    ext = pycolmap.FeatureExtractionOptions()
    ext.num_threads = threads
    ext.use_gpu = False
    ext.sift.max_num_features = int(job["max_features"])
    # Import first (single-threaded, in name order) so image ids do not depend on extraction threads.
    with pycolmap.Database.open(db):
        pass  # creates the empty database file
    pycolmap.import_images(db, image_dir, camera_mode=pycolmap.CameraMode.SINGLE, image_names=names,
                           options=reader)
    pycolmap.extract_features(
        db, image_dir, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
        extraction_options=ext, device=dev,
    )
    t_extract = time.perf_counter() - t0
    _emit({"event": "progress", "stage": "extract", "done": len(names), "total": len(names)})

    _emit({"event": "progress", "stage": "match", "done": 0, "total": 1})
    t0 = time.perf_counter()
    mopt = pycolmap.FeatureMatchingOptions()
    mopt.num_threads = threads
    mopt.use_gpu = False
    # A fixed RANSAC seed per pair makes verification independent of which thread verifies which pair.
    vopt = pycolmap.TwoViewGeometryOptions()
    vopt.ransac.random_seed = seed
    pairing = job["pairing"]
    if pairing == "exhaustive":
        pycolmap.match_exhaustive(db, matching_options=mopt, verification_options=vopt, device=dev)
    elif pairing == "sequential":
        sp = pycolmap.SequentialPairingOptions()
        sp.overlap = int(job["seq_overlap"])
        sp.loop_detection = False  # never: it downloads a vocab tree and aborts offline
        sp.num_threads = threads
        pycolmap.match_sequential(db, matching_options=mopt, verification_options=vopt,
                                  pairing_options=sp, device=dev)
    elif pairing == "pairs":
        ip = pycolmap.ImportedPairingOptions()
        ip.match_list_path = job["pairs_file"]
        pycolmap.match_image_pairs(db, matching_options=mopt, verification_options=vopt,
                                   pairing_options=ip, device=dev)
    else:
        raise ValueError(f"unknown pairing {pairing!r}")
    t_match = time.perf_counter() - t0
    with pycolmap.Database.open(db) as database:
        num_matched_pairs = int(database.num_matched_image_pairs())
        num_verified = int(database.num_verified_image_pairs())
    _emit({"event": "progress", "stage": "match", "done": 1, "total": 1})

    out = Path(job["output_dir"])
    out.mkdir(parents=True, exist_ok=True)
    refine = bool(job["refine_intrinsics"])
    t0 = time.perf_counter()
    _emit({"event": "progress", "stage": "map", "done": 0, "total": len(names)})
    if job["mapper"] == "incremental":
        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = map_threads
        opts.ba_refine_focal_length = refine
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = refine
        opts.mapper.abs_pose_refine_focal_length = refine
        opts.mapper.abs_pose_refine_extra_params = refine
        _set_all(opts, "random_seed", seed)
        _set_all(opts, "num_threads", map_threads)
        _set_all(opts, "use_gpu", False)
        opts.ba_use_gpu = False
        state = {"n": 0}

        def _next_image() -> None:
            state["n"] += 1
            done = min(state["n"], len(names))
            _emit({"event": "progress", "stage": "map", "done": done, "total": len(names)})

        recs = pycolmap.incremental_mapping(db, image_dir, out, options=opts, next_image_callback=_next_image)
    else:
        gopts = pycolmap.GlobalPipelineOptions()
        gopts.num_threads = map_threads
        gopts.mapper.bundle_adjustment.refine_focal_length = refine
        gopts.mapper.bundle_adjustment.refine_extra_params = refine
        gopts.mapper.bundle_adjustment.refine_principal_point = False
        # GLOMAP's BA defaults to a direct sparse Schur solve whatever the size; above ~1000 images
        # (3000 on `large`) one LM iteration took > 25 min on 2 cores. Let Ceres pick the solver by size
        # as COLMAP's incremental mapper does (iterative Schur + Schur-Jacobi for big problems).
        gopts.mapper.bundle_adjustment.ceres.auto_select_solver_type = True
        _set_all(gopts, "random_seed", seed)
        _set_all(gopts, "num_threads", map_threads)
        _set_all(gopts, "use_gpu", False)
        recs = pycolmap.global_mapping(db, image_dir, out, options=gopts)
    t_map = time.perf_counter() - t0
    summary: dict[str, Any] = {
        "t_extract_s": t_extract,
        "t_match_s": t_match,
        "t_map_s": t_map,
        "num_models": len(recs),
        "num_matched_pairs": num_matched_pairs,
        "num_verified_pairs": num_verified,
        "num_registered": 0,
    }
    if recs:
        best_key = max(recs, key=lambda k: (recs[k].num_reg_images(), -int(k)))
        best = recs[best_key]
        model_dir = Path(job["model_dir"])
        if model_dir.exists():
            shutil.rmtree(model_dir)
        model_dir.mkdir(parents=True)
        best.write_binary(model_dir)
        summary["num_registered"] = int(best.num_reg_images())
        summary["model_sizes"] = sorted((int(r.num_reg_images()) for r in recs.values()), reverse=True)
    _emit({"event": "progress", "stage": "map", "done": len(names), "total": len(names)})
    return summary


def main(argv: list[str]) -> int:
    """Entry point: run the job file ``argv[1]``; returns the process exit code."""
    if len(argv) != 2:
        sys.stderr.write("usage: python -m pipeline.sfm._worker JOB.json\n")
        return 2
    try:
        job = json.loads(Path(argv[1]).read_text())
        summary = run_job(job)
    except Exception as e:  # noqa: BLE001 - reported to the parent as one line
        traceback.print_exc(file=sys.stderr)
        _emit({"event": "error", "message": f"{type(e).__name__}: {e}".replace("\n", " ")})
        return 1
    _emit({"event": "done", **summary})
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))

"""Fault campaign: corrupt, kill and crowd the cache, and count how the pipeline copes.

Usage::

    python tools/fault_campaign.py [--cases 200] [--stage-cases 200] [--kills 20] [--seed 0]
        [--only mutations,kill,concurrent,enospc,ray] [--work DIR] [--md out.md]

A pristine cache of the tiny env (scene, explore, episodes, oracle targets at 64x36) is built once, then:

* **mutations**: per artefact kind (``scene``, ``explore``, ``episodes``), ``--cases`` seeded mutations of its
  cached files (bit flips, truncations, dropped, duplicated or swapped MCAP records and chunks, sidecar flips and
  truncations; a mutation that leaves the bytes unchanged is drawn again). Each goes through ``pipeline diff``
  (mutated against pristine), once inside the cache and once copied out of it (no manifest to check against),
  and ``--stage-cases`` of them through ``pipeline run CONSUMER --force CONSUMER`` (``scene`` -> ``episodes``,
  ``episodes`` -> oracle ``targets``, ``explore`` -> no-itg ``targets``, which reads the DB images). Outcomes:

  - *clean*: ``diff`` exits 2 with one line naming the file; a run either exits 2 with one line naming the file
    (nothing cached, no staging left) or exits 0 after recomputing the corrupt entry, its consumer's output equal
    to the pristine one;
  - *crash*: exit 1 (a stage raised on the corrupt input) or a multi-line error;
  - *traceback*: an exception escaped the CLI;
  - *accepted*: exit 0 or 1 (``diff``: "same" or "DIFFERENT") on a corrupt file, or a run that succeeded while
    the corrupt file stayed in the cache or changed the consumer's output.

* **kill**: ``--kills`` times ``kill -9`` of ``pipeline run targets`` at a random moment (the cache wiped every
  5 kills so that kills land early in the chain too); after each, every published entry must match its
  manifest; at the end a rerun completes with the pristine result.
* **concurrent**: two ``pipeline run`` of one target at once: both succeed and each stage runs once.
* **enospc**: the cache on a tmpfs too small for explore's output (root only): a clean error, nothing published.
* **ray**: a local ``ray start --head``; a worker running a stage is killed; the run completes and the cache
  verifies.

Every command runs in-process through :func:`pipeline.cli.main` (mutations) or as a subprocess (the rest).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import pipeline.core.isa  # noqa: F401  (first: pins the CPU instruction set numpy and torch load with)

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TINY = ["-p", "env=tiny", "-p", "db_size=12", "-p", "width=64", "-p", "height=36", "-p", "trials=2"]
TARGETS = [*TINY, "-p", "method=oracle"]
NOITG = [*TINY, "-p", "method=no-itg"]  # reads explore's images (the DB) with the shipped VNM
CONSUMER = {"scene": ("episodes", TINY), "episodes": ("targets", TARGETS), "explore": ("targets", NOITG)}
KINDS = ("scene", "explore", "episodes")
MAGIC = b"\x89MCAP0\r\n"
CHUNK_OPCODE = 0x06
OUTCOMES = ("clean", "crash", "traceback", "accepted")


# ---------------------------------------------------------------------------------------------------------------
# MCAP records and mutations


def mcap_records(buf: bytes) -> list[tuple[int, int, int]]:
    """``(offset, length incl. the 9-byte header, opcode)`` of each record between the magics (stops at damage)."""
    out, o, end = [], len(MAGIC), len(buf) - len(MAGIC)
    while o + 9 <= end:
        op = buf[o]
        (n,) = struct.unpack_from("<Q", buf, o + 1)
        if o + 9 + n > end:
            break
        out.append((o, 9 + n, op))
        o += 9 + n
    return out


def _splice(buf: bytes, recs: list[tuple[int, int, int]], order: list[int]) -> bytes:
    head = buf[: recs[0][0]]
    tail = buf[recs[-1][0] + recs[-1][1]:]
    return head + b"".join(buf[recs[i][0]: recs[i][0] + recs[i][1]] for i in order) + tail


def mutate(buf: bytes, kind: str, rng: np.random.Generator) -> bytes:
    """One mutation of an MCAP file's bytes (``kind`` names it; see :data:`MUTATIONS`)."""
    recs = mcap_records(buf)
    idx = list(range(len(recs)))
    chunks = [i for i, r in enumerate(recs) if r[2] == CHUNK_OPCODE]
    if kind in ("flip", "flip3"):
        b = bytearray(buf)
        for _ in range(1 if kind == "flip" else 3):
            b[int(rng.integers(len(b)))] ^= int(rng.integers(1, 256))
        return bytes(b)
    if kind == "truncate":
        return buf[: int(rng.integers(len(buf)))]
    pool = chunks if kind.endswith("chunk") or kind == "swap_chunks" else idx
    if not pool or (kind.startswith("swap") and len(pool) < 2):
        return buf
    if kind in ("drop_record", "drop_chunk"):
        i = int(rng.choice(pool))
        return _splice(buf, recs, [j for j in idx if j != i])
    if kind in ("dup_record", "dup_chunk"):
        i = int(rng.choice(pool))
        return _splice(buf, recs, [k for j in idx for k in ([j, j] if j == i else [j])])
    if kind in ("swap_records", "swap_chunks"):
        a, c = (int(x) for x in rng.choice(pool, size=2, replace=False))
        order = list(idx)
        order[a], order[c] = order[c], order[a]
        return _splice(buf, recs, order)
    raise ValueError(kind)


MUTATIONS = ("flip", "flip3", "truncate", "drop_record", "dup_record", "swap_records", "drop_chunk", "dup_chunk",
             "swap_chunks", "sidecar_flip", "sidecar_truncate")


def plan_mutation(art_dir: Path, mcap_name: str, case: int, seed: int) -> tuple[str, str, bytes]:
    """``(mutation, file name, new bytes)`` for case ``case``; never the unchanged bytes."""
    rng = np.random.default_rng([seed, case])
    sidecars = sorted(p.relative_to(art_dir).as_posix() for p in art_dir.rglob("*")
                      if p.is_file() and p.name not in (mcap_name, "manifest.json"))
    kinds = [m for m in MUTATIONS if sidecars or not m.startswith("sidecar")]
    for attempt in range(100):
        m = kinds[(case + attempt) % len(kinds)]
        if m.startswith("sidecar"):
            name = str(rng.choice(sidecars))
            buf = (art_dir / name).read_bytes()
            new = mutate(buf, "flip" if m == "sidecar_flip" else "truncate", rng)
        else:
            name = mcap_name
            buf = (art_dir / name).read_bytes()
            new = mutate(buf, m, rng)
        if new != buf:
            return m, name, new
    raise RuntimeError(f"no effective mutation for {art_dir}")


# ---------------------------------------------------------------------------------------------------------------
# Running commands and checking the cache


def cli(argv: list[str]) -> tuple[int | None, str, str]:
    """``pipeline.cli.main(argv)`` in-process: (exit code or None when an exception escaped, stdout, stderr)."""
    from pipeline.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc: int | None = main(argv)
        except BaseException as e:  # noqa: BLE001 - counting escapes is the point
            import traceback

            err.write("Traceback (escaped the CLI)\n" + "".join(traceback.format_exception(e)))
            rc = None
    return rc, out.getvalue(), err.getvalue()


def cache_problems(cache: Path) -> list[str]:
    """Independent check: every published entry's files match its manifest (size and sha256)."""
    import hashlib

    bad = []
    for mf in sorted((cache / "objects").glob("*/*/manifest.json")):
        d = mf.parent
        try:
            files = json.loads(mf.read_text())["files"]
        except (OSError, ValueError, KeyError) as e:
            bad.append(f"{d.name[:12]}: manifest unreadable ({e})")
            continue
        for rel, rec in files.items():
            p = d / rel
            if not p.is_file():
                bad.append(f"{d.name[:12]}: {rel} missing")
            elif p.stat().st_size != int(rec["bytes"]) or hashlib.sha256(p.read_bytes()).hexdigest() != rec["sha256"]:
                bad.append(f"{d.name[:12]}: {rel} does not match its manifest")
    return bad


def objects(cache: Path) -> dict[str, Path]:
    """``{stage: object dir}`` of the published entries (one per stage in these caches)."""
    out = {}
    for mf in (cache / "objects").glob("*/*/manifest.json"):
        out[json.loads(mf.read_text())["stage"]] = mf.parent
    return out


def one_line_naming(err: str, names: list[str]) -> bool:
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
    return len(lines) == 1 and "Traceback" not in err and any(n in lines[0] for n in names)


def _diff_outcome(rc: int | None, err: str, names: list[str]) -> str:
    if rc is None or "Traceback" in err:
        return "traceback"
    if rc == 2:
        return "clean" if one_line_naming(err, names) else "crash"
    return "accepted" if rc in (0, 1) else "crash"


def build_pristine(work: Path, name: str = "pristine", argvs: list[list[str]] | None = None) -> Path:
    """A fresh cache of the tiny chain with this code (never reused: its keys would be another code's)."""
    p = work / name
    shutil.rmtree(p, ignore_errors=True)
    for argv in argvs or (["run", "targets", *TARGETS], ["run", "explore", *TINY]):
        rc, _, err = cli([*argv, "--cache", str(p)])
        if rc != 0:
            raise SystemExit(f"building the pristine cache failed: {err}")
    return p


# ---------------------------------------------------------------------------------------------------------------
# Parts of the campaign


def run_mutations(work: Path, pristine: Path, cases: int, stage_cases: int, seed: int,
                  kinds: tuple[str, ...] = KINDS) -> list[dict[str, Any]]:
    rows = []
    main_pristine = pristine
    for kind in kinds:
        # explore's consumer (no-itg targets) gets a cache of its own: one artefact per stage in each
        pristine = (main_pristine if kind != "explore" or stage_cases == 0
                    else build_pristine(work, "pristine-explore", [["run", "targets", *NOITG]]))
        pobj = objects(pristine)
        src = pobj[kind]
        mcap_name = f"{kind}.mcap"
        counts: dict[str, Counter[str]] = {"diff": Counter(), "loose": Counter(), "stage": Counter()}
        by_mut: dict[str, Counter[str]] = {}
        examples: dict[str, str] = {}
        wc = work / "w"
        for case in range(cases):
            m, name, new = plan_mutation(src, mcap_name, case, seed)
            # diff: the mutated file, inside a cache, against the pristine copy
            shutil.rmtree(wc, ignore_errors=True)
            shutil.copytree(pristine, wc)
            d = wc / src.relative_to(pristine)
            (d / name).write_bytes(new)
            rc, _out, err = cli(["diff", str(d / mcap_name), str(src / mcap_name), "--cache", str(wc)])
            oc = _diff_outcome(rc, err, [str(d), d.name, mcap_name])
            counts["diff"][oc] += 1
            by_mut.setdefault(m, Counter())[f"diff:{oc}"] += 1
            if oc != "clean":
                examples.setdefault(f"diff:{oc}", f"{m} {name}: rc={rc} {err.strip().splitlines()[-1:] }")
            # the same file outside any cache (no manifest: only the MCAP's own CRCs and the sidecar digests)
            loose = work / "loose"
            shutil.rmtree(loose, ignore_errors=True)
            shutil.copytree(d, loose)
            (loose / "manifest.json").unlink()
            rc, _out, err = cli(["diff", str(loose / mcap_name), str(src / mcap_name)])
            oc = _diff_outcome(rc, err, [str(loose), mcap_name, name])
            counts["loose"][oc] += 1
            by_mut[m][f"loose:{oc}"] += 1
            if oc != "clean":
                examples.setdefault(f"loose:{oc}", f"{m} {name}: rc={rc} {err.strip().splitlines()[-1:] }")
            if kind not in CONSUMER or case >= stage_cases:
                continue
            # stage: the consumer forced to run on the (cached, corrupt) input
            consumer, params = CONSUMER[kind]
            shutil.rmtree(wc, ignore_errors=True)
            shutil.copytree(pristine, wc)
            (d / name).write_bytes(new)
            rc, _out, err = cli(["run", consumer, *params, "--force", consumer, "--cache", str(wc)])
            staging_left = any((wc / "staging").iterdir()) if (wc / "staging").is_dir() else False
            if rc is None or "Traceback" in err:
                oc = "traceback"
            elif rc == 0:
                wobj = objects(wc)
                same = (consumer in wobj and json.loads((wobj[consumer] / "manifest.json").read_text())["digest"]
                        == json.loads((pobj[consumer] / "manifest.json").read_text())["digest"])
                oc = "clean" if same and not cache_problems(wc) else "accepted"
            elif rc == 2:
                oc = ("clean" if one_line_naming(err, [str(d), d.name, name, kind]) and not staging_left
                      else "crash")
            else:
                oc = "crash"
            counts["stage"][oc] += 1
            by_mut[m][f"stage:{oc}"] += 1
            if oc != "clean":
                examples.setdefault(f"stage:{oc}", f"{m} {name}: rc={rc} {err.strip().splitlines()[-1:]}")
        for path in ("diff", "loose", "stage"):
            c = counts[path]
            if sum(c.values()):
                part = {"diff": "diff (in the cache)", "loose": "diff (file outside a cache)",
                        "stage": f"run {CONSUMER.get(kind, ('',))[0]} --force"}[path]
                rows.append({"part": part, "kind": kind, "tried": sum(c.values()),
                             **{o: c[o] for o in OUTCOMES}})
        print(f"[{kind}] by mutation: " + json.dumps({k: dict(v) for k, v in sorted(by_mut.items())}),
              file=sys.stderr)
        for k, v in examples.items():
            print(f"[{kind}] example {k}: {v}", file=sys.stderr)
    return rows


def _popen(args: list[str], cache: Path, **extra: str) -> subprocess.Popen[str]:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
               OMP_WAIT_POLICY="PASSIVE", **extra)
    return subprocess.Popen([sys.executable, "-m", "pipeline", *args, "--cache", str(cache)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def _verify_cmd(cache: Path) -> tuple[bool, str]:
    """``pipeline verify`` where it exists, else the campaign's own check."""
    rc, out, err = cli(["verify", "--cache", str(cache)])
    if rc is not None and "invalid choice" not in err:
        return rc == 0, (out + err).strip().splitlines()[-1] if (out + err).strip() else ""
    bad = cache_problems(cache)
    return not bad, "; ".join(bad[:3]) or "no `pipeline verify`; own check clean"


def run_kills(work: Path, pristine: Path, kills: int, seed: int) -> list[dict[str, Any]]:
    rng = np.random.default_rng([seed, 99])
    kc = work / "k"
    shutil.rmtree(kc, ignore_errors=True)
    clean = bad = 0
    notes = []
    for i in range(kills):
        if i % 5 == 0:
            shutil.rmtree(kc, ignore_errors=True)
        proc = _popen(["run", "targets", *TARGETS], kc)
        delay = float(rng.uniform(2.0, 14.0))
        try:
            proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
        ok, msg = _verify_cmd(kc)
        if ok and not cache_problems(kc):
            clean += 1
        else:
            bad += 1
            notes.append(f"kill {i} at {delay:.1f} s: {msg}")
    proc = _popen(["run", "targets", *TARGETS], kc)
    _, err = proc.communicate(timeout=900)
    final = objects(kc).get("targets")
    same = final is not None and (json.loads((final / "manifest.json").read_text())["digest"]
                                  == json.loads((objects(pristine)["targets"] / "manifest.json").read_text())["digest"])
    for n in notes:
        print(f"[kill] {n}", file=sys.stderr)
    print(f"[kill] rerun rc={proc.returncode}, result equal to pristine: {same}", file=sys.stderr)
    return [{"part": "kill -9", "kind": "scene..targets", "tried": kills, "clean": clean, "crash": bad,
             "traceback": 0, "accepted": 0 if (proc.returncode == 0 and same) else 1}]


def run_concurrent(work: Path) -> list[dict[str, Any]]:
    cc = work / "c"
    shutil.rmtree(cc, ignore_errors=True)
    procs = [_popen(["run", "episodes", *TINY], cc) for _ in range(2)]
    outs = [p.communicate(timeout=900) for p in procs]
    done = Counter(ln.split()[1] for _, err in outs for ln in err.splitlines() if ln.startswith("[done]"))
    ok = all(p.returncode == 0 for p in procs) and done == Counter({"scene": 1, "episodes": 1})
    print(f"[concurrent] exit codes {[p.returncode for p in procs]}, stages run {dict(done)}", file=sys.stderr)
    return [{"part": "concurrent run", "kind": "scene, episodes", "tried": 1, "clean": int(ok), "crash": int(not ok),
             "traceback": 0, "accepted": 0}]


def run_enospc(work: Path, pristine: Path) -> list[dict[str, Any]]:
    if os.geteuid() != 0:
        print("[enospc] skipped: needs root to mount a tmpfs", file=sys.stderr)
        return []
    mnt = Path(tempfile.mkdtemp(prefix="enospc.", dir=work))
    pobj = objects(pristine)
    scene_bytes = sum(p.stat().st_size for p in pobj["scene"].rglob("*") if p.is_file())
    explore_bytes = sum(p.stat().st_size for p in pobj["explore"].rglob("*") if p.is_file())
    size_kb = (scene_bytes + explore_bytes // 3) // 1024  # room for the input, not for the output
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kb}k", "tmpfs", str(mnt)], check=True)
    try:
        cache = mnt / "cache"
        (cache / "objects").mkdir(parents=True)
        shutil.copytree(pobj["scene"], cache / pobj["scene"].relative_to(pristine))
        proc = _popen(["run", "explore", *TINY], cache)
        _, err = proc.communicate(timeout=900)
        published = sorted(objects(cache))
        staging = list((cache / "staging").iterdir()) if (cache / "staging").is_dir() else []
        lines = [ln for ln in err.strip().splitlines() if ln.startswith("error:")]
        ok = (proc.returncode != 0 and len(lines) == 1 and "Traceback" not in err and published == ["scene"]
              and not staging)
        print(f"[enospc] rc={proc.returncode} {lines[-1:] if lines else err.strip().splitlines()[-1:]}; "
              f"published {published}; staging left {len(staging)}", file=sys.stderr)
    finally:
        subprocess.run(["umount", str(mnt)], check=False)
    return [{"part": "full disk", "kind": "explore", "tried": 1, "clean": int(ok), "crash": int(not ok),
             "traceback": int("Traceback" in err), "accepted": 0}]


def run_ray(work: Path, pristine: Path) -> list[dict[str, Any]]:
    ray_bin = Path(sys.executable).with_name("ray")
    if not ray_bin.is_file():
        print("[ray] skipped: ray is not installed", file=sys.stderr)
        return []
    tmp = Path(tempfile.mkdtemp(prefix="ray.", dir="/tmp"))
    port = 6390
    # A throw-away cluster on the loopback address only, so without Ray's token authentication.
    env = dict(os.environ, RAY_AUTH_MODE="disabled")
    subprocess.run([str(ray_bin), "start", "--head", f"--port={port}", "--num-cpus=2", "--include-dashboard=false",
                    "--node-ip-address=127.0.0.1", f"--temp-dir={tmp}", "--disable-usage-stats"],
                   check=True, capture_output=True, env=env)
    ok = False
    try:
        rc_ = work / "r"
        shutil.rmtree(rc_, ignore_errors=True)
        proc = _popen(["run", "episodes", *TINY, "--executor", "ray", "--address", f"127.0.0.1:{port}"], rc_,
                      RAY_AUTH_MODE="disabled")
        killed = None
        t0 = time.time()
        while proc.poll() is None and time.time() - t0 < 120 and killed is None:
            ps = subprocess.run(["pgrep", "-f", "ray::execute_job"], capture_output=True, text=True).stdout.split()
            if ps:
                time.sleep(1.0)
                os.kill(int(ps[0]), signal.SIGKILL)
                killed = int(ps[0])
            time.sleep(0.2)
        _, err = proc.communicate(timeout=900)
        ok = proc.returncode == 0 and killed is not None and not cache_problems(rc_) and "episodes" in objects(rc_)
        print(f"[ray] killed worker {killed}; rc={proc.returncode}; cache problems {cache_problems(rc_)}; "
              f"{err.strip().splitlines()[-1:]}", file=sys.stderr)
    finally:
        subprocess.run([str(ray_bin), "stop", "--force"], capture_output=True, check=False)
        shutil.rmtree(tmp, ignore_errors=True)
    return [{"part": "ray worker killed", "kind": "scene, episodes", "tried": 1, "clean": int(ok),
             "crash": int(not ok), "traceback": 0, "accepted": 0}]


def table(rows: list[dict[str, Any]]) -> str:
    head = "| part | kind | tried | clean | crash | traceback | accepted |\n|---|---|---|---|---|---|---|\n"
    return head + "".join(f"| {r['part']} | {r['kind']} | {r['tried']} | {r['clean']} | {r['crash']} | "
                          f"{r['traceback']} | {r['accepted']} |\n" for r in rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", type=int, default=200, help="mutations per artefact kind through diff")
    ap.add_argument("--stage-cases", type=int, default=200, help="of those, run through the consuming stage")
    ap.add_argument("--kills", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", default="mutations,kill,concurrent,enospc,ray")
    ap.add_argument("--kinds", default=",".join(KINDS), help="artefact kinds to mutate")
    ap.add_argument("--work", type=Path, default=None, help="work folder (default: a temporary one)")
    ap.add_argument("--md", type=Path, default=None)
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    work = args.work or Path(tempfile.mkdtemp(prefix="faults."))
    work.mkdir(parents=True, exist_ok=True)
    parts = set(args.only.split(","))
    t0 = time.time()
    pristine = build_pristine(work)
    rows: list[dict[str, Any]] = []
    if "mutations" in parts:
        rows += run_mutations(work, pristine, args.cases, args.stage_cases, args.seed,
                              tuple(args.kinds.split(",")))
    if "kill" in parts:
        rows += run_kills(work, pristine, args.kills, args.seed)
    if "concurrent" in parts:
        rows += run_concurrent(work)
    if "enospc" in parts:
        rows += run_enospc(work, pristine)
    if "ray" in parts:
        rows += run_ray(work, pristine)
    md = table(rows)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                            text=True).stdout.strip()
    md += f"\ncode `{commit}`, seed {args.seed}, {time.time() - t0:.0f} s\n"
    print(md)
    if args.md:
        args.md.write_text(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

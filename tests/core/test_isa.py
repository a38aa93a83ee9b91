"""The CPU instruction-set pins (pipeline.core.isa): set before numpy and torch load, recorded in manifests."""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

from pipeline.core import isa

ROOT = Path(__file__).resolve().parents[2]
X86 = platform.machine().lower() in ("x86_64", "amd64")


def test_pins_set_only_what_is_unset_on_x86_and_nothing_elsewhere() -> None:
    env: dict[str, str] = {"ONEDNN_MAX_CPU_ISA": "AVX512_CORE"}
    done = isa.pin_cpu_isa(env, machine="x86_64")
    assert env["ONEDNN_MAX_CPU_ISA"] == "AVX512_CORE"  # the user's choice stands
    assert done == {k: v for k, v in isa.PINS.items() if k != "ONEDNN_MAX_CPU_ISA"}
    assert env["ATEN_CPU_CAPABILITY"] == "avx2"
    native: dict[str, str] = {isa.NATIVE_ENV: "1"}
    assert isa.pin_cpu_isa(native, machine="x86_64") == {} and native == {isa.NATIVE_ENV: "1"}
    arm: dict[str, str] = {}
    assert isa.pin_cpu_isa(arm, machine="aarch64") == {} and arm == {}


def _isa_of_fresh_process(**extra: str) -> dict[str, object]:
    env = {k: v for k, v in os.environ.items() if k not in isa.PINS and k != isa.NATIVE_ENV}
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")])
    env.update(extra)
    code = ("import json, pipeline, numpy, torch; from pipeline.core.isa import effective_isa; "
            "print(json.dumps(effective_isa()))")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120,
                         check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


@pytest.mark.skipif(not X86, reason="the pins apply on x86-64 only")
def test_import_pipeline_first_runs_torch_and_numpy_at_avx2() -> None:
    """A fresh process that imports pipeline before numpy and torch runs neither at AVX-512, whatever the CPU;
    GSPLATVNM_NATIVE_ISA=1 gives the libraries their own choice back (AVX-512 where the CPU has it)."""
    pinned = _isa_of_fresh_process()
    assert pinned["torch"] in ("AVX2", "DEFAULT"), pinned
    assert isinstance(pinned["numpy"], list)
    assert not [f for f in pinned["numpy"] if "AVX512" in f or f == "X86_V4"], pinned
    native = _isa_of_fresh_process(**{isa.NATIVE_ENV: "1"})
    # what the CPU has, from the kernel: numpy's own feature table reads the pinned-off features as absent
    cpuinfo = Path("/proc/cpuinfo")
    flags = set(cpuinfo.read_text().split()) if cpuinfo.exists() else set()
    if {"avx512f", "avx512cd", "avx512bw", "avx512dq", "avx512vl"} <= flags:  # this CPU has AVX-512 (X86_V4)
        assert native["torch"] == "AVX512" and "X86_V4" in native["numpy"], native  # type: ignore[operator]


def test_the_manifest_records_the_instruction_set(tmp_path: Path) -> None:
    import tests.core.fixture_stages  # noqa: F401
    from pipeline.core.cache import Cache
    from pipeline.core.executors import make_executor
    from pipeline.core.graph import resolve
    from pipeline.core.runner import Runner

    root = resolve("fx_sum", {"fx_source.n": "3"})
    report = Runner(Cache(tmp_path / "c"), make_executor("local"), verbose=False).run(root)
    cpu = report.artefacts[id(root)].manifest["host"]["cpu"]
    assert cpu["machine"] == platform.machine() and "numpy" in cpu and "torch" in cpu

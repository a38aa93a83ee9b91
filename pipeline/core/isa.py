"""One CPU instruction set for every run, whatever x86-64 machine it lands on.

torch (its ATen kernels and oneDNN) and numpy pick their SIMD code at run time: AVX-512 where the CPU has it,
AVX2 otherwise. The two give float results that differ in the last bits, and the closed loop turns those into
different trajectories: on an AVX-512 machine the tracking rows recorded on AVX2 machines did not come back (val-0
seed 0: every episode's step count moved, one from 65 to 419 steps), and with these pins they came back exactly
(datasets/results/corridor-2026-12-24). So the pipeline runs torch and numpy at AVX2 on x86-64, which every
machine this project has run on supports.

:func:`pin_cpu_isa` sets the variables those libraries read when they load, so it must run before numpy and torch
are imported: ``import pipeline`` does it first thing, and worker processes inherit the variables. A variable
already set is left alone; ``GSPLATVNM_NATIVE_ISA=1`` turns the pins off (the libraries' own choice: maybe faster,
not comparable with recorded results). :func:`effective_isa` says what a process actually runs at; the runner
records it in every artefact's manifest.
"""

from __future__ import annotations

import importlib
import os
import platform
import sys
from collections.abc import MutableMapping

NATIVE_ENV = "GSPLATVNM_NATIVE_ISA"
"""Set to 1 to keep each library's native instruction set."""

PINS: dict[str, str] = {
    "ATEN_CPU_CAPABILITY": "avx2",  # torch's ATen kernels (default: the best the CPU has)
    "ONEDNN_MAX_CPU_ISA": "AVX2",  # oneDNN (torch's convolutions)
    "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR",  # numpy's dispatched AVX-512 loops
}
"""The variables :func:`pin_cpu_isa` sets on x86-64, and their values."""


def pin_cpu_isa(environ: MutableMapping[str, str] | None = None, machine: str | None = None) -> dict[str, str]:
    """Pin torch's and numpy's instruction set to AVX2 on x86-64, unless ``GSPLATVNM_NATIVE_ISA=1``.

    Args:
        environ: the environment to change (default: ``os.environ``).
        machine: ``platform.machine()`` unless given.

    Returns:
        The variables this call set (those already set, and every variable off x86-64, are left alone).
    """
    env = os.environ if environ is None else environ
    arch = (machine if machine is not None else platform.machine()).lower()
    if env.get(NATIVE_ENV, "") == "1" or arch not in ("x86_64", "amd64"):
        return {}
    done = {}
    for name, value in PINS.items():
        if name not in env:
            env[name] = value
            done[name] = value
    return done


def effective_isa() -> dict[str, object]:
    """What this process runs at: torch's kernel capability and numpy's enabled dispatched SIMD features.

    Returns:
        ``{"machine": ..., "torch": "AVX2" | "AVX512" | ..., "numpy": [features]}``; a library that is not
        imported yet is not imported for this and reads ``None``.
    """
    out: dict[str, object] = {"machine": platform.machine(), "torch": None, "numpy": None}
    torch = sys.modules.get("torch")
    if torch is not None:
        out["torch"] = str(torch.backends.cpu.get_cpu_capability())
    if "numpy" in sys.modules:
        mu = importlib.import_module("numpy._core._multiarray_umath")  # numpy >= 2
        out["numpy"] = [f for f in mu.__cpu_dispatch__ if mu.__cpu_features__.get(f)]
    return out

"""Thread state per stage: numba's first parallel kernel must not change torch's thread count mid-stage."""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.conftest import ROOT

SCRIPT = """
import numba, numpy as np, torch
from pipeline.core.threads import settle_threads

@numba.njit(parallel=True)
def k(x):
    s = 0.0
    for i in numba.prange(x.shape[0]):
        s += x[i]
    return s

torch.set_num_threads(1)
assert torch.get_num_threads() == 1  # as pipeline.vnm.threads.single_thread reads it
if {settle}:
    assert settle_threads() == 1
k(np.ones(64))
print(torch.get_num_threads())
"""


def _threads_after_kernel(settle: bool) -> int:
    out = subprocess.run([sys.executable, "-c", SCRIPT.format(settle=settle)], capture_output=True, text=True,
                         check=True, cwd=ROOT, env={"NUMBA_NUM_THREADS": "2", "OMP_WAIT_POLICY": "PASSIVE",
                                          "PATH": "/usr/bin:/bin"})
    return int(out.stdout.strip().splitlines()[-1])


def test_settled_threads_survive_the_first_numba_kernel() -> None:
    numba = pytest.importorskip("numba")
    if numba.config.NUMBA_DEFAULT_NUM_THREADS < 2:
        pytest.skip("one CPU: numba's layer cannot change the count")
    assert _threads_after_kernel(settle=False) == 2, "the hazard is gone: numba no longer resets OpenMP"
    assert _threads_after_kernel(settle=True) == 1

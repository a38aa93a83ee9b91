"""Torch thread-count control for the navigation loop and VNM training."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch


@contextmanager
def single_thread() -> Iterator[None]:
    """Run the block with one torch intra-op thread, then restore the previous count.

    The control loop's tensors are tiny (a 9-node window, 8 x 8 x 2 diffusion samples): with a second thread
    each step waits on thread hand-offs instead of computing, about 4x slower on the 2-core CPU
    (``tools/bench_vnm.py --threads 1`` vs ``--threads 2``).

    numba's threading layer is launched first: its first parallel kernel (the renderer) would otherwise reset
    the count to ``NUMBA_NUM_THREADS`` in the middle of the block (:mod:`pipeline.core.threads`).
    """
    from pipeline.core.threads import settle_threads

    settle_threads()
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)

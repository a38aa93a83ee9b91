"""One thread state for every stage, whatever ran before it in the same process.

numba's OpenMP threading layer, the first time one of its parallel kernels runs in a process, resets the
OpenMP thread count to ``NUMBA_NUM_THREADS``. torch's intra-op pool is that same OpenMP pool, so a stage that
renders (numba) after setting torch's threads silently runs its torch code on another thread count from then on,
and float reductions come out in another order. The closed loop amplifies such 1e-7 differences into different
trajectories: the same rollout gave different outcomes when its scene had been built earlier in the same worker
process. :func:`settle_threads` launches numba's layer once, then restores torch's count to the process default.
"""

from __future__ import annotations

_DEFAULT: int | None = None


def _launch_numba() -> None:
    try:
        import numba
        import numpy as np
    except ImportError:  # numba is a project dependency; stay usable without it
        return

    @numba.njit(parallel=True)
    def _touch(x: np.ndarray) -> float:  # type: ignore[type-arg]
        s = 0.0
        for i in numba.prange(x.shape[0]):
            s += x[i]
        return s

    _touch(np.ones(4))


def settle_threads() -> int:
    """Launch numba's threading layer (once per process) and set torch to the process's default thread count.

    Returns:
        The torch intra-op thread count now in effect (the value torch started with in this process).
    """
    global _DEFAULT
    import torch

    if _DEFAULT is None:
        _DEFAULT = torch.get_num_threads()
        _launch_numba()
    torch.set_num_threads(_DEFAULT)
    return _DEFAULT

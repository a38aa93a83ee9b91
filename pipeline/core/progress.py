"""Progress reporting: rich progress bars on a terminal, plain lines otherwise (CI, pipes, workers)."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Protocol


class Advance(Protocol):
    def __call__(self, n: int = 1) -> None: ...


def is_tty() -> bool:
    return sys.stderr.isatty()


def log(msg: str) -> None:
    """One status line on stderr (stdout stays clean for ``--json`` output)."""
    print(msg, file=sys.stderr, flush=True)


@contextmanager
def progress(total: int, description: str) -> Iterator[Advance]:
    """Report progress of ``total`` units of work.

    Yields:
        ``advance(n=1)``: call it as units complete.
    """
    if is_tty():
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        with Progress(
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
            transient=True,
        ) as bar:
            task = bar.add_task(description, total=total)
            yield lambda n=1: bar.advance(task, n)
        return
    state = {"done": 0, "next": 0.1, "t0": time.monotonic()}

    def advance(n: int = 1) -> None:
        state["done"] += n
        frac = state["done"] / max(total, 1)
        if frac >= state["next"] or state["done"] >= total:
            log(f"  {description}: {int(state['done'])}/{total} ({time.monotonic() - state['t0']:.1f} s)")
            while state["next"] <= frac:
                state["next"] += 0.1

    yield advance

"""Timing for the bench scripts: the least time of repeated calls (the machines here are
noisy, so a minimum, not a mean; contenders run in turn in one process)."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any


def best(fn: Callable[[], Any], repeats: int, warm: bool = True) -> tuple[float, Any]:
    """(the least seconds of ``repeats`` calls of ``fn``, the last call's answer); ``warm``:
    one untimed call first (kernels built, plans made, buffers touched)."""
    if warm:
        fn()
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def seconds(fn: Callable[[], Any], repeats: int, warm: bool = True) -> float:
    """``best``'s seconds alone."""
    return best(fn, repeats, warm)[0]

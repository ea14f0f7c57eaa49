"""The host's BLAS on one thread while an optimiser drives the device.

An optimiser's loop alternates device launches with small BLAS calls (scipy's L-BFGS-B,
numpy's products of the control points' arrays). OpenBLAS's helper threads spin for a
while after each call they share, on the cores PoCL's threads are computing on, and each
slows the other (docs/performance.md). While any registration or atlas runs, BLAS keeps
to the calling thread; the limit is counted, so that optimisations side by side (job
workers) lift it only when the last one ends.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

_lock = threading.Lock()
_holders = 0
_saved: Any = None  # threadpoolctl's limiter of the first holder, restored by the last
# threadpoolctl lets one thread at a time set OpenBLAS's process-wide count (and ignores the
# others): every change is made on one of ours, whichever job thread asks (made again in a
# forked child, which has none of its parent's threads)
_setter: tuple[int, ThreadPoolExecutor] | None = None


def _on_setter(fn: Callable[[], Any]) -> Any:
    global _setter
    if _setter is None or _setter[0] != os.getpid():
        _setter = (os.getpid(), ThreadPoolExecutor(1, thread_name_prefix="currents-blas-limit"))
    return _setter[1].submit(fn).result()


def _limit() -> Any:
    from threadpoolctl import threadpool_limits  # imported with the optimiser, not the service

    return threadpool_limits(limits=1, user_api="blas")


@contextlib.contextmanager
def one_blas_thread() -> Iterator[None]:
    """BLAS on one thread within, whatever ran beside it (a counted, process-wide limit)."""
    global _holders, _saved
    with _lock:
        if _holders == 0:
            _saved = _on_setter(_limit)
        _holders += 1
    try:
        yield
    finally:
        with _lock:
            _holders -= 1
            if _holders == 0:
                _on_setter(_saved.restore_original_limits)
                _saved = None

"""Kernels built before they are asked for: at a server's start, the default metric's
programs for every kind and dimension of shape in the store, in the background.

A program's first build takes a second or more (PoCL compiles it); PoCL keeps what it
built in its kernel cache (``Settings.kernel_cache_dir``), so a restarted server loads
instead of building, and this thread costs little there.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable

import numpy as np

from ..compute import engine
from ..compute.device import Device
from ..domain.errors import CurrentsError
from ..domain.shapes import Shape, from_arrays, from_points

# what a default request computes: the default metric in the precisions `auto` may use,
# with the source's gradient (the API's default) and without (matrices)
WARM_PRECISIONS = ("single", "double")
WARM_GRADIENTS = ("source", "none")
DEFAULT_METRIC = {"points": "measure"}  # the metric a kind is compared by when currents do not apply


def probe(kind: str, dim: int) -> Shape | None:
    """A two-element shape of ``kind`` in ``dim`` dimensions (its programs are those of any
    shape of that kind and dimension); None for a kind without pair kernels."""
    x = np.zeros((4, dim))
    x[1, 0] = x[2, 1] = 1.0
    x[3, :] = 1.0  # off the plane in 3D: a flat shape is compared in 2D, with other kernels
    try:
        if kind == "curve":
            return from_arrays(x, edges=np.array([[0, 1], [1, 3]]))
        if kind == "surface":
            return from_arrays(x, faces=np.array([[0, 1, 2], [1, 3, 2]]))
        if kind == "points":
            return from_points(x)
    except CurrentsError:
        pass
    return None


def warm(device: Device, kinds: Iterable[tuple[str, int]], stop: threading.Event) -> int:
    """Build the default metric's programs for each (kind, dim); the number of distances
    computed. Stops between builds once ``stop`` is set."""
    done = 0
    for kind, dim in kinds:
        shape = probe(kind, dim)
        if shape is None:
            continue
        for precision in WARM_PRECISIONS:
            for gradient in WARM_GRADIENTS:
                if stop.is_set():
                    return done
                metric = {"metric": DEFAULT_METRIC.get(kind, "currents"), "lengthscale": 1.0, "precision": precision}
                engine.squared_distance(shape, shape, metric, gradient=gradient, device=device)
                done += 1
    return done


class Warmup:
    """``warm`` on a daemon thread; ``close()`` stops it between builds and waits for it."""

    def __init__(self, device: Device, kinds: list[tuple[str, int]]):
        self.stop = threading.Event()
        self.done = 0
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, args=(device, kinds), name="warm-kernels", daemon=True)
        self.thread.start()

    def _run(self, device: Device, kinds: list[tuple[str, int]]) -> None:
        try:
            self.done = warm(device, kinds, self.stop)
        except Exception as exc:  # a failed build is the first request's to report, not start-up's
            self.error = exc

    def close(self, timeout: float = 60.0) -> None:
        self.stop.set()
        self.thread.join(timeout)

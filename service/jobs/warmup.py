"""Kernels built before they are asked for: at a server's start, the default metric's
programs for every kind and dimension of shape in the store, then the registrations'
(the shooting and its reverse pass, ``kernels/lddmm.cl``) for each of those dimensions and
the optimiser's module, in the background.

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
from ..compute.lddmm import LANES, MOST_VECTORS
from ..compute.shooting import DeviceShooting
from ..domain.errors import CurrentsError
from ..domain.shapes import Shape, from_arrays, from_points

# what a default request computes: the default metric in the precisions `auto` may use,
# with the source's gradient (the API's default) and without (matrices)
WARM_PRECISIONS = ("single", "double")
WARM_GRADIENTS = ("source", "none")
DEFAULT_METRIC = {"points": "measure"}  # the metric a kind is compared by when currents do not apply
# x_backward's vectors a work-item warmed: its builds (lddmm.cl's XV, powers of two) up to MOST_VECTORS
WARM_VECTORS = tuple(1 << k for k in range(MOST_VECTORS.bit_length()))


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
    """Build the default metric's programs for each (kind, dim), then the registrations'
    for each dim (``warm_shootings``); the number of distances and shootings computed.
    Stops between builds once ``stop`` is set."""
    kinds = list(kinds)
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
    done += warm_shootings(device, sorted({dim for _, dim in kinds}), stop)
    if not stop.is_set():
        # the optimiser's module, whose scipy.optimize takes a third of a second to import:
        # a registration's first job imports it otherwise
        from ..compute import registration  # noqa: F401
    return done


def warm_shootings(device: Device, dims: Iterable[int], stop: threading.Event) -> int:
    """A registration's kernels in each of ``dims`` built and run once (PoCL compiles a
    kernel's work-groups at its first launch): the control points' path in one work-group
    and a stage a launch, and the reverse pass's vertices for each vector count lddmm.cl's
    XV takes up to MOST_VECTORS (more only where a registration's sums would pass
    MAX_SUMS_BYTES, whose build is then a small part of its time); the number of
    shootings. Stops between them once ``stop`` is set."""
    done = 0
    for dim in dims:
        sizes = [(xv, False) for xv in WARM_VECTORS] + [(1, True)]
        for xv, wide in sizes:
            if stop.is_set():
                return done
            shooting = DeviceShooting(device, 1.0, dim, 2, 1, LANES * xv, wide=wide, vectors=xv)
            x = np.zeros((LANES * xv, dim))  # xv vectors: one work-item
            shooting.shoot(np.zeros((1, dim)), np.zeros((1, dim)), x)
            shooting.pullback(x)
            done += 1
    return done


class Warmup:
    """``warm`` on a daemon thread; ``close()`` stops it between builds and waits for it;
    ``state``: building, done or failed."""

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

    @property
    def state(self) -> str:
        if self.thread.is_alive():
            return "building"
        return "failed" if self.error is not None else "done"

    def close(self, timeout: float = 60.0) -> None:
        self.stop.set()
        self.thread.join(timeout)

"""The shooting and its reverse pass on the device (``kernels/lddmm.cl``), in double
precision: ``lddmm.shoot`` and ``lddmm.pullback`` (the numpy reference) in five launches,
the trajectory kept on the device between them.

The control points' path (q, p) does not depend on the vertices, and each vertex moves,
and its cotangent moves back, on its own along that path: the control points run in one
work-group, the vertices one a work-item over the whole device, and what the vertices give
back to the control points is summed a (stage, control point) a work-item. The device's
arrays are coordinate-major, (dim, rows), their rows padded to a multiple of four
(``lddmm.padded``): zero momenta and zero gradients, which change no sum.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from .device import Device
from .lddmm import LANES, padded
from .platforms import kernel_dir

GROUP = 64  # work-items of the control points' work-group
SPREAD = 32  # work-items of a work-group of vertices (many groups: every core)


class DeviceShooting:
    """One deformation's shooting for ``n`` control points and ``m`` vertices in ``dim``
    dimensions over ``time_points``, its buffers made once and reused by every evaluation.

    ``shoot(q0, p0, x0)`` -> final vertices (m, dim); ``pullback(gx)`` -> (d/dq0, d/dp0)
    (n, dim) of a function of the final vertices whose gradient is ``gx`` (m, dim), for
    the latest shooting.
    """

    def __init__(self, device: Device, lengthscale: float, dim: int, time_points: int, n: int, m: int):
        if time_points < 2:
            raise ValueError("time_points must be at least 2")
        import pyopencl as cl

        self.cl, self.device = cl, device
        self.n, self.m, self.dim, self.steps = n, m, dim, time_points - 1
        self.rows = {"n": padded(n), "m": padded(m)}
        self.c = 1.0 / lengthscale**2
        self.h = 1.0 / (time_points - 1)
        path = kernel_dir() / "lddmm.cl"
        names = ("cp_forward", "x_forward", "x_backward", "cp_vertices", "cp_backward")
        defines = {"DIM": dim, "LW": LANES}
        self.kernels = {k: device.build(path, k, defines) for k in names}
        states, stages = time_points, 2 * self.steps
        N, M = self.rows["n"], self.rows["m"]
        sizes = {
            "Q": states * N,
            "P": states * N,
            "QM": self.steps * N,
            "PM": self.steps * N,
            "X": states * M,
            "XM": self.steps * M,
            "GX": M,
            "E": stages * M,
            "CQ": stages * N,
            "CP": stages * N,
            "GQ": N,
            "GP": N,
            "WA": N,
            "WB": N,
            "MQ": N,
            "MP": N,
        }
        mf = cl.mem_flags
        self.buffers = {k: cl.Buffer(device.context, mf.READ_WRITE, 8 * max(v, 1) * dim) for k, v in sizes.items()}
        self._shot = False

    def _run(self, name: str, global_size: int, local_size: int | None, *args: Any) -> None:
        knl = self.kernels[name]
        sizes = (-(-global_size // local_size) * local_size,) if local_size else (global_size,)
        knl(self.device.queue, sizes, (local_size,) if local_size else None, *args)

    def _launch(self, name: str, global_size: int, local_size: int | None, buffers: str, *scalars: Any) -> None:
        """Kernel ``name`` over ``buffers`` (their names, in its argument order), then ``scalars``."""
        self._run(name, global_size, local_size, *(self.buffers[k] for k in buffers.split()), *scalars)

    def _write(self, name: str, a: np.ndarray, rows: str, pad_with_first: bool = False) -> None:
        """``a`` (count, dim) into buffer ``name`` as (dim, padded count): the padding rows
        zero, or copies of the first row (points: finite, and moved by zero momenta)."""
        out = np.zeros((self.dim, self.rows[rows]))
        a = np.asarray(a, np.float64)
        out[:, : len(a)] = a.T
        if pad_with_first and len(a):
            out[:, len(a) :] = a[0][:, None]
        self.cl.enqueue_copy(self.device.queue, self.buffers[name], out, is_blocking=True)

    def _read(self, name: str, rows: str, count: int, offset_rows: int = 0) -> np.ndarray:
        """The first ``count`` rows (count, dim) of buffer ``name``'s (dim, padded) block
        that starts ``offset_rows`` padded blocks in."""
        out = np.empty((self.dim, self.rows[rows]))
        offset = 8 * offset_rows * self.dim * self.rows[rows]
        self.cl.enqueue_copy(self.device.queue, out, self.buffers[name], src_offset=offset, is_blocking=True)
        return np.ascontiguousarray(out[:, :count].T)

    def shoot(
        self, q0: np.ndarray, p0: np.ndarray, x0: np.ndarray, check: Callable[[], None] | None = None
    ) -> np.ndarray:
        """The vertices x0 (m, dim) at t = 1, shot along (q0, p0) (n, dim)."""
        if check is not None:
            check()
        N, M = self.rows["n"], self.rows["m"]
        n, m, s = np.int32(N), np.int32(M), np.int32(self.steps)
        c, h = np.float64(self.c), np.float64(self.h)
        with self.device.lock:
            self._write("Q", q0, "n", pad_with_first=True)
            self._write("P", p0, "n")
            self._write("X", x0, "m", pad_with_first=True)
            self._launch("cp_forward", GROUP, GROUP, "Q P QM PM", n, s, c, h)
            self._launch("x_forward", M, SPREAD, "Q P QM PM X XM", n, m, s, c, h)
            final = self._read("X", "m", self.m, self.steps)
            self.device.launches += 2
        self._shot = True
        return final

    def pullback(self, gx: np.ndarray, check: Callable[[], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(d/dq0, d/dp0) (n, dim) from the gradient ``gx`` (m, dim) at the final vertices
        of the latest ``shoot``."""
        if not self._shot:
            raise RuntimeError("pullback needs a shooting first")
        if check is not None:
            check()
        N, M = self.rows["n"], self.rows["m"]
        n, m, s = np.int32(N), np.int32(M), np.int32(self.steps)
        c, h = np.float64(self.c), np.float64(self.h)
        with self.device.lock:
            self._write("GX", gx, "m")
            self._launch("x_backward", M, SPREAD, "Q P QM PM X XM GX E", n, m, s, c, h)
            self._launch("cp_vertices", 2 * self.steps * N, SPREAD, "Q P QM PM X XM E CQ CP", n, m, s, c)
            self._launch("cp_backward", GROUP, GROUP, "Q P QM PM CQ CP GQ GP WA WB MQ MP", n, s, c, h)
            gq, gp = self._read("GQ", "n", self.n), self._read("GP", "n", self.n)
            self.device.launches += 3
        return gq, gp

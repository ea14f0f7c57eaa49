"""The shooting and its reverse pass on the device (``kernels/lddmm.cl``), in double
precision: ``lddmm.shoot`` and ``lddmm.pullback`` (the numpy reference) in four launches,
the trajectory kept on the device between them.

The control points' path (q, p) does not depend on the vertices, and each vertex moves,
and its cotangent moves back, on its own along that path: the control points run in one
work-group, the vertices over the whole device: LANES a work-item (one a lane) forward,
some vectors of LANES a work-item back (``lddmm.reverse_items``). What the vertices give
back to the control points at each stage is summed over each work-item's vertices as their
cotangents move back, each kernel value computed once for both; the control points' own
reverse pass adds those sums over the work-items at each stage.
The device's arrays are coordinate-major, (dim, rows), their rows padded to a multiple of
LANES (``lddmm.padded``): zero momenta and zero gradients, which change no sum.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from .device import Device
from .lddmm import LANES, padded, reverse_items, stage_sums, vector_bound
from .platforms import kernel_dir

GROUP = 64  # work-items of the control points' work-group
SPREAD = 32  # work-items of a work-group of cp_start (a number each)
# work-items (LANES vertices each) of x_forward's work-group: one, so that the vertices'
# vectors are shared over the cores one at a time (each sums alone: the same bits at any size)
VERTEX_GROUP = 1
# padded control points from which each stage of their path is a launch over every core
# (lddmm.cl's wide path) rather than one work-group's loop (docs/performance.md)
WIDE_ROWS = 256
# buffers one after the other in one allocation, copied as one: the shooting's start, the
# gradients at t = 0
GROUPS = (("Q0", "P0", "X0"), ("GQ", "GP"))


class DeviceShooting:
    """One deformation's shooting for up to ``n`` control points and ``m`` vertices in
    ``dim`` dimensions over ``time_points``, for ``batch`` registrations side by side (one
    launch a pass for all), its buffers made once and reused by every evaluation.

    ``shoot(q0, p0, x0)`` -> final vertices (m, dim); ``pullback(gx)`` -> (d/dq0, d/dp0)
    (n, dim) of a function of the final vertices whose gradient is ``gx`` (m, dim), for
    the latest shooting. ``shoot_batch`` and ``pullback_batch`` take and give one such
    array a registration, each with its own counts (at most n and m).
    """

    def __init__(
        self,
        device: Device,
        lengthscale: float,
        dim: int,
        time_points: int,
        n: int,
        m: int,
        batch: int = 1,
        wide: bool | None = None,
        vectors: int | None = None,
        sizes: Sequence[tuple[int, int]] | None = None,
    ):
        """``wide``: the control points' path a stage a launch (True), or one work-group's
        loop (False); by default wide from WIDE_ROWS padded control points. ``sizes``: each
        registration's (control points, vertices), at most (n, m) (by default (n, m) for
        all): its reverse pass's work-items are those it would have alone, and so are its
        bits. ``vectors``: the reverse pass's vectors of LANES vertices a work-item for all
        (by default each registration's ``lddmm.reverse_items``)."""
        if time_points < 2:
            raise ValueError("time_points must be at least 2")
        if batch < 1 or n < 1 or m < 1:
            raise ValueError("a shooting needs at least one registration, control point and vertex")
        import pyopencl as cl

        self.cl, self.device = cl, device
        self.n, self.m, self.dim, self.steps, self.batch = n, m, dim, time_points - 1, batch
        self.rows = {"n": padded(n), "m": padded(m)}
        self.c = 1.0 / lengthscale**2
        self.h = 1.0 / (time_points - 1)
        path = kernel_dir() / "lddmm.cl"
        names = ("cp_forward", "x_forward", "cp_backward", "cp_start", "cp_stage", "cp_back_stage")
        states, stages = time_points, 2 * self.steps
        N, M = self.rows["n"], self.rows["m"]
        each = [(n, m)] * batch if sizes is None else list(sizes)
        if len(each) != batch or any(not (1 <= a <= n and 1 <= b <= m) for a, b in each):
            raise ValueError(f"sizes must give {batch} (control points, vertices) of at most ({n}, {m})")
        # each registration's (vectors a work-item, work-items) of x_backward, as alone
        self.reverse = [
            reverse_items(a, b, dim, time_points) if vectors is None else (vectors, -(-padded(b) // LANES // vectors))
            for a, b in each
        ]
        self.items = max(r[1] for r in self.reverse)  # the sums' stride
        defines = {"DIM": dim, "LW": LANES}
        self.kernels = {k: device.build(path, k, defines) for k in names}
        xv = vector_bound(max(r[0] for r in self.reverse))  # the arrays of the most vectors a work-item
        self.kernels["x_backward"] = device.build(path, "x_backward", {**defines, "XV": xv})
        rows = {
            "Q0": N,
            "P0": N,
            "Q": states * N,
            "P": states * N,
            "QM": self.steps * N,
            "PM": self.steps * N,
            "X0": M,
            "X": states * M,
            "XM": self.steps * M,
            "XF": M,
            "GX": M,
            "GQ": N,
            "GP": N,
            "MQ": N,
            "MP": N,
        }
        mf = cl.mem_flags
        doubles = {k: v * dim * batch for k, v in rows.items()}
        doubles["SUMS"] = stages * stage_sums(self.items, N, dim) * batch  # x_backward's, for the control points
        self.buffers: dict[str, Any] = {}  # by name: its own allocation or a region of a group's
        self.groups: dict[str, tuple[Any, list[int], int]] = {}  # "Q0 P0 X0" -> (allocation, starts, doubles)
        # arrays written together (the shooting's start) or read together (the gradients) are
        # regions of one buffer: one copy each way, and each copy costs a wait on the device;
        # each region begins on the device's alignment for sub-buffers
        align = max(1, int(device.device.mem_base_addr_align) // 64)  # bits -> doubles
        for group in GROUPS:
            starts, end = [], 0
            for k in group:
                starts.append(end)
                end = -(-(end + doubles[k]) // align) * align
            parent = cl.Buffer(device.context, mf.READ_WRITE, 8 * end)
            for k, start in zip(group, starts):
                self.buffers[k] = parent.get_sub_region(8 * start, 8 * doubles[k])
            self.groups[" ".join(group)] = (parent, starts, end)
        for k, v in doubles.items():
            if k not in self.buffers:
                self.buffers[k] = cl.Buffer(device.context, mf.READ_WRITE, 8 * v)
        self.buffers["VX"] = cl.Buffer(
            device.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.array(self.reverse, np.int32).ravel()
        )
        self._shot: list[int] | None = None  # the latest shooting's control point counts
        self._pulled: list[int] | None = None  # the latest pullback's vertex counts
        self.wide = N >= WIDE_ROWS if wide is None else wide

    def _run(self, name: str, global_size: int, local_size: int, *args: Any) -> None:
        knl = self.kernels[name]
        sizes = (-(-global_size // local_size) * local_size, self.batch)
        knl(self.device.queue, sizes, (local_size, 1), *args)

    def _launch(self, name: str, global_size: int, local_size: int, buffers: str, *scalars: Any) -> None:
        """Kernel ``name`` over ``buffers`` (their names, in its argument order), then
        ``scalars``, for every registration of the batch."""
        self._run(name, global_size, local_size, *(self.buffers[k] for k in buffers.split()), *scalars)

    def _host(self, arrays: Sequence[np.ndarray], rows: str, pad_with_first: bool = False) -> np.ndarray:
        """One (count, dim) array a registration as the device holds them, (batch, dim,
        padded count): the padding rows zero, or copies of the first row (points: finite,
        and moved by zero momenta)."""
        out = np.zeros((self.batch, self.dim, self.rows[rows]))
        for b, a in enumerate(arrays):
            a = np.asarray(a, np.float64)
            out[b, :, : len(a)] = a.T
            if pad_with_first and len(a):
                out[b, :, len(a) :] = a[0][:, None]
        return out

    def _write(self, name: str, *hosts: np.ndarray) -> None:
        """``_host`` arrays into buffer ``name`` (a group's: one a region, in order), one copy."""
        if name not in self.groups:
            self.cl.enqueue_copy(self.device.queue, self.buffers[name], hosts[0], is_blocking=True)
            return
        parent, starts, end = self.groups[name]
        whole = np.zeros(end)
        for h, start in zip(hosts, starts):
            whole[start : start + h.size] = h.ravel()
        self.cl.enqueue_copy(self.device.queue, parent, whole, is_blocking=True)

    def _read(self, names: str, rows: str, counts: Sequence[int]) -> list[list[np.ndarray]]:
        """For each of ``names`` (one buffer or a group's regions, ``rows`` each), the first
        ``counts[b]`` rows (count, dim) of each registration's array, in one copy."""
        shape = (self.batch, self.dim, self.rows[rows])
        if names in self.groups:
            parent, starts, end = self.groups[names]
            whole = np.empty(end)
            self.cl.enqueue_copy(self.device.queue, whole, parent, is_blocking=True)
            size = int(np.prod(shape))
            arrays = [whole[start : start + size].reshape(shape) for start in starts]
        else:
            arrays = [np.empty(shape)]
            self.cl.enqueue_copy(self.device.queue, arrays[0], self.buffers[names], is_blocking=True)
        return [[np.ascontiguousarray(a[b, :, :k].T) for b, k in enumerate(counts)] for a in arrays]

    def _check_counts(self, arrays: Sequence[np.ndarray], most: int, what: str) -> None:
        if len(arrays) != self.batch:
            raise ValueError(f"{len(arrays)} {what} arrays for a batch of {self.batch}")
        for a in arrays:
            if len(a) > most:
                raise ValueError(f"{len(a)} {what} rows; this shooting holds {most}")

    def shoot(
        self, q0: np.ndarray, p0: np.ndarray, x0: np.ndarray, check: Callable[[], None] | None = None
    ) -> np.ndarray:
        """The vertices x0 (m, dim) at t = 1, shot along (q0, p0) (n, dim)."""
        return self.shoot_batch([q0], [p0], [x0], check)[0]

    def shoot_batch(
        self,
        q0: Sequence[np.ndarray],
        p0: Sequence[np.ndarray],
        x0: Sequence[np.ndarray],
        check: Callable[[], None] | None = None,
    ) -> list[np.ndarray]:
        """Registration b's vertices x0[b] (m_b, dim) at t = 1, shot along (q0[b], p0[b])
        (n_b, dim), for every b of the batch at once."""
        self._check_counts(q0, self.n, "control point")
        self._check_counts(x0, self.m, "vertex")
        if check is not None:
            check()
        M = self.rows["m"]
        n, m, s, c, h = self._scalars()
        with self.device.lock:
            self._write(
                "Q0 P0 X0",
                self._host(q0, "n", pad_with_first=True),
                self._host(p0, "n"),
                self._host(x0, "m", pad_with_first=True),
            )
            if self.wide:
                self._wide_forward(check)
            else:
                self._launch("cp_forward", GROUP, GROUP, "Q0 P0 Q P QM PM", n, s, c, h)
            self._launch("x_forward", M // LANES, VERTEX_GROUP, "Q P QM PM X0 X XM XF", n, m, s, c, h)
            (final,) = self._read("XF", "m", [len(x) for x in x0])
            self.device.launches += 2
        self._shot = [len(q) for q in q0]
        return final

    def _scalars(self) -> tuple[np.int32, np.int32, np.int32, np.float64, np.float64]:
        """The launches' scalar arguments: padded n, padded m, steps, c, h."""
        N, M = self.rows["n"], self.rows["m"]
        return np.int32(N), np.int32(M), np.int32(self.steps), np.float64(self.c), np.float64(self.h)

    def _lengths(self) -> tuple[int, int, int]:
        """(n dim, a trajectory's, the midpoints' lengths) in doubles."""
        nd = self.rows["n"] * self.dim
        return nd, (self.steps + 1) * nd, self.steps * nd

    def _wide_forward(self, check: Callable[[], None] | None) -> None:
        """The control points' path a stage a launch (cp_stage), every control point a
        work-item; the lock is held."""
        nd, sl, ml = self._lengths()
        rows = self.rows["n"]
        n, c, h, L = np.int32(rows), np.float64(self.c), self.h, np.int64
        self._launch("cp_start", nd, SPREAD, "Q0 P0 Q P", n, np.int32(self.steps))
        for k in range(self.steps):
            if check is not None:
                check()
            st, mid, nxt = L(k * nd), L(k * nd), L((k + 1) * nd)
            b = self.buffers
            self._run(
                "cp_stage",
                rows,
                16,
                b["Q"],
                b["P"],
                st,
                L(sl),
                b["Q"],
                b["P"],
                st,
                L(sl),
                b["QM"],
                b["PM"],
                mid,
                L(ml),
                n,
                c,
                np.float64(0.5 * h),
            )
            self._run(
                "cp_stage",
                rows,
                16,
                b["QM"],
                b["PM"],
                mid,
                L(ml),
                b["Q"],
                b["P"],
                st,
                L(sl),
                b["Q"],
                b["P"],
                nxt,
                L(sl),
                n,
                c,
                np.float64(h),
            )
        self.device.launches += 1 + 2 * self.steps

    def _wide_backward(self, check: Callable[[], None] | None) -> None:
        """The control points' cotangents back a stage a launch (cp_back_stage); the lock is
        held."""
        nd, sl, ml = self._lengths()
        rows = self.rows["n"]
        n, c, h, L = np.int32(rows), np.float64(self.c), self.h, np.int64
        stage = stage_sums(self.items, rows, self.dim)
        sums_len = L(2 * self.steps * stage)
        b = self.buffers
        for name in ("GQ", "GP"):
            self.cl.enqueue_fill_buffer(self.device.queue, b[name], np.zeros(1), 0, b[name].size)
        for k in range(self.steps - 1, -1, -1):
            if check is not None:
                check()
            self._run(
                "cp_back_stage",
                rows,
                16,
                b["QM"],
                b["PM"],
                L(k * nd),
                L(ml),
                b["GQ"],
                b["GP"],
                np.float64(h),
                b["SUMS"],
                L((2 * k + 1) * stage),
                sums_len,
                b["VX"],
                b["MQ"],
                b["MP"],
                np.int32(0),
                n,
                c,
            )
            self._run(
                "cp_back_stage",
                rows,
                16,
                b["Q"],
                b["P"],
                L(k * nd),
                L(sl),
                b["MQ"],
                b["MP"],
                np.float64(0.5 * h),
                b["SUMS"],
                L(2 * k * stage),
                sums_len,
                b["VX"],
                b["GQ"],
                b["GP"],
                np.int32(1),
                n,
                c,
            )
        self.device.launches += 2 * self.steps

    def pullback(self, gx: np.ndarray, check: Callable[[], None] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(d/dq0, d/dp0) (n, dim) from the gradient ``gx`` (m, dim) at the final vertices
        of the latest ``shoot``."""
        return self.pullback_batch([gx], check)[0]

    def pullback_batch(
        self, gx: Sequence[np.ndarray], check: Callable[[], None] | None = None
    ) -> list[tuple[np.ndarray, np.ndarray]]:
        """(d/dq0[b], d/dp0[b]) (n_b, dim) from the gradient ``gx[b]`` (m_b, dim) at
        registration b's final vertices, for the latest ``shoot_batch``."""
        if self._shot is None:
            raise RuntimeError("pullback needs a shooting first")
        self._pulled = None
        self._check_counts(gx, self.m, "vertex gradient")
        if check is not None:
            check()
        n, m, s, c, h = self._scalars()
        with self.device.lock:
            self._write("GX", self._host(gx, "m"))
            items = np.int32(self.items)
            self._launch("x_backward", self.items, 1, "Q P QM PM X XM GX SUMS VX", n, m, s, c, h, items)
            if self.wide:
                self._wide_backward(check)
            else:
                self._launch("cp_backward", GROUP, GROUP, "Q P QM PM SUMS GQ GP MQ MP VX", n, s, c, h, items)
            gq, gp = self._read("GQ GP", "n", self._shot)
            self._pulled = [len(g) for g in gx]
            self.device.launches += 1 if self.wide else 2
        return list(zip(gq, gp))

    def initial_vertex_gradients(self) -> list[np.ndarray]:
        """Each registration's gradient (m_b, dim) with respect to its vertices at t = 0
        (an atlas's template), of the latest ``pullback_batch``'s function."""
        if self._pulled is None:
            raise RuntimeError("the vertices' gradients need a pullback first")
        with self.device.lock:
            return self._read("GX", "m", self._pulled)[0]

"""OpenCL host side: device selection, programs built once per context, pair-sum launches.

Nothing here knows about HTTP, storage or shapes: it sums pair terms of two element sets
given as ``(fields, n)`` arrays (see ``kernels/pairsum.h``).
"""
from __future__ import annotations

import dataclasses
import os
import re
import threading
import time
from pathlib import Path

import numpy as np

KERNEL_CODES = {"gaussian": 1, "cauchy": 2}
PAIRING_CODES = {"dot": 1, "varifold_unoriented": 2, "varifold_oriented": 3, "dotdot": 4}

SUB = 64  # targets summed in real_t before a flush into double
LOCAL = 8  # work-group size; launches are padded to a multiple of it with no-op units


class NoDeviceError(RuntimeError):
    """No usable OpenCL device was found."""


def kernel_dir() -> Path:
    """Folder holding ``pairsum.cl``: ``service/kernels`` in a wheel, ``kernels/`` in a checkout."""
    here = Path(__file__).resolve().parent
    for candidate in (here / "kernels", here.parent / "kernels"):
        if (candidate / "pairsum.cl").is_file():
            return candidate
    raise FileNotFoundError(f"pairsum.cl not found in {here / 'kernels'} or {here.parent / 'kernels'}")


@dataclasses.dataclass(frozen=True)
class PairKernel:
    """What the pair-sum kernel computes, as far as its build depends on it.

    pdim, adim : point and attribute sizes of an element
    point_kernel : "gaussian" | "cauchy"
    coefs : per-scale coefficients, 1/(2 l^2) (gaussian) or 1/l^2 (cauchy)
    pairing : "dot" | "varifold_unoriented" | "varifold_oriented" | "dotdot"
    param : pairing parameter (2 / s_n^2 for the oriented varifold)
    double : float64 pair terms instead of float32
    """

    pdim: int
    adim: int
    point_kernel: str
    coefs: tuple[float, ...]
    pairing: str
    param: float = 0.0
    double: bool = False
    vw: int = 8  # sources per work-item (vector lanes): 4, 8 or 16
    exp_impl: int = 0  # 0 builtin exp, 1 native_exp, 2 polynomial (float only); see pairsum.h

    @property
    def dtype(self):
        return np.float64 if self.double else np.float32

    def defines(self, with_grad: bool) -> dict[str, int]:
        return {
            "REAL_DOUBLE": int(self.double),
            "PDIM": self.pdim,
            "ADIM": self.adim,
            "POINT_KERNEL": KERNEL_CODES[self.point_kernel],
            "NSCALES": len(self.coefs),
            "PAIRING": PAIRING_CODES[self.pairing],
            "WITH_GRAD": int(with_grad),
            "SUB": SUB,
            "VW": self.vw,
            "EXP_IMPL": self.exp_impl,
        }


@dataclasses.dataclass(frozen=True)
class DeviceInfo:
    platform: str
    name: str
    version: str
    compute_units: int


def _find_device(platform_hint: str | None, device_hint: str | None):
    import pyopencl as cl

    looked_for = (
        "looked for the PoCL CPU device from the 'pocl-binary-distribution' package "
        "(pip install 'pyopencl[pocl]') and any platform registered with the OpenCL ICD "
        f"loader (OCL_ICD_VENDORS={os.environ.get('OCL_ICD_VENDORS', 'unset')})"
    )
    try:
        platforms = cl.get_platforms()
    except (cl.Error, RuntimeError) as exc:
        raise NoDeviceError(f"No OpenCL platform found: {looked_for}; the loader said: {exc}") from exc
    candidates = []
    for platform in platforms:
        if platform_hint and platform_hint.lower() not in platform.name.lower():
            continue
        try:
            devices = platform.get_devices()
        except cl.Error:
            continue
        for device in devices:
            if device_hint and device_hint.lower() not in device.name.lower():
                continue
            if "cl_khr_fp64" not in device.extensions:
                continue  # float64 accumulation is part of every precision
            candidates.append((platform, device))
    if not candidates:
        hint = ""
        if platform_hint or device_hint:
            hint = f" matching platform={platform_hint!r} device={device_hint!r}"
        raise NoDeviceError(f"No OpenCL device with float64 support{hint} found: {looked_for}.")

    # default: PoCL's CPU device first (the newest PoCL when several are installed: a newer
    # LLVM targets the CPU better, e.g. Debian's 3.1 emits AVX-512 where PyPI's 3.0 stops at
    # AVX2, measured 20% faster), then any CPU, then the rest
    def rank(pd):
        platform, device = pd
        found = re.search(r"PoCL (\d+)\.(\d+)", platform.version)
        version = (int(found.group(1)), int(found.group(2))) if found else (0, 0)
        return (
            "portable computing language" not in platform.name.lower(),
            not (device.type & cl.device_type.CPU),
            (-version[0], -version[1]),
        )

    return sorted(candidates, key=rank)[0]


class Device:
    """One OpenCL context and queue, with the pair-sum programs built once per define set.

    Calls are serialised by a lock: pyopencl kernel objects carry their arguments, so two
    threads must not launch through the same one at the same time.
    """

    def __init__(self, platform: str | None = None, device: str | None = None):
        import pyopencl as cl

        self._cl = cl
        cl_platform, cl_device = _find_device(platform, device)
        self.device = cl_device
        self.context = cl.Context([cl_device])
        self.queue = cl.CommandQueue(self.context)
        self.info = DeviceInfo(
            platform=cl_platform.name.strip(),
            name=cl_device.name.strip(),
            version=cl_device.version.strip(),
            compute_units=int(cl_device.max_compute_units),
        )
        self.is_cpu = bool(cl_device.type & cl.device_type.CPU)
        self._kernels: dict[tuple, object] = {}  # build defines -> built cl.Kernel
        self._sources: dict[str, str] = {}
        self.lock = threading.RLock()
        self.launches = 0  # kernel launches so far (tests and benches read it)

    def release(self) -> None:
        """Wait for queued work and drop the built kernels; the context goes with the object."""
        with self.lock:
            self.queue.finish()
            self._kernels.clear()

    def _kernel(self, kernel: PairKernel, with_grad: bool):
        return self._build("pairsum", "pairsum", kernel.defines(with_grad), denormals_to_zero=not kernel.double)

    def _build(self, source: str, function: str, defines: dict[str, int], denormals_to_zero: bool = False):
        """Kernel ``function`` of ``kernels/<source>.cl`` built with ``defines``, once per context."""
        key = (source, function, tuple(sorted(defines.items())))
        knl = self._kernels.get(key)
        if knl is None:
            options = [f"-D{k}={v}" for k, v in defines.items()]
            options += ["-I", str(kernel_dir())]
            if denormals_to_zero:
                # denormal products of tiny area-weighted normals cost 1.4-1.8x (measured);
                # flushing them changes results far below the accuracy bounds
                options.append("-cl-denorms-are-zero")
            text = self._sources.get(source)
            if text is None:
                text = self._sources[source] = (kernel_dir() / f"{source}.cl").read_text()
            prog = self._cl.Program(self.context, text).build(options=options)
            knl = self._kernels[key] = self._cl.Kernel(prog, function)
        return knl

    def exp_throughput(self, double: bool = False, vw: int = 8, exp_impl: int = 0, iters: int = 2000) -> float:
        """Measured exps per second of ``kernels/roofline.cl`` (exp + FMA only): the roofline
        the pair kernels are compared with."""
        cl = self._cl
        dtype = np.float64 if double else np.float32
        knl = self._build("roofline", "exp_fma", {"REAL_DOUBLE": int(double), "VW": vw, "EXP_IMPL": exp_impl},
                          denormals_to_zero=not double)
        n = 64 * 64 * self.info.compute_units
        out = cl.Buffer(self.context, cl.mem_flags.WRITE_ONLY, 8 * n)
        best = float("inf")
        with self.lock:
            for _ in range(4):
                t0 = time.perf_counter()
                knl(self.queue, (n,), (LOCAL,), np.int32(iters), dtype(1e-5), out)
                self.queue.finish()
                best = min(best, time.perf_counter() - t0)
        return n * iters * 4 * vw / best

    def pack(self, sets: list[np.ndarray], kernel: PairKernel, origin: np.ndarray | None = None) -> "Packed":
        """Upload element sets (each (fields, n) float64) side by side into one device buffer.

        Coordinates are shifted by a common origin (the centre of all the points' bounding
        box unless given) in float64 before the cast, so that float32 differences stay exact
        for shapes far from the origin (scanner coordinates).
        """
        fields = kernel.pdim + kernel.adim
        for a in sets:
            if a.shape[0] != fields:
                raise ValueError(f"element arrays must have {fields} rows, got {a.shape}")
        counts = np.array([a.shape[1] for a in sets], np.int64)
        vw = kernel.vw
        padded = -(-counts // vw) * vw
        offsets = np.concatenate([[0], np.cumsum(padded)[:-1]]).astype(np.int64)
        stride = int(padded.sum()) or vw
        if stride >= 2**31:
            raise ValueError("too many elements for one launch (2^31)")
        if origin is None:
            filled = [a[: kernel.pdim] for a in sets if a.shape[1]]
            if filled:
                lo = np.min([a.min(axis=1) for a in filled], axis=0)
                hi = np.max([a.max(axis=1) for a in filled], axis=0)
                origin = 0.5 * (lo + hi)
            else:
                origin = np.zeros(kernel.pdim)
        host = np.zeros((fields, stride), kernel.dtype)  # padding: zero attributes contribute 0
        for a, off in zip(sets, offsets):
            block = np.array(a, np.float64)
            block[: kernel.pdim] -= origin[:, None]
            host[:, off : off + a.shape[1]] = block
        mf = self._cl.mem_flags
        buf = self._cl.Buffer(self.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=host)
        return Packed(buf, stride, offsets, counts, origin, kernel.dtype, vw)

    def _launch_size(self) -> int:
        """Units wanted in a launch for every core to stay busy to the end. Never below
        that of two cores, so that a one-thread PoCL (a Dask worker) lays out the same
        work list, hence the same sums to the bit, as a two-core one."""
        return 64 * max(2, self.info.compute_units)

    def run_units(self, kernel: PairKernel, packed: "Packed", units: np.ndarray, with_grad: bool = False):
        """One launch over a work list; (values (n,), grads (n, fields, vw) or None)."""
        cl = self._cl
        n = len(units)
        if n == 0:
            return np.zeros(0), (np.zeros((0, kernel.pdim + kernel.adim, kernel.vw)) if with_grad else None)
        n_launch = -(-n // LOCAL) * LOCAL
        work = np.zeros((n_launch, 4), np.int32)  # trailing no-op units: begin = end = 0
        work[:n] = units
        value_h = np.empty(n_launch, np.float64)
        grad_h = np.empty((n_launch, kernel.pdim + kernel.adim, kernel.vw), np.float64) if with_grad else None
        mf = cl.mem_flags
        with self.lock:
            knl = self._kernel(kernel, with_grad)
            units_b = cl.Buffer(self.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=work)
            coef_b = cl.Buffer(self.context, mf.READ_ONLY | mf.COPY_HOST_PTR,
                               hostbuf=np.asarray(kernel.coefs, kernel.dtype))
            value_b = cl.Buffer(self.context, mf.WRITE_ONLY, value_h.nbytes)
            args = [np.int32(packed.stride), packed.buffer, units_b, coef_b, kernel.dtype(kernel.param), value_b]
            if with_grad:
                grad_b = cl.Buffer(self.context, mf.WRITE_ONLY, grad_h.nbytes)
                args.append(grad_b)
            knl(self.queue, (n_launch,), (LOCAL,), *args)
            self.launches += 1
            cl.enqueue_copy(self.queue, value_h, value_b)
            if with_grad:
                cl.enqueue_copy(self.queue, grad_h, grad_b)
            self.queue.finish()
        return value_h[:n], (grad_h[:n] if with_grad else None)

    def cross_terms(self, kernel: PairKernel, packed: "Packed", pairs: np.ndarray) -> np.ndarray:
        """E(S_a, S_b) for every row (a, b) of ``pairs`` (k, 2), indices into the packed
        sets, in as few launches as the work list allows (one for a typical tile)."""
        pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
        units, owner = plan_units(packed, pairs, self._launch_size())
        values, _ = self.run_units(kernel, packed, units)
        return np.bincount(owner, weights=values, minlength=len(pairs))

    def pairsum(self, kernel: PairKernel, src: np.ndarray, tgt: np.ndarray, with_grad: bool = False):
        """E = sum_ij k(p_i, q_j) pair(a_i, b_j) and, optionally, dE/d(fields of source i).

        Parameters
        ----------
        src : (pdim + adim, n) float
            Source elements: point coordinates, then attributes, one column per element.
        tgt : (pdim + adim, m) float
            Target elements, same layout (may be the same array as ``src``).

        Returns
        -------
        value : float
        grad : (n, pdim + adim) float64 or None
        """
        fields = kernel.pdim + kernel.adim
        n, m = src.shape[1], tgt.shape[1]
        if n == 0 or m == 0:
            return 0.0, (np.zeros((n, fields)) if with_grad else None)
        same = src is tgt
        packed = self.pack([src] if same else [src, tgt], kernel)
        units, _ = plan_units(packed, np.array([[0, 0 if same else 1]]), self._launch_size())
        values, grads = self.run_units(kernel, packed, units, with_grad)
        value = float(values.sum())
        if not with_grad:
            return value, None
        # units run block-major: `splits` consecutive units per source block
        n_blocks = packed.blocks(0)
        g = grads.reshape(n_blocks, -1, fields, kernel.vw).sum(axis=1)  # (blocks, fields, vw)
        return value, g.transpose(0, 2, 1).reshape(n_blocks * kernel.vw, fields)[:n].copy()


@dataclasses.dataclass
class Packed:
    """Element sets resident on the device: set k occupies columns offsets[k] .. + counts[k]."""

    buffer: object
    stride: int
    offsets: np.ndarray
    counts: np.ndarray
    origin: np.ndarray
    dtype: type
    vw: int

    def blocks(self, k: int) -> int:
        return int(-(-self.counts[k] // self.vw))


def plan_units(packed: Packed, pairs: np.ndarray, want: int) -> tuple[np.ndarray, np.ndarray]:
    """Work list for ``pairs`` (k, 2) of packed sets: (units (N, 4) int32, owner (N,) pair).

    Each pair gives one unit per source block and target range. Targets are split only when
    the pairs' source blocks alone would leave cores idle (fewer than ``want`` units), and
    never below 256 targets per unit, so small shapes in large batches stay one unit per
    block and one large pair is spread over every core.
    """
    src, tgt = pairs[:, 0], pairs[:, 1]
    n_blocks = -(-packed.counts[src] // packed.vw)
    n_tgt = packed.counts[tgt]
    total = int(n_blocks.sum())
    splits = np.maximum(1, -(-want // max(total, 1)))
    splits = np.minimum(splits, np.maximum(1, n_tgt // 256))
    chunk = -(-n_tgt // splits)
    chunk = -(-chunk // SUB) * SUB
    splits = -(-n_tgt // np.maximum(chunk, 1))
    per_pair = n_blocks * splits
    owner = np.repeat(np.arange(len(pairs)), per_pair)
    local = np.arange(per_pair.sum()) - np.repeat(np.cumsum(per_pair) - per_pair, per_pair)
    sp = splits[owner]
    block = local // sp
    split = local % sp
    begin = packed.offsets[tgt][owner] + split * chunk[owner]
    end = np.minimum(begin + chunk[owner], packed.offsets[tgt][owner] + n_tgt[owner])
    units = np.zeros((len(owner), 4), np.int32)
    units[:, 0] = packed.offsets[src][owner] // packed.vw + block
    units[:, 1] = begin
    units[:, 2] = end
    return units, owner


_default: Device | None = None
_default_lock = threading.Lock()


def default_device() -> Device:
    """The process-wide device for the Python API and the CLI, created on first use."""
    global _default
    with _default_lock:
        if _default is None:
            from .settings import Settings

            s = Settings()
            s.apply_pocl_environment()
            _default = Device(s.opencl_platform, s.opencl_device)
        return _default

"""OpenCL host side: device selection, programs built once per context, pair-sum launches.

Nothing here knows about HTTP, storage or shapes: it sums pair terms of two element sets
given as ``(fields, n)`` arrays (see ``kernels/pairsum.h``).
"""
from __future__ import annotations

import dataclasses
import os
import threading
from pathlib import Path

import numpy as np

KERNEL_CODES = {"gaussian": 1, "cauchy": 2}
PAIRING_CODES = {"dot": 1, "varifold_unoriented": 2, "varifold_oriented": 3}

VW = 8  # source elements per work-item, must match kernels/pairsum.h
SUB = 64  # targets summed in real_t before a flush into double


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
    pairing : "dot" | "varifold_unoriented" | "varifold_oriented"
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

    # default: PoCL's CPU device first, then any CPU, then the rest
    def rank(pd):
        platform, device = pd
        return (
            "portable computing language" not in platform.name.lower(),
            not (device.type & cl.device_type.CPU),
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
        self._source = (kernel_dir() / "pairsum.cl").read_text()
        self.lock = threading.RLock()
        self.launches = 0  # kernel launches so far (tests and benches read it)

    def release(self) -> None:
        """Wait for queued work and drop the built kernels; the context goes with the object."""
        with self.lock:
            self.queue.finish()
            self._kernels.clear()

    def _kernel(self, kernel: PairKernel, with_grad: bool):
        defines = kernel.defines(with_grad)
        key = tuple(sorted(defines.items()))
        knl = self._kernels.get(key)
        if knl is None:
            options = [f"-D{k}={v}" for k, v in defines.items()]
            options += ["-I", str(kernel_dir())]
            if not kernel.double:
                # denormal products of tiny area-weighted normals cost 1.4-1.8x (perf-notes);
                # flushing them changes results far below the accuracy bounds
                options.append("-cl-denorms-are-zero")
            prog = self._cl.Program(self.context, self._source).build(options=options)
            knl = self._kernels[key] = self._cl.Kernel(prog, "pairsum")
        return knl

    def _plan(self, n_blocks: int, n_tgt: int) -> tuple[int, int]:
        """Split targets so that the launch has enough work-items for every core."""
        want = 32 * self.info.compute_units
        splits = max(1, -(-want // n_blocks))
        splits = min(splits, max(1, n_tgt // 256))  # keep at least 256 targets per item
        chunk = -(-n_tgt // splits)
        chunk = -(-chunk // SUB) * SUB
        splits = -(-n_tgt // chunk)
        return splits, chunk

    def pairsum(self, kernel: PairKernel, src: np.ndarray, tgt: np.ndarray, with_grad: bool = False):
        """E = sum_ij k(p_i, q_j) pair(a_i, b_j) and, optionally, dE/d(fields of source i).

        Parameters
        ----------
        src : (pdim + adim, n) float
            Source elements: point coordinates, then attributes, one column per element.
        tgt : (pdim + adim, m) float
            Target elements, same layout.

        Returns
        -------
        value : float
        grad : (n, pdim + adim) float64 or None
        """
        cl = self._cl
        fields = kernel.pdim + kernel.adim
        if src.shape[0] != fields or tgt.shape[0] != fields:
            raise ValueError(f"element arrays must have {fields} rows, got {src.shape} and {tgt.shape}")
        n, m = src.shape[1], tgt.shape[1]
        if n == 0 or m == 0:
            return 0.0, (np.zeros((n, fields)) if with_grad else None)

        # a common origin for both point sets keeps float32 differences exact for shapes
        # far from the origin (scanner coordinates)
        pts = np.concatenate([src[: kernel.pdim], tgt[: kernel.pdim]], axis=1)
        origin = 0.5 * (pts.min(axis=1) + pts.max(axis=1))
        dtype = kernel.dtype
        n_pad = -(-n // VW) * VW
        src_c = np.array(src, dtype=np.float64)
        src_c[: kernel.pdim] -= origin[:, None]
        src_h = np.zeros((fields, n_pad), dtype)  # padding: zero attributes contribute 0
        src_h[:, :n] = src_c
        tgt_h = np.array(tgt, dtype=np.float64)
        tgt_h[: kernel.pdim] -= origin[:, None]
        tgt_h = np.ascontiguousarray(tgt_h, dtype=dtype)

        n_blocks = n_pad // VW
        splits, chunk = self._plan(n_blocks, m)
        value_h = np.empty((splits, n_blocks), np.float64)
        grad_h = np.empty((splits, fields, n_pad), np.float64) if with_grad else None
        coefs = np.asarray(kernel.coefs, dtype)

        mf = cl.mem_flags
        with self.lock:
            knl = self._kernel(kernel, with_grad)
            ctx = self.context
            src_b = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=src_h)
            tgt_b = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=tgt_h)
            coef_b = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=coefs)
            value_b = cl.Buffer(ctx, mf.WRITE_ONLY, value_h.nbytes)
            args = [np.int32(n_pad), src_b, np.int32(m), np.int32(m), tgt_b, np.int32(chunk),
                    coef_b, dtype(kernel.param), value_b]
            if with_grad:
                grad_b = cl.Buffer(ctx, mf.WRITE_ONLY, grad_h.nbytes)
                args.append(grad_b)
            knl(self.queue, (n_blocks, splits), None, *args)
            self.launches += 1
            cl.enqueue_copy(self.queue, value_h, value_b)
            if with_grad:
                cl.enqueue_copy(self.queue, grad_h, grad_b)
            self.queue.finish()

        value = float(value_h.sum())
        if not with_grad:
            return value, None
        return value, grad_h.sum(axis=0)[:, :n].T.copy()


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

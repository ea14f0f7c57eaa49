"""OpenCL host side: device selection, programs built once per context, and the one pair-sum
primitive every computation goes through.

Nothing here knows about HTTP, storage or shapes: it sums pair terms between element sets
given as ``(fields, n)`` arrays (see ``kernels/pairsum.h``), packed once onto the device.

One primitive, one answer: ``Device.pair_sums(kernel, packed, pairs)`` gives E(S_a, S_b)
for every pair (a, b) of packed sets, and the bits of each value depend on the two sets
only, never on what else is packed or launched with them: each set is stored relative to
its own centre, each pair is shifted into its own frame, and each pair's work list is laid
out from its own sizes. A single distance is then a 1 x 1 batch of the matrices' primitive,
and a cached self-term is the same number whichever call computed it.
"""

from __future__ import annotations

import dataclasses
import os
import re
import threading
from pathlib import Path

import numpy as np

from ..domain.errors import NoDeviceError
from ..domain.metrics import KernelSpec

KERNEL_CODES = {"gaussian": 1, "cauchy": 2}
PAIRING_CODES = {"dot": 1, "varifold_unoriented": 2, "varifold_oriented": 3, "dotdot": 4}

SUB = 64  # targets summed in real_t before a flush into double
LOCAL = 8  # work-group size; launches are padded to a multiple of it with no-op units
MIN_TARGETS = 256  # a unit's target range is never split below this


def kernel_dir() -> Path:
    """Folder holding ``pairsum.cl``: ``service/kernels`` in a wheel, ``kernels/`` in a checkout."""
    here = Path(__file__).resolve().parents[1]
    for candidate in (here / "kernels", here.parent / "kernels"):
        if (candidate / "pairsum.cl").is_file():
            return candidate
    raise FileNotFoundError(f"pairsum.cl not found in {here / 'kernels'} or {here.parent / 'kernels'}")


@dataclasses.dataclass(frozen=True)
class PairKernel:
    """A ``KernelSpec`` as a device runs it: with its vector width (sources per work-item,
    the lanes of one vector: 4, 8 or 16) and its exp (0 builtin, 1 native_exp, 2 a
    polynomial, float only; see pairsum.h)."""

    spec: KernelSpec
    vw: int
    exp_impl: int = 0

    @property
    def dtype(self):
        return np.float64 if self.spec.double else np.float32

    @property
    def fields(self) -> int:
        return self.spec.pdim + self.spec.adim

    def defines(self, with_grad: bool) -> dict[str, int]:
        s = self.spec
        return {
            "REAL_DOUBLE": int(s.double),
            "PDIM": s.pdim,
            "ADIM": s.adim,
            "POINT_KERNEL": KERNEL_CODES[s.point_kernel],
            "NSCALES": len(s.coefs),
            "PAIRING": PAIRING_CODES[s.pairing],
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


@dataclasses.dataclass
class Packed:
    """Element sets resident on the device: set k occupies columns offsets[k] .. + counts[k],
    its points stored relative to ``origins[k]`` (float64)."""

    buffer: object
    stride: int
    offsets: np.ndarray
    counts: np.ndarray
    origins: np.ndarray
    vw: int

    def blocks(self, k: int) -> int:
        return int(-(-self.counts[k] // self.vw))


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
        # units one large pair is spread over, for every core to stay busy to the end; never
        # below that of two cores, so that a one-thread PoCL (a Dask worker) lays out the
        # same work list, hence the same sums to the bit, as a two-core one
        self.units_wanted = 64 * max(2, self.info.compute_units)

    def release(self) -> None:
        """Wait for queued work and drop the built kernels; the context goes with the object."""
        with self.lock:
            self.queue.finish()
            self._kernels.clear()

    def kernel(self, spec: KernelSpec, vw: int | None = None, exp_impl: int = 0) -> PairKernel:
        """How this device runs ``spec``: 16 float lanes per work-item (one AVX-512 register,
        or two AVX2 chains that hide exp's latency: 1.5x faster than 8), 8 in double (16
        was slower on PyPI's PoCL; bench/results/pair-*.json)."""
        return PairKernel(spec, vw or (8 if spec.double else 16), exp_impl)

    def build(self, path: Path, function: str, defines: dict[str, int], denormals_to_zero: bool = False):
        """Kernel ``function`` of the OpenCL source ``path`` built with ``defines``, once per
        context (``pairsum.h`` is on the include path)."""
        key = (str(path), function, tuple(sorted(defines.items())))
        knl = self._kernels.get(key)
        if knl is None:
            options = [f"-D{k}={v}" for k, v in defines.items()]
            options += ["-I", str(kernel_dir())]
            if denormals_to_zero:
                # denormal products of tiny area-weighted normals cost 1.4-1.8x (measured);
                # flushing them changes results far below the accuracy bounds
                options.append("-cl-denorms-are-zero")
            text = self._sources.get(str(path))
            if text is None:
                text = self._sources[str(path)] = Path(path).read_text()
            prog = self._cl.Program(self.context, text).build(options=options)
            knl = self._kernels[key] = self._cl.Kernel(prog, function)
        return knl

    def _pairsum_kernel(self, kernel: PairKernel, with_grad: bool):
        return self.build(
            kernel_dir() / "pairsum.cl", "pairsum", kernel.defines(with_grad), denormals_to_zero=not kernel.spec.double
        )

    def pack(self, sets: list[np.ndarray], kernel: PairKernel) -> Packed:
        """Upload element sets (each (fields, n) float64) side by side into one device buffer.

        Each set's points are stored relative to the centre of its own bounding box, in
        float64 before the cast, so that float32 differences stay exact for shapes far from
        the origin (scanner coordinates) and no set depends on the others packed with it.
        """
        fields, pdim = kernel.fields, kernel.spec.pdim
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
        origins = np.zeros((len(sets), pdim))
        host = np.zeros((fields, stride), kernel.dtype)  # padding: zero attributes contribute 0
        for k, (a, off) in enumerate(zip(sets, offsets)):
            if a.shape[1]:
                origins[k] = 0.5 * (a[:pdim].min(axis=1) + a[:pdim].max(axis=1))
            block = np.array(a, np.float64)
            block[:pdim] -= origins[k][:, None]
            host[:, off : off + a.shape[1]] = block
        mf = self._cl.mem_flags
        buf = self._cl.Buffer(self.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=host)
        return Packed(buf, stride, offsets, counts, origins, vw)

    def pair_sums(self, kernel: PairKernel, packed: Packed, pairs: np.ndarray, with_grad: bool = False):
        """E(S_a, S_b) = sum_ij k(p_i, q_j) pair(a_i, b_j) for every row (a, b) of ``pairs``
        (k, 2), indices into the packed sets, in one launch.

        Returns
        -------
        values : (k,) float64
        grads : with ``with_grad``, for each pair the (n_a, fields) float64 gradient of its
            value with respect to the fields (points, then attributes) of S_a's elements
        """
        pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
        if len(pairs) == 0:
            return np.zeros(0), ([] if with_grad else None)
        units, owner, per_pair = plan_units(packed, pairs, self.units_wanted)
        shifts = np.zeros((len(pairs), 4))
        shifts[:, : kernel.spec.pdim] = packed.origins[pairs[:, 0]] - packed.origins[pairs[:, 1]]
        unit_values, unit_grads = self._run(kernel, packed, units, shifts, with_grad)
        values = np.bincount(owner, weights=unit_values, minlength=len(pairs))
        if not with_grad:
            return values, None
        grads, start = [], 0
        for (a, _), n_units in zip(pairs, per_pair):
            n_blocks = packed.blocks(a)
            if n_units == 0:  # an empty set (a closed surface's boundary term)
                grads.append(np.zeros((packed.counts[a], kernel.fields)))
                continue
            g = unit_grads[start : start + n_units].reshape(n_blocks, -1, kernel.fields, kernel.vw).sum(axis=1)
            grads.append(g.transpose(0, 2, 1).reshape(n_blocks * kernel.vw, kernel.fields)[: packed.counts[a]].copy())
            start += n_units
        return values, grads

    def _run(self, kernel: PairKernel, packed: Packed, units: np.ndarray, shifts: np.ndarray, with_grad: bool):
        """One launch over a work list; (values (n,), grads (n, fields, vw) or None)."""
        cl = self._cl
        n = len(units)
        if n == 0:  # only empty sets (a closed surface's boundary term)
            return np.zeros(0), (np.zeros((0, kernel.fields, kernel.vw)) if with_grad else None)
        n_launch = -(-n // LOCAL) * LOCAL
        work = np.zeros((n_launch, 4), np.int32)  # trailing no-op units: begin = end = 0
        work[:n] = units
        value_h = np.empty(n_launch, np.float64)
        grad_h = np.empty((n_launch, kernel.fields, kernel.vw), np.float64) if with_grad else None
        mf = cl.mem_flags
        with self.lock:
            knl = self._pairsum_kernel(kernel, with_grad)
            units_b = cl.Buffer(self.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=work)
            shifts_b = cl.Buffer(
                self.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(shifts, kernel.dtype)
            )
            coef_b = cl.Buffer(
                self.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.asarray(kernel.spec.coefs, kernel.dtype)
            )
            value_b = cl.Buffer(self.context, mf.WRITE_ONLY, value_h.nbytes)
            args = [
                np.int32(packed.stride),
                packed.buffer,
                units_b,
                shifts_b,
                coef_b,
                kernel.dtype(kernel.spec.param),
                value_b,
            ]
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


def plan_units(packed: Packed, pairs: np.ndarray, wanted: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Work list for ``pairs`` (k, 2) of packed sets: (units (N, 4) int32, owner (N,) pair,
    units per pair (k,)).

    Each pair gives one unit per source block and target range, block-major, from its own
    sizes alone (so its sums are the same bits in any batch): its targets are split until
    the pair has about ``wanted`` units, never below ``MIN_TARGETS`` targets a unit.
    A large pair is spread over every core; a tile of many small pairs keeps one unit per
    block. ``units[:, 3]`` is the pair's row, where the kernel finds its frame shift.
    """
    src, tgt = pairs[:, 0], pairs[:, 1]
    n_blocks = -(-packed.counts[src] // packed.vw)
    n_tgt = packed.counts[tgt]
    splits = np.maximum(1, -(-wanted // np.maximum(n_blocks, 1)))
    splits = np.minimum(splits, np.maximum(1, n_tgt // MIN_TARGETS))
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
    units[:, 3] = owner
    return units, owner, per_pair


_default: Device | None = None
_default_lock = threading.Lock()


def default_device() -> Device:
    """The process-wide device for the Python API, the CLI and Dask workers, created on
    first use."""
    global _default
    with _default_lock:
        if _default is None:
            from ..settings import Settings

            s = Settings()
            s.apply_pocl_environment()
            _default = Device(s.opencl_platform, s.opencl_device)
        return _default

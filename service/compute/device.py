"""OpenCL host side: the device, its programs built once per context, and the one pair-sum
primitive every computation goes through (which device: ``platforms``; a kernel and its
rounding model: ``pair_kernel``; packed sets: ``packing``; work lists: ``plans``; spatial order and blocks: ``layout``).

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
import math
import threading
import weakref
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..domain.errors import OutOfRange
from ..domain.metrics import KernelSpec
from .formulas import codes
from .packing import Packed, SetLayout, _kept_layout
from .pair_kernel import (
    EPS,
    MAX_RADIUS,
    MAX_SHIFT,
    SMALLEST_NORMAL,
    PairKernel,
    out_of_range,
)
from .plans import (
    ExactPlans,
    exact_units,
    halves,
    launchable,
    one_range_units,
    truncated_units,
)
from .platforms import DeviceInfo, find_device, kernel_dir

PACKS_KEPT, PACKS_KEPT_MAX = 4, 2**16  # packed pairs a device keeps, of at most so many columns

# the bits of the sums: changed with every change to the work lists or the kernel's arithmetic
# that changes a sum's bits (a store drops the sums it cached under another)
SUMS_VERSION = "4"


class Sums(NamedTuple):
    """What ``Device.pair_sums`` returns (see there)."""

    values: np.ndarray
    bounds: np.ndarray
    grads: list[np.ndarray | None] | None
    grad_bounds: list[np.ndarray | None] | None
    skipped: np.ndarray


LAUNCH_PAIRS_KEPT = 8  # an exact launch of at most this many pairs is kept with its pack (a distance's)
LAUNCHES_KEPT = 8  # per pack, the latest


@dataclasses.dataclass(eq=False)  # one launch is itself only (arrays inside)
class Launch:
    """What a ``Device.pair_sums`` launch needs besides the sums (see there): the pairs (k, 2),
    ``graded`` (k,), whether it is ``exact`` (not truncated), the units (n, 4) int32 and
    target ranges (r, 2) of the work list, each unit's pair (``owner``, (n,)) and weight
    (``weights``, (n,)), units per pair, frame shifts (k, 4) and bound constants
    ``bc``, the order the units launch in (``launch_order``; None: their own); per pair the
    normalisation ``factor``, what truncation ``skipped`` (and per source block ``far``), the
    bound's ``relative`` part and its floor ``tiny``, and ``grad_scales`` (k, fields) undoing
    the gradients' normalisation. The pairs are the caller's in the order ``perm`` (the graded
    first: only their units' rows of the output hold gradients). ``buffers``: the work list,
    shifts and output on the device, made by its first run; ``host``: the array the output is
    read into, while no call holds it."""

    pairs: np.ndarray
    graded: np.ndarray
    exact: bool
    units: np.ndarray
    weights: np.ndarray
    ranges: np.ndarray
    owner: np.ndarray
    per_pair: np.ndarray
    shifts: np.ndarray
    bc: tuple[Any, ...]
    factor: np.ndarray
    skipped: np.ndarray
    far: list[np.ndarray | None] | None
    relative: np.ndarray
    tiny: np.ndarray
    grad_scales: np.ndarray
    order: np.ndarray | None
    # per pair, (set, first unit, units, blocks of the set) of a graded one, else None (the
    # read-back's walk over the pairs, in Python numbers: numpy scalars are slower to work on)
    readback: list[tuple[int, int, int, int] | None]
    perm: np.ndarray | None = None  # the caller's pairs in this launch's order (None: as given)
    back: np.ndarray | None = None  # where each caller's pair lies in this order (perm inverted)
    buffers: tuple[Any, ...] | None = None
    host: np.ndarray | None = None


class Device:
    """One OpenCL context and queue, with the pair-sum programs built once per define set.

    Calls are serialised by a lock: pyopencl kernel objects carry their arguments, so two
    threads must not launch through the same one at the same time.
    """

    def __init__(self, platform: str | None = None, device: str | None = None):
        import pyopencl as cl

        self._cl = cl
        cl_platform, cl_device = find_device(platform, device)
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
        self._kernels: dict[tuple[Any, ...], Any] = {}  # build defines -> built cl.Kernel
        self._programs: dict[tuple[str, tuple[str, ...]], Any] = {}  # (source, options) -> built cl.Program
        self._sources: dict[str, str] = {}
        self._launchables: dict[
            tuple[PairKernel, bool], tuple[Any, Any]
        ] = {}  # (PairKernel, with_grad) -> (cl.Kernel, coefficients)
        # built kernel's pointer -> (weak reference to the Launch, coefficient buffer) it was last set for
        self._arguments: dict[int, tuple[Any, Any]] = {}
        self._packs: dict[
            tuple[Any, ...], tuple[list[SetLayout], Packed]
        ] = {}  # (layout key, layout ids) -> (layouts, Packed), see pack
        self._packs_lock = threading.Lock()
        self.exact_plans = ExactPlans()  # exact launches' work lists by the packed sets' counts
        self.lock = threading.RLock()
        self.launches = 0  # kernel launches so far (tests and benches read it)
        # units one large pair is spread over, for every core to stay busy to the end; never
        # below that of two cores, so that a one-thread PoCL (a Dask worker) lays out the
        # same work list, hence the same sums to the bit, as a two-core one. On a CPU, 8 a
        # core in work-groups of 4: PoCL's threads balance those to the end, and fewer, longer
        # units leave less to add up on the host (64 a core in groups of 8 measured slower on
        # small pairs with a gradient: docs/performance.md)
        self.units_wanted = (8 if self.is_cpu else 64) * max(2, self.info.compute_units)
        self.local_size = 4 if self.is_cpu else 8  # launches are padded to a multiple of it with no-op units

    def release(self) -> None:
        """Wait for queued work and drop the built kernels; the context goes with the object."""
        with self.lock:
            self.queue.finish()
            self._kernels.clear()
            self._programs.clear()
            self._launchables.clear()
            self._arguments.clear()
            with self._packs_lock:
                self._packs.clear()

    def kernel(self, spec: KernelSpec, vw: int | None = None, exp_impl: int = 2, with_bound: int = 1) -> PairKernel:
        """How this device runs ``spec``: 16 float lanes per work-item (one AVX-512 register,
        or two AVX2 chains that hide exp's latency: 1.5x faster than 8), 8 in double (16
        was slower on PyPI's PoCL; bench/results/pair-*.json); the inline polynomial exp
        (PoCL's builtin is an out-of-line call, docs/performance.md)."""
        return PairKernel(spec, vw or (8 if spec.double else 16), exp_impl, with_bound)

    def build(self, path: Path, function: str, defines: dict[str, int], denormals_to_zero: bool = False) -> Any:
        """Kernel ``function`` of the OpenCL source ``path`` built with ``defines``, once per
        context (``pairsum.h`` is on the include path, the codes of its point kernels and
        pairings, ``formulas.codes()``, among the defines); the kernels of one source and
        defines come from one build of its program."""
        key = (str(path), function, tuple(sorted(defines.items())))
        knl = self._kernels.get(key)
        if knl is None:
            options = [f"-D{k}={v}" for k, v in {**codes(), **defines}.items()]
            # -w: a compiler's warnings are no user's business (PoCL on a CPU that LLVM names
            # without AVX-512 warns of every 16-lane argument); errors are still raised
            options += ["-I", str(kernel_dir()), "-w"]
            if denormals_to_zero:
                # denormal products of tiny area-weighted normals are slow (measured);
                # flushing them changes results far below the accuracy bounds
                options.append("-cl-denorms-are-zero")
            program_key = (str(path), tuple(options))
            prog = self._programs.get(program_key)
            if prog is None:
                text = self._sources.get(str(path))
                if text is None:
                    text = self._sources[str(path)] = Path(path).read_text()
                prog = self._programs[program_key] = self._cl.Program(self.context, text).build(options=options)
            knl = self._kernels[key] = self._cl.Kernel(prog, function)
        return knl

    def _launchable(self, kernel: PairKernel, with_grad: bool) -> tuple[Any, Any]:
        """(built kernel, coefficient buffer) of ``kernel``, kept per kernel: looking them up
        again (defines, build key, an upload) would cost every launch."""
        key = (kernel, with_grad)
        hit = self._launchables.get(key)
        if hit is None:
            if len(self._launchables) >= 256:  # many lengthscales over a server's life
                self._launchables.clear()
            coefs = np.asarray(kernel.coefs, kernel.dtype)
            mf = self._cl.mem_flags
            buf = self._cl.Buffer(self.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=coefs)
            knl = self.build(
                kernel_dir() / "pairsum.cl",
                "pairsum",
                kernel.defines(with_grad),
                denormals_to_zero=not kernel.spec.double,
            )
            hit = self._launchables[key] = (knl, buf)
        return hit

    def pack(
        self, sets: list[np.ndarray], kernel: PairKernel, memos: list[dict[Any, SetLayout] | None] | None = None
    ) -> Packed:
        """Upload element sets (each (fields, n) float64) side by side into one device buffer.

        Each set is laid out on its own (``set_layout``), or taken from ``memos`` (per set, a
        dict kept with its elements, or None), where its layout is kept for the next call
        with the same layout parameters (``PairKernel.layout_key``; the last LAYOUTS_KEPT).
        Raises OutOfRange when a set is more lengthscales across than the precision holds.
        """
        fields, pdim, spec, vw = kernel.fields, kernel.spec.pdim, kernel.spec, kernel.vw
        for a in sets:
            if a.shape[0] != fields:
                raise ValueError(f"element arrays must have {fields} rows, got {a.shape}")
        sizes = [a.shape[1] for a in sets]
        stride = sum(-(-c // vw) * vw for c in sizes) or vw
        if stride >= 2**31:
            raise ValueError("too many elements for one launch (2^31)")
        layouts = [_kept_layout(a, kernel, None if memos is None else memos[k]) for k, a in enumerate(sets)]
        # a small pair packed from kept layouts is kept too: packing it again (concatenation,
        # upload) is a few percent of its sums; a key holds its layouts, so no id is reused
        keep = memos is not None and all(m is not None for m in memos) and len(sets) <= 2 and stride <= PACKS_KEPT_MAX
        key = (kernel.layout_key, *map(id, layouts))
        if keep:
            with self._packs_lock:  # jobs' threads pack too
                hit = self._packs.pop(key, None)
                if hit is not None:
                    self._packs[key] = hit  # the latest last
                    return hit[1]
        counts = np.array(sizes, np.int64)
        padded = -(-counts // vw) * vw
        offsets = np.concatenate([[0], np.cumsum(padded)[:-1]]).astype(np.int64)
        host = np.zeros((fields + 1, stride), kernel.dtype)  # padding: zero attributes contribute 0
        blocks = np.zeros((5, stride // vw + vw))  # rows padded for the kernel's vector loads
        norms = np.zeros((1 + len(kernel.parts), stride))
        for lay, off in zip(layouts, offsets):
            cols, first = slice(off, off + lay.n), off // vw
            host[:, cols] = lay.host
            norms[:, cols] = lay.norms
            blocks[:, first : first + lay.blocks.shape[1]] = lay.blocks
        radii = np.array([lay.radius for lay in layouts])
        if radii.max(initial=0.0) > MAX_RADIUS[spec.double]:
            raise out_of_range(float(radii.max()), spec.double)
        mf = self._cl.mem_flags
        buf = self._cl.Buffer(self.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=host)
        blocks_buf = self._cl.Buffer(self.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=blocks)
        origins = np.array([lay.origin for lay in layouts]).reshape(len(sets), pdim)
        scales = np.array([lay.scales for lay in layouts]).reshape(len(sets), len(kernel.groups))
        packed = Packed(
            buf,
            blocks_buf,
            [lay.order for lay in layouts],
            blocks,
            stride,
            offsets,
            counts,
            origins,
            radii,
            scales,
            kernel.unit,
            vw,
            norms,
        )
        if keep:
            with self._packs_lock:
                self._packs[key] = (layouts, packed)
                while len(self._packs) > PACKS_KEPT:
                    self._packs.pop(next(iter(self._packs)))
        return packed

    def pair_sums(
        self,
        kernel: PairKernel,
        packed: Packed,
        pairs: np.ndarray,
        with_grad: bool | np.ndarray = False,
        budgets: np.ndarray | None = None,
        kept_budgets: np.ndarray | None = None,
    ) -> Sums:
        """E(S_a, S_b) = sum_ij k(p_i, q_j) pair(a_i, b_j) for every row (a, b) of ``pairs``
        (k, 2), indices into the packed sets, in one launch, with a bound on its rounding.
        ``with_grad``: bool, or (k,) bools, the pairs whose gradients are wanted (the others
        run in the same launch without theirs, and give the same bits as without any). An
        exact sum of a set against itself of at least HALF_MIN_BLOCKS blocks runs over half
        its block pairs (``half_units``), its value the same bits with or without gradient.

        ``budgets`` (k,) (gaussian kernels only): for each pair, how much of the sum
        may be left out; block pairs far enough apart are then skipped (plans.truncated_units)
        and the bound includes what they could hold. None: every pair is summed (the default).
        ``kept_budgets`` (k,) (with ``budgets``, not for a self-term without gradient): the
        budgets of an earlier truncated call on these pairs (<= 0: none), whose block pairs
        are left out: its sums plus these are the sums under ``budgets`` (and the bound is
        these bounds less what the earlier call skipped).

        Returns
        -------
        values : (k,) float64
        bounds : (k,) float64, |value - exact| <= bound (for the elements as given)
        grads : with ``with_grad``, for each pair the (n_a, fields) float64 gradient of its
            value with respect to the fields (points, then attributes) of S_a's elements
            (None for a pair whose gradient is not wanted)
        grad_bounds : with ``with_grad``, for each pair (n_a, 1 + len(kernel.parts)) bounds on
            the norms of what the skipped pairs add to each element's gradient: its point
            part, then each attribute part (zero where nothing was skipped; None as grads)
        skipped : (k,) float64, the part of ``bounds`` that bounds what was skipped
        """
        pairs = np.asarray(pairs, np.int64).reshape(-1, 2)
        graded = np.asarray(with_grad, bool)
        if graded.ndim == 0:  # (cheaper than np.broadcast_to on this hot path)
            graded = np.full(len(pairs), bool(graded))
        elif graded.shape != (len(pairs),):
            raise ValueError(f"with_grad: one bool or one per pair ({len(pairs)}), got {graded.shape}")
        with_grad = bool(graded.any()) or (np.ndim(with_grad) == 0 and bool(with_grad))
        if len(pairs) == 0:
            return Sums(np.zeros(0), np.zeros(0), [] if with_grad else None, [] if with_grad else None, np.zeros(0))
        # an exact launch's work list depends on the pairs alone: kept with the pack, for a
        # distance asked again (a warm server) to go straight to the kernel
        # (on a small pack only, as the device keeps those: a large one's output buffer alone
        # can hold tens of MB, and its sums take long enough that laying them out is nothing)
        kept = budgets is None and len(pairs) <= LAUNCH_PAIRS_KEPT and packed.stride <= PACKS_KEPT_MAX
        key = (kernel, with_grad, self.units_wanted, pairs.tobytes(), graded.tobytes()) if kept else None
        launch = packed.launches.get(key) if kept else None
        if launch is None:
            # the graded pairs first: their units' gradient rows are then the output's first
            # rows and the only ones copied back (a pair's sums do not depend on its place)
            perm = np.argsort(~graded, kind="stable") if with_grad and not graded.all() else None

            def ordered(x: Any) -> Any:  # per-pair arguments in the launch's order
                return x if perm is None or x is None else np.asarray(x)[perm]

            launch = self._launch(
                kernel,
                packed,
                ordered(pairs),
                ordered(graded),
                with_grad,
                ordered(budgets),
                ordered(kept_budgets),
                perm,
            )
            if kept:
                with self._packs_lock:
                    packed.launches[key] = launch
                    while len(packed.launches) > LAUNCHES_KEPT:
                        packed.launches.pop(next(iter(packed.launches)))
        pairs = launch.pairs
        units, weights, owner = launch.units, launch.weights, launch.owner
        factor, far = launch.factor, launch.far
        skipped = factor * launch.skipped  # what the bound holds for the pairs left out
        raw, raw_b, unit_grads, out_h = self._run(kernel, packed, launch, with_grad)
        # a symmetric sum's units stand for their mirror images too (weight 2), the rest of a
        # graded self-term's for nothing (0)
        raw, raw_b = raw * weights, raw_b * weights
        with np.errstate(over="ignore", invalid="ignore"):
            values = np.bincount(owner, weights=raw, minlength=len(pairs)) * factor
            weighted = np.bincount(owner, weights=raw_b, minlength=len(pairs)) * factor
        bounds = launch.relative * weighted + launch.tiny + skipped
        if not (np.isfinite(values).all() and np.isfinite(bounds).all()):
            raise OutOfRange(
                "the sums of these shapes are beyond float64's range (their areas or lengths are "
                "too large to multiply): rescale the shapes"
            )
        if not with_grad or unit_grads is None:
            launch.host = out_h  # back to the launch: nothing here refers to it any more
            return Sums(values, bounds, None, None, skipped)
        grads: list[np.ndarray | None] = []
        grad_bounds: list[np.ndarray | None] = []
        for k, walk in enumerate(launch.readback):
            if walk is None:
                grads.append(None)
                grad_bounds.append(None)
                continue
            sa, start, n_units, n_blocks = walk
            grad_bounds.append(_skipped_gradients(kernel, packed, sa, factor[k], None if far is None else far[k]))
            if n_units == 0:  # an empty set (a closed surface's boundary term)
                grads.append(np.zeros((packed.counts[sa], kernel.fields)))
                continue
            if launch.exact:  # every block has the same number of units, one per target range
                per_block = unit_grads[start : start + n_units].reshape(n_blocks, -1, kernel.fields, kernel.vw)
                g = per_block[:, 0]
                if per_block.shape[1] > 1:  # added in numpy's own order of .sum(axis=1)
                    g = g.copy()
                    for j in range(1, per_block.shape[1]):
                        g += per_block[:, j]
            else:  # at most one unit a block: those that keep anything
                g = np.zeros((n_blocks, kernel.fields, kernel.vw))
                np.add.at(
                    g,
                    units[start : start + n_units, 0] - packed.offsets[sa] // packed.vw,
                    unit_grads[start : start + n_units],
                )
            g = g.reshape(-1).take(packed.gradient_gather(sa, kernel.fields))  # (n, fields), the set's order
            g *= launch.grad_scales[k]
            if not np.isfinite(g).all():
                raise OutOfRange("the gradient of these shapes is beyond float64's range: rescale the shapes")
            grads.append(g)
        launch.host = out_h
        if launch.perm is not None and launch.back is not None:  # back to the caller's order
            back = launch.back
            values, bounds, skipped = values[back], bounds[back], skipped[back]
            grads, grad_bounds = [grads[i] for i in back], [grad_bounds[i] for i in back]
        return Sums(values, bounds, grads, grad_bounds, skipped)

    def _launch(
        self,
        kernel: PairKernel,
        packed: Packed,
        pairs: np.ndarray,
        graded: np.ndarray,
        with_grad: bool,
        budgets: np.ndarray | None = None,
        kept_budgets: np.ndarray | None = None,
        perm: np.ndarray | None = None,
    ) -> Launch:
        """The work list and constants of ``pair_sums``'s launch (see there), for ``pairs`` and
        the per-pair arguments in the launch's order, the caller's ``perm``."""
        spec, pdim = kernel.spec, kernel.spec.pdim
        a, b = pairs[:, 0], pairs[:, 1]
        eps = EPS[spec.double]
        shifts = np.zeros((len(pairs), 4))
        shift = (packed.origins[a] - packed.origins[b]) / packed.unit
        limit = MAX_SHIFT[spec.double]
        shifts[:, :pdim] = np.clip(shift, -limit, limit)  # farther apart: k = 0 either way
        factor = np.prod(packed.scales[a] * packed.scales[b], axis=1)  # exact: powers of two
        skipped, far = np.zeros(len(pairs)), None
        if budgets is None:
            units, weights, ranges, owner, per_pair, order = self.exact_plans.get(
                packed, pairs, graded, with_grad, self.units_wanted
            )
        else:
            if spec.point_kernel != "gaussian":
                raise ValueError("only gaussian kernels' sums can be truncated with a bound")
            cut = np.asarray(budgets, float) / factor
            kept = None if kept_budgets is None else np.asarray(kept_budgets, float) / factor
            units, weights, ranges, skipped, far = self._truncated_plan(
                kernel, packed, pairs, shifts, cut, graded, kept
            )
            owner, per_pair, order = launchable(units, weights, ranges, graded, with_grad)
        # the float64 steps before the cast (centring, block frames, the shift between
        # blocks), in units of the precision's roundoff on a coordinate of size 1
        centring = (np.abs(packed.origins[a]).max(axis=1) + np.abs(packed.origins[b]).max(axis=1)) / packed.unit
        reach = centring + packed.radii[a] + packed.radii[b] + np.abs(shifts[:, :pdim]).max(axis=1)
        shifts[:, 3] = 2 * reach * (EPS[True] / eps)
        # the bound's constants in units of roundoff (docs/metrics.md; the kernel adds what
        # depends on the blocks): exp, the product, the pairing, a block's partial sum, the
        # multiscale sum on every term; the rounding of the argument x, relative to x. A
        # block's partial sum: 4 interleaved sums of vw / 4 terms, added pairwise
        partial = packed.vw // 4 + 1
        c_rest = kernel.exp_rounding + 1 + kernel.pairing_rounding() + partial + (len(spec.lengthscales) - 1)
        c_arg = pdim + 2 + 4 + kernel.exp_argument  # the arithmetic; the points at their distance; exp's
        bc = (float(c_rest), float(c_arg), math.sqrt(float(kernel.coefs.max())), 0.0)
        # the float64 sums after the kernel's: a flush per target block, the lanes, the units
        # that add to the value (those of weight 0 add exact zeros); relative to
        # sum |terms| <= weighted / c_rest
        chunks = packed.blocks_of(b) + 4 + np.bincount(owner, weights=weights != 0, minlength=len(pairs))
        relative = 1.01 * (eps + EPS[True] * chunks / c_rest)
        # products flushed to zero below float32's smallest normal number, and far pairs' k held
        # at the smallest normal number by the polynomial exp (0 in double: pairsum.h), each
        # off by less than it times m_i m_j (normalised m_i m_j <= 36)
        tiny = SMALLEST_NORMAL if not spec.double else 2.0**-1022
        tiny = factor * (packed.counts[a] * packed.counts[b] * len(spec.lengthscales) * 64.0 * tiny)
        # the gradients' normalisation undone (powers of two: one exact product per number)
        grad_scales = np.repeat(factor[:, None], kernel.fields, axis=1)
        grad_scales[:, :pdim] /= packed.unit
        for gi, sl in enumerate(kernel.groups):
            grad_scales[:, pdim + sl.start : pdim + sl.stop] /= packed.scales[a, gi][:, None]
        first = np.concatenate([[0], np.cumsum(per_pair)[:-1]]).tolist()
        readback = [
            (sa, first[k], int(per_pair[k]), packed.blocks_of(sa)) if graded[k] else None
            for k, sa in enumerate(pairs[:, 0].tolist())
        ]
        return Launch(
            pairs,
            graded,
            budgets is None,
            units,
            weights,
            ranges,
            owner,
            per_pair,
            shifts,
            bc,
            factor,
            skipped,
            far,
            relative,
            tiny,
            grad_scales,
            order,
            readback,
            perm,
            None if perm is None else np.argsort(perm),
        )

    def _truncated_plan(
        self,
        kernel: PairKernel,
        packed: Packed,
        pairs: np.ndarray,
        shifts: np.ndarray,
        budgets: np.ndarray,
        graded: bool | np.ndarray,
        kept: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[np.ndarray | None] | None]:
        """Units of every pair (pair by pair, rows grouped by pair) and their skipped bounds,
        in the packed sets' normalised units. A pair whose sets lie too close for anything to
        be skipped, or that would keep most of its pairs, is laid out as an exact one (the
        small units of a truncated plan cost more than the pairs they save). A set against
        itself without a gradient sums half its block pairs (their sum is symmetric).
        A pair with a ``kept`` budget (> 0, an earlier plan's) always gets the units of what
        its budget adds to that plan.
        Returns (units, their weights, ranges, skipped (k,), far: per pair the (2, blocks of
        S_a) sums of what each source block skipped, for the ``graded`` pairs (bool or (k,)),
        else None)."""
        units, weights, ranges, skipped, n_ranges = [], [], [], np.zeros(len(pairs)), 0
        pdim, c_min, n_s = kernel.spec.pdim, float(kernel.coefs.min()), len(kernel.spec.lengthscales)
        c_max = float(kernel.coefs.max())
        graded = np.broadcast_to(np.asarray(graded, bool), len(pairs))
        far = [np.zeros((2, packed.blocks_of(sa))) if g else None for sa, g in zip(pairs[:, 0], graded)]
        for k, (sa, sb) in enumerate(pairs):
            with_grad = bool(graded[k])
            symmetric = bool(sa == sb and not with_grad)  # summed over half its block pairs
            first_a, nb_a = packed.offsets[sa] // packed.vw, packed.blocks_of(sa)
            first_b, nb_b = packed.offsets[sb] // packed.vw, packed.blocks_of(sb)
            every = (
                n_s
                * packed.block_table[4, first_a : first_a + nb_a].sum()
                * packed.block_table[4, first_b : first_b + nb_b].sum()
            )
            reach = float(np.linalg.norm(shifts[k, :pdim])) + math.sqrt(pdim) * (packed.radii[sa] + packed.radii[sb])
            # some block pair can be skipped only if the farthest points are far enough apart
            u, kept_k = None, 0.0 if kept is None else float(kept[k])
            if kept_k > 0 or (0 < budgets[k] and every <= budgets[k] * math.exp(min(c_min * reach * reach, 700.0))):
                shift = np.pad(shifts[k, :pdim], (0, 3 - pdim))
                u, w, rg, skipped[k], skipped_by_block = truncated_units(
                    packed.block_table,
                    first_a,
                    nb_a,
                    first_b,
                    nb_b,
                    shift,
                    packed.vw,
                    c_min,
                    n_s,
                    float(budgets[k]),
                    k,
                    symmetric,
                    c_max if with_grad else None,
                    kept_k,
                )
                # the work kept, against the exact layout's (a symmetric sum's: half)
                share = (rg[:, 1] - rg[:, 0]).astype(np.int64).sum() / max(nb_b * packed.vw, 1) / max(nb_a, 1)
                if share > 0.6 * (0.5 if symmetric else 1.0) and kept_k <= 0:
                    u, skipped[k] = None, 0.0
                elif with_grad:
                    far[k] = skipped_by_block
            if u is None:
                u, w = exact_units(
                    packed, pairs[k : k + 1], halves(packed, pairs[k : k + 1]), self.units_wanted, graded[k : k + 1]
                )
                u[:, 3] = k
                u, rg = one_range_units(u)
            u[:, 1:3] += n_ranges
            n_ranges += len(rg)
            units.append(u)
            weights.append(w)
            ranges.append(rg)
        return np.concatenate(units), np.concatenate(weights), np.concatenate(ranges), skipped, far

    def _run(
        self, kernel: PairKernel, packed: Packed, launch: Launch, with_grad: bool
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
        """One launch over ``launch``'s work list (units (n, 4) and the target ranges (r, 2)
        they index); (values (n,), magnitudes (n,), grads (n, fields, vw) or None: rows of
        units without a gradient, ~pair, are not written; the host array they are views of).
        Units of very unequal sizes run in ``launch.order``, their results in the units' order.
        The work list, shifts and output buffer are made on the device once a launch (kept
        with it), and the host array is the launch's when it is free (``Launch.host``)."""
        cl = self._cl
        n = len(launch.units)
        if n == 0:  # only empty sets (a closed surface's boundary term)
            return np.zeros(0), np.zeros(0), (np.zeros((0, kernel.fields, kernel.vw)) if with_grad else None), None
        n_launch = -(-n // self.local_size) * self.local_size
        # gradient rows for the graded pairs' units, the first ones (``Launch.perm``)
        graded_rows = int(launch.per_pair[launch.graded].sum()) if with_grad else 0
        grad_size = graded_rows * kernel.fields * kernel.vw
        mf = cl.mem_flags
        with self.lock:
            # value, bound per unit, then gradients: the launch's array, taken by one call at a
            # time (a fresh one of some 100 kB costs its page faults on every call)
            out_h, launch.host = launch.host, None
            if out_h is None:
                out_h = np.empty(2 * n_launch + grad_size, np.float64)
            knl, coef_b = self._launchable(kernel, with_grad)
            if launch.buffers is None:
                # units (trailing no-op units: begin = end = 0), the output row of each (its
                # place among the units), then the ranges: one buffer
                work = np.zeros(5 * n_launch + 2 * len(launch.ranges), np.int32)
                rows = np.arange(n_launch, dtype=np.int32)
                if launch.order is not None:
                    rows[:n] = launch.order
                work[: 4 * n] = launch.units[rows[:n]].reshape(-1)
                if with_grad:  # the trailing no-op units sum no gradient (they have no row for one)
                    work[4 * n + 3 : 4 * n_launch : 4] = ~0
                # a graded unit of weight 0 adds nothing to the value: its row as ~row, for
                # the kernel to sum its gradient without the bound (pairsum.cl)
                units_of = rows[:n].copy()
                rows[:n] = np.where(launch.weights[units_of] == 0, ~units_of, units_of)
                work[4 * n_launch : 5 * n_launch] = rows
                work[5 * n_launch :] = np.asarray(launch.ranges, np.int32).reshape(-1)
                ro = mf.READ_ONLY | mf.COPY_HOST_PTR
                launch.buffers = (
                    cl.Buffer(self.context, ro, hostbuf=work),
                    cl.Buffer(self.context, ro, hostbuf=np.ascontiguousarray(launch.shifts)),
                    cl.Buffer(self.context, mf.WRITE_ONLY, out_h.nbytes),
                )
            work_b, shifts_b, out_b = launch.buffers
            # a built kernel keeps its arguments (one program serves every kernel of the same
            # defines): set again only when another launch used it since, or its coefficients
            # were uploaded again (pyopencl's invoker sets them all every call)
            last = self._arguments.get(knl.int_ptr)
            if last is None or last[0]() is not launch or last[1] is not coef_b:
                knl.set_args(
                    np.int32(packed.stride),
                    packed.buffer,
                    packed.blocks,
                    work_b,
                    shifts_b,
                    coef_b,
                    kernel.dtype(kernel.spec.param),
                    np.array(launch.bc, cl.cltypes.double4),
                    out_b,
                )
                # weakly: a launch that is gone frees its buffers, and the next one sets its own
                self._arguments[knl.int_ptr] = (weakref.ref(launch), coef_b)
            cl.enqueue_nd_range_kernel(self.queue, knl, (n_launch,), (self.local_size,))
            self.launches += 1
            # one blocking copy: it waits for the kernel without the GIL (queue.finish() and
            # PoCL's non-blocking copies keep it)
            cl.enqueue_copy(self.queue, out_h, out_b)
        sums = out_h[: 2 * n_launch].reshape(n_launch, 2)[:n]
        grads = out_h[2 * n_launch :].reshape(graded_rows, kernel.fields, kernel.vw) if with_grad else None
        return sums[:, 0], sums[:, 1], grads, out_h


def _skipped_gradients(kernel: PairKernel, packed: Packed, k: int, factor: float, far: np.ndarray | None) -> np.ndarray:
    """(n_k, 1 + parts) bounds on what skipped pairs add to the gradient of set k's elements
    (in its own order and units), from ``far`` (2, blocks of k), what each block skipped
    (plans.truncated_units; None: nothing): |point part| <= m_i sum_j m_j |grad k_ij| and
    |attribute part| <= c_i sum_j m_j k_ij, as the gradient's own normalisation is undone."""
    n = packed.counts[k]
    out = np.zeros((n, 1 + len(kernel.parts)))
    if far is None or n == 0:
        return out
    cols = slice(packed.offsets[k], packed.offsets[k] + n)
    per_element = np.repeat(far, packed.vw, axis=1)[:, :n]
    out[:, 0] = packed.norms[0, cols] * per_element[1] * (factor / packed.unit)
    for p, (_, group) in enumerate(kernel.parts):
        scale = 1.0 if group is None else packed.scales[k, group]
        out[:, 1 + p] = packed.norms[1 + p, cols] * per_element[0] * (factor / scale)
    out[packed.orders[k]] = out.copy()  # back to the set's own order
    return out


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

"""Work lists for the pair-sum kernel: which source block meets which target columns.

A unit is (block, begin, end, pair): one source block of a pair summed against a range of
target columns. ``exact_units`` and ``half_units`` cover every block pair (a self-pair's
half once, by symmetry); ``truncated_units`` leaves out block pairs far enough apart that
their terms are below a budget (the skipped mass is bounded by ``slopes``); ``launch_order``
orders units for the device. Every list is laid out from its own pair's sizes, so a sum's
bits never depend on what it is launched with.
"""

from __future__ import annotations

import math
import threading
from typing import Any, Protocol

import numpy as np

CELL_BLOCKS = 8  # target blocks per cell of the truncated work lists
KEPT_MARGIN = 1e-9  # relative: far beyond two BLAS products' rounding apart, of x = c d^2 near a threshold
GROUP_CELLS = 8  # cells of a target group, source blocks of a source group: CELL_BLOCKS times this


def one_range_units(units: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Units (u, 4) (block, begin, end, pair) as the kernel takes them: (units whose
    columns 1, 2 index ``ranges``, ranges (u, 2) int32 of target columns)."""
    ranges = np.ascontiguousarray(units[:, 1:3], np.int32)
    out = units.astype(np.int32, copy=True)
    out[:, 1] = np.arange(len(units))
    out[:, 2] = out[:, 1] + 1
    return out, ranges


def _boxes(table: np.ndarray, starts: np.ndarray, first: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bounding boxes of consecutive runs of blocks first + starts[c] .. (c + 1): centres
    (m, 3), radii (m,), sums of magnitudes (m,)."""
    t = table[:, first : first + n]
    lo = np.minimum.reduceat(t[:3] - t[3], starts, axis=1).T
    hi = np.maximum.reduceat(t[:3] + t[3], starts, axis=1).T
    return 0.5 * (lo + hi), 0.5 * np.sqrt(((hi - lo) ** 2).sum(axis=1)), np.add.reduceat(t[4], starts)


def _gap(ca: np.ndarray, ra: np.ndarray, cb: np.ndarray, rb: np.ndarray, c_min: float) -> np.ndarray:
    """c_min (max(d - r_a - r_b, 0))^2 for every pair of balls: (m_a, m_b)."""
    # |a - b|^2 expanded (a BLAS product), less its rounding: the distance is never overstated
    na, nb = (ca * ca).sum(axis=1), (cb * cb).sum(axis=1)
    d2 = na[:, None] + nb[None, :] - 2.0 * (ca @ cb.T) - 1e-12 * (na[:, None] + nb[None, :])
    d = np.sqrt(np.maximum(d2, 0.0))
    d -= ra[:, None]
    d -= rb[None, :]
    np.maximum(d, 0.0, out=d)
    d *= d
    d *= c_min
    return np.asarray(d)


def _runs(near: np.ndarray, cidx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Runs of near cells along each row of ``near`` (rows, m), the columns being the cells
    ``cidx`` (m,) ascending; a run breaks where the next cell is not adjacent. Returns
    (row, first column, last column) of every run, row-major."""
    joined = np.zeros(len(cidx), bool)
    joined[1:] = cidx[1:] == cidx[:-1] + 1
    starts = near.copy()
    starts[:, 1:] &= ~(near[:, :-1] & joined[None, 1:])
    ends = near.copy()
    ends[:, :-1] &= ~(near[:, 1:] & joined[None, 1:])
    rows, first = np.nonzero(starts)
    _, last = np.nonzero(ends)
    return rows, first, last


def _units(blocks: np.ndarray, counts: np.ndarray, first_range: int, pair: int) -> np.ndarray:
    """Units (k, 4) of source ``blocks`` (k,) taking ``counts`` (k,) consecutive ranges each,
    from range ``first_range`` on."""
    u = np.empty((len(blocks), 4), np.int64)
    ends = first_range + np.cumsum(counts)
    u[:, 0], u[:, 1], u[:, 2], u[:, 3] = blocks, ends - counts, ends, pair
    return u


def slopes(far_terms: np.ndarray, x: np.ndarray, c_min: float, c_max: float, L: float) -> np.ndarray:
    """From ``far_terms`` = n_s e^(-x) at x = c_min d^2 where x >= L (skipped; 0 elsewhere):
    n_s times the sup over d' >= d of 2 c_max d' e^(-c_min d'^2), what |grad_p k| can be at
    distance d or more for k a sum of gaussians of coefficients <= c_max."""
    # 2 c d e^(-c d^2) rises up to d^2 = 1 / (2 c), x = 1/2, then falls
    if L >= 0.5:  # the usual case: skipped pairs lie far out, where it falls
        return np.asarray(far_terms * ((2.0 * c_max / math.sqrt(c_min)) * np.sqrt(x)))
    X = np.maximum(x, 0.5)
    return np.asarray(far_terms * ((2.0 * c_max / math.sqrt(c_min)) * np.sqrt(X) * np.exp(x - X)))


def truncated_units(
    table: np.ndarray,
    first_a: int,
    nb_a: int,
    first_b: int,
    nb_b: int,
    shift: np.ndarray,
    vw: int,
    c_min: float,
    n_scales: int,
    budget: float,
    pair: int,
    symmetric: bool = False,
    c_max: float | None = None,
    kept_budget: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, np.ndarray | None]:
    """Work list for one pair of packed sets whose far block pairs may be skipped.

    ``table`` (5, n) is the packed sets' block table (centres, radii, sums of magnitudes),
    set a's blocks are first_a .. first_a + nb_a - 1 (likewise b's), ``shift`` (3,) moves a's
    frame into b's. Target blocks are grouped into cells of CELL_BLOCKS consecutive blocks
    (neighbours along the Morton curve). Block pair terms n_scales e^(-c_min d^2) m_i m_j
    (k <= n_scales e^(-c_min r^2) for any mixture of gaussians, c_min the least coefficient,
    d the least distance of two boxes) are skipped when at most the budget spread over every
    pair, e^-L = budget / (n_scales sum_i m_i sum_j m_j). The test runs on two levels: groups
    of GROUP_CELLS cells against groups of as many cells' worth of source blocks first, and
    source block against cell only inside groups that are near.

    ``symmetric``: a set against itself (shift 0), whose sum is symmetric: a block keeps its
    own cell (weight 1) and the cells after it (weight 2), not those before.

    ``c_max`` (the largest coefficient; a gradient is wanted, not with ``symmetric``): also
    what each source block skipped, for the gradient's bound.

    ``kept_budget`` (> budget; not with ``symmetric``): the budget of an earlier plan of this
    pair, whose block pairs are left out: the units sum what this budget adds to that plan.
    The two plans' distances come from different products, which may round apart: a block
    pair within a hair (KEPT_MARGIN) of the earlier threshold, of which it is not known
    whether the earlier plan summed it, is not summed and counted as skipped.

    Returns (units (u, 4) int32: block, first range, end range, pair; weights (u,) of the
    units' sums; ranges (r, 2) int32 of target columns; skipped: a bound on
    sum_ij m_i m_j k_ij over the skipped pairs, <= budget; with ``c_max``, far (2, nb_a):
    per source block, sum_j m_j bounds of k_ij (row 0) and of |grad_p k_ij| (row 1) over
    the targets it skipped, else None).
    """
    far: np.ndarray | None = np.zeros((2, nb_a)) if c_max is not None else None
    empty: tuple[np.ndarray, np.ndarray, np.ndarray] = (
        np.zeros((0, 4), np.int32),
        np.zeros(0),
        np.zeros((0, 2), np.int32),
    )
    if nb_a == 0 or nb_b == 0:
        return (*empty, 0.0, far)
    cells = np.arange(0, nb_b, CELL_BLOCKS)  # cell c: blocks cells[c] .. cells[c] + CELL_BLOCKS - 1 of b
    cc, rc, mc = _boxes(table, cells, first_b, nb_b)
    ca = table[:3, first_a : first_a + nb_a].T + shift
    ra, ma = table[3, first_a : first_a + nb_a], table[4, first_a : first_a + nb_a]
    every = n_scales * ma.sum() * mc.sum()
    if every <= 0:
        return (*empty, 0.0, far)
    L = math.inf if budget <= 0 else (math.log(every / budget) if budget < every else 0.0)
    # the earlier plan's threshold, by the same expression as it (-1: none; 0 kept nothing)
    L_kept = math.log(every / kept_budget) if 0 < kept_budget < every else -1.0
    hair = KEPT_MARGIN * (1.0 + L_kept)
    least = min(L, L_kept - hair) if L_kept >= 0 else L  # the least x of a pair skipped here
    g = CELL_BLOCKS * GROUP_CELLS  # source blocks of a source group
    ga_c, ga_r, ga_m = _boxes(table, np.arange(0, nb_a, g), first_a, nb_a)
    ga_c = ga_c + shift
    gb = np.arange(0, len(cells), GROUP_CELLS)
    gb_c, gb_r, gb_m = _boxes(np.vstack([np.vstack([cc.T, rc]), mc]), gb, 0, len(cells))
    x = _gap(ga_c, ga_r, gb_c, gb_r, c_min)
    near_groups = x < L
    kept_groups, maybe_groups = x < L_kept - hair, x < L_kept + hair  # surely, perhaps summed before
    # a symmetric sum: groups after the row's twice (for their mirror images), before it never
    mirror = np.triu(np.full(x.shape, 2.0), 1) + np.eye(*x.shape) if symmetric else 1.0
    far_groups = mirror * n_scales * np.exp(-x) * ~near_groups
    skipped = float(ga_m @ (far_groups @ gb_m))
    if far is not None and c_max is not None:  # every block of a source group skips what its group skips
        far[0] = np.repeat(far_groups @ gb_m, g)[:nb_a]
        far[1] = np.repeat(slopes(far_groups, x, c_min, c_max, least) @ gb_m, g)[:nb_a]
    units: list[np.ndarray] = []
    weights: list[np.ndarray] = []
    ranges: list[np.ndarray] = []
    n_ranges = 0

    def columns(
        c_first: np.ndarray, c_last: np.ndarray
    ) -> np.ndarray:  # target columns (k, 2) of the cells c_first .. c_last
        end = np.minimum(first_b + cells[c_last] + CELL_BLOCKS, first_b + nb_b)
        return np.stack([(first_b + cells[c_first]) * vw, end * vw], axis=1)

    def group(
        i: int,
    ) -> tuple[
        np.ndarray, np.ndarray, np.ndarray, float
    ]:  # the units of source group i, their ranges numbered from 0, and what it skips
        js = np.nonzero(near_groups[i, i:] if symmetric else near_groups[i])[0] + (i if symmetric else 0)
        cidx = (js[:, None] * GROUP_CELLS + np.arange(GROUP_CELLS)).ravel()
        cidx = cidx[cidx < len(cells)]  # ascending: the cells of near groups, in order
        rows = np.arange(i * g, min((i + 1) * g, nb_a))
        xb = _gap(ca[rows], ra[rows], cc[cidx], rc[cidx], c_min)
        near = xb < L
        left = ~near  # skipped
        if L_kept >= 0:  # leave out what the earlier plan summed, and skip what it may have
            before = (xb < L_kept - hair) & kept_groups[i, cidx // GROUP_CELLS][None, :]
            unsure = ~before & (xb < L_kept + hair) & maybe_groups[i, cidx // GROUP_CELLS][None, :]
            near &= ~before & ~unsure
            left |= unsure
        far_terms = n_scales * np.exp(-xb) * left
        if symmetric:
            own = rows // CELL_BLOCKS  # the row's own cell: always near (its ball holds the block)
            after = cidx[None, :] > own[:, None]
            far_terms *= 2.0 * after
            near &= after
        per_block = far_terms @ mc[cidx]
        skip = float(ma[rows] @ per_block)
        if far is not None and c_max is not None:
            far[0, rows] += per_block
            far[1, rows] += slopes(far_terms, xb, c_min, c_max, least) @ mc[cidx]
        r, first, last = _runs(near, cidx)
        rg, per_row = columns(cidx[first], cidx[last]), np.bincount(r, minlength=len(rows))
        kept = np.nonzero(per_row)[0]
        if symmetric:  # each row's own cell first, as a unit of its own
            rg = np.concatenate([columns(own, own), rg])
            u = np.concatenate(
                [
                    _units(first_a + rows, np.ones(len(rows), np.int64), 0, pair),
                    _units(first_a + rows[kept], per_row[kept], len(rows), pair),
                ]
            )
            w = np.concatenate([np.ones(len(rows)), np.full(len(kept), 2.0)])
        else:
            u, w = _units(first_a + rows[kept], per_row[kept], 0, pair), np.ones(len(kept))
        return u, w, rg, skip

    for u, w, rg, skip in map(group, np.nonzero(near_groups.any(axis=1))[0].tolist()):
        u[:, 1:3] += n_ranges
        units.append(u)
        weights.append(w)
        ranges.append(rg)
        n_ranges += len(rg)
        skipped += skip
    if not units:
        return (*empty, skipped, far)
    return (
        np.concatenate(units).astype(np.int32),
        np.concatenate(weights),
        np.concatenate(ranges).astype(np.int32),
        skipped,
        far,
    )


# ------------------------------------------------------------ exact work lists

MIN_TARGETS = 256  # a unit's target range is never split below this


class PackedSets(Protocol):
    """What planning reads of packed element sets (``packing.Packed``): the vector width,
    each set's offset and count of columns, its blocks."""

    vw: int
    offsets: np.ndarray
    counts: np.ndarray

    def blocks_of(self, sets: Any) -> Any: ...


def launch_order(units: np.ndarray, ranges: np.ndarray, with_grad: bool) -> np.ndarray:
    """(n,) the order in which to launch ``units`` (n, 4): lightest first (by the targets a
    unit sums, those with a gradient counted 1.6 times; ties in their own order). PoCL's
    threads take the work-groups in chunks of half of what is left, then smaller: a launch
    whose heavy units come first keeps one core busy alone at its end, and light first keeps
    like units together (a pair's, graded or not: the same branch of the kernel unit after
    unit), measured faster than heavy and light in turn on small pairs (docs/performance.md).
    The results go back to the units' own order, so every pair's float64 sums keep their
    bits."""
    cum = np.concatenate([[0], np.cumsum(ranges[:, 1].astype(np.int64) - ranges[:, 0])])
    cost = (cum[units[:, 2]] - cum[units[:, 1]]).astype(float)
    if with_grad:
        cost[units[:, 3] >= 0] *= 1.6
    return np.argsort(cost, kind="stable")


def launchable(
    units: np.ndarray, weights: np.ndarray, ranges: np.ndarray, graded: np.ndarray, with_grad: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """A work list (units (u, 4) as ``one_range_units`` gives them, their weights and ranges)
    made ready for the kernel, for pairs of which ``graded`` (k,) want a gradient: (owner
    (u,) int64 the pair of each unit, units per pair (k,), the launch order or None). In
    place, the units of pairs without a gradient get ~pair (pairsum.cl)."""
    owner = units[:, 3].astype(np.int64)
    per_pair = np.bincount(owner, minlength=len(graded))
    if with_grad:
        units[~graded[owner], 3] = ~units[~graded[owner], 3]
    # a half sum's units range from a block to a whole set: launched lightest first
    order = launch_order(units, ranges, with_grad) if bool((weights != 1).any()) else None
    return owner, per_pair, order


HALF_MIN_BLOCKS = 16  # a set of fewer blocks is summed against itself over all its block pairs


def halves(packed: PackedSets, pairs: np.ndarray) -> np.ndarray:
    """(k,) which of ``pairs`` (k, 2) take their values from half their block pairs
    (``half_units``): a set against itself of at least HALF_MIN_BLOCKS blocks (below, the
    small units of its diagonal cost more than the pairs they save); a function of the set
    alone, so that a self-term is the same bits whatever else is asked of it."""
    return np.asarray((pairs[:, 0] == pairs[:, 1]) & (packed.blocks_of(pairs[:, 0]) >= HALF_MIN_BLOCKS))


def exact_units(
    packed: PackedSets, pairs: np.ndarray, half: np.ndarray, wanted: int, graded: bool | np.ndarray = False
) -> tuple[np.ndarray, np.ndarray]:
    """Work list of exact sums for ``pairs`` (k, 2), pair by pair: (units (N, 4), weights (N,)).
    A pair flagged in ``half`` (k,) (a set against itself) takes its value from each block
    pair once: every block against itself (weight 1) and against the blocks after it
    (weight 2, for their mirror images: the pair sum is symmetric); ``graded`` (bool or
    (k,)) such a pair's units also hold each block against the blocks before it (weight 0),
    for its gradient, which needs them all (``half_units``). The others sum all their block
    pairs (``plan_units``). Each pair's units depend on its own sizes only."""
    if not half.any():
        every, _, _ = plan_units(packed, pairs, wanted)
        return every, np.ones(len(every))
    each_graded = np.broadcast_to(np.asarray(graded, bool), len(pairs))
    units: list[np.ndarray] = []
    weights: list[np.ndarray] = []
    for k in range(len(pairs)):
        if half[k]:
            u, w = half_units(packed, int(pairs[k, 0]), wanted, whole=bool(each_graded[k]))
        else:
            u, _, _ = plan_units(packed, pairs[k : k + 1], wanted)
            w = np.ones(len(u))
        u[:, 3] = k
        units.append(u)
        weights.append(w)
    return np.concatenate(units), np.concatenate(weights)


def half_units(packed: PackedSets, s: int, wanted: int, whole: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Units (block, begin, end, 0) and weights of set ``s`` against itself over half its block
    pairs: block i against itself (weight 1), then against the columns of blocks i + 1 ..
    (weight 2) in ranges of about a ``wanted``-th of that triangle, whole target blocks, never
    below MIN_TARGETS (but for a block's last range); with ``whole``, then against the
    columns of blocks 0 .. i - 1 in ranges of the same size, and empty ranges after them,
    for every block to have as many units (weight 0: what the gradient needs besides, and
    the units a block's gradient is the sum of, as for a pair of two sets). Block by block,
    the half's units are the same with or without ``whole``."""
    vw, nb, off = packed.vw, packed.blocks_of(s), int(packed.offsets[s])
    if nb == 0:
        return np.zeros((0, 4), np.int32), np.zeros(0)
    first = off // vw
    rest = (nb - 1 - np.arange(nb)) * vw  # columns after each block
    chunk = max(MIN_TARGETS, -(-int(rest.sum()) // wanted))
    chunk = -(-chunk // vw) * vw
    after = -(-rest // chunk)
    before = -(-(np.arange(nb) * vw) // chunk) if whole else np.zeros(nb, np.int64)
    per_block = 1 + after + before
    if whole:
        per_block[:] = per_block.max()
    block = np.repeat(np.arange(nb), per_block)
    local = np.arange(per_block.sum()) - np.repeat(np.cumsum(per_block) - per_block, per_block)
    upper = local <= after[block]  # the block itself (local 0) and the ranges after it
    begin = np.where(local == 0, block * vw, (block + 1) * vw + (local - 1) * chunk)
    end = np.where(local == 0, (block + 1) * vw, np.minimum(begin + chunk, nb * vw))
    low = (local - 1 - after[block]) * chunk  # the ranges before it
    begin = np.where(upper, begin, low)
    end = np.where(upper, end, np.minimum(low + chunk, block * vw))
    begin = np.minimum(begin, end)  # the empty ranges at a block's end
    units = np.zeros((len(block), 4), np.int32)
    units[:, 0] = first + block
    units[:, 1] = off + begin
    units[:, 2] = off + end
    return units, np.where(local == 0, 1.0, np.where(upper, 2.0, 0.0))


def plan_units(packed: PackedSets, pairs: np.ndarray, wanted: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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
    chunk = -(-chunk // packed.vw) * packed.vw  # whole target blocks
    splits = -(-n_tgt // np.maximum(chunk, 1))
    per_pair = n_blocks * splits
    owner = np.repeat(np.arange(len(pairs)), per_pair)
    local = np.arange(per_pair.sum()) - np.repeat(np.cumsum(per_pair) - per_pair, per_pair)
    sp = splits[owner]
    block = local // sp
    split = local % sp
    begin = packed.offsets[tgt][owner] + split * chunk[owner]
    n_cols = packed.blocks_of(tgt) * packed.vw  # a set's columns, its padding included
    end = np.minimum(begin + chunk[owner], packed.offsets[tgt][owner] + n_cols[owner])
    units = np.zeros((len(owner), 4), np.int32)
    units[:, 0] = packed.offsets[src][owner] // packed.vw + block
    units[:, 1] = begin
    units[:, 2] = end
    units[:, 3] = owner
    return units, owner, per_pair


# an exact launch's work list: units (u, 4) int32, weights (u,), ranges (u, 2) int32, owner
# (u,) int64, units per pair (k,), the launch order (u,) or None
ExactPlan = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]


class ExactPlans:
    """Exact launches' work lists by what they depend on: the packed sets' counts and
    offsets, the pairs, which are graded, the units wanted; not the sets' numbers. An
    optimiser's moving source is packed again at every evaluation with the same counts, and
    its work list is then this cache's: the latest, shared read-only, at most ``kept`` of
    them and ``budget`` bytes in all (a list above an eighth of it is not kept: a large
    matrix tile's, laid out in a fraction of its sums' time)."""

    def __init__(self, kept: int = 64, budget: int = 64 << 20):
        self.kept, self.budget = kept, budget
        self._plans: dict[tuple[Any, ...], ExactPlan] = {}
        self._bytes = 0
        self._lock = threading.Lock()

    def get(self, packed: PackedSets, pairs: np.ndarray, graded: np.ndarray, with_grad: bool, wanted: int) -> ExactPlan:
        """The work list of ``pairs`` (k, 2) over ``packed``, ``graded`` (k,) the pairs whose
        gradients are wanted: the units of pairs without a gradient hold ~pair (pairsum.cl)."""
        counts, offsets = np.asarray(packed.counts), np.asarray(packed.offsets)
        key = (packed.vw, counts.tobytes(), offsets.tobytes(), pairs.tobytes(), graded.tobytes(), with_grad, wanted)
        with self._lock:
            plan = self._plans.pop(key, None)
            if plan is not None:
                self._plans[key] = plan  # the latest last
                return plan
        # a set against itself takes its value from half its block pairs, with a gradient
        # too (which needs them all, the rest weighing 0): the same bits whatever was asked
        units, weights = exact_units(packed, pairs, halves(packed, pairs), wanted, graded)
        units, ranges = one_range_units(units)
        owner, per_pair, order = launchable(units, weights, ranges, graded, with_grad)
        plan = (units, weights, ranges, owner, per_pair, order)
        for a in plan:
            if a is not None:
                a.flags.writeable = False
        size = _nbytes(plan)
        if size > self.budget // 8:
            return plan
        with self._lock:
            if key not in self._plans:
                self._plans[key] = plan
                self._bytes += size
            while self._plans and (len(self._plans) > self.kept or self._bytes > self.budget):
                self._bytes -= _nbytes(self._plans.pop(next(iter(self._plans))))
        return plan


def _nbytes(plan: ExactPlan) -> int:
    return sum(a.nbytes for a in plan if a is not None)

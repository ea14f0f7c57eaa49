"""Distance matrices: planning tiles of shape pairs, computing them on the device, and the
job runner that persists their progress.

A matrix over shapes S_1..S_n (or rows x columns) needs the self-terms <S_i,S_i> and the
cross terms <S_i,S_j> of the pairs: for a square matrix only i < j (it is symmetric with a
zero diagonal). Pairs are grouped into tiles of about ``tile_evaluations`` kernel
evaluations; a tile is one kernel launch over all its pairs (``Device.cross_terms``), with
every shape's elements uploaded once per job.
"""
from __future__ import annotations

import dataclasses
import logging
import queue
import threading
import uuid
from typing import Callable

import numpy as np

from . import engine
from .metrics import MetricSpec, check_matrix_compatible, plan, self_term_key
from .opencl import Device
from .shapes import Shape

log = logging.getLogger(__name__)

DEFAULT_TILE_EVALUATIONS = 200_000_000  # about 0.1-0.3 s of kernel time on two cores


@dataclasses.dataclass(frozen=True)
class MatrixLayout:
    """Which shapes a matrix is over, as indices into one combined list of distinct shapes.

    rows, cols : (r,), (c,) int indices into the combined list, in the order asked for,
    repeats included (two files can hold the same geometry, hence the same id); cols is
    rows for a square matrix (``square`` True).
    """

    rows: np.ndarray
    cols: np.ndarray
    square: bool

    @classmethod
    def build(cls, row_ids: list[str], col_ids: list[str] | None) -> tuple["MatrixLayout", list[str]]:
        """(layout, combined ids): each distinct id once, in order of first appearance,
        the rows' before the columns'."""
        combined: list[str] = []
        where: dict[str, int] = {}

        def index(ids: list[str]) -> np.ndarray:
            for sid in ids:
                if sid not in where:
                    where[sid] = len(combined)
                    combined.append(sid)
            return np.array([where[s] for s in ids], np.int64)

        rows = index(row_ids)
        if col_ids is None:
            return cls(rows, rows, True), combined
        return cls(rows, index(col_ids), False), combined

    def pairs(self) -> np.ndarray:
        """(k, 2) combined indices (a < b) of the distinct cross terms needed, sorted: each
        pair of distinct shapes once, however often either appears."""
        if self.square:
            u = np.unique(self.rows)
            i, j = np.triu_indices(len(u), k=1)
            return np.stack([u[i], u[j]], 1)
        a, b = np.meshgrid(self.rows, self.cols, indexing="ij")
        lo, hi = np.minimum(a, b).ravel(), np.maximum(a, b).ravel()
        keep = lo != hi  # the same shape on both sides: d^2 = 0, no work
        if not keep.any():
            return np.zeros((0, 2), np.int64)
        return np.unique(np.stack([lo[keep], hi[keep]], 1), axis=0)

    def total_pairs(self) -> int:
        return len(self.pairs())


def combine(scales, values) -> np.ndarray:
    """sum_k scales[k] * values[k], the terms added in a fixed order."""
    total = scales[0] * values[0]
    for c, v in zip(scales[1:], values[1:]):
        total = total + c * v
    return total


def plan_tiles(pairs: np.ndarray, sizes: np.ndarray, budget: int) -> list[np.ndarray]:
    """Split ``pairs`` (k, 2) into consecutive tiles of about ``budget`` evaluations;
    ``sizes`` (n,) or (n, terms) element counts.

    Deterministic in (pairs, sizes, budget): a resumed job finds the same tiles.
    """
    if len(pairs) == 0:
        return []
    sizes = sizes.reshape(len(sizes), -1)
    cost = (sizes[pairs[:, 0]] * sizes[pairs[:, 1]]).sum(axis=1)
    tile_of = np.floor_divide(np.cumsum(cost) - cost, max(int(budget), 1))
    cuts = np.flatnonzero(np.diff(tile_of)) + 1
    return np.split(pairs, cuts)


class MatrixComputation:
    """The device side of one matrix: elements packed once, self-terms, tiles.

    shapes : the combined list of distinct shapes (MatrixLayout.build's ids, loaded); all
    are compared in one dimension (planar shapes at z = 0 when some shape is 3D).
    device : may be None to plan and assemble without computing (partial results).
    """

    def __init__(self, shapes: list[Shape], layout: MatrixLayout, spec: MetricSpec, device: Device | None,
                 tile_evaluations: int = DEFAULT_TILE_EVALUATIONS):
        if not shapes:
            raise ValueError("a matrix needs at least one shape")
        self.dim = check_matrix_compatible([(s.kind, s.dim) for s in shapes], spec)
        spec = spec.for_kind(shapes[0].kind)
        self.self_term_keys = [self_term_key(spec, s.dim, self.dim) for s in shapes]
        shapes = [s.embedded(self.dim) for s in shapes]
        self.shapes, self.layout, self.spec, self.device = shapes, layout, spec, device
        plans = [plan(spec, s) for s in shapes]
        first = plans[0].terms
        self.kernels = [t.kernel for t in first]
        self.scales = [t.scale for t in first]
        # fields[k][i]: term k of shape i; sizes (n, terms) element counts
        self.fields = [[p.terms[k].elements.fields for p in plans] for k in range(len(first))]
        self.sizes = np.array([[p.terms[k].elements.points.shape[0] for k in range(len(first))] for p in plans],
                              np.int64)
        self._packed = None
        self.pairs = layout.pairs()
        self.tiles = plan_tiles(self.pairs, self.sizes, tile_evaluations)

    @property
    def packed(self):
        if self._packed is None:  # uploaded on first use, once for the whole job
            self._packed = [self.device.pack(f, k) for f, k in zip(self.fields, self.kernels)]
        return self._packed

    def cross_terms(self, pairs: np.ndarray) -> np.ndarray:
        """sum over the terms of scale * E(S_a, S_b) for every row (a, b) of ``pairs``."""
        return combine(self.scales, [self.device.cross_terms(k, p, pairs) for k, p in zip(self.kernels, self.packed)])

    def self_terms(self, known: list[engine.SelfTerm | None]) -> list[engine.SelfTerm]:
        """<S_i, S_i> for every shape: the known ones kept, the rest in one batched launch.

        The batched values equal ``engine.self_term``'s only to rounding (another work list),
        so cached values are preferred whenever they exist.
        """
        missing = [k for k, t in enumerate(known) if t is None]
        out = list(known)
        if missing:
            idx = np.array(missing)
            values = self.cross_terms(np.stack([idx, idx], 1))
            for k, v in zip(missing, values):
                out[k] = engine.SelfTerm(float(v))
        return out

    def run_tile(self, t: int) -> np.ndarray:
        """Cross terms <S_a, S_b> of tile t's pairs, (k,) float64."""
        return self.cross_terms(self.tiles[t])

    def assemble(self, energies: np.ndarray, tile_values: dict[int, np.ndarray]) -> np.ndarray:
        """The (r, c) squared distances from self-energies and the tiles' cross terms.

        Rows and columns of a repeated shape are equal; the entries of pairs whose tile or
        self-terms are missing are NaN (a partial result), those of a shape with itself 0.
        """
        n = len(energies)
        cross = np.full((n, n), np.nan)
        for t, pairs in enumerate(self.tiles):
            if t in tile_values:
                cross[pairs[:, 0], pairs[:, 1]] = tile_values[t]
                cross[pairs[:, 1], pairs[:, 0]] = tile_values[t]
        r, c = self.layout.rows, self.layout.cols
        # symmetric to the bit: E_a + E_b == E_b + E_a and the cross term is stored once
        d2 = energies[r][:, None] + energies[c][None, :] - 2.0 * cross[np.ix_(r, c)]
        d2[r[:, None] == c[None, :]] = 0.0
        return d2


class InProcessTiles:
    """Tiles on this process's device, one after the other (the default backend)."""

    def __init__(self, comp: MatrixComputation):
        self.comp = comp

    def run(self, todo: list[int]):
        for t in todo:
            yield t, self.comp.run_tile(t)

    def close(self) -> None:
        pass


def compute_matrix(shapes: list[Shape], columns: list[Shape] | None, metric, device: Device,
                   progress: Callable[[int, int], None] | None = None,
                   tile_evaluations: int = DEFAULT_TILE_EVALUATIONS) -> np.ndarray:
    """Squared distances between ``shapes`` (square) or ``shapes`` x ``columns``, in-process.

    Shapes of equal geometry (the same content hash) are computed once and give equal
    rows. ``progress(done_pairs, total_pairs)`` is called after every tile.
    """
    spec = MetricSpec.parse(metric)
    ids = [s.content_hash() for s in shapes]
    col_ids = None if columns is None else [s.content_hash() for s in columns]
    by_id = {sid: s for sid, s in zip(ids + (col_ids or []), list(shapes) + list(columns or []))}
    layout, combined = MatrixLayout.build(ids, col_ids)
    comp = MatrixComputation([by_id[sid] for sid in combined], layout, spec, device, tile_evaluations)
    energies = np.array([t.energy for t in comp.self_terms([None] * len(combined))])
    values, done = {}, 0
    total = layout.total_pairs()
    for t, tile_values in InProcessTiles(comp).run(list(range(len(comp.tiles)))):
        values[t] = tile_values
        done += len(comp.tiles[t])
        if progress:
            progress(done, total)
    return comp.assemble(energies, values)


# ------------------------------------------------------------------ the job runner


class JobCancelled(Exception):
    pass


class ShapeGone(LookupError):
    """A shape a job needs was deleted after the job was submitted."""


class JobRunner:
    """Runs matrix jobs one at a time on a background thread, persisting every tile.

    ``load_shape(id) -> Shape`` gives stored shapes; the store keeps jobs, tiles, results.
    A job interrupted by a shutdown stays ``running`` in the store and is resumed from its
    finished tiles by the next runner (``resume_unfinished``).
    """

    def __init__(self, store, device: Device, load_shape: Callable[[str], Shape],
                 tile_evaluations: int = DEFAULT_TILE_EVALUATIONS, dask_scheduler: str | None = None):
        self.store, self.device, self.load_shape = store, device, load_shape
        self.tile_evaluations = tile_evaluations
        self.dask_scheduler = dask_scheduler
        self._client = None
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._cancelled: set[str] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="currents-jobs", daemon=True)
        self._thread.start()

    def _backend(self, comp: MatrixComputation):
        """Where tiles run: this process, or the Dask cluster when a scheduler is set."""
        if self.dask_scheduler is None:
            return InProcessTiles(comp)
        from . import cluster

        if self._client is None:
            try:
                self._client = cluster.connect(self.dask_scheduler)
            except Exception as exc:
                raise RuntimeError(f"cannot reach the Dask scheduler at {self.dask_scheduler}: {exc}") from None
        return cluster.DaskTiles(self._client, comp)

    # -------------------------------------------------------------- API side

    def submit(self, row_ids: list[str], col_ids: list[str] | None, spec: MetricSpec) -> str:
        layout, _ = MatrixLayout.build(row_ids, col_ids)
        job_id = uuid.uuid4().hex
        self.store.create_job(job_id, spec.key(), row_ids, col_ids, layout.total_pairs(), self.tile_evaluations)
        self._queue.put(job_id)
        return job_id

    def cancel(self, job_id: str) -> bool:
        """Mark a queued or running job cancelled; False if it had already finished."""
        if not self.store.cancel_job(job_id):
            return False
        self._cancelled.add(job_id)
        return True

    def partial_matrix(self, job: dict) -> np.ndarray:
        """The squared distances of ``job`` from what it has finished: the pairs of missing
        tiles (and of shapes whose self-term was not computed yet) are NaN."""
        spec = MetricSpec.from_key(job["metric_key"])
        layout, combined = MatrixLayout.build(job["rows"], job["columns"])
        comp = MatrixComputation([self._load(sid) for sid in combined], layout, spec, None,
                                 job["tile_evaluations"])
        known = self.store.get_self_terms(combined, comp.self_term_keys)
        energies = np.array([np.nan if t is None else t.energy for t in known])
        return comp.assemble(energies, self.store.job_tiles(job["id"]))

    def _load(self, sid: str) -> Shape:
        try:
            return self.load_shape(sid)
        except Exception:
            raise ShapeGone(f"shape {sid} is no longer stored (deleted after the job was submitted)") from None

    def resume_unfinished(self) -> list[str]:
        ids = self.store.unfinished_jobs()
        for job_id in ids:
            self._queue.put(job_id)
        return ids

    def shutdown(self, timeout: float = 30.0) -> None:
        """Stop after the current tile; an unfinished job stays resumable."""
        self._stop.set()
        self._queue.put(None)
        self._thread.join(timeout)
        if self._client is not None:
            self._client.close()

    # -------------------------------------------------------------- worker side

    def _loop(self) -> None:
        while not self._stop.is_set():
            job_id = self._queue.get()
            if job_id is None or self._stop.is_set():
                break
            try:
                self._run(job_id)
            except JobCancelled:
                log.info("job %s cancelled", job_id)
            except Exception as exc:  # a job must end failed with a reason, never hang running
                log.exception("job %s failed", job_id)
                self.store.finish_job(job_id, "failed", error=str(exc))
            finally:
                self._cancelled.discard(job_id)

    def _check(self, job_id: str) -> None:
        if job_id in self._cancelled:
            raise JobCancelled
        if self._stop.is_set():
            raise _Interrupted

    def _run(self, job_id: str) -> None:
        job = self.store.get_job(job_id)
        if job is None or job["status"] not in ("queued", "running"):
            return
        self.store.set_job_status(job_id, "running")
        spec = MetricSpec.from_key(job["metric_key"])
        layout, combined = MatrixLayout.build(job["rows"], job["columns"])
        shapes = [self._load(sid) for sid in combined]
        comp = MatrixComputation(shapes, layout, spec, self.device, job["tile_evaluations"])
        known = self.store.get_self_terms(combined, comp.self_term_keys)
        terms = comp.self_terms(known)
        self.store.keep_self_terms(combined, comp.self_term_keys, known, terms)
        energies = np.array([t.energy for t in terms])
        values = self.store.job_tiles(job_id)
        todo = [t for t in range(len(comp.tiles)) if t not in values]
        backend = None
        try:
            self._check(job_id)
            backend = self._backend(comp) if todo else None
            for t, tile_values in (backend.run(todo) if todo else ()):
                if t is not None:  # None: a heartbeat, to look for a cancel
                    values[t] = tile_values
                    self.store.put_tile(job_id, t, tile_values, len(comp.tiles[t]))
                self._check(job_id)
        except _Interrupted:
            return  # left running in the store: the next runner resumes it
        finally:
            if backend is not None:
                backend.close()
        if job_id in self._cancelled:
            raise JobCancelled
        self.store.put_result(job_id, comp.assemble(energies, values))


class _Interrupted(Exception):
    pass

"""The job runner: jobs of every kind (``kinds``) on background threads, one a lane, each
finished matrix tile persisted, so that a job interrupted by a restart resumes where it stopped.

Planning and computing a matrix is ``compute.matrix``'s; where the tiles run is a
``TileBackend``'s (this process, or a Dask cluster through ``cluster``).
"""

from __future__ import annotations

import collections
import logging
import sqlite3
import threading
import time
import uuid
from collections.abc import Callable
from typing import Any

import numpy as np

from ..compute.device import Device
from ..compute.matrix import (
    MatrixComputation,
    MatrixRun,
    choose_method,
    spectral_matrix,
)
from ..compute.spectral import SpectrumCache
from ..domain.errors import ShapeGone
from ..domain.metrics import AUTO_TOLERANCE
from ..domain.shapes import Outline, Shape
from ..settings import TILE_EVALUATIONS as DEFAULT_TILE_EVALUATIONS
from .backends import InProcessTiles, TileBackend
from .endings import JobEndings
from .kinds import LANES, AtlasJob, DistanceJob, Job, MatrixJob, RegistrationJob, job_of, lane_of

log = logging.getLogger(__name__)
PROGRESS_INTERVAL = 0.2  # seconds between a registration's progress writes


class JobCancelled(Exception):
    pass


class Pending:
    """The jobs waiting to run, by lane (``lane_of``), and how many of each lane run. A
    worker takes the oldest matrix or distance first; a registration only while fewer than
    ``workers - 1`` run (with one worker: while none does), so that one worker is always
    free for the short jobs and a long registration never holds them queued."""

    def __init__(self, workers: int):
        self.workers = workers
        self._cond = threading.Condition()
        self._waiting: dict[str, collections.deque[str]] = {lane: collections.deque() for lane in LANES}
        self._running: collections.Counter[str] = collections.Counter()
        self._closed = False

    def put(self, job_id: str, lane: str) -> None:
        with self._cond:
            self._waiting[lane].append(job_id)
            self._cond.notify_all()

    def _lane_to_take(self) -> str | None:
        if self._waiting["compute"]:
            return "compute"
        if self._waiting["registrations"] and self._running["registrations"] < max(1, self.workers - 1):
            return "registrations"
        return None

    def take(self) -> tuple[str, str] | None:
        """The next (job, lane) a worker may run, waiting for one; None once closed."""
        with self._cond:
            while not self._closed:
                lane = self._lane_to_take()
                if lane is not None:
                    self._running[lane] += 1
                    return self._waiting[lane].popleft(), lane
                self._cond.wait()
            return None

    def done(self, lane: str) -> None:
        with self._cond:
            self._running[lane] -= 1
            self._cond.notify_all()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return sum(len(q) for q in self._waiting.values())


class JobRunner:
    """Runs jobs on ``workers`` background threads (``Pending`` says which job a free worker
    takes); every matrix tile persisted. The device is shared call by call: each of its
    launches holds its lock, so jobs side by side interleave their launches, and their
    host-side work (numpy, the optimiser) runs in parallel.

    ``load_shape(id) -> Shape`` gives stored shapes; the store keeps jobs, tiles, results.
    A job interrupted by a shutdown stays ``running`` in the store and is resumed from its
    finished tiles by the next runner (``resume_unfinished``).
    """

    def __init__(
        self,
        store,
        device: Device,
        load_shape: Callable[[str], Shape],
        tile_evaluations: int = DEFAULT_TILE_EVALUATIONS,
        dask_scheduler: str | None = None,
        workers: int = 3,
        spectra: SpectrumCache | None = None,
    ):
        """``spectra``: where matrices by the spectral path read and keep coefficients."""
        self.store, self.device, self.load_shape = store, device, load_shape
        self.spectra = spectra
        self.tile_evaluations = tile_evaluations
        self.dask_scheduler = dask_scheduler
        self._client = None
        self._pending = Pending(workers)
        self._threads: dict[str, threading.Thread] = {}
        self._cancelled: set[str] = set()
        self._stop = threading.Event()
        self._locked: dict[str, int] = {}  # job -> times it met a locked store
        self.endings = JobEndings()  # requests waiting for a job's end
        self._start()

    def _backend(self, comp: MatrixComputation) -> TileBackend:
        """Where tiles run: this process, or the Dask cluster when a scheduler is set."""
        if self.dask_scheduler is None:
            return InProcessTiles(comp)
        from . import cluster

        return cluster.DaskTiles(self._dask(), comp)

    def _dask(self):
        """The Dask client of CURRENTS_DASK_SCHEDULER, connected at the first use."""
        from . import cluster

        if self._client is None:
            try:
                self._client = cluster.connect(self.dask_scheduler)
            except Exception as exc:
                raise RuntimeError(f"cannot reach the Dask scheduler at {self.dask_scheduler}: {exc}") from None
        return self._client

    # -------------------------------------------------------------- API side

    def submit(self, job: Job, owner: str = "") -> str:
        """Keep ``job`` for ``owner`` and queue it in its lane; its id."""
        job_id = uuid.uuid4().hex
        self.store.create_job(job_id, **job.record(), owner=owner)
        self._pending.put(job_id, job.LANE)
        return job_id

    def cancel(self, job_id: str) -> bool:
        """Mark a queued or running job cancelled; False if it had already finished."""
        if not self.store.cancel_job(job_id):
            return False
        self._cancelled.add(job_id)
        self.endings.ended()  # a queued job ends here; a running one again when its run stops
        return True

    def _matrix(self, job: MatrixJob, device: Device | None) -> MatrixRun:
        layout = job.layout
        return MatrixRun([self._load(sid) for sid in layout.ids], layout, job.metric, device, job.tile_evaluations)

    def _terms(self, comp: MatrixComputation, needed=None, compute: bool = True) -> list:
        """The self-terms of a phase: cached ones, the missing ones computed and cached."""
        ids = list(comp.layout.ids)
        known = self.store.get_self_terms(ids, comp.self_term_keys, [False] * len(ids))  # no gradients
        if not compute:
            return known
        terms = comp.self_terms(known, needed)
        self.store.keep_self_terms(ids, comp.self_term_keys, known, terms)
        return terms

    def partial_matrix(self, job: dict) -> tuple[np.ndarray, np.ndarray]:
        """The squared distances of ``job`` and their bounds from what it has finished: the
        pairs of missing tiles (and of shapes whose self-term was not computed yet) are NaN."""
        typed = job_of(job)
        if not isinstance(typed, MatrixJob):
            raise TypeError(f"job {job['id']} is a {typed.KIND} job, not a matrix")
        run = self._matrix(typed, None)
        values = self.store.job_tiles(job["id"])
        terms = self._terms(run.first, compute=False)
        terms2 = None
        if all(t in values for t in range(len(run.first.tiles))) and None not in terms:
            second = run.second_phase(terms, values)
            terms2 = None if second is None else self._terms(second, compute=False)
        return run.assemble(terms, values, terms2)

    def _load(self, sid: str) -> Shape:
        try:
            return self.load_shape(sid)
        except Exception:
            raise ShapeGone(f"shape {sid} is no longer stored (deleted after the job was submitted)") from None

    def _read(self, sid: str) -> Shape:
        """The stored shape, read past the shape cache: a spectral matrix reads each shape
        once, to transform it, and a database's would push out every other."""
        shape = self.store.load_shape(sid)
        if shape is None:
            raise ShapeGone(f"shape {sid} is no longer stored (deleted after the job was submitted)")
        return shape

    def _enqueue(self, job_id: str) -> None:
        job = self.store.get_job(job_id)
        self._pending.put(job_id, lane_of(job["kind"] if job else "matrix"))

    def resume_unfinished(self) -> list[str]:
        ids = self.store.unfinished_jobs()
        for job_id in ids:
            self._enqueue(job_id)
        return ids

    def shutdown(self, timeout: float = 30.0) -> None:
        """Stop after the current tile (a registration: its current time step); an
        unfinished job stays resumable."""
        self.endings.close()
        self._stop.set()
        self._pending.close()
        deadline = time.monotonic() + timeout
        for thread in self._threads.values():
            thread.join(max(0.0, deadline - time.monotonic()))
        if self._client is not None:
            self._client.close()

    # -------------------------------------------------------------- worker side

    def alive(self) -> bool:
        """Whether the runner's threads run (one that died is restarted here)."""
        for name, thread in list(self._threads.items()):
            if not thread.is_alive() and not self._stop.is_set():
                log.error("the job runner's worker %s had died: restarting it", name)
                self._start(name)
        return all(t.is_alive() for t in self._threads.values())

    def queued(self) -> int:
        return len(self._pending)

    def resume(self, job_id: str) -> bool:
        """A failed or cancelled job back in the queue, keeping its finished tiles."""
        if not self.store.requeue_job(job_id):
            return False
        self._cancelled.discard(job_id)
        self._enqueue(job_id)
        return True

    def _start(self, name: str | None = None) -> None:
        for worker in [str(k) for k in range(self._pending.workers)] if name is None else [name]:
            thread = threading.Thread(target=self._loop, name=f"currents-jobs-{worker}", daemon=True)
            self._threads[worker] = thread
            thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            taken = self._pending.take()
            if taken is None or self._stop.is_set():
                break
            job_id, lane = taken
            try:
                self._run(job_id)
            except JobCancelled:
                log.info("job %s cancelled", job_id)
            except sqlite3.OperationalError as exc:
                if "locked" not in str(exc) and "busy" not in str(exc):
                    self._fail(job_id, exc)
                elif self._locked.get(job_id, 0) < 8:  # a transient lock: the job goes on later
                    self._locked[job_id] = self._locked.get(job_id, 0) + 1
                    log.warning("job %s: the store is locked, trying again", job_id)
                    self._stop.wait(min(0.5 * 2 ** self._locked[job_id], 30.0))
                    self._pending.put(job_id, lane)
                else:
                    self._fail(job_id, exc)
            except Exception as exc:  # a job must end failed with a reason, never hang running
                self._fail(job_id, exc)
            finally:
                self._cancelled.discard(job_id)
                self._pending.done(lane)
                self.endings.ended()

    def _fail(self, job_id: str, exc: Exception) -> None:
        log.error("job %s failed", job_id, exc_info=exc)
        reason = str(exc) or type(exc).__name__
        self._locked.pop(job_id, None)
        self._retry(lambda: self.store.finish_job(job_id, "failed", error=reason), job_id)

    def _retry(self, write, job_id: str, attempts: int = 8) -> None:
        """A store write the runner must not lose: retried with backoff while the store is
        locked or full; given up (logged) after ``attempts``, the runner going on."""
        delay = 0.5
        for attempt in range(attempts):
            try:
                return write()
            except Exception:  # noqa: BLE001 - a locked or full store: wait, then try again
                if attempt == attempts - 1:
                    log.exception("job %s: could not record its end in the store", job_id)
                    return
                self._stop.wait(delay)
                delay = min(2 * delay, 30.0)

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
        typed = job_of(job)
        if isinstance(typed, DistanceJob):
            return self._run_distance(job_id, typed)
        if isinstance(typed, RegistrationJob):
            return self._run_registration(job_id, typed, job.get("owner", ""))
        if isinstance(typed, AtlasJob):
            return self._run_atlas(job_id, typed, job.get("owner", ""))
        # the spectral path reads a shape only to transform it: outlines first (a shape gone
        # is the exact path's ShapeGone below)
        ids = list(typed.layout.ids)
        outlines = self.store.outlines(ids, self._read)
        if all(sid in outlines for sid in ids):
            shapes = [outlines[sid] for sid in ids]
            spectral = choose_method(shapes, None, typed.metric, self.spectra) == "spectral"
            if spectral and self._run_spectral(job_id, typed, shapes):
                return
        run = self._matrix(typed, self.device)
        values = self.store.job_tiles(job_id)
        try:
            terms = self._terms(run.first)
            self._tiles(job_id, run.first, values, 0, count=True)
            terms2 = None
            second = run.second_phase(terms, values)
            if second is not None:  # auto: the pairs single precision could not bound, in double
                terms2 = self._terms(second, run.needed_in_second())
                self._tiles(job_id, second, values, len(run.first.tiles), count=False)
        except _Interrupted:
            return  # left running in the store: the next runner resumes it
        if job_id in self._cancelled:
            raise JobCancelled
        self.store.put_result(job_id, *run.assemble(terms, values, terms2))

    def _run_spectral(self, job_id: str, job: MatrixJob, shapes: list[Outline]) -> bool:
        """A matrix by the spectral path: the layout's distinct shapes' coefficients (a cancel
        or a shutdown looked for before each), one product, the result in the job's layout;
        False where auto chose it and its bounds miss what auto promises (the exact sums
        run instead). Its progress counts the pairs in proportion to the shapes transformed
        (the product their last share), written at most every PROGRESS_INTERVAL. It keeps no
        tiles but every shape's coefficients (``spectra``): interrupted, it starts again and
        transforms only the shapes it had not reached. A shape is read only to be transformed."""
        layout = job.layout
        total = layout.total_pairs()
        last = [0.0]

        def transformed(done: int, count: int) -> None:
            now = time.monotonic()
            if now - last[0] >= PROGRESS_INTERVAL:
                last[0] = now
                self.store.set_job_progress(job_id, total * done // (count + 1), {})

        try:
            result = spectral_matrix(
                shapes,
                None,
                job.metric,
                check=lambda: self._check(job_id),
                transformed=transformed,
                cache=self.spectra,
            )
        except _Interrupted:
            return True
        if job.metric.spec.method == "auto" and not result.holds(AUTO_TOLERANCE):
            return False
        r, c = layout.rows, layout.cols
        self.store.put_result(
            job_id,
            result.squared_distances[np.ix_(r, c)],
            result.error_bounds[np.ix_(r, c)],
            result.error_estimates[np.ix_(r, c)],
        )
        return True

    def _run_distance(self, job_id: str, job: DistanceJob) -> None:
        from .distances import cached_distance

        self._check(job_id)
        source, target = self._load(job.source), self._load(job.target)
        result = cached_distance(
            self.store,
            self.device,
            job.source,
            source,
            job.target,
            target,
            job.metric,
            job.gradient,
            spectra=self.spectra,
        )
        if job_id in self._cancelled:
            raise JobCancelled
        self.store.put_answer(job_id, result.to_dict(source=job.source, target=job.target))

    def _iterations(self, job_id: str) -> tuple[Callable[[Any], None], Callable[[dict], bool], Callable[[], bool]]:
        """(checkpoint, progress, stop) for an optimiser's job (a registration, an atlas):
        its progress and latest checkpoint written together, at most every PROGRESS_INTERVAL;
        a cancel or a shutdown stops it."""
        written = [0.0]
        latest: list[Any] = [None]

        def checkpoint(state: Any) -> None:
            latest[0] = state

        def progress(record: dict) -> bool:
            if job_id in self._cancelled or self._stop.is_set():
                return False
            # a store commit per iteration would cost more than an iteration of a small
            # registration: the status is at most PROGRESS_INTERVAL behind (the last is written)
            if time.monotonic() - written[0] >= PROGRESS_INTERVAL:
                state = latest[0]
                self.store.set_job_progress(
                    job_id, record["iteration"], record, None if state is None else state.to_dict()
                )
                written[0] = time.monotonic()
            return True

        def stop() -> bool:
            return job_id in self._cancelled or self._stop.is_set()

        return checkpoint, progress, stop

    def _run_atlas(self, job_id: str, job: AtlasJob, owner: str) -> None:
        """The job's atlas, from its latest checkpoint when it has one; the template (the
        medoid's chosen again from the same shapes, the same) stored with store_result."""
        from ..compute.atlas import AtlasCheckpoint, build_atlas, medoid_subject
        from ..compute.registration import Cancelled

        subjects = [[self._load(i) for i in subject] for subject in job.subjects]
        specs = [m.spec for m in job.metrics]
        kept = self.store.job_checkpoint(job_id)
        resume = None if kept is None else AtlasCheckpoint.from_dict(kept)
        checkpoint, progress, stop = self._iterations(job_id)
        spread = None
        if self.dask_scheduler is not None:
            from .cluster import DaskSubjects

            client = self._dask()

            def spread(objects, cohort, specs, noise, deformation):
                return DaskSubjects(client, objects, cohort, specs, noise, deformation, stop)

        try:
            template_ids = job.template
            if template_ids is None:
                self._check(job_id)
                template_ids = job.subjects[medoid_subject(subjects, specs, job.noise_stds, self.device)]
            template = [self._load(i) for i in template_ids]
            result = build_atlas(
                template,
                subjects,
                specs,
                job.deformation,
                job.noise_stds,
                self.device,
                job.max_iterations,
                job.tolerance,
                job.freeze_template,
                job.template_gradient,
                job.sobolev_lengthscale,
                job.orient_template,
                progress,
                stop,
                resume,
                checkpoint,
                spread,
            )
        except _Interrupted:
            return
        except Cancelled:
            if self._stop.is_set() and job_id not in self._cancelled:
                return  # left running: the next runner starts it again
            raise JobCancelled from None

        def one_or_all(values: list[Any]) -> Any:
            return values if job.several else values[0]

        answer = {
            "subject_ids": [one_or_all(s) for s in job.subjects],
            "template_ids": one_or_all(template_ids),
            "metric": one_or_all([m.spec.to_dict() for m in job.metrics]),
            "deformation": job.deformation.to_dict(),
            "noise_std": one_or_all(job.noise_stds),
        }
        answer.update(result.to_dict(job.several))
        if job.store_result:
            ids = self._store_moved(template_ids, template, result.template, owner, "atlas")
            answer["template_shape_id"] = one_or_all(ids)
        self._answer(job_id, answer, result.iterations, result.history[-1])

    def _store_moved(self, ids: list[str], shapes: list[Shape], vertices: list, owner: str, suffix: str) -> list[str]:
        """Each of ``shapes`` (stored as ``ids``) on its new ``vertices``, stored for
        ``owner`` under its name with ``suffix`` (``registered_name``): their ids."""
        from ..domain import geometry
        from ..domain.shapes import with_vertices

        out = []
        for sid, shape, moved in zip(ids, shapes, vertices):
            stored = with_vertices(shape, moved, registered_name(self.store.label(sid, owner) or sid, suffix))
            rec, _ = self.store.add_shape(stored, geometry.all_representations(stored), owner)
            out.append(rec["id"])
        return out

    def _answer(self, job_id: str, answer: dict, iterations: int, last: dict) -> None:
        """An optimiser's job's answer and last progress, unless it was cancelled meanwhile."""
        if job_id in self._cancelled:
            raise JobCancelled
        self.store.set_job_progress(job_id, iterations, last)
        self.store.put_answer(job_id, answer)

    def _run_registration(self, job_id: str, job: RegistrationJob, owner: str) -> None:
        """Register the job's source onto its target, from its latest checkpoint when it has
        one (a restart, a resumed cancel); its progress and checkpoint written together,
        at most every PROGRESS_INTERVAL."""
        from ..compute.registration import Cancelled, Checkpoint, register

        sources, targets = [self._load(i) for i in job.sources], [self._load(i) for i in job.targets]
        kept = self.store.job_checkpoint(job_id)
        resume = None if kept is None else Checkpoint.from_dict(kept)
        checkpoint, progress, stop = self._iterations(job_id)
        try:
            result = register(
                sources if job.several else sources[0],
                targets if job.several else targets[0],
                job.metrics if job.several else job.metrics[0],
                job.deformation,
                job.noise_stds if job.several else job.noise_stds[0],
                job.max_iterations,
                job.tolerance,
                self.device,
                progress,
                stop=stop,
                resume=resume,
                checkpoint=checkpoint,
            )
        except Cancelled:
            if self._stop.is_set() and job_id not in self._cancelled:
                return  # left running: the next runner starts it again
            raise JobCancelled from None

        def one_or_all(values: list[Any]) -> Any:  # the request's form: a list an object, or one
            return values if job.several else values[0]

        answer = {
            "source": one_or_all(job.sources),
            "target": one_or_all(job.targets),
            "metric": one_or_all([m.spec.to_dict() for m in job.metrics]),
            "deformation": job.deformation.to_dict(),
            "noise_std": one_or_all(job.noise_stds),
        }
        answer.update(result.to_dict())
        if job.store_result:
            deformed = (
                result.deformed_vertices if isinstance(result.deformed_vertices, list) else [result.deformed_vertices]
            )
            answer["shape_id"] = one_or_all(self._store_moved(job.sources, sources, deformed, owner, "registered"))
        self._answer(job_id, answer, result.iterations, result.history[-1])

    def _tiles(self, job_id: str, comp: MatrixComputation, values: dict, offset: int, count: bool) -> None:
        """Run a phase's missing tiles (stored as ``offset + t``), persisting each."""
        todo = [t for t in range(len(comp.tiles)) if offset + t not in values]
        self._check(job_id)
        if not todo:
            return
        backend = self._backend(comp)
        try:
            for t, tile_values in backend.run(todo):
                if t is not None:  # None: a heartbeat, to look for a cancel
                    values[offset + t] = tile_values
                    self.store.put_tile(job_id, offset + t, tile_values, len(comp.tiles[t]) if count else 0)
                self._check(job_id)
        finally:
            backend.close()


def registered_name(name: str, suffix: str = "registered") -> str:
    """The name a registered shape (an atlas's template: ``suffix`` "atlas") is stored
    under: its source's, less a file extension, with "-" and the suffix."""
    from ..domain.errors import UnknownFormat
    from ..formats.readers import format_from_name

    stem, dot, _ = name.rpartition(".")
    if dot and stem:
        try:
            format_from_name(name)
            name = stem
        except UnknownFormat:  # not a shape file's extension: the name as it is
            pass
    return f"{name[:240]}-{suffix}"


class _Interrupted(Exception):
    pass

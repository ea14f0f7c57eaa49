"""Matrix tiles and atlases' subjects on a Dask distributed cluster
(CURRENTS_DASK_SCHEDULER=tcp://host:8786).

The server keeps planning, progress, cancel and results (``jobs.JobRunner``); this module
is a ``TileBackend`` that only moves tiles: each job's element arrays are scattered to every worker once (so a dead
worker loses no data), each tile is one task, and each worker process builds its own
OpenCL device and packs a job's elements on it once (a per-process lazy global: contexts,
queues and programs are never pickled).

An atlas (``DaskSubjects``) splits its subjects into a group a worker: each group's shapes
are scattered once, each worker keeps the group's ``BatchSubjects`` (its device buffers)
between evaluations, and an evaluation of J is one task a group, their terms merged here.

Start workers with ``currents worker tcp://host:8786`` (one Dask thread per process, PoCL
using the cores), or ``dask worker ADDRESS --nthreads 1 --preload service.jobs.cluster``.
"""

from __future__ import annotations

import collections
import subprocess
import threading
import time
import uuid
from typing import Any

import numpy as np

from ..compute.device import default_device
from ..compute.host_threads import one_blas_thread
from ..compute.packing import Packed
from ..compute.pair_kernel import PairKernel
from ..domain.metrics import KernelSpec

_lock = threading.Lock()
_packed: collections.OrderedDict[str, list[tuple[PairKernel, Packed]]] = collections.OrderedDict()
_PACKED_JOBS = 2  # jobs whose elements a worker keeps on its device
_subjects: collections.OrderedDict[str, Any] = collections.OrderedDict()
_SUBJECT_GROUPS = 4  # atlases' groups of subjects a worker keeps on its device


def run_tile(
    job_key: str,
    specs: list[KernelSpec],
    fields: tuple[list[np.ndarray], ...],
    pairs: np.ndarray,
    budgets: list[np.ndarray] | None = None,
) -> tuple[list[np.ndarray], float]:
    """Worker side: (per metric term, the pair sums of ``pairs`` (k,); seconds on the device);
    ``budgets`` per term (a tolerance's, MatrixComputation.term_budgets) or None."""
    device = default_device()  # this process's own, created on first use
    with _lock:
        packed = _packed.get(job_key)
        if packed is None:
            kernels = [device.kernel(s) for s in specs]
            packed = _packed[job_key] = [(k, device.pack(list(f), k)) for f, k in zip(fields, kernels)]
            while len(_packed) > _PACKED_JOBS:
                _packed.popitem(last=False)
        else:
            _packed.move_to_end(job_key)
    t0 = time.perf_counter()
    values = [
        np.stack(device.pair_sums(k, p, pairs, budgets=None if budgets is None else budgets[n])[:2])
        for n, (k, p) in enumerate(packed)
    ]
    return values, time.perf_counter() - t0


# vertices, elements, kind, input_dim, weights (a point set's; None for other kinds)
ShapeTuple = tuple[np.ndarray, np.ndarray, str, int, np.ndarray | None]


def _shape(t: ShapeTuple):
    from ..domain.shapes import Shape

    return Shape(t[0], t[1], t[2], t[3], weights=t[4])


def _tuple(shape) -> ShapeTuple:
    weights = None if shape.weights is None else np.asarray(shape.weights)
    return (np.asarray(shape.vertices), np.asarray(shape.elements), shape.kind, shape.input_dim, weights)


def run_atlas_group(
    group_key: str, payload: tuple, p: np.ndarray, x: np.ndarray, q: np.ndarray, with_grad: bool
) -> Any:
    """Worker side: an atlas's group of subjects' ``SubjectTerms`` (or None) at (p, x, q),
    its ``BatchSubjects`` built on this process's device at the first call and kept."""
    from ..compute.atlas import BatchSubjects
    from ..domain.deformation import Deformation
    from ..domain.metrics import MetricSpec

    device = default_device()
    with _lock:
        subjects = _subjects.get(group_key)
        if subjects is None:
            objects, cohort, specs, noise, deformation = payload
            subjects = _subjects[group_key] = BatchSubjects(
                [_shape(o) for o in objects],
                [[_shape(o) for o in subject] for subject in cohort],
                [MetricSpec.parse(m) for m in specs],
                list(noise),
                Deformation.parse(deformation),
                device,
            )
            while len(_subjects) > _SUBJECT_GROUPS:
                _subjects.popitem(last=False)
        else:
            _subjects.move_to_end(group_key)
    with one_blas_thread():  # as in process: this worker's PoCL threads have its cores
        return subjects(p, x, q, with_grad)


class DaskSubjects:
    """An atlas's subjects evaluated on the cluster (``compute.atlas.Subjects``): contiguous
    groups, one a worker (``groups``: how many, by default the workers at the start), one
    task a group an evaluation; ``stop()`` True cancels the tasks and raises
    ``registration.Cancelled``."""

    def __init__(self, client, objects, cohort, specs, noise, deformation, stop=None, groups: int | None = None):
        self.client, self.stop = client, stop
        n = len(cohort)
        count = max(1, min(groups or len(client.scheduler_info()["workers"]) or 1, n))
        ends = np.linspace(0, n, count + 1).astype(int)
        self.slices = [slice(int(a), int(b)) for a, b in zip(ends[:-1], ends[1:]) if b > a]
        self.key = uuid.uuid4().hex
        head = ([_tuple(o) for o in objects], None, [m.to_dict() for m in specs], list(noise), deformation.to_dict())
        self.data = [
            client.scatter(
                [(head[0], [[_tuple(o) for o in s] for s in cohort[sl]], *head[2:])], broadcast=True, hash=False
            )[0]
            for sl in self.slices
        ]

    def __call__(self, p: np.ndarray, x: np.ndarray, q: np.ndarray, with_grad: bool):
        from ..compute.atlas import merge
        from ..compute.registration import Cancelled

        futures = [
            self.client.submit(
                run_atlas_group,
                f"{self.key}-{g}",
                data,
                p[sl],
                x,
                q,
                with_grad,
                pure=False,
                key=f"currents-atlas-{uuid.uuid4().hex}",
            )
            for g, (sl, data) in enumerate(zip(self.slices, self.data))
        ]
        while not all(f.done() for f in futures):
            if self.stop is not None and self.stop():
                self.client.cancel(futures)
                raise Cancelled
            time.sleep(0.002)
        parts = [f.result() for f in futures]  # a task lost with its worker was rerun elsewhere
        if any(part is None for part in parts):
            return None
        return merge(parts)


def dask_setup(worker) -> None:
    """``--preload service.jobs.cluster``: build the device when the worker starts, not on its
    first tile."""
    default_device()


class DaskTiles:
    """Runs a MatrixComputation's tiles as Dask tasks; ``run`` yields (tile, values) as
    they finish and (None, None) every ``tick`` seconds so the caller can check for cancel."""

    def __init__(self, client, comp, tick: float = 0.2):
        self.client, self.comp, self.tick = client, comp, tick
        self.job_key = uuid.uuid4().hex
        # one object, one key, on every worker
        self.data = client.scatter([tuple(tuple(f) for f in comp.fields)], broadcast=True, hash=False)[0]
        self.pending: dict = {}
        self.device_seconds = 0.0

    def run(self, todo: list[int]):
        for t in todo:
            fut = self.client.submit(
                run_tile,
                self.job_key,
                self.comp.kernel_specs,
                self.data,
                self.comp.tiles[t],
                self.comp.term_budgets(self.comp.tiles[t]),
                key=f"currents-tile-{self.job_key}-{t}",
                pure=False,
            )
            self.pending[fut] = t
        last = time.monotonic()
        while self.pending:
            done = [f for f in self.pending if f.done()]
            for fut in done:
                t = self.pending.pop(fut)
                values, seconds = fut.result()  # a task lost with its worker was rerun elsewhere
                self.device_seconds += seconds
                yield t, self.comp.total(values)
            if not done:
                if time.monotonic() - last >= self.tick:
                    last = time.monotonic()
                    yield None, None
                time.sleep(0.005)

    def close(self) -> None:
        if self.pending:
            self.client.cancel(list(self.pending))
            self.pending.clear()
        self.client.cancel([self.data])


def connect(address: str, timeout: float = 10.0):
    """A Dask client for the scheduler at ``address``."""
    from distributed import Client

    return Client(address, timeout=timeout, set_as_default=False)


class LocalProcesses:
    """A real Dask cluster on this machine: ``dask scheduler`` and ``workers`` processes of
    ``currents worker`` (one Dask thread, ``threads`` PoCL threads each) on 127.0.0.1, for
    tests, benchmarks and trying the cluster path without a second machine.

        with LocalProcesses(workers=2) as cluster:
            settings = Settings(dask_scheduler=cluster.address)
    """

    def __init__(self, workers: int = 2, threads: int = 1, timeout: float = 120.0):
        self.n_workers, self.threads, self.timeout = workers, threads, timeout
        self.address = ""
        self.scheduler: subprocess.Popen[bytes] | None = None
        self.workers: list[subprocess.Popen[bytes]] = []

    def __enter__(self) -> LocalProcesses:
        import os
        import socket
        import subprocess
        import sys

        with socket.socket() as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        self.address = f"tcp://127.0.0.1:{port}"
        quiet: dict[str, Any] = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL, "start_new_session": True}
        self.scheduler = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "distributed.cli.dask_scheduler",
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
                "--no-dashboard",
            ],
            **quiet,
        )
        env = dict(os.environ, POCL_MAX_PTHREAD_COUNT=str(self.threads))
        for k in range(self.n_workers):
            self.workers.append(
                subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "service",
                        "worker",
                        self.address,
                        "--name",
                        f"w{k}",
                        "--host",
                        "127.0.0.1",
                    ],
                    env=env,
                    **quiet,
                )
            )
        try:
            with connect(self.address, timeout=60) as client:
                client.wait_for_workers(self.n_workers, timeout=self.timeout)
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc) -> None:
        import os
        import signal
        import subprocess

        procs = [p for p in [self.scheduler, *self.workers] if p is not None]
        for p in reversed(procs):
            try:
                os.killpg(p.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()

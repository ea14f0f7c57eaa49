"""What the routers share: settings, store, device, a cache of loaded shapes, the last few
distances, counters."""

from __future__ import annotations

import collections
import dataclasses
import threading

from ..compute.device import Device
from ..domain.errors import NotFound, StoreFull, TooManyJobs
from ..domain.shapes import Shape
from ..jobs.distances import RecentDistances
from ..jobs.runner import JobRunner
from ..jobs.spectra import StoredSpectra
from ..jobs.warmup import Warmup
from ..settings import Settings
from ..store.database import Store
from .device_queue import DeviceQueue


class ShapeCache:
    """Shapes loaded from the store (with their representations), most recent kept."""

    def __init__(self, store: Store, size: int = 256):
        self.store, self.size = store, size
        self._items: collections.OrderedDict[str, Shape] = collections.OrderedDict()
        self._lock = threading.Lock()

    def get(self, sid: str) -> Shape:
        with self._lock:
            shape = self._items.get(sid)
            if shape is not None:
                self._items.move_to_end(sid)
                return shape
        shape = self.store.load_shape(sid)
        if shape is None:
            raise NotFound("shape", sid)
        with self._lock:
            self._items[sid] = shape
            while len(self._items) > self.size:
                self._items.popitem(last=False)
        return shape

    def forget(self, sid: str) -> None:
        with self._lock:
            self._items.pop(sid, None)


@dataclasses.dataclass
class AppContext:
    settings: Settings
    store: Store
    device: Device
    shapes: ShapeCache
    jobs: JobRunner
    queue: DeviceQueue
    spectra: StoredSpectra
    warmup: Warmup | None = None  # the start-up's kernel builds (None: CURRENTS_WARM_KERNELS off)
    counters: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    recent: RecentDistances = dataclasses.field(default_factory=RecentDistances)

    def check_jobs(self, owner: str) -> None:
        """429 when ``owner`` already has CURRENTS_MAX_JOBS_PER_OWNER jobs queued or running."""
        limit = self.settings.max_jobs_per_owner
        if (n := self.store.count_active_jobs(owner)) >= limit:
            raise TooManyJobs(
                f"{n} of your jobs are queued or running, the most one key may have at once "
                f"(CURRENTS_MAX_JOBS_PER_OWNER = {limit}): wait for some to end, or cancel some",
                retry_after=10,
            )

    def check_quota(self, adds_mb: float = 0.0, what: str = "this") -> None:
        """507 when the store already holds its quota (CURRENTS_MAX_STORE_MB), or would pass
        it with the ``adds_mb`` that ``what`` will keep."""
        quota = self.settings.max_store_mb
        if quota is None:
            return
        used = self.store.size_mb()
        if used >= quota or used + adds_mb > quota:
            more = f"; {what} would add about {adds_mb:.1f} MiB" if adds_mb else ""
            raise StoreFull(
                f"the store holds {used:.1f} MiB, its quota is {quota:g} MiB "
                f"(CURRENTS_MAX_STORE_MB){more}: delete shapes or jobs first"
            )

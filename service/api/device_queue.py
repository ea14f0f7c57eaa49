"""The queue in front of the device: synchronous distances wait for it on the event loop, at
most ``CURRENTS_MAX_QUEUED`` of them, and one whose client left gives up its place."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

from fastapi import Request

from ..domain.errors import Busy

T = TypeVar("T")


class ClientGone(Exception):
    """The client disconnected while its request waited: nothing is computed."""


class DeviceQueue:
    """Distances wait for the device here, on the event loop (not in the thread pool, so
    that /health and the rest stay answered), at most ``limit`` of them; a waiting request
    whose client went away leaves the queue."""

    def __init__(self, limit: int):
        self.limit, self.waiting = limit, 0
        self._lock = asyncio.Lock()
        # the one thread the distances run on, one at a time (the lock): handing work to it
        # and back costs less than the shared thread pool's hops
        self._thread = ThreadPoolExecutor(1, thread_name_prefix="currents-device")

    def close(self) -> None:
        self._thread.shutdown(wait=False)

    async def run(self, request: Request, fn: Callable[[], T]) -> T:
        if self.waiting >= self.limit:
            raise Busy(
                f"{self.waiting} distances are waiting for the device (CURRENTS_MAX_QUEUED = {self.limit}): "
                "try again shortly, or submit large work as a job",
                retry_after=2,
            )
        self.waiting += 1
        waited = self._lock.locked()
        try:
            if not waited:  # nobody ahead: no timed wait (a task and a timer)
                await self._lock.acquire()
            else:
                while True:
                    try:
                        await asyncio.wait_for(self._lock.acquire(), timeout=0.1)
                        break
                    except TimeoutError:
                        if await request.is_disconnected():
                            raise ClientGone from None
        finally:
            self.waiting -= 1
        try:
            if waited and await request.is_disconnected():  # it may have left while it waited
                raise ClientGone
            return await asyncio.get_running_loop().run_in_executor(self._thread, fn)
        finally:
            self._lock.release()

"""A job's end, told to the requests waiting for it (``GET /jobs/{id}?wait=``) without
holding a thread each: a waiter is a future of its event loop, set from the runner's thread.

A waiter learns only that some job ended and reads its own job's status again; an end it
was not woken for (written by another process, say) is seen at its next look (``RECHECK_S``).
"""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Awaitable, Callable

RECHECK_S = 1.0  # the longest a waiter sleeps between looks at the store
ENDED = ("succeeded", "failed", "cancelled")


class JobEndings:
    """Futures to wake at the next job's end, each on its own event loop."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._waiters: set[tuple[asyncio.AbstractEventLoop, asyncio.Future[None]]] = set()
        self.closed = False  # the server stops: waits end at once (its shutdown waits for open requests)

    def close(self) -> None:
        """The server stops: every waiter is woken, and later waits return at once."""
        self.closed = True
        self.ended()

    def ended(self) -> None:
        """A job ended (any way): wake every waiter. Called from any thread."""
        with self._lock:
            waiters, self._waiters = self._waiters, set()
        for loop, future in waiters:
            try:
                loop.call_soon_threadsafe(_wake, future)
            except RuntimeError:  # its loop closed: nobody waits there any more
                pass

    async def until_ended(self, job: dict, read: Callable[[], Awaitable[dict]], timeout: float) -> dict:
        """``job`` (a store record) as ``read()`` gives it again once it has ended, or when
        ``timeout`` s have passed or the server stops: the latest read."""
        deadline = time.monotonic() + timeout
        while job["status"] not in ENDED and not self.closed:
            left = deadline - time.monotonic()
            if left <= 0:
                break
            # made before the read: an end between the read and the wait still wakes it
            future = self._waiter()
            try:
                job = await read()
                if job["status"] not in ENDED:
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(asyncio.shield(future), min(left, RECHECK_S))
            finally:
                with self._lock:
                    self._waiters.discard((future.get_loop(), future))
        return job

    def _waiter(self) -> asyncio.Future[None]:
        """A future of the running loop, set at the next end (at once after a close)."""
        loop = asyncio.get_running_loop()
        future: asyncio.Future[None] = loop.create_future()
        with self._lock:
            self._waiters.add((loop, future))
        if self.closed:  # after the add: a close between the two has woken it, or this does
            _wake(future)
        return future


def _wake(future: asyncio.Future[None]) -> None:
    if not future.done():
        future.set_result(None)

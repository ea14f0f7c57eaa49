"""A job's end, told to the requests waiting for it (``GET /jobs/{id}?wait=``) without
holding a thread each: a waiter is a future of its event loop, set from the runner's thread.

A waiter learns only that some job ended and reads its own job's status again; an end it
was not woken for (written by another process, say) is seen at its next look (``RECHECK_S``).
"""

from __future__ import annotations

import asyncio
import threading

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

    def waiter(self) -> asyncio.Future[None]:
        """A future of the running loop set at the next end; make it before looking at the
        job's status, so that an end between the look and the wait is not missed."""
        loop = asyncio.get_running_loop()
        future: asyncio.Future[None] = loop.create_future()
        with self._lock:
            self._waiters.add((loop, future))
        if self.closed:  # after the add: a close between the two has woken it, or this does
            _wake(future)
        return future

    async def wait(self, future: asyncio.Future[None], timeout: float) -> None:
        """Until ``future`` (a ``waiter``) is set or ``timeout`` s have passed."""
        try:
            await asyncio.wait_for(asyncio.shield(future), max(0.0, timeout))
        except TimeoutError:
            pass

    def forget(self, future: asyncio.Future[None]) -> None:
        """``future`` is waited for no more (set or not)."""
        with self._lock:
            self._waiters.discard((future.get_loop(), future))


def _wake(future: asyncio.Future[None]) -> None:
    if not future.done():
        future.set_result(None)

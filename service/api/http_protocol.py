"""uvicorn's HTTP/1.1 protocol with the connection rules that keep real clients served while
others connect and stall (slowloris), from one address or many:

- a request's headers must arrive within CURRENTS_HEADER_TIMEOUT seconds of its first byte
  (or of connecting), whatever uvicorn's keep-alive timer does;
- one client address holds at most CURRENTS_MAX_CONNECTIONS_PER_CLIENT connections (a new
  one beyond is closed at once);
- when CURRENTS_MAX_CONNECTIONS are open, a new connection takes the place of the oldest
  one that is waiting for headers and has never been answered (then of the oldest idle
  keep-alive one): connections that stall cannot fill the pool, however fast they come
  back. Only when every connection is in a request is the new one answered 503.

The body's deadline is the app's (``api.limits``).
"""

from __future__ import annotations

import collections
import json

from uvicorn.protocols.http.h11_impl import H11Protocol

from .problems import problem


def _refusal(detail: str) -> bytes:
    """A whole 503 problem answer, written before closing a connection that is not let in."""
    body = json.dumps(problem(503, "Service unavailable", detail, "busy"))
    return (
        b"HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/problem+json\r\nretry-after: 1\r\n"
        b"connection: close\r\ncontent-length: " + str(len(body)).encode() + b"\r\n\r\n" + body.encode()
    )


BUSY_RESPONSE = _refusal("every connection is in a request (CURRENTS_MAX_CONNECTIONS): try again")
CROWDED_RESPONSE = _refusal(
    "this address has as many connections open as one may (CURRENTS_MAX_CONNECTIONS_PER_CLIENT)"
)


class Pool:
    """The open connections of one server, in the order they came, and their count by
    client address."""

    def __init__(self, max_total: int, max_per_client: int):
        self.max_total, self.max_per_client = max_total, max_per_client
        self.open: dict[GuardedH11Protocol, None] = {}  # insertion-ordered: oldest first
        self.by_client: collections.Counter[str] = collections.Counter()
        self.refused = self.evicted = 0

    def admit(self, conn: GuardedH11Protocol) -> bool:
        """Whether ``conn`` may stay open (room is made for it when there is none)."""
        if self.by_client[conn.address] >= self.max_per_client:
            self.refused += 1
            return False
        if len(self.open) >= self.max_total:
            victim = self._victim()
            if victim is None:
                self.refused += 1
                return False
            self.evicted += 1
            victim.drop("the pool of connections is full and this one waited longest for its headers")
            self.release(victim)
        self.open[conn] = None
        self.by_client[conn.address] += 1
        return True

    def _victim(self) -> GuardedH11Protocol | None:
        idle = None
        for conn in self.open:
            if conn.waiting():
                if not conn.served:
                    return conn  # the oldest that never sent a whole request
                idle = idle or conn
        return idle

    def release(self, conn: GuardedH11Protocol) -> None:
        if self.open.pop(conn, False) is None:
            self.by_client[conn.address] -= 1
            if self.by_client[conn.address] <= 0:
                del self.by_client[conn.address]


class GuardedH11Protocol(H11Protocol):
    """H11Protocol under a ``Pool`` and a header deadline (``guarded_protocol`` sets both)."""

    pool: Pool
    header_timeout: float
    _header_timer = None
    served = 0
    address = ""

    def waiting(self) -> bool:
        """Between requests: no request in flight (headers not yet all in, or idle)."""
        return self.cycle is None or self.cycle.response_complete

    def _arm(self) -> None:
        if self._header_timer is None:
            self._header_timer = self.loop.call_later(self.header_timeout, self._headers_too_slow)

    def _disarm(self) -> None:
        if self._header_timer is not None:
            self._header_timer.cancel()
            self._header_timer = None

    def _headers_too_slow(self) -> None:
        self._header_timer = None
        if self.waiting():
            self.drop(f"its request headers took over {self.header_timeout:.0f} s")

    def drop(self, why: str) -> None:
        if not self.transport.is_closing():
            self.logger.info("closing a connection from %s: %s", self.address or "?", why)
            self.transport.close()

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        self.address = self.client[0] if self.client else ""
        if not self.pool.admit(self):
            crowded = self.pool.by_client[self.address] >= self.pool.max_per_client
            transport.write(CROWDED_RESPONSE if crowded else BUSY_RESPONSE)
            transport.close()
            return
        self._arm()

    def data_received(self, data: bytes) -> None:
        if self.waiting():
            self._arm()
        super().data_received(data)
        if not self.waiting():
            self._disarm()  # the headers are in: the request runs

    def on_response_complete(self) -> None:
        self.served += 1
        super().on_response_complete()

    def connection_lost(self, exc) -> None:
        self._disarm()
        self.pool.release(self)
        super().connection_lost(exc)


def guarded_protocol(header_timeout: float, max_connections: int, max_per_client: int) -> type[GuardedH11Protocol]:
    """A protocol class for ``uvicorn.run(http=...)`` with its own ``Pool`` (one a server)."""
    return type(
        "GuardedH11Protocol",
        (GuardedH11Protocol,),
        {"pool": Pool(max_connections, max_per_client), "header_timeout": header_timeout},
    )

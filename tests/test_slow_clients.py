"""Slow clients deny nobody: 500 connections from 50 addresses that send their headers a
byte at a time (or nothing), coming back as soon as they are closed, while a real client's
requests are answered (at least 95%; an adversarial review saw every one a 503 for a
minute). A real ``currents serve`` on loopback; every load bounded in count and time."""

import asyncio
import contextlib
import socket
import threading
import time

import httpx
import pytest

from helpers import Server, free_port

pytestmark = pytest.mark.slow


class SlowLoad:
    """``n`` connections from 127.0.0.2.. (``addresses`` of them) to ``port``: each sends a
    request line and then one header byte a second (``nothing``: not a byte), and connects
    again as soon as it is closed, until ``stop()``, or ``limit_s`` seconds at most."""

    def __init__(self, port: int, n: int = 500, addresses: int = 50, nothing: bool = False, limit_s: float = 120):
        self.port, self.n, self.addresses, self.nothing, self.limit_s = port, n, addresses, nothing, limit_s
        self.connects = 0
        self.open = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    def __enter__(self):
        self._thread.start()
        deadline = time.monotonic() + 30
        while self.connects < self.n and time.monotonic() < deadline:
            time.sleep(0.05)
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(30)

    async def _one(self, k: int) -> None:
        source = f"127.0.0.{2 + k % self.addresses}"
        end = time.monotonic() + self.limit_s
        while not self._stop.is_set() and time.monotonic() < end:
            writer = None
            try:
                reader, writer = await asyncio.open_connection("127.0.0.1", self.port, local_addr=(source, 0))
                self.connects += 1
                self.open += 1
                if not self.nothing:
                    writer.write(b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
                while not self._stop.is_set() and time.monotonic() < end:
                    with contextlib.suppress(asyncio.TimeoutError):
                        if await asyncio.wait_for(reader.read(1000), 1.0) == b"":
                            break  # closed by the server: come back at once
                    if not self.nothing:
                        writer.write(b"a")
                        await writer.drain()
            except (OSError, ConnectionError):
                await asyncio.sleep(0.01)
            finally:
                if writer is not None:
                    self.open -= 1
                    writer.close()

    async def _main(self) -> None:
        await asyncio.gather(*(self._one(k) for k in range(self.n)))


def real_requests(url: str, n: int = 100) -> tuple[int, list[float]]:
    """``n`` requests from 127.0.0.1, each on a connection of its own: (answered 200, times)."""
    ok, times = 0, []
    for k in range(n):
        t0 = time.monotonic()
        try:
            with httpx.Client(timeout=5) as client:
                r = client.get(url + ("/health" if k % 2 else "/shapes"))
                ok += r.status_code == 200
        except httpx.HTTPError:
            pass
        times.append(time.monotonic() - t0)
    return ok, times


@pytest.mark.parametrize("nothing", [False, True], ids=["slow-headers", "silent"])
def test_a_real_client_is_served_under_500_slow_connections(tmp_path, nothing):
    port = free_port()
    with Server(tmp_path, port) as server, SlowLoad(port, nothing=nothing) as load:
        time.sleep(1.0)  # the pool (256) is full of them
        ok, times = real_requests(server.url)
        connects = load.connects
    assert connects >= 500
    assert ok >= 95, (ok, sorted(times)[-5:])
    print(f"answered {ok}/100, slowest {max(times):.2f} s, slow connections made {connects}")


def test_one_address_holds_a_bounded_number_of_connections(tmp_path):
    port = free_port()
    with Server(tmp_path, port, CURRENTS_MAX_CONNECTIONS_PER_CLIENT="8"):
        socks = []
        for _ in range(12):
            s = socket.socket()
            s.bind(("127.0.0.9", 0))
            s.connect(("127.0.0.1", port))
            socks.append(s)
        time.sleep(0.5)
        refused = 0
        for s in socks:
            s.settimeout(0.2)
            try:
                answer = s.recv(1000)
                refused += answer.startswith(b"HTTP/1.1 503") and b"CURRENTS_MAX_CONNECTIONS_PER_CLIENT" in answer
            except TimeoutError:
                pass
            s.close()
        assert refused == 4
        # another address is served meanwhile
        assert httpx.get(f"http://127.0.0.1:{port}/health", timeout=5).status_code == 200

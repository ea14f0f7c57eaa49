"""uvicorn's HTTP/1.1 protocol with a deadline for a request's headers: a connection that
stalls mid-header (slowloris) is closed after CURRENTS_HEADER_TIMEOUT seconds, whatever
uvicorn's keep-alive timer does. (The body's deadline is the app's: ``api.limits``.)"""

from __future__ import annotations

from uvicorn.protocols.http.h11_impl import H11Protocol


def timed_protocol(header_timeout: float) -> type[H11Protocol]:
    """An H11Protocol class whose connections must send a request's headers within
    ``header_timeout`` seconds of their first byte (or of connecting)."""

    class TimedH11Protocol(H11Protocol):
        _header_timer = None

        def _between_requests(self) -> bool:
            return self.cycle is None or self.cycle.response_complete

        def _arm(self) -> None:
            if self._header_timer is None:
                self._header_timer = self.loop.call_later(header_timeout, self._headers_too_slow)

        def _disarm(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _headers_too_slow(self) -> None:
            self._header_timer = None
            if self._between_requests() and not self.transport.is_closing():
                self.logger.info("closing a connection whose request headers took over %.0f s", header_timeout)
                self.transport.close()

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._arm()

        def data_received(self, data: bytes) -> None:
            if self._between_requests():
                self._arm()
            super().data_received(data)
            if not self._between_requests():
                self._disarm()  # the headers are in: the request runs

        def connection_lost(self, exc) -> None:
            self._disarm()
            super().connection_lost(exc)

    return TimedH11Protocol

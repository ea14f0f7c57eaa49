"""Upload size limit, enforced before the body is read: from Content-Length when the client
sends one, else while the body streams in."""

from __future__ import annotations

import asyncio

from .problems import send_problem


class _TooLarge(Exception):
    pass


class BodyLimit:
    """Pure ASGI middleware: 413 with a problem+json body for requests over ``max_mb`` MiB."""

    def __init__(self, app, max_mb: float, timeout: float = 30.0):
        self.app, self.max_mb, self.timeout = app, max_mb, timeout
        self.max_bytes = int(max_mb * 2**20)

    async def _slow(self, send) -> None:
        await send_problem(
            send,
            408,
            "Request timeout",
            f"the request body paused for over {self.timeout:g} s (CURRENTS_BODY_TIMEOUT)",
            "body-timeout",
            close=True,
        )

    async def _reject(self, send) -> None:
        await send_problem(
            send,
            413,
            "Payload too large",
            f"the request body is larger than the limit of {self.max_mb:g} MiB (CURRENTS_MAX_UPLOAD_MB)",
            "too-large",
            close=True,
        )

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    too_big = int(value) > self.max_bytes
                except ValueError:
                    too_big = False
                if too_big:
                    return await self._reject(send)
        seen = 0
        started = rejected = body_done = False

        async def limited_receive():
            nonlocal seen, rejected, body_done
            if rejected:
                return {"type": "http.disconnect"}
            if body_done:  # waiting for a disconnect, not for a body: no deadline
                return await receive()
            try:
                message = await asyncio.wait_for(receive(), self.timeout)
            except TimeoutError:
                rejected = True
                if not started:
                    await self._slow(send)
                raise _TooLarge from None
            if message["type"] == "http.request":
                body_done = not message.get("more_body", False)
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    # answer 413 now, whatever the route does with the body (FastAPI would
                    # turn an error here into a 400), and tell the route the client left
                    rejected = True
                    if not started:
                        await self._reject(send)
                    raise _TooLarge
            return message

        async def tracking_send(message):
            nonlocal started
            if rejected:
                return  # the 413 has been sent
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except _TooLarge:
            pass
        except Exception:
            if not rejected:
                raise

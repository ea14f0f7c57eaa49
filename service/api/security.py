"""Who may do what: optional API keys (Bearer tokens; shapes and jobs belong to the key
that made them), allowed Host headers against DNS rebinding, no state change from a
cross-site browser form. One pure ASGI middleware in front of the app, and the caller's
identity for the routers (``deps.Caller``)."""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import json
from pathlib import Path

from ..settings import Settings

# no key needed: no data in them (the page asks for data through the API, with the key)
PUBLIC = ("/health", "/docs", "/redoc", "/docs-assets", "/openapi.json", "/web")
UNSAFE = {"POST", "PUT", "PATCH", "DELETE"}


def digest(key: str) -> str:
    return hashlib.sha256(key.encode()).hexdigest()


@dataclasses.dataclass(frozen=True)
class Caller:
    """owner: whose shapes and jobs a request makes ("" without keys); sees: the owner
    whose resources it may read (None: all, an administrator's or a service without keys)."""

    owner: str
    sees: str | None


class Keys:
    """The configured keys, as SHA-256 digests (CURRENTS_API_KEYS, CURRENTS_API_KEYS_FILE,
    CURRENTS_ADMIN_KEYS)."""

    def __init__(self, settings: Settings):
        users = {digest(k) for k in _split(settings.api_keys)}
        if settings.api_keys_file:
            lines = Path(settings.api_keys_file).read_text().splitlines()
            users |= {line.strip().lower() for line in lines if line.strip() and not line.startswith("#")}
        self.admins = {digest(k) for k in _split(settings.admin_keys)}
        self.users = users | self.admins
        self.enabled = bool(self.users)

    def caller(self, authorization: str | None) -> Caller | None:
        """The caller a request's Authorization header names (None: no valid key)."""
        if not self.enabled:
            return Caller(owner="", sees=None)
        if not authorization or not authorization.lower().startswith("bearer "):
            return None
        d = digest(authorization[7:].strip())
        if not any(hmac.compare_digest(d, u) for u in self.users):
            return None
        return Caller(owner=d, sees=None if d in self.admins else d)


def _split(value: str | None) -> list[str]:
    return [v.strip() for v in (value or "").split(",") if v.strip()]


class Guard:
    """Pure ASGI middleware: Host, cross-site and key checks before any route runs;
    problem+json 400 / 403 / 401."""

    def __init__(self, app, settings: Settings):
        self.app = app
        self.keys = Keys(settings)
        self.hosts = {h.lower() for h in _split(settings.allowed_hosts)}

    async def _problem(self, send, status: int, title: str, code: str, detail: str, headers=()):
        body = json.dumps({"type": f"/problems/{code}", "title": title, "status": status, "detail": detail}).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/problem+json"),
                                (b"content-length", str(len(body)).encode()), *headers]})  # fmt: skip
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", ())}
        host = headers.get("host", "")
        name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
        if "*" not in self.hosts and name.lower() not in self.hosts:
            return await self._problem(send, 400, "Bad request", "host-not-allowed",
                                       f"the Host header {host[:80]!r} is not one this service answers to "
                                       "(CURRENTS_ALLOWED_HOSTS)")  # fmt: skip
        if scope["method"] in UNSAFE and _cross_site(headers, host):
            return await self._problem(send, 403, "Forbidden", "cross-site",
                                       "a request from another site's page may not change anything here")  # fmt: skip
        path = scope.get("path", "")
        caller = self.keys.caller(headers.get("authorization"))
        if caller is None and path != "/" and not any(path == p or path.startswith(p + "/") for p in PUBLIC):
            return await self._problem(send, 401, "Unauthorized", "unauthorized",
                                       "this service needs an API key: send Authorization: Bearer <key>",
                                       [(b"www-authenticate", b'Bearer realm="currents"')])  # fmt: skip
        scope.setdefault("state", {})["caller"] = caller or Caller(owner="", sees="")
        return await self.app(scope, receive, send)


def _cross_site(headers: dict, host: str) -> bool:
    """A browser's request from a page of another origin (curl and clients send neither)."""
    if headers.get("sec-fetch-site") == "cross-site":
        return True
    origin = headers.get("origin")
    if not origin or origin == "null":
        return origin == "null"
    return origin.split("://", 1)[-1].rstrip("/").lower() != host.lower()

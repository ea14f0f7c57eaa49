"""Who may do what: optional API keys (Bearer tokens; shapes and jobs belong to the key
that made them), allowed Host headers against DNS rebinding, no state change from a
cross-site browser form. One pure ASGI middleware in front of the app, and the caller's
identity for the routers (``deps.Caller``)."""

from __future__ import annotations

import dataclasses
import hashlib
import hmac
import re
from pathlib import Path

from ..domain.errors import CurrentsError
from ..settings import Settings
from .problems import send_problem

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


class BadKeys(CurrentsError):
    """Keys were asked for (a setting names some) and none is usable: the service refuses
    to start rather than answer everyone."""

    code, title = "bad-keys", "Unusable API keys"


class BadTLS(CurrentsError):
    code, title = "bad-tls", "Unusable TLS files"


def tls_files(settings: Settings) -> tuple[str | None, str | None]:
    """uvicorn's ``ssl_certfile`` and ``ssl_keyfile`` from CURRENTS_TLS_CERT and
    CURRENTS_TLS_KEY (both None: plain HTTP). ``BadTLS`` unless both are set, readable, and the key
    is the certificate's: a server asked for HTTPS never starts on plain HTTP, nor fails
    later with a traceback."""
    import ssl

    cert, key = settings.tls_cert, settings.tls_key
    if cert is None and key is None:
        return None, None
    if cert is None or key is None:
        names = ("CURRENTS_TLS_CERT", "CURRENTS_TLS_KEY")
        given, missing = names if key is None else names[::-1]
        raise BadTLS(f"{given} is set but {missing} is not: HTTPS needs both the certificate and its key")
    try:
        ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER).load_cert_chain(str(cert), str(key))
    except FileNotFoundError as exc:
        raise BadTLS(f"CURRENTS_TLS_CERT or CURRENTS_TLS_KEY: no file {exc.filename}") from None
    except (ssl.SSLError, OSError) as exc:
        raise BadTLS(
            f"CURRENTS_TLS_CERT {cert} and CURRENTS_TLS_KEY {key} are not a PEM certificate and its key ({exc})"
        ) from None
    return str(cert), str(key)


HEX_DIGEST = re.compile(r"[0-9a-f]{64}")


class Keys:
    """The configured keys, as SHA-256 digests (CURRENTS_API_KEYS, CURRENTS_API_KEYS_FILE,
    CURRENTS_ADMIN_KEYS). ``BadKeys`` when any of them is set and no user key results (a
    file that is missing, or holds only comments; a list of blanks), or when a file's line
    is not a digest: a setting that asked for keys never leaves the service open."""

    def __init__(self, settings: Settings):
        users = {digest(k) for k in _split(settings.api_keys)}
        if settings.api_keys_file:
            users |= read_digests(Path(settings.api_keys_file))
        self.admins = {digest(k) for k in _split(settings.admin_keys)}
        self.users = users | self.admins
        self.enabled = bool(self.users)
        asked = [
            n
            for n, v in (
                ("CURRENTS_API_KEYS", settings.api_keys),
                ("CURRENTS_API_KEYS_FILE", settings.api_keys_file),
                ("CURRENTS_ADMIN_KEYS", settings.admin_keys),
            )
            if v is not None
        ]
        if asked and not self.enabled:
            raise BadKeys(
                f"{' and '.join(asked)} set, but no API key in {'them' if len(asked) > 1 else 'it'}: "
                "refusing to serve without keys (unset it for an open service)"
            )
        if settings.admin_keys is not None and not self.admins:
            raise BadKeys("CURRENTS_ADMIN_KEYS is set, but holds no key")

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


def read_digests(path: Path) -> set[str]:
    """The SHA-256 hex digests of a keys file: one a line, ``#`` starting a comment (a whole
    line's or after the digest); ``BadKeys`` for a missing file or a line that is no digest."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else type(exc).__name__
        raise BadKeys(f"CURRENTS_API_KEYS_FILE {str(path)!r} cannot be read: {reason}") from None
    found = set()
    for number, line in enumerate(text.splitlines(), 1):
        value = line.split("#", 1)[0].strip().lower()
        if not value:
            continue
        if not HEX_DIGEST.fullmatch(value):
            raise BadKeys(
                f"CURRENTS_API_KEYS_FILE {str(path)!r}, line {number}: not a SHA-256 hex digest "
                '(64 hex digits; make one with: printf %s "$KEY" | sha256sum)'
            )
        found.add(value)
    return found


def _split(value: str | None) -> list[str]:
    return [v.strip() for v in (value or "").split(",") if v.strip()]


class Guard:
    """Pure ASGI middleware: Host, cross-site and key checks before any route runs;
    problem+json 400 / 403 / 401."""

    def __init__(self, app, settings: Settings, keys: Keys | None = None):
        self.app = app
        self.keys = keys or Keys(settings)
        self.hosts = {h.lower() for h in _split(settings.allowed_hosts)}

    async def _problem(self, send, status: int, title: str, code: str, detail: str, headers=()):
        await send_problem(send, status, title, detail, code, headers)

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", ())}
        host = headers.get("host", "")
        name = host_name(host)
        if name is None or ("*" not in self.hosts and name not in self.hosts):
            return await self._problem(
                send,
                400,
                "Bad request",
                "host-not-allowed",
                f"the Host header {host[:80]!r} is not one this service answers to (CURRENTS_ALLOWED_HOSTS)",
            )
        if scope["method"] in UNSAFE and _cross_site(headers, host):
            return await self._problem(
                send, 403, "Forbidden", "cross-site", "a request from another site's page may not change anything here"
            )
        path = scope.get("path", "")
        caller = self.keys.caller(headers.get("authorization"))
        if caller is None and path != "/" and not any(path == p or path.startswith(p + "/") for p in PUBLIC):
            return await self._problem(
                send,
                401,
                "Unauthorized",
                "unauthorized",
                "this service needs an API key: send Authorization: Bearer <key>",
                [(b"www-authenticate", b'Bearer realm="currents"')],
            )
        scope.setdefault("state", {})["caller"] = caller or Caller(owner="", sees="")
        return await self.app(scope, receive, send)


HOST = re.compile(
    r"(?P<name>\[[0-9a-fA-F:.]+\]|[A-Za-z0-9](?:[A-Za-z0-9.-]{0,251}[A-Za-z0-9])?)(?::(?P<port>[0-9]{1,5}))?"
)


def host_name(host: str) -> str | None:
    """The name of a Host header (lower case, without its port), or None when the header is
    no host[:port] at all (``a:1@b``, ``a:abc``, a port over 65535, spaces...)."""
    m = HOST.fullmatch(host)
    if m is None or (m["port"] is not None and int(m["port"]) > 65535):
        return None
    return m["name"].lower()


def _cross_site(headers: dict, host: str) -> bool:
    """A browser's request from a page of another origin (curl and clients send neither)."""
    if headers.get("sec-fetch-site") == "cross-site":
        return True
    origin = headers.get("origin")
    if not origin or origin == "null":
        return origin == "null"
    return origin.split("://", 1)[-1].rstrip("/").lower() != host.lower()

"""The service's door, as pure ASGI middleware so that it decides before any route runs and
before any body is parsed (docs/service.md "Security"):

1. `Host` must be one of the allowed hosts (default localhost, 127.0.0.1, [::1] and the bind
   address; `hil serve --allowed-host`), else 421: no page of another site reaches the
   service through DNS rebinding. WebSockets also need an allowed `Origin` (`origin_allowed`).
2. Every call that changes anything needs `Authorization: Bearer TOKEN`: none 401, one that
   is not known 403, a viewer token 403 (read-only; it may ask for a stream ticket, which
   only lets it read). Reads (GET, HEAD) are open while the service is bound to loopback and
   need a token (a viewer's will do) when it is bound beyond. `/api/health`, the `/docs`
   page, its assets and the OpenAPI document are always open (they hold no data); `POST
   /api/estop` needs no token, ever (its reset does).
3. A body is read here, counted on the bytes that arrive (a chunked upload too), and refused
   with 413 past the limit (1 MiB by default) before the route sees any of it.

Tokens: the service's own (HIL_TOKEN, or made at start and written to DATA_DIR/token, mode
0600; name `admin`), and the named tokens of `hil token NAME [--viewer]`, kept in the store
as SHA-256 digests. The token's name and the client's address go into the request's scope
(`scope["hil.who"]`) for the run history.
"""

import hashlib
import hmac
import ipaddress
import json
import os
import re
import secrets
from pathlib import Path
from urllib.parse import urlsplit

BODY_LIMIT = 1 << 20  # bytes
TOKEN_FILE = "token"
ADMIN, OPERATOR, VIEWER = "admin", "operator", "viewer"
ROLES = (OPERATOR, VIEWER)  # what `hil token` makes
READS = ("GET", "HEAD")
OPEN_PATHS = ("/api/health", "/docs", "/openapi.json", "/")  # "/": the console's page
OPEN_PREFIXES = ("/docs/", "/console/", "/vendor/uplot/")
ESTOP = "/api/estop"  # no token: a stop must never wait for one
ESTOP_RESET = "/api/estop/reset"  # a token, like every other write
# A stream ticket is asked for with POST, but it only lets its holder read: a viewer's will do.
STREAM_TICKET = re.compile(r"/api/runs/[^/]+/stream-ticket")


def digest(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def new_token() -> str:
    """A bearer token: 32 random bytes, URL-safe text."""
    return secrets.token_urlsafe(32)


def write_token(data_dir, token: str) -> Path:
    """DATA_DIR/token, readable and writable by its owner only (made so before the token is
    in it)."""
    path = Path(data_dir) / TOKEN_FILE
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(token + "\n")
    return path


def is_loopback(host: str) -> bool:
    """True for a loopback bind address (127.0.0.0/8, ::1, localhost)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def default_hosts(bind: str) -> tuple[str, ...]:
    """localhost, 127.0.0.1, [::1] and the bind address (a wildcard bind adds nothing: a
    lab's name for the machine goes in with --allowed-host)."""
    hosts = ["localhost", "127.0.0.1", "[::1]"]
    if bind not in ("0.0.0.0", "::", ""):
        hosts.append(f"[{bind}]" if ":" in bind and not bind.startswith("[") else bind)
    return tuple(dict.fromkeys(hosts))


def host_name(value: str) -> str:
    """A Host header's host without its port, lower case (`[::1]:8000` -> `[::1]`)."""
    value = value.strip().lower()
    if value.startswith("["):
        return value[:value.find("]") + 1] if "]" in value else value
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


def origin_allowed(origin: str | None, allowed_hosts) -> bool:
    """A WebSocket's `Origin`: absent (a script, not a browser page) or http(s) on one of the
    allowed hosts. The stream routes call it before they accept."""
    if origin is None:
        return True
    try:
        parts = urlsplit(origin)
    except ValueError:
        return False
    if parts.scheme not in ("http", "https") or not parts.hostname:
        return False
    return host_name(parts.netloc) in {h.lower() for h in allowed_hosts}


class TokenBook:
    """Who a bearer token is: the service's own token, or a named one of the store."""

    def __init__(self, admin_token: str, store):
        self._admin = digest(admin_token)
        self._store = store

    def who(self, token: str) -> dict | None:
        """{name, role} for a known token, None for an unknown one."""
        d = digest(token)
        if hmac.compare_digest(d, self._admin):
            return {"name": ADMIN, "role": ADMIN}
        return self._store.token(d)


def _headers(scope) -> dict[str, str]:
    return {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope["headers"]}


async def _reply(send, status: int, body: dict, extra=()):
    data = json.dumps(body).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"),
                            (b"content-length", str(len(data)).encode()), *extra]})
    await send({"type": "http.response.body", "body": data})


class Door:
    """The ASGI middleware of the module's docstring around `app`."""

    def __init__(self, app, *, tokens: TokenBook, allowed_hosts, loopback: bool,
                 body_limit: int = BODY_LIMIT):
        self.app = app
        self.tokens = tokens
        self.allowed_hosts = {h.lower() for h in allowed_hosts}
        self.loopback = loopback
        self.body_limit = body_limit

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = _headers(scope)
        if host_name(headers.get("host", "")) not in self.allowed_hosts:
            if scope["type"] == "websocket":
                return await send({"type": "websocket.close", "code": 1008})
            return await _reply(send, 421, {"error": "MisdirectedRequest", "detail": (
                f"Host {headers.get('host', '')!r} is not one of this service's hosts "
                "(hil serve --allowed-host adds one)")})
        client = scope.get("client")
        who = {"name": None, "role": None, "client": client[0] if client else None}
        scope["hil.who"] = who
        if scope["type"] == "websocket":
            if not origin_allowed(headers.get("origin"), self.allowed_hosts):
                return await send({"type": "websocket.close", "code": 1008})
            return await self.app(scope, receive, send)  # the stream route checks its ticket
        path, method = scope["path"], scope["method"]
        if path == ESTOP and method == "POST":  # always accepted: a token only names who
            self._check(headers.get("authorization"), False, who, True)
            return await self.app(scope, receive, send)  # its route reads no body
        write = method not in READS
        needs = self._needs(path, method, write)
        auth = headers.get("authorization")
        if needs or auth is not None:
            reads_only = not write or STREAM_TICKET.fullmatch(path) is not None
            refused = self._check(auth, needs, who, reads_only)
            if refused is not None:
                return await _reply(send, *refused)
        if not write:
            return await self.app(scope, receive, send)
        return await self._limited(scope, receive, send, headers)

    def _needs(self, path: str, method: str, write: bool) -> bool:
        if path in OPEN_PATHS or path.startswith(OPEN_PREFIXES):
            return write  # nothing writes there: a write is refused like any other
        return write or not self.loopback

    def _check(self, auth, needs: bool, who: dict, reads_only: bool):
        """None when the request may go on, else (status, body, headers) of the refusal."""
        scheme, _, token = (auth or "").partition(" ")
        if auth is None or scheme.lower() != "bearer" or not token.strip():
            if not needs:
                return None
            return 401, {"error": "Unauthorized", "detail": (
                "this call needs Authorization: Bearer TOKEN (the token hil serve printed, "
                "DATA_DIR/token, or one of hil token)")}, [(b"www-authenticate", b"Bearer")]
        found = self.tokens.who(token.strip())
        if found is None:
            return 403, {"error": "Forbidden", "detail": "the token is not one of this "
                                                         "service's"}, []
        if needs and not reads_only and found["role"] == VIEWER:
            return 403, {"error": "Forbidden", "detail": (
                f"token {found['name']!r} is a viewer's: it reads, it changes nothing")}, []
        who.update(name=found["name"], role=found["role"])
        return None

    async def _limited(self, scope, receive, send, headers):
        """Read the whole body here (at most the limit), then hand it to the app."""
        declared = headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.body_limit:
            return await self._too_large(send)
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return None
            body = message.get("body", b"")
            size += len(body)
            if size > self.body_limit:
                return await self._too_large(send)
            chunks.append(body)
            if not message.get("more_body", False):
                break
        whole, given = b"".join(chunks), False

        async def replay():
            nonlocal given
            if not given:
                given = True
                return {"type": "http.request", "body": whole, "more_body": False}
            return await receive()

        return await self.app(scope, replay, send)

    async def _too_large(self, send):
        await _reply(send, 413, {"error": "PayloadTooLarge", "detail": (
            f"the body is larger than the service's limit of {self.body_limit} bytes")},
            [(b"connection", b"close")])

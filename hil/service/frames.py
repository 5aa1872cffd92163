"""The live stream's service side (docs/stream.md): the stream's query parameters, and who may
open a stream (tickets, the Origin rule, the listening socket's send buffer). The frames
themselves are hil.stream_format's."""


import secrets
import socket
import threading
import time
from collections.abc import Iterable
from urllib.parse import urlsplit

from hil.errors import FieldError

SEND_BUFFER_BYTES = 128 << 10  # a connection's kernel send buffer (listening_socket)


# -- the query -------------------------------------------------------------------------------
def parse_query(params, columns: list[str], default: list[str]
                ) -> tuple[list[str], int, int | None, list[FieldError]]:
    """channels (among `columns`, `default` when none is named), decimation, from_tick from
    the query, and every error as {field, reason}."""
    errors = []
    known = [c for c in columns if c != "tick"]
    raw = params.get("channels")
    if raw is None:
        channels = list(default)
    else:
        channels = list(dict.fromkeys(c.strip() for c in raw.split(",") if c.strip()))
        unknown = [c for c in channels if c not in known]
        if not channels:
            errors.append(FieldError("channels", "no channel named (comma-separated names)"))
        elif unknown:
            errors.append(FieldError("channels", "unknown channel " + ", ".join(
                repr(c) for c in unknown[:5]) + (" ..." if len(unknown) > 5 else "")
                + " (GET /api/runs/{id}/symbols lists them)"))

    def integer(name, default, lo):
        text = params.get(name)
        if text is None:
            return default
        try:
            value = int(text)
        except ValueError:
            errors.append(FieldError(name, f"{text!r} is not an integer"))
            return default
        if value < lo:
            errors.append(FieldError(name, f"{value} is below {lo}"))
        return value

    decimation = integer("decimation", 1, 1)
    from_tick = integer("from_tick", None, 0)
    return channels, decimation, from_tick, errors


# -- tickets and origins ----------------------------------------------------------------------
class TicketStore:
    """Short-lived single-use tickets for WebSockets (a browser cannot set their headers):
    `issue(run_id, token_name)` after the caller's token was checked, `check(ticket, run_id)`
    when the WebSocket opens."""

    def __init__(self, ttl_s: float = 30.0):
        self.ttl_s = ttl_s
        self._tickets: dict[str, tuple[str, str, float]] = {}
        self._lock = threading.Lock()  # issued from request threads, checked in the loop

    def issue(self, run_id: str, token_name: str, ttl_s: float | None = None) -> str:
        """A new ticket for one stream of `run_id`, valid `ttl_s` seconds (default the
        store's)."""
        ticket = secrets.token_urlsafe(32)
        now = time.monotonic()
        with self._lock:
            self._tickets = {k: v for k, v in self._tickets.items() if v[2] > now}
            self._tickets[ticket] = (run_id, token_name,
                                     now + (self.ttl_s if ttl_s is None else ttl_s))
        return ticket

    def check(self, ticket: str | None, run_id: str) -> str | None:
        """The name of the token a ticket was issued to, using it up; None when it is unknown,
        used, expired or for another run."""
        if not ticket:
            return None
        with self._lock:
            entry = self._tickets.pop(ticket, None)
        if entry is None or entry[0] != run_id or entry[2] < time.monotonic():
            return None
        return entry[1]


def origin_allowed(origin: str | None, allowed_hosts: Iterable[str]) -> bool:
    """True for no Origin (not a browser) or one whose host is among `allowed_hosts`
    (names or addresses, IPv6 with or without brackets; any port)."""
    if origin is None:
        return True
    try:
        host = urlsplit(origin).hostname
    except ValueError:
        return False
    allowed = {h.strip("[]").lower() for h in allowed_hosts}
    return host is not None and host.lower() in allowed


def listening_socket(host: str, port: int, send_buffer_bytes: int = SEND_BUFFER_BYTES
                     ) -> socket.socket:
    """A bound, listening TCP socket whose connections have a fixed kernel send buffer (for
    uvicorn's `fd` or `Server.serve(sockets=...)`). Left to autotuning the buffer grows to
    megabytes, seconds of samples a client that stopped reading would get late instead of
    being told they were lost; fixed, a stream's hidden backlog is this buffer plus the
    client's receive buffer."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, send_buffer_bytes)  # inherited
    sock.bind((host.strip("[]"), port))
    sock.listen(128)
    return sock

"""The live stream's wire (docs/stream.md): binary sample frames and JSON text messages, the
stream's query parameters, and who may open a stream (tickets, the Origin rule, the listening
socket's send buffer).

A sample frame is a 32-byte header followed by the samples, all little-endian:

    offset  type     field
    0       4 bytes  magic b"HILS"
    4       uint16   version (1)
    6       uint16   kind (1: samples)
    8       int64    first tick (the tick of the first sample)
    16      uint32   n samples
    20      uint32   n channels (the ones chosen, the tick not counted)
    24      uint64   samples lost by this client so far (its total, this frame's excluded)
    32      float64  [n samples, 1 + n channels], row-major: each row the tick, then the
                     channels in the order of the start message

The header's length is a multiple of 8, so a browser views the samples in place
(`new Float64Array(buffer, 32)`). Text messages are JSON objects with a `type`: `start`, `end`
or `error` (`encode_message`).
"""

import json
import secrets
import socket
import struct
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from urllib.parse import urlsplit

import numpy as np

from hil.errors import FieldError

MAGIC = b"HILS"
VERSION = 1
KIND_SAMPLES = 1
HEADER = struct.Struct("<4sHHqIIQ")
HEADER_BYTES = HEADER.size  # 32
SAMPLE_DTYPE = np.dtype("<f8")
SEND_BUFFER_BYTES = 128 << 10  # a connection's kernel send buffer (listening_socket)


@dataclass
class SampleFrame:
    """One decoded frame: `samples` [n, 1 + n_channels] (column 0 the tick), `lost` the
    client's samples lost before it."""

    first_tick: int
    lost: int
    samples: np.ndarray

    @property
    def ticks(self) -> np.ndarray:
        return self.samples[:, 0].astype(np.int64)


def encode_frame(samples: np.ndarray, lost: int) -> bytes:
    """The frame of `samples` ([n, 1 + n_channels], tick first; n >= 1) with the client's
    lost count so far."""
    n, width = samples.shape
    head = HEADER.pack(MAGIC, VERSION, KIND_SAMPLES, int(samples[0, 0]), n, width - 1, lost)
    return head + samples.astype(SAMPLE_DTYPE, copy=False).tobytes()


def decode_frame(data: bytes) -> SampleFrame:
    """A binary frame's content; ValueError for bytes that are not a version-1 sample frame."""
    if len(data) < HEADER_BYTES:
        raise ValueError(f"a sample frame has at least {HEADER_BYTES} bytes, got {len(data)}")
    magic, version, kind, first, n, nch, lost = HEADER.unpack_from(data)
    if magic != MAGIC or version != VERSION or kind != KIND_SAMPLES:
        raise ValueError(f"not a version {VERSION} sample frame (magic {magic!r}, version "
                         f"{version}, kind {kind})")
    expect = HEADER_BYTES + n * (1 + nch) * SAMPLE_DTYPE.itemsize
    if len(data) != expect:
        raise ValueError(f"a frame of {n} samples x {nch} channels has {expect} bytes, "
                         f"got {len(data)}")
    samples = np.frombuffer(data, SAMPLE_DTYPE, offset=HEADER_BYTES).reshape(n, 1 + nch)
    return SampleFrame(first, lost, samples)


def encode_message(kind: str, **fields) -> str:
    """A text message: {"type": kind, ...fields}."""
    return json.dumps({"type": kind, **fields})


def decode(message: bytes | str) -> SampleFrame | dict:
    """One message as received: a SampleFrame for a binary frame, the dict of a text one."""
    if isinstance(message, str):
        return json.loads(message)
    return decode_frame(bytes(message))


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

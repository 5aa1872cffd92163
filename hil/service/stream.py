"""Live streams of a run's trace over WebSockets (docs/stream.md).

One `Broadcaster` per run reads the run's trace ring (hil.loop.ring.RingReader) and fans the
records out to every client of the run, each with its own channels, decimation and queue. A
client that asks for an earlier tick (`from_tick`) is first served from the trace file (the
recorder's, hil.loop.trace_file, read in bounded chunks), then from the broadcaster's recent
history (the records the recorder may not have flushed yet), then live, with no tick twice and
none left out: the replay follows the file until the history reaches back to the next tick it
wants, and joins the live fan-out in the same step (nothing runs in between on the event loop).

Each client's queue is bounded (`queue_s` seconds of samples): a client that does not keep up
loses its oldest queued samples, counted and reported in every frame's header and in the end
message, and neither the loop (the ring never waits for a reader) nor the other clients wait
for it. The stream ends with the run's end record (`end_record`), then closes.

`stream_router(resolve, allowed_hosts=..., tickets=...)` is the FastAPI side (tickets, the
Origin rule and the query's parsing are in hil.service.frames): the route
`WebSocket /api/runs/{run_id}/stream`, which refuses a foreign `Origin` and a missing or bad
ticket before the handshake completes (HTTP 403 / 401, a JSON body), an unknown run with 404,
and bad parameters after it with an `error` message and close code 4422.
"""

import asyncio
import json
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from fastapi import APIRouter, WebSocket
from fastapi.responses import JSONResponse
from starlette.websockets import WebSocketDisconnect

from hil.errors import NotFound, TraceFormatError
from hil.experiment.rundir import RunDirectory
from hil.loop.ring import RingReader
from hil.loop.trace_file import load_trace, read_header
from hil.service.frames import TicketStore, origin_allowed, parse_query
from hil.stream_format import encode_frame, encode_message

POLL_S = 0.01  # how often a broadcaster reads the ring (s): the stream's added latency
QUEUE_S = 0.5  # a client's queue: samples of this many seconds of ticks, oldest dropped
END_WAIT_S = 60.0  # how long the end record is waited for after the ring's last record (s)
START_WAIT_S = 60.0  # how long a stream waits for a run that has no ring yet (s)
CATCH_UP_S = 15.0  # how long a replay waits for the trace file to reach the history (s)
FILE_CHUNK_ROWS = 4096  # records per read of the trace file during a replay
HISTORY_BYTES = 16 << 20  # a broadcaster's recent records at most (bytes), at most a ring
FRAME_MAX_BYTES = 64 << 10  # a frame's samples at most (what a client may queue unread)
CLOSE_INVALID = 4422  # the close code for refused parameters (as HTTP 422)
END_KEYS = ("state", "fault", "fault_detail", "fault_tick", "stopped_by", "ticks")
FIXED_UNITS = {"t": "s", "compute_us": "us", "lateness_us": "us"}


# -- what a run's stream reads ----------------------------------------------------------------
@dataclass
class StreamSource:
    """A run as its stream sees it: the run directory (trace file, loop.json, summary.json)
    and `ring_name()`, the live ring's shared-memory name or None (not yet created, or the
    run's segments released)."""

    out: RunDirectory
    ring_name: Callable[[], str | None] = lambda: None

    @classmethod
    def of_session(cls, session) -> "StreamSource":
        """A run held by a hil.experiment.session.RunSession."""
        return cls(session.out, lambda: session.ring_name)

    @property
    def trace_path(self) -> Path:
        return self.out.trace

    def end_record(self) -> dict | None:
        """How the run ended (END_KEYS), once it has: the loop's result (loop.json), else the
        run record (summary.json, written also when the loop died); None before."""
        for path in (self.out.loop_result, self.out.summary):
            try:
                data = json.loads(path.read_text())
            except (OSError, ValueError):
                continue
            return {k: data.get(k) for k in END_KEYS}
        return None


def _wanted(first: int, stop: int, from_tick: int, decimation: int) -> int:
    """How many ticks of [first, stop) a client with this from_tick and decimation takes."""
    first = max(first, from_tick)
    return max(0, (stop - 1) // decimation - (first - 1) // decimation)


class Subscriber:
    """One client's selection (`index`: the record columns it gets, the tick first), its
    bounded queue of samples and its lost count."""

    def __init__(self, index: list[int], decimation: int, from_tick: int, limit: int):
        self.index = np.asarray(index)
        self.decimation = decimation
        self.next_tick = from_tick  # the first tick not yet queued or sent
        self.limit = max(1, limit)
        self.queue: deque[np.ndarray] = deque()
        self.queued = 0
        self.lost = 0
        self.done = False  # the run ended: nothing more will be offered
        self.wake = asyncio.Event()

    def select(self, records: np.ndarray) -> np.ndarray:
        """The rows of `records` this client wants, its columns only; moves next_tick on."""
        ticks = records[:, 0]
        keep = ticks >= self.next_tick
        if self.decimation > 1:
            keep &= ticks % self.decimation == 0
        if len(ticks):
            self.next_tick = max(self.next_tick, int(ticks[-1]) + 1)
        return records[keep][:, self.index]

    def offer(self, records: np.ndarray):
        rows = self.select(records)
        if not len(rows):
            return
        self.queue.append(rows)
        self.queued += len(rows)
        while self.queued > self.limit and len(self.queue) > 1:
            old = self.queue.popleft()
            self.queued -= len(old)
            self.lost += len(old)
        self.wake.set()

    def skip(self, first: int, stop: int):
        """Ticks [first, stop) are gone before anyone could send them: count those wanted."""
        self.lost += _wanted(first, stop, self.next_tick, self.decimation)
        self.next_tick = max(self.next_tick, stop)

    def take(self, max_rows: int) -> np.ndarray | None:
        """Queued samples, oldest first, at most about max_rows of them in one array."""
        if not self.queue:
            return None
        parts, n = [], 0
        while self.queue and (not parts or n + len(self.queue[0]) <= max_rows):
            part = self.queue.popleft()
            parts.append(part)
            n += len(part)
        self.queued -= n
        return parts[0] if len(parts) == 1 else np.concatenate(parts)

    def finish(self):
        self.done = True
        self.wake.set()


class Broadcaster:
    """The one reader of a run's ring, fanning its records out to the run's subscribers; keeps
    the last `history` records for replays joining it."""

    def __init__(self, source: StreamSource, poll_s: float = POLL_S):
        self.source = source
        self.poll_s = poll_s
        self.columns: list[str] | None = None  # the records' columns, once known
        self.symbols: list[dict] = []
        self.period_s: float | None = None
        self.subscribers: set[Subscriber] = set()
        self.history: deque[np.ndarray] = deque()
        self.history_rows = 0
        self.history_limit = 0
        self.next_tick: int | None = None  # the tick of the next record read from the ring
        self.ended = False
        self.end: dict | None = None
        self.ready = asyncio.Event()  # columns known (or known to be none)
        self.finished = asyncio.Event()  # ended, the end record taken
        self._reader: RingReader | None = None
        self._task: asyncio.Task | None = None

    def start(self):
        if self._task is None:
            self._task = asyncio.get_running_loop().create_task(self._run())

    async def stop(self):
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
        self._close_reader()

    # -- the reading task ---------------------------------------------------------------------
    async def _run(self):
        try:
            await self._attach()
            if self._reader is not None:
                await self._follow()
            await self._wait_end()
        finally:
            self._close_reader()
            self.ended = True
            self.ready.set()
            for sub in list(self.subscribers):
                sub.finish()
            self.finished.set()

    async def _attach(self):
        """Until the ring is attached, or the run is known to have no live part left."""
        deadline = time.monotonic() + START_WAIT_S
        while True:
            name = self.source.ring_name()
            if name is not None:
                try:
                    self._reader = RingReader(name, start="oldest")
                except (FileNotFoundError, ValueError):
                    self._reader = None  # released meanwhile: the files have it all
                if self._reader is not None:
                    r = self._reader
                    self._layout(r.columns, r.symbols, r.meta, r.period_s)
                    self.history_limit = min(r.capacity, HISTORY_BYTES // (8 * r.width))
                    self._read()
                    self.ready.set()
                    return
            if self.source.end_record() is not None or time.monotonic() > deadline:
                self._layout_from_file()  # no live part: what the trace file holds
                self.ready.set()
                return
            await asyncio.sleep(self.poll_s)

    def _layout(self, columns, symbols, meta, period_s):
        self.columns = list(columns)
        self.symbols = symbols
        self.period_s = meta.get("period_s", period_s)

    def _layout_from_file(self):
        try:
            header, _, _ = read_header(str(self.source.trace_path))
        except (OSError, TraceFormatError):
            self.columns = ["tick"]  # no trace: no channel to give
            return
        self._layout(header["columns"], header["symbols"], header["meta"], None)

    def _read(self):
        reader = self._reader
        if self.next_tick is None and reader.head == 0:
            self.next_tick = 0  # an empty ring: its first record is tick 0
        got = reader.read()
        records = got.records
        if got.lost and self.next_tick is not None:
            for sub in self.subscribers:  # this reader itself fell a whole ring behind
                sub.skip(self.next_tick, self.next_tick + got.lost)
        if not len(records):
            return
        self.next_tick = int(records[-1, 0]) + 1
        self.history.append(records)
        self.history_rows += len(records)
        while self.history_rows - len(self.history[0]) >= self.history_limit:
            self.history_rows -= len(self.history.popleft())
        for sub in self.subscribers:
            sub.offer(records)

    async def _follow(self):
        reader = self._reader
        while True:
            # Look before reading: whatever a closed ring or a dead writer holds is final.
            final = reader.closed or not reader.writer_alive()
            self._read()
            if final:
                return
            await asyncio.sleep(self.poll_s)

    async def _wait_end(self):
        deadline = time.monotonic() + END_WAIT_S
        while (end := self.source.end_record()) is None and time.monotonic() < deadline:
            await asyncio.sleep(max(self.poll_s, 0.05))
        self.end = end or {k: None for k in END_KEYS}

    def _close_reader(self):
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    # -- subscribers ------------------------------------------------------------------------
    def first_held(self) -> int | None:
        """The first tick this broadcaster can still give (history or live); None when it
        cannot tell yet (no ring attached, the run not ended)."""
        if self.history:
            return int(self.history[0][0, 0])
        if self.ended:
            return None
        return self.next_tick

    def join(self, sub: Subscriber, force: bool = False) -> list[np.ndarray] | None:
        """Add `sub` to the fan-out if the history reaches back to its next tick (or `force`:
        the ticks between are counted lost); the history's records it wants (to send before its
        queue), or None when it does not reach back yet."""
        first = self.first_held()
        if not self.ended and first is None and not force:
            return None
        if first is not None and first > sub.next_tick:
            if not force:
                return None
            sub.skip(sub.next_tick, first)
        backlog = [rows for rows in (sub.select(r) for r in self.history) if len(rows)]
        if self.ended:
            sub.finish()
        else:
            self.subscribers.add(sub)
        return backlog

    def leave(self, sub: Subscriber):
        self.subscribers.discard(sub)

    def unit(self, name: str) -> str:
        if name in FIXED_UNITS:
            return FIXED_UNITS[name]
        for s in self.symbols:
            if s["name"] == name:
                return s.get("unit", "")
        return ""


class Streams:
    """The broadcasters of every run being streamed, by run id, in one event loop."""

    def __init__(self, poll_s: float = POLL_S):
        self.poll_s = poll_s
        self._by_run: dict[str, tuple[Broadcaster, int]] = {}

    def attach(self, run_id: str, source: StreamSource) -> Broadcaster:
        b, users = self._by_run.get(run_id, (None, 0))
        if b is None:
            b = Broadcaster(source, self.poll_s)
            b.start()
        self._by_run[run_id] = (b, users + 1)
        return b

    async def detach(self, run_id: str, b: Broadcaster):
        _, users = self._by_run[run_id]
        if users > 1:
            self._by_run[run_id] = (b, users - 1)
            return
        del self._by_run[run_id]  # the last client: nobody reads the ring for nothing
        await b.stop()


# -- the route --------------------------------------------------------------------------------
def _file_rows(path: str, first_tick: int, names: list[str], max_rows: int) -> np.ndarray:
    """The first (at most max_rows) records of the trace file from `first_tick` on, columns
    `names`; none when the file has none (yet)."""
    try:
        trace = load_trace(path, ticks=(first_tick, None))
    except (OSError, TraceFormatError):
        return np.zeros((0, len(names)))
    chunks = trace.chunks(names, chunk_rows=max_rows)
    try:
        return next(chunks, np.zeros((0, len(names))))
    finally:
        chunks.close()


class _Client:
    """One WebSocket's stream: replay, join, live, end."""

    def __init__(self, ws: WebSocket, b: Broadcaster, sub: Subscriber, names: list[str],
                 from_tick: int | None):
        self.ws, self.b, self.sub, self.names, self.from_tick = ws, b, sub, names, from_tick
        self.sent = 0
        self.frame_rows = max(1, FRAME_MAX_BYTES // (8 * len(names)))

    async def send(self, rows: np.ndarray):
        for i in range(0, len(rows), self.frame_rows):
            part = rows[i:i + self.frame_rows]
            self.sent += len(part)
            await self.ws.send_bytes(encode_frame(part, self.sub.lost))

    async def run(self):
        b, sub = self.b, self.sub
        backlog = b.join(sub, force=True) if self.from_tick is None else await self._replay()
        for rows in backlog:
            await self.send(rows)
        while True:
            rows = sub.take(self.frame_rows)
            if rows is not None:
                await self.send(rows)
                continue
            if sub.done:
                break
            sub.wake.clear()
            await sub.wake.wait()
        await b.finished.wait()
        await self.ws.send_text(encode_message("end", **b.end, lost=sub.lost,
                                               samples=self.sent))
        await self.ws.close(1000, "run ended")

    async def _replay(self) -> list[np.ndarray]:
        """Serve the trace file from from_tick until the history reaches back; the backlog."""
        b, sub = self.b, self.sub
        path = str(b.source.trace_path)
        stuck_since = time.monotonic()
        while True:
            rows = await asyncio.to_thread(_file_rows, path, sub.next_tick, self.names,
                                           FILE_CHUNK_ROWS)
            if len(rows):
                sub.next_tick = int(rows[-1, 0]) + 1
                if sub.decimation > 1:
                    rows = rows[rows[:, 0] % sub.decimation == 0]
                if len(rows):
                    await self.send(rows)
                stuck_since = time.monotonic()
                continue
            # No await between this look and the join: no record can slip in between.
            backlog = b.join(sub, force=time.monotonic() - stuck_since > CATCH_UP_S)
            if backlog is not None:
                return backlog
            await asyncio.sleep(max(b.poll_s, 0.05))  # until the recorder's next flush


def stream_router(resolve: Callable[[str], StreamSource], *, allowed_hosts: Iterable[str],
                  tickets: TicketStore | None = None,
                  ticket_required: Callable[[], bool] = lambda: False,
                  queue_s: float = QUEUE_S, poll_s: float = POLL_S,
                  prefix: str = "/api") -> APIRouter:
    """The router of `WebSocket {prefix}/runs/{run_id}/stream` (docs/stream.md).

    `resolve(run_id)` gives the run's StreamSource or raises hil.errors.NotFound;
    `allowed_hosts` the hosts a browser's Origin may name; `tickets` checks the `ticket` query
    parameter (a ticket given is always checked; `ticket_required()` says whether one must be
    given, e.g. when the service is bound beyond loopback)."""
    router = APIRouter(prefix=prefix)
    streams = Streams(poll_s)
    allowed = list(allowed_hosts)

    async def deny(ws: WebSocket, status: int, error: str, detail: str):
        await ws.send_denial_response(JSONResponse({"error": error, "detail": detail},
                                                   status_code=status))

    @router.websocket("/runs/{run_id}/stream")
    async def stream(ws: WebSocket, run_id: str):
        if not origin_allowed(ws.headers.get("origin"), allowed):
            return await deny(ws, 403, "Forbidden", f"origin {ws.headers.get('origin')!r} "
                              "is not among the service's allowed hosts")
        ticket = ws.query_params.get("ticket")
        if ticket is None and ticket_required():
            return await deny(ws, 401, "Unauthorized", "a stream needs a ticket: POST "
                              f"{prefix}/runs/{run_id}/stream-ticket, then ?ticket=...")
        if ticket is not None and (tickets is None or tickets.check(ticket, run_id) is None):
            return await deny(ws, 403, "Forbidden", "stream ticket refused (unknown, used, "
                              "expired or for another run)")
        try:
            source = resolve(run_id)
        except NotFound as exc:
            return await deny(ws, 404, "NotFound", str(exc))
        await ws.accept()
        b = streams.attach(run_id, source)
        try:
            await _serve(ws, b, run_id, queue_s)
        except (WebSocketDisconnect, OSError):
            pass  # the client went away: its stream just ends
        finally:
            await streams.detach(run_id, b)

    return router


async def _serve(ws: WebSocket, b: Broadcaster, run_id: str, queue_s: float):
    await b.ready.wait()
    channels, decimation, from_tick, errors = parse_query(ws.query_params, b.columns,
                                                         [x["name"] for x in b.symbols])
    if errors:
        await ws.send_text(encode_message("error", errors=[e.to_dict() for e in errors]))
        reason = "; ".join(f"{e.field}: {e.reason}" for e in errors)
        await ws.close(CLOSE_INVALID, reason.encode()[:123].decode(errors="ignore"))
        return
    names = ["tick"] + channels
    period = b.period_s or 0.0
    sub = Subscriber([b.columns.index(n) for n in names], decimation,
                     0 if from_tick is None else from_tick,
                     round(queue_s / (period * decimation)) if period > 0 else FILE_CHUNK_ROWS)
    if from_tick is None and b.next_tick is not None:
        sub.next_tick = b.next_tick  # live: from the next record read on
    await ws.send_text(encode_message(
        "start", run=run_id, channels=[{"name": n, "unit": b.unit(n)} for n in channels],
        period_s=b.period_s, decimation=decimation, from_tick=from_tick))
    client = _Client(ws, b, sub, names, from_tick)
    listener = asyncio.create_task(_until_closed(ws))
    sender = asyncio.create_task(client.run())
    try:
        done, _ = await asyncio.wait({listener, sender}, return_when=asyncio.FIRST_COMPLETED)
        for task in done:
            task.result()
    finally:
        b.leave(sub)
        for task in (listener, sender):
            task.cancel()


async def _until_closed(ws: WebSocket):
    """Returns when the client closes (messages from it are ignored)."""
    while True:
        msg = await ws.receive()
        if msg["type"] == "websocket.disconnect":
            return

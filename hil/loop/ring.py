"""The trace ring: every symbol every tick, in shared memory, one writer, many readers.

Segment layout (little-endian, x86-64):

    int64[16] header: magic, version, capacity, width, head, closed, writer_pid,
                      layout_bytes, data_offset, period_ns, 0...
    layout:  UTF-8 JSON {"columns": [...], "symbols": [...], "meta": {...}}
    data:    float64[capacity, width], 64-byte aligned

A record is `[seq, tick, t, compute_us, lateness_us, flags, value_0 ... value_n-1]`; `seq` counts
records from 0 and `head` is the number of records completely written. The writer stamps a
slot's seq with -1, writes the record, stamps the seq, then publishes `head = seq + 1` (one
aligned 8-byte store). A reader copies records below `head`, then reads `head` again: a record
of seq s is intact only if `head_after - s < capacity`, because the writer only touches the slot
of s once it works on seq s + capacity (while head == s + capacity). Anything older counts as
lost, and the reader skips ahead and reports how many. x86-64 keeps stores in program order
(TSO), which this relies on; a weakly ordered CPU would need explicit fences.

`flags` is the trace file's bit mask (FLAG_LATE, FLAG_OVERRUN, FLAG_HELD, FLAG_SKIPPED, defined
in hil.loop.trace_file, which readers import without numba).
"""

import json
import os
from dataclasses import dataclass

import numpy as np
from numba import njit

from compiled.calls import FLOAT, INT, Kernel, array
from hil.loop import shm
from hil.loop.symbols import SymbolTable
from hil.loop.trace_file import FLAG_HELD as FLAG_HELD  # the ring's records carry them
from hil.loop.trace_file import FLAG_LATE as FLAG_LATE
from hil.loop.trace_file import FLAG_OVERRUN as FLAG_OVERRUN
from hil.loop.trace_file import FLAG_SKIPPED as FLAG_SKIPPED

MAGIC = 0x48494C52494E4731  # "HILRING1"
VERSION = 1
HEADER_WORDS = 16
H_MAGIC, H_VERSION, H_CAPACITY, H_WIDTH, H_HEAD, H_CLOSED, H_PID, H_LAYOUT, H_OFFSET, \
    H_PERIOD = range(10)
FIXED_COLUMNS = ("tick", "t", "compute_us", "lateness_us", "flags")
N_FIXED = len(FIXED_COLUMNS)


@njit(cache=True)
def _fill_record(data, i, tick, t, compute_us, lateness_us, flags, values):
    """Row i's fixed columns and symbol values (not its seq: TraceRing.publish stamps it)."""
    row = data[i]
    row[1] = tick
    row[2] = t
    row[3] = compute_us
    row[4] = lateness_us
    row[5] = flags
    for k in range(values.shape[0]):
        row[N_FIXED + 1 + k] = values[k]


# _fill_record through its entry point (compiled.calls): int tick and flags, float times (an
# int time is converted), the values only read.
_FILL = Kernel(_fill_record, data=array("float64", 2), i=INT, tick=INT, t=FLOAT,
               compute_us=FLOAT, lateness_us=FLOAT, flags=INT,
               values=array("float64", 1, readonly=True))


def _layout_offset(layout_len: int) -> int:
    return (HEADER_WORDS * 8 + layout_len + 63) // 64 * 64


class TraceRing:
    """The loop's side: create the ring for a symbol table, publish one record per tick."""

    def __init__(self, seg, header, data, columns, symbols, meta, owner):
        self._seg = seg
        self._header = header
        self.data = data
        self.columns = columns
        self.symbols = symbols
        self.meta = meta
        self.capacity = data.shape[0]
        self.width = data.shape[1]
        self.name = seg.name.lstrip("/") if seg is not None else None
        self._owner = owner
        self._next = int(header[H_HEAD])
        # The record's body is copied by one compiled call, bound to the ring's own rows;
        # the values when new ones come.
        self._fill, self._values = _FILL.bind(data=data), None

    @classmethod
    def create(cls, name: str, table: SymbolTable, capacity: int, period_s: float,
               meta: dict | None = None) -> "TraceRing":
        """A ring of `capacity` records for every symbol of `table`."""
        if capacity < 2:
            raise ValueError(f"capacity must be >= 2 records, got {capacity}")
        columns = list(FIXED_COLUMNS) + table.names
        layout = json.dumps({"columns": columns, "symbols": [s.public() for s in table],
                             "meta": meta or {}}).encode()
        offset = _layout_offset(len(layout))
        width = 1 + len(columns)
        seg = shm.create(name, offset + 8 * capacity * width)
        seg.buf[HEADER_WORDS * 8:HEADER_WORDS * 8 + len(layout)] = layout
        data = np.ndarray((capacity, width), dtype=np.float64, buffer=seg.buf, offset=offset)
        data[:, 0] = -1.0
        header = np.ndarray((HEADER_WORDS,), dtype=np.int64, buffer=seg.buf)
        header[1:10] = (VERSION, capacity, width, 0, 0, os.getpid(), len(layout), offset,
                        round(period_s * 1e9))
        header[H_MAGIC] = MAGIC  # last: a reader that sees the magic sees the whole layout
        return cls(seg, header, data, columns, json.loads(layout)["symbols"], meta or {}, True)

    def claim(self, pid: int | None = None):
        """Name the writer process (the loop), whose death readers watch for."""
        self._header[H_PID] = os.getpid() if pid is None else pid

    def prefault(self) -> str | None:
        """Touch every page now and lock them (hil.loop.shm.lock_pages), so no tick takes a
        page fault; None, or why the lock was refused (the pages are touched anyway)."""
        self.data[:, 1:] = 0.0
        return shm.lock_pages(self.data)

    def publish(self, tick: int, t: float, compute_us: float, lateness_us: float, flags: int,
                values: np.ndarray):
        """Append one record (the loop's only per-tick call here; no allocation kept)."""
        s = self._next
        data = self.data
        i = s % self.capacity
        # The stamps are numpy stores around the compiled copy of the record's body: compiled
        # code may reorder or drop stores to one row (the -1 stamp is overwritten before
        # the function returns), a call's boundary is kept in order (TSO, module docstring).
        data[i, 0] = -1.0
        if values is not self._values:
            self._bind_fill(values)
        self._fill(data, i, tick, t, compute_us, lateness_us, flags, values)
        data[i, 0] = s
        self._header[H_HEAD] = s + 1
        self._next = s + 1

    def warmup(self, values: np.ndarray):
        """Bind the record's compiled copy to these values (the loop's symbol table) without
        writing a record."""
        self._bind_fill(values)

    def _bind_fill(self, values: np.ndarray):
        _FILL.bind(values=values)
        self._values = values

    @property
    def head(self) -> int:
        return int(self._header[H_HEAD])

    def close_writer(self):
        """Mark the run's end for the readers: no record will follow."""
        self._header[H_CLOSED] = 1

    def close(self):
        self._header = None
        self.data = None
        shm.close(self._seg)
        self._seg = None

    def unlink(self):
        if self.name:
            shm.unlink(self.name)


@dataclass
class ReadResult:
    """Records read in order (n x len(columns)), first seq, and samples lost before them."""

    records: np.ndarray
    first_seq: int
    lost: int


class RingReader:
    """A reader in any process: follows `head`, detects lost samples and torn records; a
    context manager that releases its mapping."""

    def __init__(self, name: str, start: str = "oldest"):
        """`start`: "oldest" (everything still in the ring) or "newest" (from now on)."""
        self._seg = shm.attach(name)
        header = np.ndarray((HEADER_WORDS,), dtype=np.int64, buffer=self._seg.buf)
        if header[H_MAGIC] != MAGIC or header[H_VERSION] != VERSION:
            shm.close(self._seg)
            raise ValueError(f"segment {name!r} is not a trace ring (version {VERSION})")
        self._header = header
        n, offset = int(header[H_LAYOUT]), int(header[H_OFFSET])
        layout = json.loads(bytes(self._seg.buf[HEADER_WORDS * 8:HEADER_WORDS * 8 + n]))
        self.name = name
        self.columns: list[str] = layout["columns"]
        self.symbols: list[dict] = layout["symbols"]
        self.meta: dict = layout["meta"]
        self.capacity = int(header[H_CAPACITY])
        self.width = int(header[H_WIDTH])
        self.period_s = int(header[H_PERIOD]) * 1e-9
        self._data = np.ndarray((self.capacity, self.width), dtype=np.float64,
                                buffer=self._seg.buf, offset=offset)
        head = self.head
        self.next_seq = max(0, head - (self.capacity - 1)) if start == "oldest" else head
        self.lost = 0  # samples lost so far by falling behind

    @property
    def head(self) -> int:
        return int(self._header[H_HEAD])

    @property
    def closed(self) -> bool:
        return bool(self._header[H_CLOSED])

    @property
    def writer_pid(self) -> int:
        return int(self._header[H_PID])

    def writer_alive(self) -> bool:
        """False once the writer process has exited or died (a zombie counts as dead)."""
        return _alive(self.writer_pid)

    def column(self, name: str) -> int:
        """Index of a column in the records `read` returns."""
        return self.columns.index(name)

    def read(self, max_records: int | None = None) -> ReadResult:
        """Every intact record from `next_seq` on (at most `max_records`), in order."""
        cap = self.capacity
        head = self.head
        start = self.next_seq
        lost = 0
        if head - start > cap - 1:
            lost = head - (cap - 1) - start
            start = head - (cap - 1)
        n = head - start
        if max_records is not None:
            n = min(n, max_records)
        out = np.empty((n, self.width))
        i0 = start % cap
        first = min(n, cap - i0)
        out[:first] = self._data[i0:i0 + first]
        out[first:] = self._data[:n - first]
        valid_from = self.head - (cap - 1)
        if start < valid_from:  # the writer lapped us during the copy
            drop = min(n, valid_from - start)
            out, start, n, lost = out[drop:], start + drop, n - drop, lost + drop
        expect = np.arange(start, start + n, dtype=np.float64)
        if not np.array_equal(out[:, 0], expect):
            bad = int(np.argmax(out[:, 0] != expect))
            raise RuntimeError(f"ring {self.name!r}: record {start + bad} carries seq "
                               f"{out[bad, 0]:.0f} (a second writer, or memory ordering)")
        self.next_seq = start + n
        self.lost += lost
        return ReadResult(out[:, 1:], start, lost)

    def latest(self) -> np.ndarray | None:
        """The newest complete record (columns as in `read`), None before the first."""
        for _ in range(3):
            head = self.head
            if head == 0:
                return None
            row = self._data[(head - 1) % self.capacity].copy()
            if row[0] == head - 1 and self.head - (head - 1) < self.capacity:
                return row[1:]
        return None

    def close(self):
        self._header = None
        self._data = None
        shm.close(self._seg)
        self._seg = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except (FileNotFoundError, IndexError):
        return False

"""The trace file (`.htr`, version 1): its header, its records, and reading it in bounded memory.

Format:
- line 1: a UTF-8 JSON object ending in "\\n": {"format": "hil-trace", "version": 1,
  "columns": [...], "symbols": [...], "meta": {...}, "dtype": "<f8", "record_bytes": 8 n}
  where columns are `tick, t, compute_us, lateness_us, flags` and then every symbol;
- then fixed-size records of n little-endian float64, one per tick, in tick order.
Nothing else is in the file, so a file cut anywhere loses at most its partial last record.

`flags` is a bit mask: FLAG_LATE (the tick started later than the lateness tolerance after its
deadline), FLAG_OVERRUN (its compute time exceeded the period), FLAG_HELD (run held),
FLAG_SKIPPED (the tick started so late that the deadlines after it were skipped; the symbol
`loop.skipped` counts them).

Reading: `load_trace(path)` reads the header only; a column is read when asked
(`trace["left.x"]`), chunk by chunk with plain reads into one reused buffer, keeping only that
column. Plain reads rather than a mapping because records are row-major: one column touches
every page of the file, and a mapping would count each of them in the reader's RSS, where a read
buffer holds one chunk. `Trace.read` and `Trace.select` take several columns in one pass,
`Trace.chunks` streams them (the exports do), `load_trace(path, columns, ticks)` reads chosen
columns of a tick range at once.

This module imports numpy and the standard library only, so any process (a service, a summary)
reads traces without numba or the drivers.
"""

import bisect
import json
import os
from collections.abc import Iterator, Sequence

import numpy as np

from hil.errors import TraceFormatError

FORMAT = "hil-trace"
VERSION = 1
DTYPE = np.dtype("<f8")
FLAG_LATE = 1
FLAG_OVERRUN = 2
FLAG_HELD = 4
FLAG_SKIPPED = 8
CHUNK_BYTES = 4 << 20  # records read per plain read: the reader's buffer, in bytes
HEADER_MAX_BYTES = 64 << 20  # a first line longer than this is not a trace header


def file_header(columns: Sequence[str], symbols: list, meta: dict, **extra) -> dict:
    """The header line's object for records of `columns` (extra keys: `ring`, `flight`, ...)."""
    return {"format": FORMAT, "version": VERSION, "columns": list(columns), "symbols": symbols,
            "meta": meta, "dtype": DTYPE.str, "record_bytes": DTYPE.itemsize * len(columns),
            **extra}


def encode_header(header: dict) -> bytes:
    return (json.dumps(header) + "\n").encode()


def encode_records(records: np.ndarray) -> bytes:
    """Records (n x columns) as the file's bytes."""
    return records.astype(DTYPE, copy=False).tobytes()


def read_header(path: str) -> tuple[dict, int, int]:
    """(header, offset of the first record, file size in bytes) of the trace file `path`."""
    with open(path, "rb") as f:
        line = bytearray()
        while True:
            piece = f.read(1 << 16)
            nl = piece.find(b"\n")
            if nl >= 0:
                line += piece[:nl]
                break
            if not piece:
                raise TraceFormatError(f"{path}: no complete header line")
            line += piece
            if len(line) > HEADER_MAX_BYTES:
                raise TraceFormatError(f"{path}: no header line in its first "
                                       f"{HEADER_MAX_BYTES} bytes")
        size = os.fstat(f.fileno()).st_size
    try:
        header = json.loads(line)
    except ValueError as exc:
        raise TraceFormatError(f"{path}: header is not JSON ({exc})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT \
            or header.get("version") != VERSION:
        raise TraceFormatError(f"{path}: not a {FORMAT} version {VERSION} file")
    columns = header.get("columns")
    if (not isinstance(columns, list) or header.get("dtype") != DTYPE.str
            or header.get("record_bytes") != DTYPE.itemsize * len(columns) or not columns):
        raise TraceFormatError(f"{path}: header's columns, dtype and record_bytes disagree")
    return header, len(line) + 1, size


class _RecordFile:
    """Rows [first, first + rows) of a trace file's records, read by plain reads."""

    def __init__(self, path: str, offset: int, ncol: int, first: int, rows: int):
        self.path, self.offset, self.ncol, self.first, self.rows = path, offset, ncol, first, rows

    def blocks(self, chunk_rows: int) -> Iterator[np.ndarray]:
        """Consecutive blocks of records (at most chunk_rows x ncol), each a view of one reused
        buffer that the next block overwrites."""
        buf = np.empty((min(chunk_rows, self.rows), self.ncol), dtype=DTYPE)
        rb = self.ncol * DTYPE.itemsize
        with open(self.path, "rb", buffering=0) as f:
            f.seek(self.offset + self.first * rb)
            done = 0
            while done < self.rows:
                block = buf[:min(chunk_rows, self.rows - done)]
                view, got = memoryview(block).cast("B"), 0
                while got < len(view):
                    n = f.readinto(view[got:])
                    if not n:
                        raise TraceFormatError(f"{self.path}: the file shrank while read")
                    got += n
                yield block
                done += len(block)

    def record(self, row: int) -> np.ndarray:
        """Row `row` (0 is `first`) as ncol floats."""
        rb = self.ncol * DTYPE.itemsize
        with open(self.path, "rb", buffering=0) as f:
            blob = os.pread(f.fileno(), rb, self.offset + (self.first + row) * rb)
        if len(blob) < rb:
            raise TraceFormatError(f"{self.path}: the file shrank while read")
        return np.frombuffer(blob, dtype=DTYPE)


class Trace:
    """A trace: `columns`, `symbols`, `meta`, and its records, either in memory
    (`Trace(columns, data, symbols, meta)`, data ticks x columns, e.g. the ring's records) or in
    a trace file read on demand (`load_trace`). `trace["left.q1"]` is one column (read in chunks
    from a file, keeping only that column); `len(trace)` the records; `end` the recorder's end
    summary (None if it never finished); `partial_bytes` the bytes of a cut last record that
    were dropped."""

    def __init__(self, columns, data, symbols, meta, end=None, partial_bytes=0, *,
                 source: _RecordFile | None = None, chunk_rows: int | None = None):
        self.columns = list(columns)
        self.symbols = symbols
        self.meta = meta
        self.end = end
        self.partial_bytes = partial_bytes
        self._data = data
        self._source = source
        self._index = {n: i for i, n in enumerate(self.columns)}
        rb = DTYPE.itemsize * max(1, len(self.columns))
        self.chunk_rows = chunk_rows or max(1, CHUNK_BYTES // rb)

    def __repr__(self) -> str:
        where = "in memory" if self._source is None else f"in {self._source.path}"
        return f"Trace({len(self)} records x {len(self.columns)} columns {where})"

    def __len__(self) -> int:
        return self._data.shape[0] if self._source is None else self._source.rows

    def __contains__(self, name) -> bool:
        return name in self._index

    def _indices(self, names) -> list[int]:
        try:
            return [self._index[n] for n in names]
        except KeyError as exc:
            raise KeyError(f"no column {exc.args[0]!r} in the trace") from None

    def __getitem__(self, name: str) -> np.ndarray:
        return self.read([name])[:, 0]

    def read(self, names: Sequence[str]) -> np.ndarray:
        """The columns `names` (records x len(names)), in one pass over the records."""
        idx = self._indices(names)
        if self._source is None:
            return self._data[:, idx] if len(idx) > 1 else self._data[:, idx[0]:idx[0] + 1]
        out = np.empty((len(self), len(idx)), dtype=DTYPE)
        row = 0
        for block in self._source.blocks(self.chunk_rows):
            np.take(block, idx, axis=1, out=out[row:row + len(block)])
            row += len(block)
        return out

    def select(self, names: Sequence[str]) -> "Trace":
        """A trace in memory of the columns `names` only (read in one pass)."""
        names = list(dict.fromkeys(names))
        return Trace(names, self.read(names), self.symbols, self.meta, self.end,
                     self.partial_bytes)

    def chunks(self, names: Sequence[str] | None = None,
               chunk_rows: int | None = None) -> Iterator[np.ndarray]:
        """The columns `names` (default all) in consecutive blocks of at most `chunk_rows`
        records (each its own array)."""
        idx = self._indices(self.columns if names is None else names)
        step = chunk_rows or self.chunk_rows
        if self._source is None:
            for row in range(0, len(self), step):
                yield self._data[row:row + step, idx]
            return
        for block in self._source.blocks(step):
            yield block[:, idx]

    def last(self, name: str) -> float:
        """The value of column `name` in the last record (IndexError if there is none)."""
        i = self._indices([name])[0]
        if not len(self):
            raise IndexError("the trace has no records")
        if self._source is None:
            return float(self._data[-1, i])
        return float(self._source.record(len(self) - 1)[i])

    @property
    def data(self) -> np.ndarray:
        """Every record (ticks x columns): the whole trace in memory (prefer `read`)."""
        return self._data if self._source is None else self.read(self.columns)

    @property
    def ticks(self) -> np.ndarray:
        return self["tick"].astype(np.int64)

    def unit(self, name: str) -> str:
        if name in ("t",):
            return "s"
        if name in ("compute_us", "lateness_us"):
            return "us"
        for s in self.symbols:
            if s["name"] == name:
                return s["unit"]
        return ""


def _tick_rows(records: _RecordFile, tick_col: int, ticks) -> tuple[int, int]:
    """The rows [a, b) of records whose tick lies in the half-open range `ticks`
    (first, stop), either end None for open; ticks are in increasing order in the file."""
    first, stop = ticks

    def tick(row):
        return records.record(row)[tick_col]

    rows = range(records.rows)
    a = 0 if first is None else bisect.bisect_left(rows, first, key=tick)
    b = records.rows if stop is None else bisect.bisect_left(rows, stop, lo=a, key=tick)
    return a, b


def load_trace(path: str, columns: Sequence[str] | None = None, ticks=None,
               chunk_rows: int | None = None) -> Trace:
    """A trace file, also one cut mid-write (the partial last record is dropped). Without
    `columns` only the header is read and a column is read when asked; with `columns` those
    columns are read now, in one pass. `ticks` (first, stop) keeps the records with
    first <= tick < stop (either None for open). `chunk_rows`: records per read (default
    CHUNK_BYTES of them)."""
    header, offset, size = read_header(path)
    names = header["columns"]
    body = size - offset
    rb = header["record_bytes"]
    records = _RecordFile(path, offset, len(names), 0, body // rb)
    if ticks is not None and records.rows:
        a, b = _tick_rows(records, names.index("tick"), ticks)
        records = _RecordFile(path, offset, len(names), a, b - a)
    end = None
    if os.path.exists(path + ".end.json"):
        with open(path + ".end.json") as f:
            end = json.load(f)
    trace = Trace(names, None, header["symbols"], header["meta"], end, body % rb,
                  source=records, chunk_rows=chunk_rows)
    return trace if columns is None else trace.select(columns)


# -- exports -------------------------------------------------------------------------------------
def _names(trace: Trace, names) -> list[str]:
    names = list(names) if names is not None else [c for c in trace.columns if c != "t"]
    trace._indices(names)  # refuses unknown names before writing anything
    return names


def write_ascii(f, names, units, blocks, title: str, fmt: str = "%.9g"):
    """TRACE30-style ASCII into the open text file `f`: '%' comment lines (`title`, the
    column names, their units, "-" for none, a space as "*"), then one line per record of
    whitespace-separated values of each block of `blocks` (loads with
    numpy.loadtxt(comments="%") or MATLAB `load -ascii`). `fmt` "%.17g" writes every float64
    exactly."""
    f.write(f"% {title}\n")
    f.write("% " + " ".join(names) + "\n")
    # One word per unit, so that the line splits into the columns ("N m" as "N*m").
    f.write("% " + " ".join(u.replace(" ", "*") or "-" for u in units) + "\n")
    for block in blocks:
        np.savetxt(f, block, fmt=fmt)


def write_csv(f, names, units, blocks, fmt: str = "%.9g"):
    """CSV into the open text file `f`: one header row `name [unit]` (the name alone without
    a unit), then the records of each block of `blocks`."""
    f.write(",".join(f"{n} [{u}]" if u else n for n, u in zip(names, units, strict=True))
            + "\n")
    for block in blocks:
        np.savetxt(f, block, fmt=fmt, delimiter=",")


def export_ascii(trace: Trace, path: str, names=None):
    """The columns `names` of `trace`, time first, as `write_ascii` writes them. Streams the
    trace chunk by chunk."""
    names = ["t"] + _names(trace, names)
    with open(path, "w") as f:
        write_ascii(f, names, [trace.unit(n) for n in names], trace.chunks(names),
                    f"hil trace, {len(trace)} samples, period {trace.meta.get('period_s')} s")


def export_csv(trace: Trace, path: str, names=None):
    """CSV with a header row `t [s],left.q1 [rad],...` (`write_csv`). Streams the trace chunk
    by chunk."""
    names = ["t"] + _names(trace, names)
    with open(path, "w") as f:
        write_csv(f, names, [trace.unit(n) for n in names], trace.chunks(names))


def missing_ticks(trace: Trace) -> np.ndarray:
    """Ticks absent between the first and the last one (empty for a complete trace)."""
    gaps, last = [], None
    for chunk in trace.chunks(["tick"]):
        t = chunk[:, 0].astype(np.int64)
        if last is not None:
            t = np.concatenate(([last], t))
        for i in np.flatnonzero(np.diff(t) > 1):
            gaps.append(np.arange(t[i] + 1, t[i + 1]))
        last = t[-1]
    return np.concatenate(gaps) if gaps else np.zeros(0, np.int64)


__all__ = ["FORMAT", "VERSION", "FLAG_LATE", "FLAG_OVERRUN", "FLAG_HELD", "FLAG_SKIPPED",
           "CHUNK_BYTES", "TraceFormatError", "Trace", "load_trace", "read_header",
           "file_header", "encode_header", "encode_records", "export_ascii", "export_csv",
           "write_ascii", "write_csv",
           "missing_ticks"]

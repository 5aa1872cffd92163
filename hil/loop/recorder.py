"""The trace recorder: a process other than the loop that follows the ring and writes every
sample at full rate to a trace file (the format and its reader: hil.loop.trace_file, whose
`load_trace`, `Trace`, exports and `missing_ticks` are importable from here too).

The recorder appends with plain `os.write` about once a second (`flush_s`) and fsyncs, so a
crash of the recorder or of the machine loses at most that last second; the loop's death loses
nothing, because the ring outlives it and the recorder drains it. When it ends, the recorder
writes `<file>.end.json`: records written, samples lost (it fell more than the ring behind) with
their seq ranges, and why it ended ("closed" by the loop, "writer died", "stopped", "parent
died").

The recorder process ignores the terminal's signals (the parent stops the run; the recorder
then drains the ring to its close). When its parent dies it goes on draining while the loop
makes its own parent_lost stop, and ends at the ring's close, at the writer's death, or
`orphan_grace_s` after the parent's death, whichever comes first.
"""

import json
import os
import time

from hil.loop.ring import RingReader
from hil.loop.trace_file import (
    FORMAT,
    VERSION,
    Trace,
    TraceFormatError,
    encode_header,
    encode_records,
    export_ascii,
    export_csv,
    file_header,
    load_trace,
    missing_ticks,
)
from hil.safety.processes import children_shielded, ignore_terminal_signals, parent_alive


# -- recording ----------------------------------------------------------------------------------
def record(ring_name: str, path: str, flush_s: float = 1.0, poll_s: float = 0.01,
           stop_event=None, max_s: float | None = None, parent_pid: int | None = None,
           orphan_grace_s: float = 5.0) -> dict:
    """Follow the ring `ring_name` into `path` until the loop closes it, the loop process dies,
    `stop_event` is set, `max_s` passes (s) or, with `parent_pid`, `orphan_grace_s` (s) after
    that parent died; returns the end summary (also in <path>.end.json)."""
    reader = RingReader(ring_name)
    header = file_header(reader.columns, reader.symbols, reader.meta, ring=ring_name,
                         started_unix_s=time.time())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    records, lost_ranges, chunks = 0, [], []
    start = last_flush = time.monotonic()
    orphaned_at = None
    end = "stopped"
    def drain():
        nonlocal records
        got = reader.read()
        if got.lost:
            lost_ranges.append([got.first_seq - got.lost, got.first_seq])
        if len(got.records):
            chunks.append(encode_records(got.records))
            records += len(got.records)

    try:
        _write_all(fd, encode_header(header))
        while True:
            # Look before draining: whatever a closed ring or a dead writer holds is final.
            closed = reader.closed
            alive = closed or reader.writer_alive()
            now = time.monotonic()
            stop = ((stop_event is not None and stop_event.is_set())
                    or (max_s is not None and now - start > max_s))
            drain()
            if now - last_flush >= flush_s:
                _flush(fd, chunks)
                last_flush = now
            if closed and reader.next_seq >= reader.head:
                end = "closed"
                break
            if not alive:
                end = "writer died"
                break
            if stop:
                break
            if parent_pid is not None and orphaned_at is None and not parent_alive(parent_pid):
                orphaned_at = now
            if orphaned_at is not None and now - orphaned_at > orphan_grace_s:
                end = "parent died"
                break
            time.sleep(poll_s)
        _flush(fd, chunks)
    finally:
        os.close(fd)
        reader.close()
    summary = {"records": records, "lost": int(sum(b - a for a, b in lost_ranges)),
               "lost_ranges": lost_ranges, "end": end, "path": path}
    with open(path + ".end.json", "w") as f:
        json.dump(summary, f)
    return summary


def _write_all(fd, data: bytes):
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _flush(fd, chunks: list):
    if chunks:
        _write_all(fd, b"".join(chunks))
        chunks.clear()
        os.fsync(fd)


def _record_main(ring_name, path, flush_s, stop_event, done_queue, parent_pid):
    ignore_terminal_signals()
    summary = record(ring_name, path, flush_s=flush_s, stop_event=stop_event,
                     parent_pid=parent_pid)
    done_queue.put(summary)
    # The trace is closed and the summary handed over (join_thread: the queue's feeder has
    # written it): skip the interpreter's finalisation, which takes seconds the run's caller
    # would wait for.
    done_queue.close()
    done_queue.join_thread()
    os._exit(0)


class RecorderProcess:
    """`record` in its own process (multiprocessing 'spawn')."""

    def __init__(self, ring_name: str, path: str, flush_s: float = 1.0):
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self.path = path
        self._stop = ctx.Event()
        self._done = ctx.Queue()
        self.process = ctx.Process(target=_record_main, name="hil-recorder", daemon=True,
                                   args=(ring_name, path, flush_s, self._stop, self._done,
                                         os.getpid()))
        with children_shielded():
            self.process.start()
        self.summary: dict | None = None

    def wait(self, timeout: float = 30.0) -> dict:
        """The end summary once the recorder has finished (TimeoutError after `timeout`); a
        recorder that died without one gives `end` "recorder died (exit code N)" and no
        counts."""
        if self.summary is None:
            import queue

            end = time.monotonic() + timeout
            while self.summary is None:
                try:
                    self.summary = self._done.get(timeout=0.1)
                except queue.Empty:
                    if not self.process.is_alive() and self._done.empty():
                        self.summary = {"records": None, "lost": None, "lost_ranges": [],
                                        "end": f"recorder died (exit code "
                                               f"{self.process.exitcode})", "path": self.path}
                    elif time.monotonic() > end:
                        raise TimeoutError(f"recorder for {self.path} still running after "
                                           f"{timeout} s") from None
            self.process.join(timeout)
        return self.summary

    def stop(self, timeout: float = 30.0) -> dict:
        """Drain what is in the ring now and finish."""
        self._stop.set()
        return self.wait(timeout)

    def kill(self):
        if self.process.is_alive():
            self.process.kill()
        self.process.join(5)


__all__ = ["record", "RecorderProcess", "Trace", "load_trace", "export_ascii", "export_csv",
           "missing_ticks", "TraceFormatError", "FORMAT", "VERSION"]

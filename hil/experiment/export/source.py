"""What every export writes, read from a run directory (hil.experiment.rundir): the chosen
channels of the trace in consecutive blocks through the bounded reader
(hil.loop.trace_file: one chunk of records in memory), each block led by the three time
columns, and the run's metadata.

Time columns:
- `tick`: the tick number k;
- `t` (s): the nominal time k T;
- `t_real` (s): when tick k really started, from tick 0's deadline: (k + the deadlines skipped
  before it) T + its lateness (hil.loop.timing.Pacer; the trace's `lateness_us` and the
  previous record's `loop.skipped`). Add the metadata's `t0_unix_s` (the wall clock at tick
  0's deadline, the loop result's) for the Unix time. An unpaced lockstep run waits for no
  deadline: its ticks ran as fast as the computer could, and their real time is the nominal
  one.

Options: `channels` (names or shell-style globs, `left.*`; default every column but the time
ones), `from_s` / `to_s` (a range of nominal time, both ends included), `max_points` (keep
every n-th tick so that at most that many are written: a preview, not a filtered signal).
A refused option raises hil.errors.SetupInvalid naming it (`RUN_DIR`, `channels`, `from_s`,
`to_s`, `max_points`).
"""

import fnmatch
import json
import math
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from hil.errors import FieldError, SetupInvalid
from hil.experiment.rundir import MARKER, RunDirectory, is_run_directory
from hil.experiment.software import software_version
from hil.loop.trace_file import Trace, load_trace

FORMAT, VERSION = "hil-export", 1
TIME_COLUMNS = ("tick", "t", "t_real")
TIME_UNITS = {"tick": "", "t": "s", "t_real": "s"}
TIME_DESCRIPTIONS = {
    "tick": "tick number k",
    "t": "nominal time k T (s)",
    "t_real": "the tick's real start from tick 0's deadline (s): (k + deadlines skipped) T + "
              "lateness; + t0_unix_s for Unix time",
}


def _refuse(field: str, reason: str):
    raise SetupInvalid([FieldError(field, reason)])


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def select_channels(columns: list[str], wanted) -> list[str]:
    """The trace's columns `wanted` names (names or globs, in the order given, each once);
    every column but the time ones without `wanted`. SetupInvalid (field `channels`) for a
    name or a glob that matches none."""
    pool = [c for c in columns if c not in TIME_COLUMNS]
    if not wanted:
        return pool
    out = []
    for pattern in wanted:
        hits = [c for c in pool if fnmatch.fnmatchcase(c, pattern)]
        if not hits:
            if pattern in TIME_COLUMNS:
                continue  # every export has them already
            _refuse("channels", f"no channel {pattern!r} in the trace (`hil vars SETUP` lists "
                                "a setup's symbols)")
        out += hits
    return list(dict.fromkeys(out))


class ExportSource:
    """The trace of the run directory `run_dir` as the exports read it: `names` (the time
    columns, then the channels), `units`, `rows` (the ticks written), `blocks()` and
    `meta`."""

    def __init__(self, run_dir, channels=None, from_s: float | None = None,
                 to_s: float | None = None, max_points: int | None = None):
        self.run = run = RunDirectory(run_dir)
        if not run.path.is_dir():
            _refuse("RUN_DIR", f"{run.path}: no such folder")
        if not is_run_directory(run.path):
            _refuse("RUN_DIR", f"{run.path} is not a run directory (no {MARKER} marker)")
        if not run.trace.is_file():
            _refuse("RUN_DIR", f"{run.path} holds no trace ({run.trace.name})")
        whole = load_trace(str(run.trace))
        self.period_s = float(whole.meta.get("period_s") or 0.0)
        if not self.period_s > 0 or not len(whole):
            _refuse("RUN_DIR", f"{run.trace}: no records or no period in its header")
        self.channels = select_channels(whole.columns, channels)
        self.trace = self._range(whole, from_s, to_s)
        if max_points is not None and (not isinstance(max_points, int) or max_points < 1):
            _refuse("max_points", f"must be a whole number >= 1, got {max_points!r}")
        self.step = 1 if max_points is None else max(1, math.ceil(len(self.trace) / max_points))
        self.rows = math.ceil(len(self.trace) / self.step)
        self.names = list(TIME_COLUMNS) + self.channels
        self.units = {n: TIME_UNITS[n] if n in TIME_UNITS else whole.unit(n) for n in self.names}
        described = {s["name"]: s.get("description", "") for s in whole.symbols}
        self.descriptions = {n: TIME_DESCRIPTIONS.get(n, described.get(n, "")) for n in self.names}
        self.options = {"channels": list(channels) if channels else None, "from_s": from_s,
                        "to_s": to_s, "max_points": max_points}
        self.meta = self._meta(whole)

    def _range(self, whole: Trace, from_s, to_s) -> Trace:
        for field, v in (("from_s", from_s), ("to_s", to_s)):
            if v is not None and not (math.isfinite(v) and v >= 0):
                _refuse(field, f"must be a finite time >= 0 s, got {v}")
        if from_s is not None and to_s is not None and to_s < from_s:
            _refuse("to_s", f"{to_s} s is before from_s = {from_s} s")
        if from_s is None and to_s is None:
            return whole
        period = self.period_s
        first = None if from_s is None else math.ceil(from_s / period - 1e-9)
        stop = None if to_s is None else math.floor(to_s / period + 1e-9) + 1
        trace = load_trace(str(self.run.trace), ticks=(first, stop))
        if not len(trace):
            last = whole.last("tick")
            _refuse("from_s" if from_s is not None else "to_s",
                    f"no tick between {from_s or 0} s and {to_s if to_s is not None else 'the end'}"
                    f": the trace holds ticks 0 to {last:.0f} ({last * period:.3f} s)")
        return trace

    def blocks(self) -> Iterator[np.ndarray]:
        """Consecutive blocks (ticks x len(names)) of the ticks written, each its own array."""
        trace = self.trace
        skipped = "loop.skipped" in trace
        need = list(dict.fromkeys(["tick", "lateness_us"] + (["loop.skipped"] if skipped else [])
                                  + self.channels))
        at = {n: i for i, n in enumerate(need)}
        cols = [at[c] for c in self.channels]
        row, before = 0, self._skipped_before()
        for block in trace.chunks(need):
            keep = np.arange((-row) % self.step, len(block), self.step)
            row += len(block)
            # A record's `loop.skipped` counts the deadlines skipped up to its own tick's
            # wait; its deadline is moved by those skipped before it: the previous record's.
            counts = block[:, at["loop.skipped"]] if skipped else np.zeros(len(block))
            shifted = np.concatenate(([before], counts[:-1]))
            before = counts[-1]
            if not len(keep):
                continue
            b = block[keep]
            out = np.empty((len(b), len(self.names)))
            tick = b[:, at["tick"]]
            out[:, 0] = tick
            out[:, 1] = tick * self.period_s
            out[:, 2] = (tick + shifted[keep]) * self.period_s + b[:, at["lateness_us"]] * 1e-6
            out[:, 3:] = b[:, cols]
            yield out

    def _skipped_before(self) -> float:
        """`loop.skipped` of the record before the range's first (0 from tick 0)."""
        first = int(next(self.trace.chunks(["tick"], 1))[0, 0])
        if first == 0 or "loop.skipped" not in self.trace:
            return 0.0
        prev = load_trace(str(self.run.trace), ["loop.skipped"], ticks=(first - 1, first))
        return float(prev["loop.skipped"][0]) if len(prev) else 0.0

    def _meta(self, whole: Trace) -> dict:
        run = self.run
        record = _read_json(run.summary) or {}
        loop = _read_json(run.loop_result) or {}
        setup = _read_json(run.setup) or whole.meta.get("setup")
        return {
            "format": FORMAT, "version": VERSION,
            "run_dir": str(run.path), "setup_name": whole.meta.get("setup_name"),
            "setup": setup,
            "run": {k: record.get(k, loop.get(k)) for k in (
                "state", "fault", "fault_detail", "stopped_by", "mode", "profile", "paced",
                "passed")},
            "param_log": record.get("param_log", []),
            "param_changes": loop.get("param_log", record.get("param_changes", [])),
            "software": software_version(),
            "run_software": record.get("software"),
            "exported_unix_s": time.time(),
            "period_s": self.period_s,
            "t0_unix_s": loop.get("t0_unix_s"),
            "paced": bool(whole.meta.get("paced", record.get("paced", False))),
            "columns": [{"name": n, "unit": self.units[n], "description": self.descriptions[n]}
                        for n in self.names],
            "range": dict(self.options, decimation=self.step, rows=self.rows,
                          first_tick=int(next(self.trace.chunks(["tick"], 1))[0, 0]),
                          last_tick=int(self.trace.last("tick"))),
        }

    def meta_json(self) -> str:
        return json.dumps(self.meta, allow_nan=False, default=str)

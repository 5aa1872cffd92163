"""A sweep's output directory:

    sweep.json        the spec as run: axes, seeds, metrics, claim, the software version
    points.jsonl      one row per finished point, appended and flushed as each one finishes
                      (an interrupted sweep keeps every row written; the next call skips them)
    results.parquet   the table: one row per point of the spec, in the spec's order
    results.csv       the same table as CSV
    traces/KEY.npz    a point's traces, when the spec asks for them

A row: `point` (its index in the spec), `key`, one column per axis (named by its path),
`seed`, `state`, `fault`, `fault_detail`, every metric, `claim_value` and `claim_passed` (with
a claim), and the timing columns `time_run_s` (the run in the worker, s), `time_task_s` (the
whole task in the worker, s), `time_done_unix` (when it finished, s since the epoch).
"""

import json
import math
import os
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pa_csv
import pyarrow.parquet as pq

JOURNAL = "points.jsonl"
SPEC = "sweep.json"
TABLE = "results.parquet"
CSV = "results.csv"
TRACES = "traces"


def _plain(v):
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, list | tuple | dict):
        return json.dumps(v)  # a pair or matrix axis value: one cell, as JSON
    return v


class Results:
    """The output directory `out` of one sweep: `done` (key -> row) of the rows written
    before, `add(row)` writes one more as soon as it comes, `write_tables(points)` the
    tables."""

    def __init__(self, out):
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.done = {}
        path = self.out / JOURNAL
        if path.exists():
            for line in path.read_text().splitlines():
                try:
                    row = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line cut short by a kill: that point runs again
                self.done[row["key"]] = row
        self._journal = open(path, "a")

    def write_spec(self, data: dict):
        (self.out / SPEC).write_text(json.dumps(data, indent=2) + "\n")

    def add(self, row: dict):
        """Keep a finished point's row (and its traces) on disk now."""
        traces = row.pop("traces", None)
        if traces:
            (self.out / TRACES).mkdir(exist_ok=True)
            np.savez_compressed(self.out / TRACES / f"{row['key']}.npz", **traces)
        row = {k: _plain(v) for k, v in row.items()}
        self._journal.write(json.dumps(row) + "\n")
        self._journal.flush()
        os.fsync(self._journal.fileno())
        self.done[row["key"]] = row

    def close(self):
        self._journal.close()

    def write_tables(self, points, keys, columns) -> int:
        """results.parquet and results.csv: one row per point of `points` that has a row,
        in their order (`keys[i]` point i's key; `columns` the row's columns after `point`,
        `key`, the axes and `seed`); the number of rows."""
        rows = []
        for p, key in zip(points, keys, strict=True):
            if key not in self.done:
                continue
            row = {"point": p.index, "key": key}
            row.update({axis: _plain(v) for axis, v in p.values.items()})
            row["seed"] = p.seed
            done = self.done[key]
            row.update({c: done.get(c) for c in columns})
            rows.append(row)
        if not rows:
            return 0
        table = pa.Table.from_pylist(rows)
        pq.write_table(table, self.out / TABLE)
        pa_csv.write_csv(table, self.out / CSV)
        return len(rows)


def read_table(out):
    """The results table of a sweep's output directory (a pyarrow Table)."""
    return pq.read_table(Path(out) / TABLE)


def read_spec(out) -> dict:
    return json.loads((Path(out) / SPEC).read_text())

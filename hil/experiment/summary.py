"""A setup run judged from its trace: the summary `run_setup` returns and the JSON line
`hil run --json` prints. Everything here reads the trace (a `.htr` file or the ring's records
as a `hil.loop.trace_file.Trace`), so a run recorded by any process, or cut short by a killed
loop, is summarised the same way.

The experiment's ticks are the trace's records without the held ones (flag 4); their time is
`exp.t` (the experiment clock, which stops while held), their phase `exp.phase`. `summarize`
reads the trace in chunks (Trace.chunks) of the columns it needs (`summary_columns`), so a
trace file of any size is summarised in memory of about one float per grasped tick beside
one chunk; the traces it returns are read when asked (`RunTraces`).
"""

import json
import math
from collections.abc import Mapping

import numpy as np

from drivers.rig import ARMS
from hil.experiment.controller import ENTRIES, ee_names
from hil.experiment.dual_arm import DualArmMetrics, grasped_of
from hil.experiment.metrics import PhaseMetrics, evaluate_expectations, reach_tolerance
from hil.experiment.setup import EXPECT_KEYS, Setup
from hil.loop.symbols import arm_joint_names
from hil.loop.trace_file import FLAG_HELD, FLAG_LATE, FLAG_OVERRUN, Trace
from hil.maths.model import controller_model
from hil.outcome import RunState
from hil.standin import parse_faults

TRACES = {  # RunResult.traces name -> its [arm, ...] columns
    "q": arm_joint_names("q"), "qd": arm_joint_names("qd"), "qdd": arm_joint_names("qdd"),
    "x": ee_names(), "xd": ee_names("d"), "x_true": ee_names("", "true."),
    "x_target": ee_names("_d"), "tau": arm_joint_names("tau"),
    "delta": arm_joint_names("delta"), "f_v": ee_names("", "f_v."),
}


def experiment_rows(trace) -> np.ndarray:
    """Indices of the experiment's ticks: every record that is not held."""
    return np.flatnonzero((trace["flags"].astype(np.int64) & FLAG_HELD) == 0)


def traces_of(trace, rows=None, names=None) -> dict:
    """[tick, arm, ...] arrays of the experiment's ticks (zeros for a signal the setup does not
    have), plus `t` (experiment time) and `phase`; `names` (default all of TRACES, t and
    phase) chooses which. Without `rows` (the experiment's rows) the trace is read in chunks,
    into arrays of the experiment's length counted first."""
    names = list(TRACES) + ["t", "phase"] if names is None else names
    if rows is not None:
        return _traces_at(trace, rows, names)
    n = sum(len(experiment_rows(Trace(["flags"], block, [], {})))
            for block in trace.chunks(["flags"]))
    present = [c for c in trace_columns(names) if c in trace]
    shapes = _traces_at(Trace(present, np.zeros((0, len(present))), [], {}),
                        np.zeros(0, np.int64), names)
    out = {name: np.empty((n,) + v.shape[1:], v.dtype) for name, v in shapes.items()}
    row = 0
    for block in trace.chunks(present):
        chunk = Trace(present, block, [], {})
        rows = experiment_rows(chunk)
        for name, values in _traces_at(chunk, rows, names).items():
            out[name][row:row + len(rows)] = values
        row += len(rows)
    return out


def trace_columns(names) -> list[str]:
    """The columns the traces `names` (of TRACES, t and phase) are read from, and flags."""
    cols = ["flags"] + [c for name in names if name in TRACES for c in TRACES[name]]
    cols += [c for name, c in (("t", "exp.t"), ("phase", "exp.phase")) if name in names]
    return list(dict.fromkeys(cols))


def _traces_at(trace, rows, names) -> dict:
    out = {}
    for name in names:
        if name not in TRACES:
            continue
        if all(c in trace for c in TRACES[name]):
            out[name] = np.stack([trace[c][rows] for c in TRACES[name]],
                                 axis=1).reshape(-1, 2, 2)
        else:
            out[name] = np.zeros((len(rows), 2, 2))
    for name, col, dtype in (("t", "exp.t", np.float64), ("phase", "exp.phase", np.int64)):
        if name in names:
            out[name] = (trace[col][rows] if col in trace else np.zeros(len(rows))).astype(dtype)
    return out


class RunTraces(Mapping):
    """The traces of a run's experiment ticks (`traces_of`), each read from the trace when
    first asked and then kept."""

    def __init__(self, trace):
        self._trace = trace
        self._got = {}

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._got:
            if name not in self:
                raise KeyError(name)
            self._got[name] = traces_of(self._trace, names=[name])[name]
        return self._got[name]

    def __iter__(self):
        return iter(list(TRACES) + ["t", "phase"])

    def __len__(self) -> int:
        return len(TRACES) + 2

    def __contains__(self, name) -> bool:
        return name in TRACES or name in ("t", "phase")


def fault_of(code: str | None, detail: str, trace) -> dict | None:
    """The run's fault as {code (a hil.outcome.FaultCode value), detail, t_s (experiment
    time of the last tick, s)}, None without one; code and detail as the loop reported them."""
    if code is None:
        return None
    t_s = trace.last("exp.t") if len(trace) and "exp.t" in trace else 0.0
    return {"code": code, "detail": detail, "t_s": t_s}


MATRICES = [f"ctrl.{stem}_{e}" for stem in "MKB" for e in ENTRIES]
# The traces a summary reads, as traces_of names them.
SUMMARY_TRACES = ["x", "xd", "x_target", "q", "t", "phase"]


def summary_columns(trace) -> list[str]:
    """The columns of `trace` that `summarize` reads."""
    return [c for c in trace_columns(SUMMARY_TRACES) + MATRICES if c in trace]


def _matrix(chunk, stem: str, row: int) -> np.ndarray:
    return np.array([chunk[f"ctrl.{stem}_{e}"][row] for e in ENTRIES]).reshape(2, 2)


def summarize(setup: Setup, trace, fault: dict | None) -> tuple[dict, RunTraces, list]:
    """(summary, traces, expectations) of a run of `setup` (docs/control.md lists the
    summary's keys; M, K, B of the reference response are the trace's at each phase start).
    The trace is read in chunks; the traces are a RunTraces, read when asked."""
    names = summary_columns(trace)
    impedance = setup.controller.kind != "pd"
    # Phase i spans the experiment's ticks from its first to its last one (a first pass over
    # two columns finds them), its metrics start from the state at its first tick.
    spans, n, grasped = {}, 0, 0
    is_grasped = grasped_of(setup)
    first = [c for c in ("flags", "exp.phase") if c in trace]
    for block in trace.chunks(first):
        chunk = Trace(first, block, [], {})
        ph = traces_of(chunk, experiment_rows(chunk), ["phase"])["phase"]
        for i in np.unique(ph):
            idx = np.flatnonzero(ph == i)
            spans[int(i)] = (spans.get(int(i), (n + idx[0],))[0], n + idx[-1] + 1)
        n += len(ph)
        grasped += int(is_grasped[ph].sum())
    bounds = []
    for i in range(len(setup.phases)):
        if i not in spans:
            break
        bounds.append(spans[i])
    acc = {}  # (phase, arm index) -> PhaseMetrics
    starts = {}  # phase -> experiment time of its first tick
    dual = DualArmMetrics(setup, grasped)
    m_kg = None
    row = 0  # experiment ticks before this chunk
    for block in trace.chunks(names):
        chunk = Trace(names, block, [], {})
        rows = experiment_rows(chunk)
        tr = traces_of(chunk, rows, SUMMARY_TRACES)
        k = len(rows)
        if impedance and row == 0 and k:
            m = _matrix(chunk, "M", rows[0])
            m_kg = float(m[0, 0]) if m[0, 1] == m[1, 0] == 0 and m[0, 0] == m[1, 1] \
                else m.tolist()
        for i, (begin, end) in enumerate(bounds):
            lo, hi = max(begin, row) - row, min(end, row + k) - row
            if lo >= hi:
                continue
            if begin == row + lo:  # the phase's first tick
                starts[i] = float(tr["t"][lo])
                km = bm = None
                if impedance:
                    minv = np.linalg.inv(_matrix(chunk, "M", rows[lo]))
                    km = minv @ _matrix(chunk, "K", rows[lo])
                    bm = minv @ _matrix(chunk, "B", rows[lo])
                for a, arm in enumerate(ARMS):
                    if setup.phases[i].targets[a] is not None:
                        tol = reach_tolerance(setup.expect, arm, setup.phases[i].tolerance_m)
                        acc[i, a] = PhaseMetrics(tr["x"][lo, a].copy(),
                                                 tr["x_target"][lo, a].copy(), tol, km, bm,
                                                 tr["xd"][lo, a].copy())
            for a in range(len(ARMS)):
                if (i, a) in acc:
                    acc[i, a].add(tr["t"][lo:hi], tr["x"][lo:hi, a], tr["xd"][lo:hi, a])
        dual.add(tr["x"], tr["q"], tr["phase"])
        row += k
    phases = [{"name": setup.phases[i].name, "t_start_s": starts[i],
               "arms": {arm: acc[i, a].result() for a, arm in enumerate(ARMS)
                        if (i, a) in acc}}
              for i in range(len(bounds))]
    period = setup.period_s
    summary = {
        "setup": setup.name,
        "controller": setup.controller.kind,
        "model": controller_model(setup.controller.model,
                                  setup.controller.inertia_factors).source,
        "period_s": period,
        "duration_s": n * period,
        "ticks": n,
        "M_kg": m_kg,
        "observer": setup.observer.enabled,
        "predictor": setup.predictor.enabled,
        "saturated_ticks": int(trace.last("safety.clamped")) if len(trace) else 0,
        "fault": fault,
        "phases": phases,
        "dual_arm": dual.result(),
    }
    return summary, RunTraces(trace), evaluate_expectations(setup.expect, summary, EXPECT_KEYS)


def judged(state: str) -> bool:
    """Whether a run that ended in `state` is judged by its expectations: not one a stop
    ended early (it never got to what they describe)."""
    return state != RunState.STOPPED.label


def passed(setup: Setup, summary: dict, expectations: list, state: str) -> bool:
    """Judged, every expectation met, and no fault unless `[expect] fault` names it."""
    return (judged(state) and all(e["passed"] for e in expectations)
            and (summary["fault"] is None or "fault" in setup.expect))


def percentiles(values) -> dict:
    v = np.asarray(values, dtype=np.float64)
    if not v.size:
        return {"p50": None, "p99": None, "max": None}
    p50, p99 = np.percentile(v, [50, 99])
    return {"p50": float(p50), "p99": float(p99), "max": float(v.max())}


def _arm_line(summary: dict, arm: str, traces, a: int, tolerance: float) -> dict:
    ms = [ph["arms"][arm] for ph in summary["phases"] if arm in ph["arms"]]
    if ms:
        return {"final_error_m": ms[-1]["final_error_m"],
                "max_path_deviation_m": max(m["path_deviation_m"] for m in ms),
                "reached": ms[-1]["reached"]}
    x = traces["x"][:, a]  # read only for an arm without a target
    if not len(x):
        return {"final_error_m": None, "max_path_deviation_m": None, "reached": False}
    # No target in any phase: the arm holds where it started.
    err = np.linalg.norm(x - x[0], axis=1)
    return {"final_error_m": float(err[-1]), "max_path_deviation_m": float(err.max()),
            "reached": bool(err[-1] <= tolerance)}


def bridge_counts(trace) -> dict:
    """What the host saw of the I/O board's link over the run (the last record's
    `rig.lost_frames`: frames missing from the board's sequence, `rig.stale_frames`: ticks that
    reused a frame), None each when the trace has no such column. The board's watchdog trips
    travel in its frames (drivers.bridge.UpFrame.watchdog_trips) but the loop does not publish
    them: the stand-in's count is the run record's `standin` (standin_counts) when the run
    started its `hil sim`."""
    out = {}
    for key, col in (("lost_frames", "rig.lost_frames"), ("stale_frames", "rig.stale_frames")):
        out[key] = int(trace.last(col)) if len(trace) and col in trace else None
    return out


def standin_counts(events_path) -> dict | None:
    """What the `hil sim` a run started counted (its events file, docs/wire.md): the bridge
    watchdog's trips the host's frames came back from (`watchdog_trips`: during the run) and
    those they never did (`watchdog_trips_after_end`: once the loop's frames stopped), its
    late ticks and the seconds it lost; None without the file."""
    try:
        with open(events_path) as f:
            events = [json.loads(line) for line in f if line.endswith("\n")]
    except (OSError, ValueError):
        return None
    trips = sum(e.get("event") == "watchdog_trip" for e in events)
    cleared = sum(e.get("event") == "watchdog_clear" for e in events)
    end = next((e for e in reversed(events) if e.get("event") == "exit"), {})
    return {"watchdog_trips": cleared, "watchdog_trips_after_end": trips - cleared,
            "late_ticks": end.get("late_ticks"), "lost_s": end.get("lost_s")}


def run_line(setup: Setup, summary: dict, traces: dict, expectations: list, trace,
             state: str, stopped_by: str | None = None, **extra) -> dict:
    """The one JSON object `hil run --json` prints (docs/loop.md "Headless runs"); `state`
    is how the run ended (a hil.outcome.RunState label), `status` the same."""
    flags = trace["flags"].astype(np.int64) if len(trace) else np.zeros(0, np.int64)
    fault = summary["fault"]
    ok = passed(setup, summary, expectations, state)
    line = {
        "state": state,
        "status": state,
        "fault": None if fault is None else fault["code"],
        "fault_detail": None if fault is None else fault["detail"],
        "fault_t_s": None if fault is None else fault["t_s"],
        "stopped_by": stopped_by,
        "setup": setup.name,
        "ticks": len(trace),
        "experiment_ticks": summary["ticks"],
        "period_s": setup.period_s,
        "late_ticks": int(np.count_nonzero(flags & FLAG_LATE)),
        "overruns": int(np.count_nonzero(flags & FLAG_OVERRUN)),
        # Deadlines the loop skipped after late ticks (0 in lockstep and old traces).
        "skipped_deadlines": (int(trace.last("loop.skipped"))
                              if len(trace) and "loop.skipped" in trace.columns else 0),
        "compute_us": percentiles(trace["compute_us"] if len(trace) else []),
        "lateness_us": percentiles(trace["lateness_us"] if len(trace) else []),
        "saturated_ticks": summary["saturated_ticks"],
        "bridge": bridge_counts(trace),
        "arms": {arm: _arm_line(summary, arm, traces, a,
                                reach_tolerance(setup.expect, arm, setup.phases[-1].tolerance_m))
                 for a, arm in enumerate(ARMS)},
    }
    dual = summary["dual_arm"]
    if dual["distance_min_m"] is not None and (setup.coupling is not None
                                                or setup.plant.payload is not None):
        line["ee_distance_m"] = {k: dual[f"distance_{k}_m"] for k in ("min", "max", "mean")}
        line["sag_m"] = dual["sag_m"]
    if setup.obstacles:
        line["min_obstacle_clearance_m"] = dual["link_clearance_m"]
        line["min_ee_obstacle_clearance_m"] = dual["clearance_m"]
    if judged(state):
        line["expect"] = {"judged": True, "passed": all(e["passed"] for e in expectations),
                          "checks": expectations}
    else:  # the values stay, for what they are worth; the verdicts do not
        line["expect"] = {"judged": False, "passed": None,
                          "checks": [dict(e, passed=None) for e in expectations]}
    line.update(extra)
    line["passed"] = ok
    line["summary"] = summary
    return jsonable(line)


def injected_faults(trace, planned, reports=None, period_s: float = 1e-3) -> list[dict]:
    """Each injected fault of the run (`planned`: its `KIND@AT...` texts, in order) and the
    tick it began on the run's clock: `{fault, at_s, tick, t_s}` (t_s = tick x period_s;
    tick None when it did not begin within the trace). In lockstep (`reports` None) the first
    tick whose `sim.faults` has the fault's bit; against a stand-in process (`reports`: its
    fault events, hil.standin.fault_reports), the tick that read the first up frame the
    stand-in sent after the fault began (`frames` after tick 0's, counted in the trace's
    `rig.seq`), with the stand-in's own run time of it (`standin_run_t_s`)."""
    out = [{"fault": text, "at_s": f.at_s, "tick": None, "t_s": None}
           for text, f in zip(planned, parse_faults(planned), strict=True)]
    if reports is None:
        if "sim.faults" in trace:
            _first_ticks(trace, "sim.faults", {i: _bit(i) for i in range(len(out))}, out)
    else:
        frames = {}
        for r in reports:
            if 0 <= r["index"] < len(out):
                out[r["index"]]["standin_run_t_s"] = r["run_t"]
                if r.get("frames") is not None:
                    frames[r["index"]] = r["frames"]
        if "rig.seq" in trace and frames:
            _first_ticks(trace, "rig.seq", frames, out, unwrap=True)
    for f in out:
        if f["tick"] is not None:
            f["t_s"] = f["tick"] * period_s
    return out


def _bit(i: int):
    return lambda col: (col.astype(np.int64) >> i & 1) == 1


def _first_ticks(trace, column: str, wanted: dict, faults: list[dict], unwrap: bool = False):
    """Each fault's `tick`: the trace's tick at the first row where its test holds (wanted:
    index -> a test of the column's values, or with `unwrap` the number of frames after the
    first row's, `rig.seq` counted across its wraps at 2^16). Read in chunks."""
    left = dict(wanted)
    base = prev = None
    total = 0
    for block in trace.chunks(["tick", column]):
        col = block[:, 1]
        if unwrap:
            seq = col.astype(np.int64)
            if base is None:
                base = prev = int(seq[0])
            steps = np.diff(seq, prepend=prev) % 65536
            counted = total + np.cumsum(steps)
            total, prev = int(counted[-1]), int(seq[-1])
        for i, test in list(left.items()):
            rows = np.flatnonzero(counted >= test if unwrap else test(col))
            if len(rows):
                faults[i]["tick"] = int(block[rows[0], 0])
                del left[i]
        if not left:
            return


def jsonable(obj):
    """Plain JSON data: non-finite floats become null, numpy scalars Python numbers."""
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj

"""One point of a sweep, as a Dask worker runs it: the setup's lockstep run through the run
session's in-process path (`hil.experiment.session.run_setup`: the same loop and setup
controller as `hil run`, no child processes, which Dask's daemonic workers may not have) and
its row of the results table. A run that faults, or a point that raises, is that point's row
(state, fault code, detail), never an exception out of the task; only a worker on other
software refuses the point (VersionMismatch), so that it never yields a row under the wrong
key."""

import time
import traceback

import numpy as np

from hil.experiment.metrics import evaluate_expectations
from hil.experiment.session import run_setup
from hil.experiment.setup import EXPECT_KEYS, setup_from_dict
from hil.experiment.software import software_version
from hil.outcome import FaultCode, RunState
from hil.sweep.metrics import metric_value
from hil.sweep.version import version_text

# Columns that differ between two runs of the same point: the comparisons leave them out.
TIMING_COLUMNS = ("time_run_s", "time_task_s", "time_done_unix")


class VersionMismatch(RuntimeError):
    """A worker whose project version or commit is not the sweep's."""


def make_task(spec, point, key: str, version: dict) -> dict:
    """The task of `point` of the sweep `spec` (hil.sweep.spec), keyed `key`, for workers on
    `version`."""
    return {"key": key, "setup": point.setup, "duration_s": spec.duration_s,
            "metrics": spec.metrics, "claim": spec.claim, "traces": spec.traces,
            "version": version}


def run_point(task: dict) -> dict:
    """Run one point; `task`: key, setup (plain data), duration_s, metrics, claim, traces
    (names of RunResult.traces to return), version (the sweep's software version). The row:
    key, state, fault, fault_detail, every metric, claim_value and claim_passed (with a
    claim), the timing columns (TIMING_COLUMNS, s); with traces, `traces` ({name: array})."""
    t0 = time.perf_counter()
    mine = software_version()
    if mine != task["version"]:
        raise VersionMismatch(f"this worker runs {version_text(mine)}, the sweep "
                              f"{version_text(task['version'])}")
    row = {"key": task["key"]}
    run_s = None
    try:
        setup = setup_from_dict(task["setup"])
        t_run = time.perf_counter()
        result = run_setup(setup, duration_s=task["duration_s"])
        run_s = time.perf_counter() - t_run
        summary = result.summary
        fault = summary["fault"]
        row.update(state=result.loop["state"], fault=None if fault is None else fault["code"],
                   fault_detail=None if fault is None else fault["detail"])
        row.update({m: metric_value(summary, m) for m in task["metrics"]})
        if task["claim"]:
            judged = evaluate_expectations(task["claim"], summary, EXPECT_KEYS)[0]
            row.update(claim_value=judged["value"], claim_passed=judged["passed"])
        if task["traces"]:
            row["traces"] = {name: np.asarray(result.traces[name]) for name in task["traces"]}
    except Exception as exc:  # the point's own failure is its result, not the sweep's
        row.update(state=RunState.FAULTED.label, fault=FaultCode.LOOP_DIED.value,
                   fault_detail=f"{type(exc).__name__}: {exc} | "
                                f"{traceback.format_exc(limit=-3).strip()}")
        row.update({m: None for m in task["metrics"]})
        if task["claim"]:
            row.update(claim_value=None, claim_passed=None)
    row.update(time_run_s=run_s, time_task_s=time.perf_counter() - t0,
               time_done_unix=time.time())
    return row


def lost_row(task: dict, detail: str) -> dict:
    """The row of a point Dask gave up on (its workers died running it too often)."""
    row = {"key": task["key"], "state": RunState.FAULTED.label,
           "fault": FaultCode.LOOP_DIED.value, "fault_detail": detail}
    row.update({m: None for m in task["metrics"]})
    if task["claim"]:
        row.update(claim_value=None, claim_passed=None)
    row.update(time_run_s=None, time_task_s=None, time_done_unix=time.time())
    return row

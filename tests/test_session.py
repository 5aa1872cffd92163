"""The run session alone drives a whole run (real loop and recorder processes, the lockstep
stand-in paced to real time): start, a parameter group at a tick, hold, resume, stop; the
parameter-change log and the trace file read back agree on the tick. And the loop child builds
parts only from its registry of factory names."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.errors import IllegalStateMove
from hil.experiment.child import FACTORIES, LoopProcess
from hil.experiment.rundir import RunDirectory, is_run_directory
from hil.experiment.session import RunSession
from hil.experiment.setup import load_setup
from hil.loop import shm
from hil.loop.core import LoopConfig
from hil.loop.recorder import load_trace, missing_ticks
from hil.loop.ring import FLAG_HELD, RingReader
from hil.outcome import RunState
from hil.safety.profiles import LOCKSTEP
from hil.tools.vars import main as vars_main

pytestmark = pytest.mark.timeout(300)

ROOT = Path(__file__).resolve().parent.parent
EXAMPLE = ROOT / "examples" / "three-part-straight-line.toml"
LEAD = 300  # ticks between sending the group and its tick
GROUP = {"ctrl.K_xx": 1600.0, "ctrl.K_yy": 1700.0}  # two gains at one tick


def _until(cond, timeout: float, what: str):
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, f"not {what} after {timeout} s"
        time.sleep(0.005)


@pytest.fixture(scope="module")
def session_run(tmp_path_factory):
    run = RunDirectory(tmp_path_factory.mktemp("session") / "run")
    # Longer than the commands need, so the stop ends it, never the setup's last phase.
    with RunSession(load_setup(EXAMPLE), run, duration_s=20.0, paced=True) as session:
        assert session.start(), "the loop did not take the start"
        _until(lambda: session.state is RunState.RUNNING, 10, "running")
        prefix = session.loop.prefix
        reader = RingReader(session.ring_name)  # a live reader, as the service's stream
        try:
            _until(lambda: reader.head > 10, 30, "recording")
        finally:
            reader.close()
        at = session.tick + LEAD
        accepted = session.send("params", values=GROUP, at_tick=at)
        _until(lambda: session.tick >= at + 100, 60, "past the group's tick")
        hold = session.send("hold")
        assert session.state is RunState.HELD
        time.sleep(0.2)
        resume = session.send("resume")
        assert session.state is RunState.RUNNING
        time.sleep(0.2)
        stop = session.send("stop", by="user")
        assert session.wait(60)
        record = session.finish()
        log = session.param_log
    with pytest.raises(IllegalStateMove):
        session.send("hold")
    yield {"run": run, "prefix": prefix, "at": at, "accepted": accepted, "hold": hold,
           "resume": resume, "stop": stop, "record": record, "log": log,
           "trace": load_trace(str(run.trace))}


def test_the_group_applies_at_its_tick_in_the_log_and_the_trace(session_run):
    at, tr = session_run["at"], session_run["trace"]
    assert session_run["accepted"]["ok"] and session_run["accepted"]["at_tick"] == at
    (group,) = session_run["log"]
    assert group["accepted"] and group["values"] == GROUP and group["applied_tick"] == at
    assert {c["name"]: (c["tick"], c["new"]) for c in group["changes"]} == {
        n: (at, v) for n, v in GROUP.items()}
    assert missing_ticks(tr).size == 0 and tr.ticks[0] == 0
    for c in group["changes"]:
        column = tr[c["name"]]
        assert c["old"] != c["new"] and column[at - 1] == c["old"]
        np.testing.assert_array_equal(column, np.where(tr.ticks >= at, c["new"], c["old"]))
    assert session_run["record"]["param_log"] == session_run["log"]
    assert session_run["record"]["param_changes"] == group["changes"]


def test_hold_and_resume_hold_exactly_the_ticks_between_them(session_run):
    tr = session_run["trace"]
    h, r = session_run["hold"]["tick"], session_run["resume"]["tick"]
    assert session_run["hold"]["ok"] and session_run["resume"]["ok"] and h < r
    held = tr.ticks[(tr["flags"].astype(np.int64) & FLAG_HELD) != 0]
    s = session_run["stop"]["tick"]  # the pose holder drives the stop's way to rest too
    np.testing.assert_array_equal(held, np.r_[np.arange(h + 1, r + 1),
                                              np.arange(s + 1, tr.ticks[-1] + 1)])


def test_a_user_stop_ends_the_run_stopped_by_the_user(session_run):
    record, tr = session_run["record"], session_run["trace"]
    assert session_run["stop"]["ok"]
    assert record["state"] == "stopped" and record["stopped_by"] == "user"
    assert record["ticks"] == len(tr) < 20000 and tr.end["end"] == "closed"
    # The ticks of the way to rest follow the stop's, within the profile's bound.
    assert tr.ticks[-1] <= session_run["stop"]["tick"] + 1 + round(
        LOCKSTEP.stop_to_rest_s / record["period_s"])


def test_the_run_directory_is_marked_and_holds_the_run(session_run):
    run = session_run["run"]
    assert is_run_directory(run.path) and not is_run_directory(run.path.parent)
    for path in (run.setup, run.loop_result, run.summary, run.trace, run.end_record):
        assert path.exists() and path in run.own_files()
    assert json.loads(run.summary.read_text()) == session_run["record"]
    assert not shm.unlink_prefix(session_run["prefix"] + "_")  # the session released them


def test_the_loop_child_refuses_a_factory_outside_the_registry(tmp_path):
    """`python -m hil.experiment.child SPEC.json` with a "module:function" that would run a
    shell command: refused by name, nothing imported or called, no segment made."""
    touched = tmp_path / "touched"
    prefix = shm.new_prefix("hiltest")
    spec = {"factory": "os:system", "kwargs": {"command": f"touch {touched}"},
            "config": LoopConfig().to_dict(), "prefix": prefix,
            "result_path": str(tmp_path / "loop.json")}
    (tmp_path / "spec.json").write_text(json.dumps(spec))
    proc = subprocess.run([sys.executable, "-m", "hil.experiment.child",
                           str(tmp_path / "spec.json")], capture_output=True, text=True,
                          cwd=ROOT, timeout=120)
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "factory: 'os:system' is not a registered loop factory" in proc.stderr
    assert "Traceback" not in proc.stderr and not touched.exists()
    result = json.loads((tmp_path / "loop.json").read_text())
    assert result["state"] == "invalid" and result["field"] == "factory"
    assert not shm.unlink_prefix(prefix + "_")


def test_a_spawned_loop_with_an_old_factory_path_is_refused(tmp_path):
    assert "hil.experiment.joint_pd:lockstep_demo" not in FACTORIES
    loop = LoopProcess("hil.experiment.joint_pd:lockstep_demo", {},
                       result_path=str(tmp_path / "loop.json"))
    try:
        loop.start()
        assert loop.join(120) == 2
        with pytest.raises(RuntimeError, match="exited with code 2"):
            loop.wait_state(timeout=1)
    finally:
        loop.cleanup()
    assert json.loads((tmp_path / "loop.json").read_text())["state"] == "invalid"


def test_hil_vars_takes_a_setup_or_demo_never_a_module_path(capsys):
    assert vars_main(["demo"]) == 0
    out = capsys.readouterr().out
    assert "loop.tick" in out and "ctrl.K_xx" not in out
    assert vars_main(["hil.experiment.joint_pd:lockstep_demo"]) == 2
    assert "a setup file, or demo" in capsys.readouterr().err

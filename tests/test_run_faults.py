"""Faults on the run's clock (issue 16, "Faults on the run's clock"), through real `hil run`
and `hil sim` processes: a fault at @0.5 lands at exactly tick 500 of a 1 ms lockstep run,
and within one tick with `--rig sim` and against a `hil sim` the run did not start; `hil sim
--fault-clock standin` counts from its own start; bad fault text is refused by field.

Where a fault lands is judged from what the loop saw, not from the run record's claim: an
encoder glitch is the tick at which the traced joint angle jumps by the glitch's counts, a
drive alarm the tick at which the loop's rig checks faulted on it; the record's `faults`
must then name the same tick."""

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.rig import RigDescription
from hil.loop.trace_file import load_trace
from hil.maths.kinematics import rig_kinematics
from hil.standin import SimProcess, fault_reports

pytestmark = pytest.mark.timeout(300)

ROOT = Path(__file__).resolve().parent.parent
# The arms hold where the stand-in powers up (the end-effectors at the home pose): a free
# run's stalls on a loaded machine then read as no motion at all (a stall during a move reads
# as a velocity spike), and the glitch's step is the only one in the angle.
HOME_X = [[float(v) for v in kin.fk(q)]
          for kin, q in zip(rig_kinematics(), RigDescription().home_pose(), strict=True)]
SETUP_DATA = {
    "name": "faults on the run's clock",
    "period_s": 0.001,
    "controller": {"kind": "three-part", "M": 20.0, "K": 1280.0, "B": 320.0},
    "phases": [{"name": "hold", "duration_s": 1.5, "left": HOME_X[0], "right": HOME_X[1],
                "tolerance_m": 0.01}],
}
GLITCH_COUNTS = 800
GLITCH = f"encoder-glitch@0.5:left1={GLITCH_COUNTS}"
ALARM = "drive-alarm@0.8:right2"
# The Left shoulder's resolver: counts per revolution (Table D-1).
LEFT1_COUNTS_PER_REV = 614400
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(
    [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}


@pytest.fixture
def setup_file(tmp_path) -> Path:
    path = tmp_path / "setup.json"
    path.write_text(json.dumps(SETUP_DATA))
    return path


def hil_run(*args, timeout=240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil", "run", *map(str, args), "--json"],
                          capture_output=True, text=True, env=ENV, cwd=ROOT, timeout=timeout)


def record(proc) -> dict:
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    lines = proc.stdout.splitlines()
    assert len(lines) == 1, (proc.stdout, proc.stderr[-3000:])
    return json.loads(lines[0])


def glitch_tick(trace) -> int:
    """The tick whose angle of the Left shoulder is the first to hold the glitch: the one
    step of left.q1 that exceeds its neighbours' by the glitch's counts."""
    q, ticks = trace["left.q1"], trace["tick"]
    steps = np.diff(q)
    k = int(np.argmax(np.abs(steps)))
    motion = np.median(steps[max(0, k - 20):k])  # the arm's own step around it
    jump = abs(steps[k] - motion)
    assert jump == pytest.approx(GLITCH_COUNTS * 2 * math.pi / LEFT1_COUNTS_PER_REV, rel=0.1)
    return int(ticks[k + 1])


def landed(line: dict, trace) -> tuple[int, int]:
    """(the glitch's tick, the drive alarm's tick) as the loop saw them, after checking that
    the run record names the same ticks."""
    assert line["state"] == "faulted" and line["fault"] == "drive_alarm", line
    glitch, alarm = glitch_tick(trace), int(trace.ticks[-1])
    faults = {f["fault"]: f for f in line["faults"]}
    assert set(faults) == {GLITCH, ALARM}
    assert faults[GLITCH]["tick"] == glitch and faults[ALARM]["tick"] == alarm, line["faults"]
    assert faults[GLITCH]["at_s"] == 0.5 and faults[ALARM]["at_s"] == 0.8
    return glitch, alarm


def test_lockstep_a_fault_at_half_a_second_lands_on_tick_500(tmp_path, setup_file):
    out = tmp_path / "run"
    line = record(hil_run(setup_file, "--duration", "1", "--fault", GLITCH, "--fault", ALARM,
                          "--out", out))
    trace = load_trace(str(out / "trace.htr"))
    assert landed(line, trace) == (500, 800)
    assert trace.meta["faults"] == [GLITCH, ALARM] and trace.meta["fault_clock"] == "run"
    # The trace's own mark: the faults' bits in sim.faults from their ticks on.
    bits = trace["sim.faults"].astype(np.int64)
    assert np.flatnonzero(bits & 1)[0] == 500 and np.flatnonzero(bits & 2)[0] == 800


def test_rig_sim_a_fault_lands_within_one_tick(tmp_path, setup_file):
    out = tmp_path / "run"
    line = record(hil_run(setup_file, "--rig", "sim", "--duration", "1", "--fault", GLITCH,
                          "--fault", ALARM, "--out", out))
    glitch, alarm = landed(line, load_trace(str(out / "trace.htr")))
    assert abs(glitch - 500) <= 1 and abs(alarm - 800) <= 1, (glitch, alarm)
    # The stand-in counted from the registers tick 0 read (found by the frame's seq).
    start, reports = fault_reports(str(out / "sim-events.jsonl"))
    assert start["exact"] and start["fault_clock"] == "run"
    assert [r["fault"] for r in reports] == [GLITCH, ALARM]
    assert [round(r["run_t"], 6) for r in reports] == [0.5, 0.8]


def test_against_a_hil_sim_started_apart_from_the_run(tmp_path, setup_file):
    events = tmp_path / "events.jsonl"
    with SimProcess(["--fault", GLITCH, "--fault", ALARM, "--events", events]) as sim:
        conn = tmp_path / "connection.json"
        conn.write_text(json.dumps(sim.connection))
        # Its faults are the stand-in's: the run cannot add any of its own there.
        refused = record(hil_run(setup_file, "--rig", conn, "--fault", GLITCH,
                                 "--out", tmp_path / "no"))
        assert refused["state"] == "invalid" and refused["field"] == "--fault", refused
        time.sleep(1.0)  # the stand-in's own clock runs ahead of the run's
        out = tmp_path / "run"
        line = record(hil_run(setup_file, "--rig", conn, "--profile", "vm",
                              "--allow-loose-profile", "--duration", "1", "--out", out))
    glitch, alarm = landed(line, load_trace(str(out / "trace.htr")))
    assert abs(glitch - 500) <= 1 and abs(alarm - 800) <= 1, (glitch, alarm)


def test_hil_sim_counts_from_its_own_start_when_asked(tmp_path):
    own, run = tmp_path / "own.jsonl", tmp_path / "run.jsonl"
    with SimProcess(["--fault", GLITCH, "--fault-clock", "standin", "--events", own]), \
            SimProcess(["--fault", GLITCH, "--events", run]):
        time.sleep(2.0)  # no host: nothing marks a run's tick 0
    begun = [e for e in map(json.loads, own.read_text().splitlines())
             if e["event"] == "fault"]
    assert [e["fault"] for e in begun] == [GLITCH]
    # Plant time from its start (the first tick ends at one period).
    assert 0.5 <= begun[0]["t"] <= 0.5 + 1e-3 + 1e-9 and begun[0]["run_t"] == begun[0]["t"]
    waited = [json.loads(e) for e in run.read_text().splitlines()]
    assert waited[-1]["event"] == "exit" and waited[-1]["t"] > 1.0
    assert not [e for e in waited if e["event"] in ("fault", "run_start")]


@pytest.mark.parametrize("text, why", [
    ("encoder-glitch", "expected KIND@AT"),
    ("drive-alarm@0.5:middle3", "target 'middle3'"),
    ("estop@soon:left", "could not convert"),
])
def test_bad_fault_text_is_refused_by_field(tmp_path, setup_file, text, why):
    proc = hil_run(setup_file, "--fault", text, "--out", tmp_path / "no")
    line = record(proc)
    assert proc.returncode == 2 and line["state"] == "invalid", line
    assert line["field"] == "--fault" and why in line["reason"] and text in line["reason"]
    assert "hil run: --fault: " in proc.stderr
    assert not (tmp_path / "no").exists()  # refused before anything was made

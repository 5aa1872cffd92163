"""The acceptance of the safety profiles with real processes: a free run against a `hil sim`
child (the run session's), whose loop process the test stops for 50 ms (SIGSTOP, SIGCONT)
once it runs. Under `rig` (lateness limit 20 ms, libfranka's 20 lost 1 kHz cycles) the run
faults with `deadline` at the tick after the stall; under `vm` (100 ms) it runs to its end.

Stalls are not motion: the same 50 ms stop, of the loop and of `hil sim`, in the middle of a
move (joints at 0.4-0.9 rad/s in lockstep, where 50 ms read as one period would be tens of
rad/s, beyond the joint-velocity limit): the run ends done, the loop's stall counted in late
ticks and skipped deadlines, the stand-in's in stale frames, and no joint speed in the trace
beyond a few times the lockstep run's peak (docs/estimation.md, "Samples with their own
time"; the estimators' own tests: tests/test_stalls.py).

The free factories (`setup.free`, `demo.free`) give a CAN rig's drives the profile's heartbeat
and SYNC timeouts.

The arms hold still where the stand-in powers up (`[start]` = the phase's targets): the one
velocity estimate that spans a stall is then still near zero, so nothing but the lateness
limit can end the run. The stall comes right after the start, so that this VM's own stalls
(which `rig` would fault on: that is why every other free test chooses `vm`) have little
time to come first.
"""

import json
import os
import signal
import time

import numpy as np
import pytest
from test_watchdog_kill import can_elbows_rig

from hil.experiment.controller import free_parts
from hil.experiment.demo_parts import free_demo
from hil.experiment.session import RunSession, run_setup, sim_args_for
from hil.experiment.setup import setup_from_dict
from hil.loop.recorder import load_trace
from hil.safety.profiles import PROFILES
from hil.standin import SimProcess

pytestmark = pytest.mark.timeout(400)

STALL_S = 0.05
HOLD = {"left": [-0.15, 0.23], "right": [0.15, 0.23]}
SETUP = {
    "name": "stall",
    "period_s": 0.001,
    "controller": {"kind": "three-part", "M": 20.0, "K": 1280.0, "B": 320.0},
    "start": HOLD,
    "phases": [{"name": "hold", "duration_s": 1.0, **HOLD}],
    "expect": {"fault": False},
}


def stalled_run(tmp_path, profile: str, setup: dict = SETUP, process: str = "loop",
                at_tick: int = 20) -> tuple[dict, dict, int]:
    """The run record, the loop's result and the tick at which `process` (the loop, or the
    `hil sim` child: "sim") was stopped."""
    setup = setup_from_dict(setup)
    with RunSession(setup, tmp_path / profile, sim_args=sim_args_for(setup),
                    profile=profile) as session:
        assert session.start(), session.replies
        end = time.monotonic() + 30
        while (session.tick or 0) < at_tick:
            assert time.monotonic() < end and not session.state.ended, session.state
            time.sleep(0.001)
        pid = session.loop.pid if process == "loop" else session.sim.proc.pid
        stalled_at = session.tick
        os.kill(pid, signal.SIGSTOP)
        try:
            time.sleep(STALL_S)
        finally:
            os.kill(pid, signal.SIGCONT)
        assert session.wait(60)
        line = session.finish()
    return line, session.loop_result, stalled_at


def test_under_rig_a_50_ms_stall_faults_with_deadline(tmp_path):
    line, result, stalled_at = stalled_run(tmp_path, "rig")
    assert line["profile"] == "rig"
    assert line["state"] == "faulted" and line["fault"] == "deadline", (
        line["fault"], line["fault_detail"])
    assert "limit 20 ms" in line["fault_detail"]
    late_ms = float(line["fault_detail"].split("tick started ")[1].split(" ms")[0])
    assert late_ms >= STALL_S * 1e3 * 0.9  # this stall's lateness, not one of the VM's own
    assert result["fault_tick"] >= stalled_at
    assert not line["passed"]


def test_under_vm_a_50_ms_stall_passes(tmp_path):
    line, result, _ = stalled_run(tmp_path, "vm")
    assert line["profile"] == "vm"
    assert line["state"] == "done", (line["fault"], line["fault_detail"])
    assert line["ticks"] == 1000 and result["fault"] is None
    # The stall happened: one tick started at least its length late (us).
    assert line["lateness_us"]["max"] >= STALL_S * 1e6 * 0.9
    assert line["passed"], [c for c in line["expect"]["checks"] if not c["passed"]]


MOVE = {  # test_run_free's move: 4 cm at the standard impedance
    "name": "stalled move",
    "period_s": 0.001,
    "controller": {"kind": "three-part", "M": 20.0, "K": 1280.0, "B": 320.0},
    "phases": [{"name": "nudge", "duration_s": 1.0, "left": [-0.15, 0.23],
                "right": [0.15, 0.23], "tolerance_m": 0.01}],
    "expect": {"fault": False},
}
MOVE_STALL_TICK = 150  # the joints at 0.4 rad/s and more here in lockstep
# A sample of the stand-in's plant lands a plant period early or late against the host's
# frames (the two clocks are not in step): one speed estimate in a few is up to twice the
# speed and the next near zero. Four times the peak leaves that room, well below the tens
# of times a stall read as one period gives.
SPEED_ROOM = 4.0
QD = ("left.qd1", "left.qd2", "right.qd1", "right.qd2")


def stalled_move(tmp_path, process: str):
    """The run record, the loop's result, the trace, the stall's tick, and the peak joint
    speed of the same move in lockstep (rad/s)."""
    line, result, at = stalled_run(tmp_path, "vm", MOVE, process, MOVE_STALL_TICK)
    assert line["state"] == "done", (line["fault"], line["fault_detail"])
    assert line["ticks"] == 1000 and result["fault"] is None
    lockstep = run_setup(setup_from_dict(MOVE)).traces["qd"]
    moving = np.abs(lockstep[at:at + 50]).max(axis=(1, 2))
    assert moving.min() > 0.3  # the stall came in the middle of the move
    tr = load_trace(line["trace_file"])
    speed = np.abs(np.stack([tr[n] for n in QD], axis=1)).max()
    assert speed <= SPEED_ROOM * np.abs(lockstep).max(), (speed, np.abs(lockstep).max())
    return line, result, tr, at


def test_a_50_ms_stall_of_the_loop_in_a_move_is_late_ticks_not_motion(tmp_path):
    line, result, tr, at = stalled_move(tmp_path, "loop")
    assert line["lateness_us"]["max"] >= STALL_S * 1e6 * 0.9
    assert line["late_ticks"] >= 1
    # the deadlines the stall passed were skipped, not caught up (loop.skipped in the trace)
    assert result["skipped"] >= 0.8 * STALL_S / MOVE["period_s"]
    assert tr["loop.skipped"][-1] == result["skipped"]


def test_a_50_ms_stall_of_hil_sim_in_a_move_is_stale_frames_not_motion(tmp_path):
    line, _, tr, at = stalled_move(tmp_path, "sim")
    # The loop went on at its period and read the last frame again while the stand-in slept:
    # the longest run of stale ticks after the stop spans most of the stall in wall time
    # (tick + skipped deadlines periods from tick 0: this VM may skip some of them too).
    window = (tr.ticks >= at) & (tr.ticks <= at + 150)
    stale = np.diff(tr["rig.stale_frames"][window]) > 0
    wall_s = (tr.ticks + tr["loop.skipped"])[window][1:] * MOVE["period_s"]
    runs, start = [], None
    for i, repeated in enumerate(np.append(stale, False)):
        if repeated and start is None:
            start = i
        elif not repeated and start is not None:
            runs.append((i - start, wall_s[i - 1] - wall_s[start]))
            start = None
    count, span_s = max(runs)
    assert count >= PROFILES["vm"].max_lost_frames and span_s >= 0.7 * STALL_S, runs
    # the stand-in's answers to the frames it found on waking are not lost frames
    assert line["fault"] is None


@pytest.mark.parametrize("name", ["rig", "vm"])
def test_the_free_factories_give_the_drives_the_profiles_can_timeouts(tmp_path, name):
    p = PROFILES[name]
    rig = tmp_path / "rig.json"
    rig.write_text(json.dumps(can_elbows_rig().to_dict()))
    with SimProcess(("--rig", str(rig))) as sim:
        for build in (lambda: free_demo(sim.connection, profile=name),
                      lambda: free_parts(SETUP, sim.connection, profile=name)):
            parts = build()
            try:
                chain = parts.io.cia402
                assert (chain.heartbeat_s, chain.consumer_timeout_s, chain.sync_timeout_s) == (
                    p.heartbeat_s, p.consumer_timeout_s, p.sync_timeout_s)
            finally:
                parts.close()

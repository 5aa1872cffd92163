"""A stop's way to rest and the e-stop, with real processes, checked on the stand-in's side.

A user stop or a signal while the arms move: the pose holder brings them to rest (the joint
speeds in the trace fall below the profile's rest speed), and only then do the stand-in's DACs
go to zero and its drives' servos off, with the plant at rest; a stop whose rest the bound
cuts short ends stopped all the same, the plant still moving when its torque went. The e-stop
flag, raised from outside the loop, faults the run `estop_request` and zeroes the torque
from the next tick, the arms still moving, also while armed and on the way to rest.

What reaches the drives comes from the stand-in's events file (HIL_SIM_EVENTS:
firmware_sim.board.StandIn.log_outputs, the in-process stand-in of lockstep and `hil sim`
alike): `dac_zero` when the DACs went to all zero, `servo` when a drive's servo switched, each
with the plant's applied torque and its true joint speeds.
"""

import json
import os
import signal
import time

import numpy as np
import pytest
from loop_wrappers import Scripted
from test_run_cli import SETUP
from test_run_signals import finish, kill_group, start_run, wait_ticks

from firmware_sim.server import EVENTS_ENV, read_events
from hil.experiment.child import LoopProcess
from hil.experiment.demo_parts import lockstep_demo
from hil.experiment.rundir import RunDirectory
from hil.experiment.session import RunSession
from hil.experiment.setup import setup_from_dict
from hil.loop import shm
from hil.loop.core import Loop, LoopConfig
from hil.loop.estop import raise_estop
from hil.loop.recorder import load_trace
from hil.loop.ring import RingReader
from hil.loop.symbols import arm_joint_names
from hil.outcome import RunState
from hil.safety.profiles import LOCKSTEP, VM

pytestmark = pytest.mark.timeout(400)

Q = arm_joint_names("q")
TAU = arm_joint_names("tau")


def joint_speeds(tr) -> np.ndarray:
    """Every joint's speed (rad/s) per record, from the trace's angles and nominal times
    by central differences over 20 ms (not the loop's own estimate)."""
    q, t = tr.read(Q), tr.read(["loop.t"])[:, 0]
    n = 10
    speed = np.full(q.shape, np.inf)
    speed[n:-n] = np.abs(q[2 * n:] - q[:-2 * n]) / (t[2 * n:] - t[:-2 * n])[:, None]
    return speed


def output_events(path) -> tuple[list[dict], list[dict]]:
    """(dac_zero events, servo-off events) of the stand-in's events file."""
    events = read_events(str(path))
    return ([e for e in events if e["event"] == "dac_zero"],
            [e for e in events if e["event"] == "servo" and not e["on"]])


def fastest(rows) -> float:
    return max(abs(v) for row in rows for v in row)


def stop_ticks(loop: dict) -> tuple[int, int]:
    """The ticks of running/held -> stopping and of stopping -> its end."""
    begin = next(t["tick"] for t in loop["transitions"] if t["to"] == "stopping")
    return begin, loop["transitions"][-1]["tick"]


@pytest.mark.parametrize("sig, rig", [(signal.SIGINT, "lockstep"), (signal.SIGTERM, "lockstep"),
                                      (signal.SIGINT, "sim")])
def test_a_signal_mid_motion_brings_the_arms_to_rest_then_zero_torque(tmp_path, monkeypatch,
                                                                      sig, rig):
    # The stand-in's events: the in-process one writes them where HIL_SIM_EVENTS says, a
    # `hil sim` the run starts into the run directory (`--events`, the run record's source).
    if rig == "lockstep":
        events = tmp_path / "events.jsonl"
        monkeypatch.setenv(EVENTS_ENV, str(events))
    else:
        events = tmp_path / "run" / "sim-events.jsonl"
    profile = LOCKSTEP if rig == "lockstep" else VM
    if rig == "sim":  # a slower move: a VM's stalls then read as less speed (issue 16, 5.)
        setup = dict(SETUP, phases=[dict(SETUP["phases"][0], duration_s=4.0)])
        proc, pids, prefix, _ = start_run(tmp_path, "--rig", "sim", setup=setup)
    else:
        proc, pids, prefix, _ = start_run(tmp_path)
    try:
        wait_ticks(proc, prefix, 450)  # mid-way through the setup's 1.2 s move
        if sig == signal.SIGINT:
            os.killpg(proc.pid, sig)  # Ctrl-C: the whole process group
        else:
            os.kill(proc.pid, sig)
        line, stderr, took = finish(proc, 60)
        exited = time.time()
    finally:
        kill_group(proc)
    assert proc.returncode == 128 + sig, stderr[-3000:]
    assert "Traceback" not in stderr, stderr[-3000:]
    run = tmp_path / "run"
    loop = json.loads((run / "loop.json").read_text())
    assert line["state"] == loop["state"] == "stopped" and loop["stopped_by"] == sig.name
    assert loop["stop"]["at_rest"] and "brought to rest" in loop["safe_stop"], loop["safe_stop"]
    # The prompt is back within about two seconds of the stop's bound (a loaded VM's margin);
    # with `hil sim` a few more: that process's own exit comes before the prompt.
    after_loop = exited - os.path.getmtime(run / "loop.json")
    assert took < profile.stop_to_rest_s + (3.0 if rig == "lockstep" else 6.0), (
        f"{took:.1f} s from {sig.name} to the exit, {after_loop:.1f} s after the loop's end")

    tr = load_trace(str(run / "trace.htr"))
    assert tr.end["end"] == "closed" and len(tr) == line["ticks"]
    begin, end = stop_ticks(loop)
    assert tr.ticks[-1] == end and end > begin
    speed = joint_speeds(tr)
    tau = tr.read(TAU)
    assert speed[begin].max() > 5 * profile.rest_speed_rad_s  # the arms moved at the stop
    # Ticks went on being recorded while stopping, the pose holder driving (the held flag, so
    # the summary's experiment leaves them out) and never dropping the torque ...
    stopping = np.arange(begin + 1, end + 1)
    assert np.all(tr.read(["loop.held"])[stopping, 0] == 1)
    assert np.all(np.abs(tau[stopping]).max(axis=1) > 0)
    # ... until every joint had been below the rest speed for the dwell.
    dwell = round(profile.rest_dwell_s / line["period_s"])
    assert np.all(speed[end - dwell + 11:end - 10] < profile.rest_speed_rad_s)

    # At the stand-in: the DACs went to zero once, after the stop, with the plant at rest, and
    # the plant's torque with them; then every servo off.
    zeros, servo_off = output_events(events)
    assert len(zeros) == 1, zeros
    zero = zeros[0]
    assert fastest(zero["qd"]) < profile.rest_speed_rad_s, zero
    assert fastest(zero["tau"]) == 0.0 and not any(zero["dac"])
    assert sorted(e["joint"] for e in servo_off) == ["left1", "left2", "right1", "right2"]
    assert all(fastest(e["qd"]) < profile.rest_speed_rad_s for e in servo_off), servo_off
    if rig == "lockstep":  # the host's frames are the stand-in's: the same frame count
        seq = tr.read(["rig.seq"])[:, 0]
        assert zero["frame_seq"] == (int(seq[-1]) + 2) & 0xFFFF  # the last tick, then zero
        assert all(e["t"] >= zero["t"] and fastest(e["tau"]) == 0.0 for e in servo_off)
    else:  # the zero frame and the servo-off commands come on two links, in either order
        assert all(abs(e["t"] - zero["t"]) < 0.5 for e in servo_off), (zero, servo_off)
    assert not shm.segments(prefix + "_")


def _lockstep_loop(tmp_path, config: LoopConfig, duration_s: float = 5.0) -> LoopProcess:
    setup = setup_from_dict(SETUP)
    loop = LoopProcess("setup.lockstep", {"setup": setup.to_dict(), "duration_s": duration_s},
                       config, result_path=str(tmp_path / "loop.json"))
    return loop.start()


def test_a_stop_the_bound_cuts_short_ends_stopped_with_the_arms_still_moving(tmp_path,
                                                                            monkeypatch):
    """A bound shorter than the rest can be reached in: the stop ends at the bound, stopped
    (not faulted), and says the arms were not at rest; the stand-in's torque went to zero
    with the plant still moving."""
    events = tmp_path / "events.jsonl"
    monkeypatch.setenv(EVENTS_ENV, str(events))
    bound_s = 0.02
    config = LoopConfig(**dict(LOCKSTEP.loop_limits(), stop_to_rest_s=bound_s), paced=True)
    loop = _lockstep_loop(tmp_path, config)
    try:
        loop.wait_state((RunState.RUNNING,), timeout=240)
        while loop.symbols.get("loop.tick") < 500:
            time.sleep(0.01)
        reply_id = loop.client().send("stop", by="user")
        assert loop.join(30) == 0
        replies = loop.client().replies()
    finally:
        loop.cleanup()
    assert next(r for r in replies if r.get("id") == reply_id)["ok"]
    result = json.loads((tmp_path / "loop.json").read_text())
    assert result["state"] == "stopped" and result["stopped_by"] == "user"
    assert result["fault"] is None
    stop = result["stop"]
    assert not stop["at_rest"] and stop["ticks"] == round(bound_s / config.period_s)
    assert "not at rest after the 0.02 s bound" in result["safe_stop"], result["safe_stop"]
    begin, end = stop_ticks(result)
    assert end - begin == stop["ticks"]
    zeros, servo_off = output_events(events)
    assert len(zeros) == 1 and fastest(zeros[0]["qd"]) > 10 * config.rest_speed_rad_s, zeros
    assert fastest(zeros[0]["tau"]) == 0.0 and len(servo_off) == 4


def test_the_e_stop_faults_the_run_with_zero_torque_from_the_next_tick(tmp_path, monkeypatch):
    """RunSession.estop() mid-motion: faulted `estop_request`, the fault tick's torque zero in
    the trace and at the stand-in (its DACs zero in the frame that tick wrote), the arms
    still moving (no way to rest), then servo off; the trace and the flight record kept."""
    events = tmp_path / "events.jsonl"
    monkeypatch.setenv(EVENTS_ENV, str(events))
    run = RunDirectory(tmp_path / "run")
    with RunSession(setup_from_dict(SETUP), run, duration_s=30.0, paced=True) as session:
        assert session.start()
        end = time.monotonic() + 60
        while session.tick < 450:
            assert time.monotonic() < end
            time.sleep(0.01)
        assert session.estop()
        assert session.wait(30)
        record = session.finish()
        assert not session.estop()  # no loop any more: nothing to stop
    assert record["state"] == "faulted" and record["fault"] == "estop_request"
    assert f"by process {os.getpid()}" in record["fault_detail"]
    loop = json.loads(run.loop_result.read_text())
    k = loop["fault_tick"]
    assert loop["stop"] == {} and loop["safe_stop"] == "zero torque, drives disabled"
    tr = load_trace(str(run.trace))
    assert tr.end["end"] == "closed" and tr.ticks[-1] == k and len(tr) == k + 1  # data kept
    tau = tr.read(TAU)
    assert np.abs(tau[k - 1]).max() > 0 and np.all(tau[k] == 0)
    assert joint_speeds(tr)[k - 10].max() > 5 * LOCKSTEP.rest_speed_rad_s
    zeros, servo_off = output_events(events)
    assert len(zeros) == 1, zeros
    zero = zeros[0]
    assert zero["frame_seq"] == (int(tr.read(["rig.seq"])[k, 0]) + 1) & 0xFFFF
    assert fastest(zero["tau"]) == 0.0 and fastest(zero["qd"]) > 5 * LOCKSTEP.rest_speed_rad_s
    assert len(servo_off) == 4 and all(e["t"] >= zero["t"] for e in servo_off)
    assert run.flight_record.exists()


def test_the_e_stop_while_armed_faults_before_any_tick(tmp_path):
    """Raised by another process's hand (raise_estop by segment name) while the loop waits
    armed, the start pose held: faulted `estop_request` from armed, no tick run."""
    config = LoopConfig(**LOCKSTEP.loop_limits(), paced=True, wait_for_start_s=60.0)
    loop = _lockstep_loop(tmp_path, config)
    try:
        assert loop.wait_state((RunState.ARMED,), timeout=240) is RunState.ARMED
        raise_estop(loop.names["estop"])
        assert loop.join(30) == 1
    finally:
        loop.cleanup()
    result = json.loads((tmp_path / "loop.json").read_text())
    assert result["state"] == "faulted" and result["fault"] == "estop_request"
    assert result["ticks"] == 0 and result["transitions"][-1]["from"] == "armed"
    assert result["safe_stop"] == "zero torque, drives disabled"
    with pytest.raises(FileNotFoundError):  # its segments are gone with the run
        raise_estop(loop.names["estop"])


def test_a_fault_on_the_way_to_rest_zeroes_the_torque_at_once(prefix):
    """The e-stop raised while stopping (in process, on the lockstep stand-in): faulted from
    the tick it is read, zero torque in that very tick, no rest awaited."""
    parts = lockstep_demo(seed=7, target_offset=np.array([[0.6, -0.6], [-0.6, 0.6]]))
    loop = Loop(parts, LoopConfig(**LOCKSTEP.loop_limits(), paced=False, duration_s=3.0),
                prefix=prefix)
    client = loop.client()

    def stop(tau, status):
        client.send("stop", by="user")
        return tau, status

    def estop(tau, status):
        raise_estop(loop.names["estop"])  # read from the next tick on
        return tau, status

    loop.controller = Scripted(parts.controller, {150: stop})
    loop.holder = Scripted(parts.holder, {170: estop})
    try:
        result = loop.run()
        with RingReader(loop.names["ring"]) as reader:
            rec = reader.read().records
            cols = {c: rec[:, i] for i, c in enumerate(reader.columns)}
    finally:
        loop.close(unlink=True)
    assert result.state == "faulted" and result.fault == "estop_request"
    assert result.fault_tick == 171 and result.ticks == 172
    assert [t["to"] for t in result.transitions[-2:]] == ["stopping", "faulted"]
    assert not result.stop["at_rest"] and result.stop["ticks"] == 21
    tau = np.stack([cols[n] for n in TAU], axis=1)
    assert np.all(np.abs(tau[151:171]).max(axis=1) > 0) and np.all(tau[171] == 0)
    assert cols["loop.stop_speed"][170] > LOCKSTEP.rest_speed_rad_s  # still moving

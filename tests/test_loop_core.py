"""The loop itself: the joint PD on the lockstep stand-in, faults, hold/resume, commands."""

import time

import numpy as np
import pytest
from loop_wrappers import Scripted, WriteLog

from hil.control.pd import pd_torque
from hil.experiment.demo_parts import lockstep_demo
from hil.loop.core import Loop, LoopConfig, LoopParts, Status
from hil.loop.ring import FLAG_HELD, RingReader
from hil.loop.symbols import arm_joint_names
from hil.loop.timing import Pacer, Realtime, RealtimeRequest
from hil.outcome import FaultCode
from hil.safety.profiles import LOCKSTEP


def trace(loop):
    with RingReader(loop.names["ring"]) as reader:
        rec = reader.read().records
        return {n: rec[:, i] for i, n in enumerate(reader.columns)}


def arm_joint(cols, stem, prefix=""):
    return np.stack([cols[n] for n in arm_joint_names(stem, prefix)], axis=1).reshape(-1, 2, 2)


def test_joint_pd_on_the_lockstep_stand_in_through_the_loop(prefix):
    step = np.array([[0.2, -0.3], [-0.2, 0.3]])
    parts = lockstep_demo(seed=4, target_offset=step)
    loop = Loop(parts, LoopConfig(paced=False, duration_s=1.5), prefix=prefix)
    home = loop.table.view(parts.controller._slots["q_d"]).copy() - step
    result = loop.run()
    assert result.state == "done" and result.ticks == 1500  # ran to its end
    assert result.fault is None and result.stopped_by is None
    assert result.transitions[-2:] == [
        {"tick": 1499, "from": "running", "to": "stopping", "reason": "duration reached"},
        {"tick": 1499, "from": "stopping", "to": "done", "reason": "ran to its end"}]
    cols = trace(loop)
    np.testing.assert_array_equal(cols["tick"], np.arange(1500))
    q, tau = arm_joint(cols, "q"), arm_joint(cols, "tau")
    q_d, k, b = arm_joint(cols, "q_d", "pd."), arm_joint(cols, "K", "pd."), \
        arm_joint(cols, "B", "pd.")
    qd = arm_joint(cols, "qd")
    np.testing.assert_allclose(q[0], home, atol=1e-4)
    # The torque the loop wrote is hil.control.pd's law on what it published.
    np.testing.assert_allclose(tau, pd_torque(k, b, q, qd, q_d), rtol=1e-12, atol=1e-12)
    # Every joint ends near its target: within the stiction band of Table D-1 over K.
    band = np.array([4.41, 0.98]) / k[-1] + 0.01
    assert np.all(np.abs(q[-1] - q_d[-1]) < band)
    assert np.all(np.abs(q[-1] - home) > 0.5 * np.abs(step))
    assert result.mean_compute_us > 0 and result.max_compute_us >= result.mean_compute_us
    loop.close(unlink=True)


@pytest.mark.parametrize("kind", ["status", "exception", "nan torque"])
def test_a_failing_tick_writes_zero_torque_faults_and_keeps_the_data(prefix, kind):
    parts = lockstep_demo(seed=5, target_offset=[[0.3, 0.0], [0.0, 0.0]])
    io = WriteLog(parts.io)

    def fail(tau, status):
        if kind == "status":
            wrapped.fault_detail = "controller says no"
            return tau, Status.FAULT
        if kind == "exception":
            raise ZeroDivisionError("bad maths")
        return np.full((2, 2), np.nan), Status.OK

    wrapped = Scripted(parts.controller, {150: fail})
    loop = Loop(LoopParts(io, wrapped, parts.holder, parts.close),
                LoopConfig(paced=False, duration_s=1.0), prefix=prefix)
    n_setup = len(io.writes)
    result = loop.run()
    assert result.state == "faulted" and result.fault_tick == 150
    # A controller that names no fault code of its own: the controller's fault.
    want = {"status": (FaultCode.CONTROLLER, "controller says no"),
            "exception": (FaultCode.TICK_EXCEPTION, "ZeroDivisionError in tick: bad maths"),
            "nan torque": (FaultCode.NAN_IN_COMMAND, "torque is not finite")}[kind]
    assert (result.fault, result.fault_detail) == want
    run_writes = io.writes[n_setup:]
    assert np.any(run_writes[149] != 0)  # the PD was pushing before
    assert np.all(run_writes[150] == 0)  # zero torque from the failing tick
    assert all(np.all(w == 0) for w in run_writes[150:])  # and after (disable)
    cols = trace(loop)
    np.testing.assert_array_equal(cols["tick"], np.arange(151))  # data kept, to that tick
    assert np.all(arm_joint(cols, "tau")[150] == 0)
    assert cols["loop.fault"][149] == 0 and cols["loop.fault"][150] == want[0].index
    assert result.transitions[-1]["to"] == "faulted" and result.transitions[-1]["tick"] == 150
    loop.close(unlink=True)


def test_e_stop_on_the_rig_faults_the_run(prefix):
    parts = lockstep_demo(seed=6)
    standin = parts.io.board._standin

    def estop(tau, status):
        standin.enable_input[1] = False
        return tau, status

    loop = Loop(LoopParts(parts.io, Scripted(parts.controller, {40: estop}), parts.holder,
                          parts.close), LoopConfig(paced=False, duration_s=0.5), prefix=prefix)
    result = loop.run()
    assert result.state == "faulted" and result.fault == FaultCode.ESTOP_INPUT
    assert result.fault_tick == 41 and "e-stop" in result.fault_detail
    assert "right" in result.fault_detail
    loop.close(unlink=True)


def test_hold_freezes_on_the_current_pose_and_resume_goes_on(prefix):
    parts = lockstep_demo(seed=7)
    loop = Loop(parts, LoopConfig(paced=False, duration_s=0.6), prefix=prefix)
    client = loop.client()
    q_d = loop.table.get("pd.left.q_d1")
    sent = {}

    def send(op, **kw):
        def act(tau, status):
            sent[op] = client.send(op, **kw)
            return tau, status
        return act

    loop.controller = Scripted(parts.controller, {
        50: send("params", values={"pd.left.q_d1": q_d + 0.3}), 100: send("hold"),
        300: send("stop", by="service")})
    loop.holder = Scripted(parts.holder, {150: send("bogus"), 200: send("resume")})
    result = loop.run()
    # Stopped at tick 300, then brought to rest by the pose holder before zero torque.
    assert result.state == "stopped" and result.ticks > 301 and result.stop["at_rest"]
    assert result.stop["ticks"] == result.ticks - 301
    assert result.stopped_by == "service" and result.fault is None
    got = client.replies()
    replies = {r["id"]: r for r in got if "ok" in r}
    assert all(replies[sent[op]]["ok"] for op in ("params", "hold", "resume", "stop"))
    assert "unknown command" in replies[sent["bogus"]]["reason"]
    cols = trace(loop)
    held = (cols["flags"].astype(int) & FLAG_HELD) != 0
    stopping = np.arange(301, result.ticks)  # the pose holder drives the way to rest too
    np.testing.assert_array_equal(np.flatnonzero(held), np.r_[np.arange(101, 201), stopping])
    assert np.all(cols["loop.held"][101:201] == 1) and np.all(cols["loop.held"][stopping] == 1)
    hold_pose = cols["hold.left.q1"][150]
    assert hold_pose == cols["left.q1"][101]  # the newest pose when the hold came in
    assert [(t["from"], t["to"], t["tick"]) for t in result.transitions[3:]] == [
        ("running", "held", 100), ("held", "running", 200), ("running", "stopping", 300),
        ("stopping", "stopped", result.ticks - 1)]
    ended = [r for r in got if r.get("event") == "ended"]
    assert ended == [{"event": "ended", "state": "stopped", "ticks": result.ticks, "fault": None,
                      "fault_detail": "", "fault_tick": None, "stopped_by": "service"}]
    loop.close(unlink=True)


def test_a_stop_while_armed_ends_stopped_by_the_user(prefix):
    parts = lockstep_demo(seed=12)
    loop = Loop(parts, LoopConfig(paced=False, duration_s=1.0, wait_for_start_s=30.0),
                prefix=prefix)
    client = loop.client()
    bad = client.send("stop", by=3)
    stop = client.send("stop")  # no `by`: the user's
    result = loop.run()
    replies = {r["id"]: r for r in client.replies() if "ok" in r}
    assert not replies[bad]["ok"] and "by must be" in replies[bad]["reason"]
    assert replies[stop]["ok"]
    assert result.state == "stopped" and result.stopped_by == "user" and result.ticks == 0
    assert [(t["from"], t["to"]) for t in result.transitions[-2:]] == [
        ("armed", "stopping"), ("stopping", "stopped")]
    loop.close(unlink=True)


def test_illegal_commands_are_refused_with_the_state_named(prefix):
    parts = lockstep_demo(seed=8)
    loop = Loop(parts, LoopConfig(paced=False, duration_s=0.05), prefix=prefix)
    client = loop.client()
    resume = client.send("resume")
    start = client.send("start")
    loop.run()
    replies = {r["id"]: r for r in client.replies() if "ok" in r}
    assert not replies[resume]["ok"]
    assert "cannot go to running from running" in replies[resume]["reason"]
    assert "from running" in replies[start]["reason"]
    loop.close(unlink=True)


def test_trigger_in_the_loop_on_a_symbol_not_shown(prefix):
    parts = lockstep_demo(seed=9)
    loop = Loop(parts, LoopConfig(paced=False, duration_s=0.5, capture_rows=1000),
                prefix=prefix)
    client = loop.client()
    k0 = loop.table.get("pd.left.K1")
    client.send("trigger_arm", config={"symbol": "pd.left.K1", "kind": "rising",
                                       "level": k0 + 1.0, "points": 100, "pre": 0.25,
                                       "channels": ["left.q1", "left.tau1"]})
    client.send("params", values={"pd.left.K1": k0 + 5.0}, at_tick=321)
    result = loop.run()
    assert result.state == "done"
    cap = loop.trigger.latest()
    assert cap.trigger_tick == 321 and cap.ticks[cap.trigger_index] == 321
    assert cap.names == ["left.q1", "left.tau1"]
    cols = trace(loop)
    np.testing.assert_array_equal(cap["left.tau1"], cols["left.tau1"][cap.ticks])
    loop.close(unlink=True)


def test_start_pose_move_while_configuring(prefix):
    parts = lockstep_demo(seed=10, start_offset=[[0.2, 0.0], [0.0, -0.2]],
                          target_offset=[[0.2, 0.0], [0.0, -0.2]])
    loop = Loop(parts, LoopConfig(paced=False, duration_s=0.05, start_move_s=0.6,
                                  start_settle_s=0.6, start_tolerance_rad=0.05), prefix=prefix)
    result = loop.run()
    assert result.state == "done", result.fault_detail
    assert result.configure["start_move"]["error_rad"] < 0.05
    assert set(result.configure["accel_bias"]) == {"left.x", "left.y", "right.x", "right.y"}
    assert [t["to"] for t in result.transitions[:3]] == ["configuring", "armed", "running"]
    loop.close(unlink=True)


def test_paced_run_reports_lateness_without_asserting_timing(prefix):
    loop = Loop(lockstep_demo(seed=11), LoopConfig(**LOCKSTEP.loop_limits(), paced=True,
                                                   duration_s=0.2), prefix=prefix)
    result = loop.run()
    assert result.state == "done" and result.ticks == 200
    cols = trace(loop)
    assert np.all(cols["lateness_us"] >= 0)
    late = (cols["flags"].astype(int) & 1) != 0
    assert late.sum() == result.late_ticks == cols["loop.late_ticks"][-1]
    loop.close(unlink=True)


def test_pacer_skips_the_deadlines_a_stall_passed():
    """A tick that starts more than a period late moves the grid on by whole periods to the
    first deadline still ahead (as cyclictest does), and counts what it skipped. The stall is
    a sleep, so the lateness has a floor but no ceiling: nothing here depends on timing."""
    p = Pacer(1e-3)
    p.start()
    due = p.deadline_ns(1)
    time.sleep(0.005)  # tick 1 starts at least 4 ms after its deadline
    late = p.wait(1)
    woke = due + late
    assert late >= 4_000_000
    assert p.skipped == late // p.period_ns >= 4
    nxt = p.deadline_ns(2)
    assert woke < nxt <= woke + p.period_ns
    assert (nxt - due) % p.period_ns == 0  # still on the grid of period multiples
    p.start()
    assert p.skipped == 0


def test_pacer_and_realtime_report():
    p = Pacer(1e-3)
    p.start()
    late = [p.wait(k) for k in range(20)]
    assert all(x >= 0 for x in late)
    assert Pacer(1e-3, paced=False).wait(5) == 0
    rt = Realtime(RealtimeRequest(cpu=0, priority=5, lock_memory=True))
    rep = rt.apply()
    rt.restore()
    asked = ["affinity", "SCHED_FIFO", "mlockall"]
    for what in asked:
        assert sum(what in s for s in rep.granted + rep.refused) == 1
    assert "granted" in rep.summary()
    bad = Realtime(RealtimeRequest(cpu=10_000, priority=1000))
    rep = bad.apply()
    bad.restore()
    assert len(rep.refused) == 2 and not rep.granted

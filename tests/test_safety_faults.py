"""Every fault the stand-in can inject ends the run safely: faulted with its code at the
detection tick, zero torque from that tick on, the drives disabled, and the flight record
written (and read back here). Lockstep where the stand-in can inject the fault in-process;
`hil sim` for killing the loop."""

import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from loop_wrappers import Scripted, WriteLog

from drivers.bridge import BridgeBoard
from drivers.rig import RigDescription, thesis_joints
from firmware_sim.cia402 import ENABLED, FAULT, SWITCH_ON_DISABLED
from firmware_sim.faults import parse_fault
from hil.control.pd import JointPD
from hil.experiment.controller import setup_parts
from hil.experiment.joint_pd import JointPdController, PoseHold
from hil.experiment.session import run_setup
from hil.experiment.setup import load_setup
from hil.loop import shm
from hil.loop.core import Loop, LoopConfig, LoopParts
from hil.loop.params import ParamGroup
from hil.loop.recorder import load_trace
from hil.loop.symbols import arm_joint_names
from hil.outcome import FaultCode
from hil.safety.profiles import LOCKSTEP, VM
from hil.standin import open_lockstep, standin_config

EXAMPLES = os.path.join(os.path.dirname(__file__), "..", "examples")
TAU = arm_joint_names("tau")


def can_rig() -> RigDescription:
    """The thesis rig with the elbows on CiA-402 drives."""
    joints = [dataclasses.replace(j, drive="cia402", axis=10 + k) if j.joint == 2 else j
              for k, j in enumerate(thesis_joints())]
    return RigDescription(joints=tuple(joints))


def joint_pd_parts(faults, wire=False, rig=None, seed=1):
    """The joint PD holding a pose slightly off home (so torque is not zero) on the
    in-process stand-in with `faults` injected."""
    rig = rig or RigDescription()
    cfg = standin_config(rig, seed=seed, faults=tuple(parse_fault(f) for f in faults))
    io, standin = open_lockstep(rig, cfg, wire=wire)
    home = rig.home_pose()
    pd = JointPD.for_model()
    ctrl = JointPdController(pd, 1e-3, target=home + 0.05, max_error_rad=1.0)
    return LoopParts(io=WriteLog(io), controller=ctrl, holder=PoseHold(pd, 1e-3),
                     close=io.close), standin


def run(parts, prefix, tmp_path, duration_s=2.0, paced=False, **config):
    flight = tmp_path / "trace.flight.htr"
    n_setup = None
    loop = Loop(parts, LoopConfig(**{**LOCKSTEP.loop_limits(), **config}, paced=paced,
                                  duration_s=duration_s, flight_record_path=str(flight)),
                prefix=prefix)
    try:
        loop.configure()
        n_setup = len(parts.io.writes)
        result = loop.run()
    finally:
        loop.close(unlink=True)
    return result, parts.io.writes[n_setup:], flight


def drives_disabled(standin) -> bool:
    """Servo off on every NSK drive, no CiA-402 drive in operation enabled."""
    for d in standin.drives.values():
        on = d.servo_on if hasattr(d, "servo_on") else d.state == ENABLED
        if on:
            return False
    return True


def assert_safe_stop(result, writes, flight, code, standin, stop="zero torque, drives disabled"):
    """Faulted with `code` (a FaultCode) at its tick, zero torque from it on, drives off,
    flight record with every symbol whose torque columns are zero from the fault tick on."""
    assert result.state == "faulted", (result.fault, result.fault_detail)
    assert result.fault == code and result.fault_detail, (result.fault, result.fault_detail)
    k = result.fault_tick
    assert k is not None and k > 0
    assert all(np.all(w == 0) for w in writes[k:]), "torque not zero from the fault tick"
    assert any(np.any(w != 0) for w in writes[:k]), "the controller never pushed"
    assert result.safe_stop.startswith(stop), result.safe_stop
    assert drives_disabled(standin)
    tr = load_trace(str(flight))
    assert tr.meta["flight"]["fault"] == code
    assert tr.meta["flight"]["fault_detail"] == result.fault_detail
    assert tr.meta["flight"]["tick"] == k
    assert tr.ticks[-1] == k
    names = {s["name"] for s in tr.symbols}
    assert names and all(n in tr for n in names)
    tau = np.stack([tr[n] for n in TAU], axis=1)
    rows = tr.ticks >= k
    assert np.all(tau[rows] == 0) and np.any(tau[~rows] != 0)
    assert tr["loop.fault"][-1] == code.index
    return k


@pytest.mark.parametrize("fault, code, wire", [
    ("drive-alarm@0.5:left2", FaultCode.DRIVE_ALARM, False),
    ("estop@0.5:right", FaultCode.ESTOP_INPUT, False),
    ("adc-saturation@0.5:1", FaultCode.SENSOR_SATURATED, False),
    ("bridge-drop@0.5+0.2:up", FaultCode.SENSOR_STALE, True),
    ("bridge-drop@0.5+0.2:down", FaultCode.SENSOR_STALE, True),
    ("bridge-corrupt@0.5+0.2:up", FaultCode.SENSOR_STALE, True),
])
def test_an_injected_fault_stops_the_run_safely(prefix, tmp_path, fault, code, wire):
    parts, standin = joint_pd_parts([fault], wire=wire)
    result, writes, flight = run(parts, prefix, tmp_path)
    k = assert_safe_stop(result, writes, flight, code, standin)
    # Fault times are plant time, which includes the 200 calibration ticks of configuring:
    # 0.5 s is run tick 300; a stale-frame fault trips a few ticks after its start.
    assert 295 <= k < 400


def test_a_lost_can_heartbeat_stops_the_run(prefix, tmp_path):
    # The host's heartbeat check runs on wall time, the fault on plant time; unpaced
    # lockstep on CAN is slower than real time here, so plant time lags wall time.
    parts, standin = joint_pd_parts(["heartbeat-loss@0.5:left2"], rig=can_rig())
    result, writes, flight = run(parts, prefix, tmp_path, duration_s=3.0)
    k = assert_safe_stop(result, writes, flight, FaultCode.CAN_HEARTBEAT, standin)
    assert k >= 300  # 0.5 s of plant time minus the configure ticks


def test_an_emcy_from_a_cia402_drive_is_a_drive_alarm(prefix, tmp_path):
    # The injected alarm makes the drive send an EMCY and go to fault: its statusword says so.
    parts, standin = joint_pd_parts(["drive-alarm@0.5:right2"], rig=can_rig())
    result, writes, flight = run(parts, prefix, tmp_path, duration_s=1.0)
    # The drive in fault makes no torque already: the quick stop of the disable leaves it as
    # it is (reported by the driver, not raised) and stops the others.
    assert_safe_stop(result, writes, flight, FaultCode.DRIVE_ALARM, standin)
    assert result.fault_detail == "right joint 2 alarm output set (EMCY 0x9000)"
    assert standin.drive(1, 1).state == FAULT
    chain = parts.io.cia402
    assert chain.stopped[13] == "fault (0x9000)" and chain.stopped[11] == "switch on disabled"
    assert chain.feedback[13].emcy_code == 0x9000


def test_an_emcy_alone_is_a_drive_alarm_and_the_safe_stop_quick_stops_the_drives(prefix,
                                                                                 tmp_path):
    # A warning EMCY: the drive stays in operation enabled, only the EMCY says something is
    # wrong. The host's feedback alarm is set from it, so the loop faults at once.
    parts, standin = joint_pd_parts(["drive-emcy@0.5:right2=0x4310"], rig=can_rig())
    result, writes, flight = run(parts, prefix, tmp_path, duration_s=1.0)
    k = assert_safe_stop(result, writes, flight, FaultCode.DRIVE_ALARM, standin)
    assert result.fault_detail == "right joint 2 alarm output set (EMCY 0x4310)"
    assert 295 <= k < 310  # 0.5 s of plant time, as the other injected faults
    chain = parts.io.cia402
    assert chain.feedback[13].emcy_code == 0x4310
    # The disable's quick stop (0x605A = 0): straight to switch on disabled, no torque.
    assert chain.stopped == {11: "switch on disabled", 13: "switch on disabled"}
    assert standin.drive(1, 1).state == SWITCH_ON_DISABLED
    assert standin.drive(1, 1).error_code == 0x4310  # latched until a fault reset


def test_drive_chain_faults_refuse_the_run_while_configuring(prefix, tmp_path):
    # The chain is not used in a tick: a garbled or silent line shows when the drives are set
    # up (and, in a run, when they are disabled; the bridge watchdog covers that case).
    for kind in ("chain-garbage", "chain-silence"):
        parts, _ = joint_pd_parts([f"{kind}@0"], wire=True)
        loop = Loop(parts, LoopConfig(paced=False, duration_s=0.5), prefix=prefix)
        try:
            result = loop.run()
        finally:
            loop.close(unlink=True)
        assert result.state == "faulted" and result.fault == FaultCode.CONFIGURING
        assert result.fault_detail.startswith("DriveTimeoutError"), result.fault_detail


def test_an_encoder_glitch_is_a_joint_velocity_fault(prefix, tmp_path):
    # A count jump is a velocity no arm can have: the setup's SafetyMonitor faults on it, on
    # the tick whose registers first hold the jump (0.65 s after tick 0: the run's clock).
    parts = setup_parts(load_setup(os.path.join(EXAMPLES, "joint-pd.toml")),
                        faults=["encoder-glitch@0.65+0.01:left1=8000"])
    standin = parts.io.board._standin
    parts = LoopParts(WriteLog(parts.io), parts.controller, parts.holder, parts.close)
    result, writes, flight = run(parts, prefix, tmp_path, duration_s=1.2)
    assert result.fault == FaultCode.JOINT_VELOCITY, (result.fault, result.fault_detail)
    k = result.fault_tick
    assert k == 650
    assert all(np.all(w == 0) for w in writes[k:])
    tr = load_trace(str(flight))
    assert tr.ticks[-1] == k
    # The setup's safety check and the loop publish the same code (as its index).
    assert tr["safety.fault"][-1] == tr["loop.fault"][-1] == FaultCode.JOINT_VELOCITY.index == 2
    assert np.all(np.stack([tr[n] for n in TAU], axis=1)[tr.ticks >= k] == 0)
    assert drives_disabled(standin)


@pytest.mark.parametrize("fault, code", [
    ("estop@0.65:left", FaultCode.ESTOP_INPUT),  # the loop's rig checks, before the step
    ("encoder-glitch@0.65+0.01:left1=8000", FaultCode.JOINT_VELOCITY),  # the setup's monitor
])
def test_a_fault_code_travels_from_its_check_to_the_summary(fault, code):
    got = run_setup(load_setup(os.path.join(EXAMPLES, "joint-pd.toml")), faults=[fault])
    assert got.loop["state"] == "faulted" and got.loop["fault"] == code
    assert got.loop["stopped_by"] is None and got.loop["fault_tick"] == 650
    assert got.summary["fault"]["code"] == code
    assert got.summary["fault"]["detail"] == got.loop["fault_detail"] != ""
    # exp.t of the last stepped tick: a rig check faults before the tick's step
    assert round(got.summary["fault"]["t_s"] * 1e3) in (649, 650)
    assert not got.passed  # the setup expects no fault


def test_nan_in_a_live_gain_is_refused_and_changes_nothing(prefix, tmp_path):
    parts, _ = joint_pd_parts([])
    loop = Loop(parts, LoopConfig(paced=False, duration_s=0.2), prefix=prefix)
    try:
        loop.configure()
        before = loop.table.get("pd.left.K1")
        # Over the command channel a NaN cannot even be sent (strict JSON) ...
        with pytest.raises(ValueError, match="JSON"):
            loop.client().send("params", values={"pd.left.K1": math.nan})
        # ... and the schedule refuses it, in a group, with the reason.
        group = ParamGroup({"pd.left.B1": 2.0, "pd.left.K1": math.nan})
        assert "not finite" in loop.params.submit(group, 0)
        assert loop.table.get("pd.left.K1") == before
        result = loop.run()
        assert loop.table.get("pd.left.K1") == before
    finally:
        loop.close(unlink=True)
    assert result.state == "done" and result.param_log == []


def test_nan_made_inside_the_controller_is_caught_the_same_tick(prefix, tmp_path):
    parts, standin = joint_pd_parts([])
    def divide_by_a_zero_gain(tau, status):  # the joint PD's torque over a gain now zero
        gain = np.float64(0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            return tau * (gain / gain), status

    parts = LoopParts(parts.io, Scripted(parts.controller, {123: divide_by_a_zero_gain}),
                      parts.holder, parts.close)
    result, writes, flight = run(parts, prefix, tmp_path, duration_s=1.0)
    assert result.fault_tick == 123 and result.fault == FaultCode.NAN_IN_COMMAND
    assert result.fault_detail == "torque is not finite"
    assert np.all(writes[123] == 0) and np.any(writes[122] != 0)
    tr = load_trace(str(flight))
    assert tr.ticks[-1] == 123
    assert tr["loop.fault"][-1] == FaultCode.NAN_IN_COMMAND.index == 1
    assert drives_disabled(standin)


def test_a_lost_parent_interrupts_the_run(prefix, tmp_path):
    parts, standin = joint_pd_parts([])
    not_my_parent = os.getppid() + 100000
    result, writes, flight = run(parts, prefix, tmp_path, parent_pid=not_my_parent)
    assert result.state == "interrupted" and result.fault == FaultCode.PARENT_LOST
    assert result.fault_tick == 0 and f"{not_my_parent} is gone" in result.fault_detail
    assert all(np.all(w == 0) for w in writes)
    assert drives_disabled(standin)
    assert load_trace(str(flight)).ticks.tolist() == [0]


ORPHAN = """
import sys, time
from hil.loop.core import LoopConfig
from hil.safety.profiles import LOCKSTEP
from hil.experiment.child import LoopProcess
from hil.loop.states import RunState
if __name__ == "__main__":
    prefix, result, flight = sys.argv[1:4]
    loop = LoopProcess("demo.lockstep", {"seed": 2},
                       LoopConfig(**LOCKSTEP.loop_limits(), paced=True, duration_s=60.0,
                                  flight_record_path=flight),
                       prefix=prefix, result_path=result).start()
    loop.wait_state((RunState.RUNNING,), timeout=120)
    print("running", flush=True)
    import os
    os._exit(0)  # the service dies; its loop process lives on
"""


def test_the_loop_is_interrupted_with_parent_lost_when_its_parent_dies(prefix, tmp_path):
    script = tmp_path / "orphan.py"
    script.write_text(ORPHAN)
    result, flight = tmp_path / "loop.json", tmp_path / "trace.flight.htr"
    env = dict(os.environ, PYTHONPATH=os.path.join(os.path.dirname(__file__), ".."))
    out = subprocess.run([sys.executable, str(script), prefix, str(result), str(flight)],
                         env=env, capture_output=True, text=True, timeout=180)
    assert "running" in out.stdout, out.stderr
    end = time.monotonic() + 60
    while not result.exists() and time.monotonic() < end:
        time.sleep(0.05)
    # The dead parent owned the segments: whoever takes over (here the test) unlinks them.
    shm.unlink_prefix(prefix + "_")
    got = json.loads(result.read_text())
    assert got["state"] == "interrupted" and got["fault"] == "parent_lost"
    assert got["stopped_by"] is None
    assert got["safe_stop"] == "zero torque, drives disabled"
    tr = load_trace(str(flight))
    assert tr.ticks[-1] == got["fault_tick"]
    assert np.all(np.stack([tr[n] for n in TAU], axis=1)[-1] == 0)


def test_killing_the_loop_lets_the_bridge_watchdog_zero_the_dacs(prefix, tmp_path):
    from watchdog_events import assert_watchdog_stop, wait_for_events

    from hil.experiment.child import LoopProcess
    from hil.loop.states import RunState
    from hil.standin import SimProcess

    events = tmp_path / "events.jsonl"
    # The stand-in's report in plant time (tests/test_watchdog_kill.py sets HIL_SIM_EVENTS).
    with SimProcess(("--seed", "4", "--events", str(events))) as sim:
        loop = LoopProcess("demo.free",
                           {"connection": sim.connection, "profile": "vm",
                            "target_offset": [[0.4, 0.0], [-0.4, 0.0]]},
                           LoopConfig(**VM.loop_limits(), paced=True, duration_s=60.0),
                           prefix=prefix)
        try:
            loop.start()
            assert loop.wait_state((RunState.RUNNING,), timeout=120) is RunState.RUNNING
            time.sleep(0.2)  # the arms are moving towards the offset target
            os.kill(loop.pid, signal.SIGKILL)
            loop.process.join(10)
            got = wait_for_events(events)
            # Then listen in as a new host: the bridge says its watchdog tripped.
            board = BridgeBoard.open(sim.connection["bridge"]["port"])
            try:
                board.exchange(np.zeros(8, dtype=np.int64))
                assert board.last.watchdog_trips >= 1
            finally:
                board.close()
        finally:
            loop.cleanup()
    print(assert_watchdog_stop(got))  # the figures (plant time), for docs/wire.md

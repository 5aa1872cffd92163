"""One drive contract, every drive path: the loop's RigIO must behave the same whether the
drives are reached by direct calls (lockstep), by the NSK protocol and the bridge's frames
on in-process streams or on real ptys to a free-running stand-in, or by CiA-402 over a real
python-can bus (virtual in-process, python-can-remote over 127.0.0.1)."""

import contextlib
import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import pytest
from server_thread import running

from drivers.connect import open_rig_io
from drivers.errors import DriveAlarmError
from drivers.rig import RigDescription, thesis_joints
from drivers.rig_io import RigIO
from firmware_sim.board import StandIn
from firmware_sim.faults import parse_fault
from hil.standin import open_lockstep, open_server, plant_config, standin_config

pytestmark = pytest.mark.timeout(90)

PATHS = ["lockstep", "lockstep-wire", "nsk-bridge-pty", "cia402-virtual", "cia402-remote"]


def contract_rig(drive: str) -> RigDescription:
    """The thesis rig, every joint on `drive`, the Right elbow's motor mounted reversed
    (direction -1: its counts and torque run against q)."""
    joints = [dataclasses.replace(j, direction=-1 if (j.arm, j.joint) == ("right", 2) else 1)
              for j in thesis_joints()]
    if drive == "cia402":
        joints = [dataclasses.replace(j, drive="cia402", axis=k + 1)
                  for k, j in enumerate(joints)]
    return RigDescription(joints=tuple(joints))


@dataclass
class DrivePath:
    io: RigIO
    standin: StandIn  # to look at the plant behind the wire
    alarm_code: str  # what an injected drive alarm reads as
    free_running: bool

    def run(self, tau, seconds: float):
        """Command tau (N m) for `seconds` of plant time."""
        t_end = self.standin.plant.t + seconds
        deadline = time.monotonic() + 20 + 5 * seconds
        while self.standin.plant.t < t_end:
            assert time.monotonic() < deadline, "the plant did not advance"
            self.io.write(tau)
            if self.free_running:
                time.sleep(0.0005)

    def holds(self, check, tau) -> bool:
        """check() after a write of tau; free running, a few more tries, each after another
        write, so that a stall of this VM between reading the host and the plant (or one
        long enough for the bridge's watchdog) is not taken for a wrong answer."""
        for _ in range(10 if self.free_running else 1):
            self.io.write(tau)
            if check():
                return True
            time.sleep(0.002)
        return False




@pytest.fixture(params=PATHS)
def open_drive_path(request):
    """A factory: open_drive_path(faults=()) -> DrivePath, closed after the test."""
    stack = contextlib.ExitStack()

    def open_(faults=()):
        kind = request.param
        rig = contract_rig("cia402" if kind.startswith("cia402") else "nsk")
        cfg = standin_config(rig, plant_config(friction=False), noise=False,
                             faults=tuple(parse_fault(f) for f in faults))
        code = "0x9000" if kind.startswith("cia402") else "A9"
        if kind in ("lockstep", "lockstep-wire", "cia402-virtual"):
            io, s = open_lockstep(rig, cfg, wire=kind == "lockstep-wire")
            stack.callback(s.close)
            stack.callback(io.close)
            return DrivePath(io, s, code, free_running=False)
        srv = stack.enter_context(running(open_server(rig, cfg)))
        io = open_rig_io(rig, srv.connection())
        stack.callback(io.close)
        return DrivePath(io, srv.standin, code, free_running=True)

    with stack:
        yield open_


def ready(path: DrivePath):
    readback = path.io.configure()
    path.io.start()
    path.io.enable()
    return readback


def test_set_up_reads_back_torque_mode_on_every_joint(open_drive_path):
    path = open_drive_path()
    readback = ready(path)
    assert len(readback) == 4 and all(r["torque_mode"] for r in readback.values())
    assert not path.io.read().drive_alarm.any()


def test_torque_in_gives_motion_out_with_the_right_sign_and_scale(open_drive_path):
    path = open_drive_path()
    ready(path)
    q0 = path.io.read().q.copy()
    tau = np.array([[20.0, 0.0], [0.0, -2.0]])
    path.run(tau, 0.15)
    plant = path.standin.plant
    # Scale: the plant gets the commanded torque, to one step of the DAC or per mille.
    assert path.holds(lambda: np.allclose(plant.tau, tau, rtol=0, atol=88.2 / 1000), tau), \
        plant.tau
    m = path.io.read()
    # Sign: positive torque, positive motion (and negative, negative).
    assert m.q[0, 0] - q0[0, 0] > 0.005 and m.q[1, 1] - q0[1, 1] < -0.005
    # Scale of the way back: the host's angle is the plant's, to within two counts and the
    # motion during a few ms of latency.
    assert path.holds(lambda: np.all(np.abs(path.io.read().q - plant.q)
                                     <= np.abs(plant.qd) * 0.005 + 2 * 2 * np.pi / 409600),
                      tau), path.io.read().q - plant.q


def test_disable_gives_zero_torque_even_for_a_commanded_torque(open_drive_path):
    path = open_drive_path()
    ready(path)
    tau = np.array([[10.0, 1.0], [-10.0, -1.0]])
    path.run(tau, 0.02)
    assert path.holds(lambda: np.all(path.standin.plant.tau != 0), tau)
    path.io.disable()
    path.run(tau, 0.02)
    assert not path.standin.plant.tau.any()


def test_an_alarm_is_reported_with_its_code_and_cleared_by_command(open_drive_path):
    path = open_drive_path(faults=["drive-alarm@1.0:left2"])
    ready(path)
    deadline = time.monotonic() + 20
    while not path.io.read().drive_alarm[0, 1]:
        assert time.monotonic() < deadline, "the alarm never showed in the status"
        path.run(np.zeros((2, 2)), 0.01)
    alarms = path.io.alarms()
    assert alarms[("left", 2)] == [path.alarm_code]
    assert all(not v for k, v in alarms.items() if k != ("left", 2))
    assert path.io.read().drive_alarm.sum() == 1
    with pytest.raises(DriveAlarmError, match=r"left joint 2\) has alarms"):
        path.io.enable()
    path.io.clear_alarms()
    assert not any(path.io.alarms().values())
    path.io.enable()
    path.run(np.zeros((2, 2)), 0.01)
    assert not path.io.read().drive_alarm.any()

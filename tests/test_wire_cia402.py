"""CiA-402 drives on a real python-can bus (virtual, in this process): NMT, heartbeat, SDO,
the state machine, torque modes, PDOs on SYNC, EMCY on faults and the communication
watchdogs."""

import dataclasses
import math
import time

import numpy as np
import pytest

from drivers.cia402 import Cia402Chain, state_of
from drivers.errors import DriverError
from drivers.rig import RigDescription, thesis_joints
from firmware_sim.board import N_DAC, StandIn
from firmware_sim.cia402 import (
    EMCY_EXTERNAL,
    EMCY_HEARTBEAT,
    EMCY_SYNC,
    ENABLED,
    QUICK_STOP,
    SWITCH_ON_DISABLED,
)
from firmware_sim.faults import parse_fault
from hil.standin import plant_config, standin_config

pytestmark = pytest.mark.timeout(60)
NODES = {(0, 0): 1, (0, 1): 2, (1, 0): 3, (1, 1): 4}


def can_rig() -> RigDescription:
    joints = [dataclasses.replace(j, drive="cia402", axis=k + 1)
              for k, j in enumerate(thesis_joints())]
    return RigDescription(joints=tuple(joints))


@pytest.fixture
def cia402_pair(request):
    """(stand-in, host chain) on one virtual CAN channel; options via indirect params."""
    options = getattr(request, "param", {})
    rig = can_rig()
    cfg = standin_config(rig, plant_config(friction=False), noise=False,
                         faults=options.get("faults", ()))
    s = StandIn(cfg)
    chain = Cia402Chain.open("virtual", cfg.can_channel, [1, 2, 3, 4],
                             **options.get("chain", {}))
    yield s, chain
    chain.close()
    s.close()


def tick(s, chain=None, n=1):
    """n periods: SYNC (when a chain is given), then the plant step."""
    for _ in range(n):
        if chain is not None:
            chain.sync()
        s.exchange(np.zeros(N_DAC, dtype=int))


def wait_for(condition, timeout_s=2.0):
    deadline = time.monotonic() + timeout_s
    while not (ok := condition()) and time.monotonic() < deadline:
        time.sleep(0.002)
    return ok


def test_nmt_start_heartbeat_and_sdo_access(cia402_pair):
    s, chain = cia402_pair
    assert chain.read(1, "device_type") == 0x00020192
    got = chain.configure_torque_mode(1)
    assert got == {"torque_mode": True, "mode_of_operation": 10, "rated_torque_nm": 88.2,
                   "max_torque_permille": 1000}
    assert s.drive(0, 0).node.nmt.state == "OPERATIONAL"
    assert wait_for(lambda: 1 in chain.last_heartbeat)  # its heartbeat, as configured
    assert s.drive(0, 0).node.sdo[0x1017].raw == round(chain.heartbeat_s * 1000)  # via SDO


def test_controlword_state_machine(cia402_pair):
    s, chain = cia402_pair
    chain.configure_torque_mode(2)

    def state():
        return state_of(chain.read(2, "statusword"))

    assert state() == "switch on disabled"
    chain.write(2, "controlword", 0x07)  # switch on is not allowed from here
    assert state() == "switch on disabled"
    for cw, want in ((0x06, "ready to switch on"), (0x07, "switched on"),
                     (0x0F, "operation enabled"), (0x07, "switched on"),
                     (0x0F, "operation enabled"), (0x06, "ready to switch on"),
                     (0x0F, "operation enabled"), (0x00, "switch on disabled")):
        chain.write(2, "controlword", cw)
        assert state() == want, f"after 0x{cw:02X}"


def test_modes_4_and_10_are_accepted_others_refused(cia402_pair):
    _, chain = cia402_pair
    for mode in (4, 10):
        chain.write(3, "mode", mode)
        assert chain.read(3, "mode_display") == mode
    with pytest.raises(DriverError, match="node 3: SDO mode refused"):
        chain.write(3, "mode", 8)
    assert chain.read(3, "mode_display") == 10


def test_cyclic_torque_on_pdos_and_max_torque(cia402_pair):
    s, chain = cia402_pair
    for node in (1, 2, 3, 4):
        chain.configure_torque_mode(node)
        chain.servo(node, True)
    chain.set_torque(2, 4.9)  # the Left elbow: 500 per mille of 9.8 N m
    tick(s, chain)
    assert s.plant.tau[0, 1] == pytest.approx(4.9)
    fb = chain.sync()[2]
    assert fb.torque_nm == pytest.approx(4.9)
    assert state_of(fb.statusword) == "operation enabled"
    q0 = fb.position_counts
    tick(s, chain, 100)
    moved = (chain.feedback[2].position_counts - q0) * 2 * math.pi / 409600
    assert moved > 0.05  # positive torque, positive motion
    chain.set_torque_limit(2, 2.45)  # 0x6072 = 250 per mille
    chain.set_torque(2, 4.9)
    tick(s, chain)
    assert s.plant.tau[0, 1] == pytest.approx(2.45)


def test_profile_torque_ramps_at_the_torque_slope(cia402_pair):
    s, chain = cia402_pair
    chain.mode = 4
    chain.configure_torque_mode(1)
    chain.write(1, "target_torque", 0)
    chain.servo(1, True)
    chain.set_torque(1, 88.2)  # 1000 per mille, at the default 10000 per mille / s
    tau = []
    for _ in range(12):
        tick(s, chain)
        tau.append(s.plant.tau[0, 0])
    # 10 per mille more each 1 ms tick, from 0 at the first.
    np.testing.assert_allclose(tau, np.arange(12) * 0.010 * 88.2, atol=1e-9)


@pytest.mark.parametrize("cia402_pair", [{"faults": (parse_fault("drive-alarm@0.01:right1"),)}],
                         indirect=True)
def test_a_fault_sends_emcy_and_resets_only_on_a_rising_edge_of_bit_7(cia402_pair):
    s, chain = cia402_pair
    chain.configure_torque_mode(3)
    chain.servo(3, True)
    tick(s, chain, 20)
    assert wait_for(lambda: any(e.code == EMCY_EXTERNAL for e in chain.nodes[3].emcy.log))
    assert state_of(chain.feedback[3].statusword) == "fault" and chain.feedback[3].alarm
    assert chain.alarms(3) == ["0x9000"]
    assert s.last.status & (1 << 2)  # its fault relay on the bridge's status bits
    chain.write(3, "controlword", 0x80)
    chain.write(3, "controlword", 0x80)  # still high: no new edge
    assert chain.alarms(3) == []  # the first edge reset it
    chain.write(3, "controlword", 0x00)
    assert state_of(chain.read(3, "statusword")) == "switch on disabled"


def test_fault_reset_needs_the_edge(cia402_pair):
    s, chain = cia402_pair
    chain.configure_torque_mode(4)
    chain.write(4, "controlword", 0x80)
    s.drive(1, 1).fault(EMCY_EXTERNAL)
    chain.write(4, "controlword", 0x80)  # bit 7 was already high
    assert state_of(chain.read(4, "statusword")) == "fault"
    chain.clear_alarms(4)  # 0 then 1
    assert state_of(chain.read(4, "statusword")) == "switch on disabled"


def test_a_lost_sync_quick_stops_the_drive(cia402_pair):
    s, chain = cia402_pair
    chain.configure_torque_mode(1)  # SYNC timeout 100 ms (sync_timeout_s)
    chain.servo(1, True)
    chain.set_torque(1, 20.0)
    tick(s, chain, 200)
    qd = s.plant.qd[0, 0]
    assert qd > 1.0 and state_of(chain.feedback[1].statusword) == "operation enabled"
    states = []
    for _ in range(150):  # the plant runs on, the host sends no SYNC
        tick(s)
        states.append(s.drive(0, 0).state)
    assert wait_for(lambda: any(e.code == EMCY_SYNC for e in chain.nodes[1].emcy.log))
    assert states[0] == ENABLED  # within the 100 ms
    assert QUICK_STOP in states[90:]  # then quick stop, braking
    assert abs(s.plant.qd[0, 0]) < qd / 2
    tick(s, n=300)
    # Stopped (below 0.02 rad/s), then disabled: quick stop option code 2.
    assert s.drive(0, 0).state == SWITCH_ON_DISABLED and s.plant.tau[0, 0] == 0.0
    assert chain.alarms(1) == ["0x8100"]


@pytest.mark.parametrize("cia402_pair", [{"faults": (parse_fault("heartbeat-loss@0.05:left2"),),
                                          "chain": {"consumer_timeout_s": 0.1}}], indirect=True)
def test_heartbeat_loss_quick_stops_the_drive_and_the_host_sees_it(cia402_pair):
    s, chain = cia402_pair
    chain.configure_torque_mode(2)
    chain.servo(2, True)
    chain.set_torque(2, 1.0)
    assert wait_for(lambda: s.drive(0, 1).last_heartbeat is not None)  # monitoring started
    tick(s, chain, 60)  # past 0.05 s: its heartbeat stops and it hears the host's no more
    assert wait_for(lambda: (tick(s, chain), s.drive(0, 1).state)[1] != ENABLED, 3.0)
    assert wait_for(lambda: any(e.code == EMCY_HEARTBEAT for e in chain.nodes[2].emcy.log))
    assert wait_for(lambda: "heartbeat lost" in chain.alarms(2), 3.0)
    assert "0x8130" in chain.alarms(2)

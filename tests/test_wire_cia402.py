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
    FAULT,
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
                   "max_torque_permille": 1000, "quick_stop_option": 0}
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


# Quick stop option 2: the braked stop, so the quick stop is seen braking the joint.
@pytest.mark.parametrize("cia402_pair", [{"chain": {"quick_stop_option": 2}}], indirect=True)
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


# -- quick stop (0x605A) and the host's servo off ------------------------------------------
def enabled_and_moving(s, chain, node, tau_nm, ticks=100):
    """Node configured, enabled and pushed for `ticks` periods (frictionless: it moves)."""
    chain.configure_torque_mode(node)
    chain.servo(node, True)
    chain.set_torque(node, tau_nm)
    tick(s, chain, ticks)
    assert state_of(chain.feedback[node].statusword) == "operation enabled"


def test_servo_off_is_a_quick_stop_with_zero_torque_at_once_by_default(cia402_pair):
    s, chain = cia402_pair
    enabled_and_moving(s, chain, 1, 20.0)
    assert abs(s.plant.qd[0, 0]) > 0.5
    assert chain.read(1, "quick_stop_option") == 0  # the host's default: stop category 0
    assert chain.servo(1, False) == "switch on disabled"
    assert chain.stopped[1] == "switch on disabled"
    chain.set_torque(1, 20.0)  # the loop still writing: the RPDO carries 0x02, not 0x0F
    tick(s, chain, 5)
    assert s.plant.tau[0, 0] == 0.0 and s.drive(0, 0).state == SWITCH_ON_DISABLED
    assert state_of(chain.feedback[1].statusword) == "switch on disabled"
    chain.servo(1, True)  # and servo on works again from there
    assert state_of(chain.read(1, "statusword")) == "operation enabled"


@pytest.mark.parametrize("cia402_pair", [{"chain": {"quick_stop_option": 2}}], indirect=True)
def test_a_braked_quick_stop_goes_through_quick_stop_active_to_switch_on_disabled(cia402_pair):
    s, chain = cia402_pair
    enabled_and_moving(s, chain, 1, 20.0, ticks=200)
    qd = s.plant.qd[0, 0]
    assert chain.quick_stop(1) == "quick stop active"
    tick(s, chain)
    assert s.plant.tau[0, 0] < 0  # braking against the motion, not the commanded torque
    assert chain.feedback[1].alarm  # quick stop active reads as an alarm
    states = []
    for _ in range(400):
        tick(s, chain)
        states.append(state_of(chain.feedback[1].statusword))
    # Braked to below 0.02 rad/s (frictionless plant: only the drive stops it), then off
    # (and free: the swinging elbow may then move it again).
    assert states[0] == "quick stop active" and states[-1] == "switch on disabled"
    assert chain.wait_state(1, ("switch on disabled",), 1.0) == "switch on disabled"
    assert s.plant.tau[0, 0] == 0.0
    start, done = s.drive(0, 0).events
    assert start["event"] == "can_quick_stop" and start["cause"] == "controlword"
    assert done["event"] == "can_quick_stop_done" and abs(done["qd"]) < 0.02 < qd
    assert 0 < done["t"] - start["t"] < 0.4  # plant time: 200 ms of push, braked quicker


@pytest.mark.parametrize("cia402_pair", [{"chain": {"quick_stop_option": 1}}], indirect=True)
def test_quick_stop_option_1_ramps_the_torque_to_zero_at_the_torque_slope(cia402_pair):
    s, chain = cia402_pair
    enabled_and_moving(s, chain, 1, 44.1, ticks=5)  # 500 per mille
    assert chain.quick_stop(1) == "quick stop active"
    tau = []
    for _ in range(60):
        tick(s, chain)
        tau.append(s.plant.tau[0, 0])
    # 10 per mille less per 1 ms tick (0x6087 = 10000 per mille / s) from 500: 50 ticks.
    np.testing.assert_allclose(tau[:50], 44.1 - np.arange(50) * 0.882, atol=1e-9)
    assert tau[50:] == [0.0] * 10
    assert state_of(chain.feedback[1].statusword) == "switch on disabled"


@pytest.mark.parametrize("cia402_pair", [{"chain": {"quick_stop_option": 6}}], indirect=True)
def test_quick_stop_options_5_to_8_stay_and_allow_enable_operation_back(cia402_pair):
    s, chain = cia402_pair
    enabled_and_moving(s, chain, 1, 20.0)
    assert chain.quick_stop(1) == "quick stop active"
    tick(s, chain, 400)  # stopped, and it stays in quick stop active with no torque
    assert state_of(chain.feedback[1].statusword) == "quick stop active"
    assert abs(s.plant.tau[0, 0]) < 0.1
    chain.write(1, "controlword", 0x0F)  # transition 16
    assert state_of(chain.read(1, "statusword")) == "operation enabled"


def test_quick_stop_option_codes_the_drive_does_not_implement_are_refused(cia402_pair):
    _, chain = cia402_pair
    for option in (3, 4, 7, -1):
        with pytest.raises(DriverError, match="SDO quick_stop_option refused"):
            chain.write(1, "quick_stop_option", option)
    assert chain.read(1, "quick_stop_option") == 2  # the drive's power-up value


@pytest.mark.parametrize("cia402_pair", [{"chain": {"quick_stop_option": 2}}], indirect=True)
def test_servo_on_ends_a_quick_stop_still_braking(cia402_pair):
    # In lockstep nothing steps the plant between a disable and the next enable: the drive
    # is still in quick stop active, which Shutdown cannot leave; Disable voltage can.
    s, chain = cia402_pair
    enabled_and_moving(s, chain, 1, 20.0)
    chain.servo(1, False)
    assert state_of(chain.read(1, "statusword")) == "quick stop active"
    chain.servo(1, True)
    assert state_of(chain.read(1, "statusword")) == "operation enabled"
    assert 1 not in chain.stopped


def test_a_drive_in_fault_is_reported_by_servo_off_not_raised(cia402_pair, caplog):
    s, chain = cia402_pair
    enabled_and_moving(s, chain, 3, 10.0, ticks=5)
    s.drive(1, 0).fault(EMCY_EXTERNAL)
    with caplog.at_level("WARNING", logger="drivers.cia402"):
        assert chain.servo(3, False) == "fault (0x9000)"
    assert "node 3: fault (0x9000) at quick stop" in caplog.text
    tick(s, chain, 3)  # the RPDO's controlword no longer asks for operation
    assert s.drive(1, 0).state == FAULT and s.plant.tau[1, 0] == 0.0
    assert chain.feedback[3].alarm


# -- EMCY on the host ------------------------------------------------------------------------
def test_an_emcy_is_an_alarm_before_the_statusword_says_anything(cia402_pair):
    s, chain = cia402_pair
    enabled_and_moving(s, chain, 2, 1.0, ticks=5)
    assert not chain.feedback[2].alarm
    s.drive(0, 1).warn(0x4310)  # a warning EMCY: the drive runs on
    fb = chain.sync()[2]  # the EMCY was on the bus before this SYNC's TPDO
    assert fb.emcy_code == 0x4310 and fb.emcy_register == 0x09 and fb.emcies == 1
    assert state_of(fb.statusword) == "operation enabled" and fb.alarm
    assert chain.alarms(2) == ["0x4310"]
    chain.clear_alarms(2)  # fault reset: the drive sends EMCY 0x0000, the host clears it
    assert wait_for(lambda: chain.feedback[2].emcies == 2)
    assert chain.feedback[2].emcy_code == 0 and chain.alarms(2) == []
    tick(s, chain)
    assert not chain.feedback[2].alarm


def test_every_drive_fault_sends_its_emcy_code_and_the_host_keeps_it(cia402_pair):
    s, chain = cia402_pair
    enabled_and_moving(s, chain, 4, 9.8, ticks=5)  # the Right elbow, full torque
    for _ in range(3000):  # frictionless, full torque: over speed (Table D-1: 4.5 rev/s)
        tick(s, chain)
        if chain.feedback[4].emcy_code:
            break
    fb = chain.feedback[4]
    assert fb.emcy_code == 0x8400 and fb.emcy_register == 0x01  # over speed, generic
    assert state_of(fb.statusword) == "fault" and chain.alarms(4) == ["0x8400"]
    chain.clear_alarms(4)
    assert wait_for(lambda: chain.feedback[4].emcy_code == 0)


# -- the statusword and the SYNC watch where CANopen tools look (CiA 301 / 402) --------------
FOLLOWS_TARGET, WARNING = 1 << 12, 1 << 7


def test_statusword_bit_12_in_cyclic_torque_mode_while_operation_is_enabled(cia402_pair):
    s, chain = cia402_pair
    chain.configure_torque_mode(1)  # mode 10
    assert not chain.sync()[1].statusword & FOLLOWS_TARGET  # switch on disabled
    chain.servo(1, True)
    fb = chain.sync()[1]
    assert fb.statusword & FOLLOWS_TARGET and state_of(fb.statusword) == "operation enabled"
    assert chain.read(1, "statusword") & FOLLOWS_TARGET  # the same by SDO
    chain.mode = 4
    chain.configure_torque_mode(2)
    chain.servo(2, True)
    fb = chain.sync()[2]  # profile torque: bit 12 is not "follows the target" there
    assert state_of(fb.statusword) == "operation enabled" and not fb.statusword & FOLLOWS_TARGET
    chain.servo(1, False)
    assert not chain.sync()[1].statusword & FOLLOWS_TARGET


def test_statusword_bit_7_while_a_warning_is_latched(cia402_pair):
    s, chain = cia402_pair
    enabled_and_moving(s, chain, 2, 0.5, ticks=5)
    assert not chain.feedback[2].statusword & WARNING
    s.drive(0, 1).warn(0x4310)
    fb = chain.sync()[2]
    assert fb.statusword & WARNING and state_of(fb.statusword) == "operation enabled"
    tick(s, chain, 5)
    assert chain.feedback[2].statusword & WARNING  # latched, not a pulse
    chain.clear_alarms(2)
    assert not chain.read(2, "statusword") & WARNING
    s.drive(0, 1).fault(EMCY_EXTERNAL)  # a fault is no warning: bit 3, not bit 7
    sw = chain.read(2, "statusword")
    assert state_of(sw) == "fault" and not sw & WARNING


def test_a_lost_sync_with_no_reaction_is_a_warning(cia402_pair):
    s, chain = cia402_pair
    enabled_and_moving(s, chain, 1, 0.0, ticks=5)
    chain.write(1, "abort_option", 0)
    tick(s, n=150)  # no SYNC for 150 ms: past 0x2100's 100 ms
    assert wait_for(lambda: any(e.code == EMCY_SYNC for e in chain.nodes[1].emcy.log))
    sw = chain.read(1, "statusword")
    assert state_of(sw) == "operation enabled" and sw & WARNING


def test_no_sync_lost_emcy_from_a_node_disabled_or_pre_operational(cia402_pair):
    s, chain = cia402_pair
    for node in (1, 2, 3):
        enabled_and_moving(s, chain, node, 0.0, ticks=5)
    chain.servo(1, False)  # node 1 disabled (switch on disabled)
    chain.nodes[2].nmt.send_command(0x80)  # node 2 NMT pre-operational, still enabled
    assert wait_for(lambda: s.drive(0, 1).node.nmt.state == "PRE-OPERATIONAL")
    tick(s, n=300)  # no SYNC for 300 ms; node 3, enabled and operational, must see it
    assert wait_for(lambda: any(e.code == EMCY_SYNC for e in chain.nodes[3].emcy.log))
    assert s.drive(1, 0).state != ENABLED  # its quick stop (0x6007 = 3)
    for node, (arm, joint) in ((1, (0, 0)), (2, (0, 1))):
        assert not [e for e in chain.nodes[node].emcy.log if e.code == EMCY_SYNC], node
        assert not [e for e in s.drive(arm, joint).events if e["event"] == "can_sync_lost"]
    assert s.drive(0, 1).state == ENABLED  # pre-operational does not touch the 402 state

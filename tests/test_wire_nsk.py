"""The NSK drive chain on the wire: the protocol byte for byte (over a real pty and over the
in-process stream), the host driver, timeouts, and what the drives do with their settings."""

import math
import time

import numpy as np
import pytest
import serial
from server_thread import running

from drivers.errors import DriveTimeoutError
from drivers.nsk import NskChain, NskCommandError
from drivers.rig import RigDescription
from firmware_sim.board import N_DAC, StandIn, StandInConfig
from firmware_sim.drive import ALARM_OVER_SPEED, ALARM_TORQUE_LIMIT
from firmware_sim.faults import parse_fault
from firmware_sim.links import chain_line
from firmware_sim.plant import PlantConfig
from hil.standin import open_server, standin_config

pytestmark = pytest.mark.timeout(60)




@pytest.fixture(params=["pty", "in-process"])
def nsk_line(request):
    """(raw port, stand-in): a pyserial port on the chain's pty with the stand-in running
    free, or the in-process stream of a lockstep stand-in."""
    rig = RigDescription()
    if request.param == "in-process":
        s = StandIn(standin_config(rig, noise=False))
        yield chain_line(s), s
        return
    with running(open_server(rig, standin_config(rig, noise=False))) as srv:
        port = serial.serial_for_url(srv.connection()["nsk_chain"]["port"], timeout=0.01)
        try:
            yield port, srv.standin
        finally:
            port.close()


def answer(port, data: bytes, timeout_s: float = 2.0) -> bytes:
    """Write `data` and collect the line's bytes until the prompt (or the timeout)."""
    port.write(data)
    got = b""
    deadline = time.monotonic() + timeout_s
    while not got.endswith(b":") and time.monotonic() < deadline:
        got += port.read(max(1, port.in_waiting))
    return got


def test_every_byte_is_echoed_cr_as_cr_lf_then_the_prompt(nsk_line):
    port, s = nsk_line
    assert answer(port, b"TM\r") == b"TM\r\n:"
    assert s.drive_on_axis(0).torque_mode
    assert answer(port, b"\r") == b"\r\n:"


def test_an_unknown_command_gets_its_own_text_back_with_a_question_mark(nsk_line):
    port, _ = nsk_line
    assert answer(port, b"XYZ\r") == b"XYZ\r\n XYZ?\r\n:"


def test_backspace_edits_the_line_and_is_echoed_as_bs_sp_bs(nsk_line):
    port, s = nsk_line
    assert answer(port, b"TX\bM\r") == b"TX\b \bM\r\n:"
    assert s.drive_on_axis(0).torque_mode


def test_readouts_are_space_data_cr_lf(nsk_line):
    port, _ = nsk_line
    assert answer(port, b"TA\r") == b"TA\r\n NORMAL\r\n:"
    assert answer(port, b"?RR\r") == b"?RR\r\n RR614400\r\n:"
    assert answer(port, b"AX1\r") == b"AX1\r\n:"
    assert answer(port, b"?RR\r") == b"?RR\r\n RR409600\r\n:"


def test_a_protected_write_needs_the_password_step_just_before_it(nsk_line):
    port, s = nsk_line
    assert answer(port, b"TL50\r") == b"TL50\r\n PASSWORD REQUIRED?\r\n:"
    assert s.drive_on_axis(0).torque_limit_pct == 100
    assert answer(port, b"/NSK ON\r") == b"/NSK ON\r\n:"
    assert answer(port, b"TL50\r") == b"TL50\r\n:"
    assert s.drive_on_axis(0).torque_limit_pct == 50
    # The password covers one command only.
    assert answer(port, b"TL60\r") == b"TL60\r\n PASSWORD REQUIRED?\r\n:"
    assert answer(port, b"?TL\r") == b"?TL\r\n TL50\r\n:"


def test_range_read_only_and_condition_errors(nsk_line):
    port, s = nsk_line
    answer(port, b"/NSK ON\r")
    assert answer(port, b"TL150\r") == b"TL150\r\n RANGE OVER?\r\n:"
    assert answer(port, b"ID3\r") == b"ID3\r\n READ ONLY?\r\n:"
    assert answer(port, b"AX7\r") == b"AX7\r\n RANGE OVER?\r\n:"  # no drive at address 7
    assert answer(port, b"SV\r") == b"SV\r\n:"
    assert answer(port, b"AC\r") == b"AC\r\n COND. MISMATCH?\r\n:"  # modes need servo off
    assert not s.drive_on_axis(0).analog_mode


def test_addressing_selects_one_drive_of_the_chain(nsk_line):
    port, s = nsk_line
    assert answer(port, b"AX2\r") == b"AX2\r\n:"
    answer(port, b"TM\r")
    assert [s.drive_on_axis(a).torque_mode for a in range(4)] == [False, False, True, False]
    assert b" AX2\r\n TM\r\n SC\r\n MO\r\n" in answer(port, b"TS\r")


@pytest.mark.parametrize("kind", ["chain-garbage", "chain-silence"])
def test_garbage_or_silence_gives_a_timeout_naming_the_axis(kind):
    rig = RigDescription()
    cfg = standin_config(rig, noise=False, faults=(parse_fault(f"{kind}@0"),))
    with running(open_server(rig, cfg)) as srv:
        chain = NskChain.open(srv.connection()["nsk_chain"]["port"], timeout_s=0.3)
        try:
            with pytest.raises(DriveTimeoutError, match="axis 2"):
                chain.alarms(2)
        finally:
            chain.close()


def test_the_host_driver_recovers_after_a_burst_of_garbage():
    s = StandIn(StandInConfig(faults=(parse_fault("chain-garbage@0+0.01"),)))
    chain = NskChain(chain_line(s), timeout_s=0.05)
    with pytest.raises(DriveTimeoutError, match="axis 1"):
        chain.configure_torque_mode(1)
    for _ in range(20):
        s.exchange(np.zeros(N_DAC, dtype=int))  # the burst is over after 10 ms
    assert chain.configure_torque_mode(1)["torque_mode"]


def test_host_driver_configures_reads_back_and_refuses_with_the_drives_message():
    s = StandIn()
    chain = NskChain(chain_line(s))
    got = chain.configure_torque_mode(3)
    assert got["torque_mode"] and got["analog_mode"] and not got["servo_on"]
    assert got["AX"] == 3 and got["TL"] == 100
    chain.write_parameter(3, "TL", 80)  # with the password step
    assert chain.read_parameter(3, "TL") == 80
    with pytest.raises(NskCommandError, match="READ ONLY"):
        chain.write_parameter(3, "RR", 1)
    chain.servo(3, True)
    assert s.drive_on_axis(3).servo_on
    with pytest.raises(NskCommandError, match="COND. MISMATCH") as err:
        chain.command(3, "PM")
    assert err.value.axis == 3


def lockstep(**options):
    return StandIn(StandInConfig(plant=PlantConfig(friction=False), noise=False, **options))


def hold_dac(s, channel, code, ticks):
    codes = np.zeros(N_DAC, dtype=int)
    codes[channel] = code
    for _ in range(ticks):
        s.exchange(codes)


def test_servo_on_in_position_mode_holds_the_joint_and_ignores_the_analog_input():
    s = lockstep()
    chain = NskChain(chain_line(s))
    q0 = s.plant.q[0, 1]
    chain.servo(1, True)  # position mode (power-up), serial command
    hold_dac(s, 1, 1024, 500)  # 5 V: 4.9 N m if it were taken, about 100 rad/s^2 here
    assert abs(s.plant.q[0, 1] - q0) < 1e-3
    chain.servo(1, False)
    chain.configure_torque_mode(1)
    chain.servo(1, True)
    hold_dac(s, 1, 1024, 100)
    assert s.plant.q[0, 1] - q0 > 0.1  # torque mode + analog: it goes


def test_torque_mode_with_serial_command_makes_no_torque():
    s = lockstep()
    chain = NskChain(chain_line(s))
    chain.command(0, "TM")
    chain.servo(0, True)
    hold_dac(s, 0, 2000, 5)
    assert s.plant.tau[0, 0] == 0.0


def test_over_speed_latches_until_cleared_and_cannot_be_cleared_while_too_fast():
    s = lockstep()
    chain = NskChain(chain_line(s))
    chain.configure_torque_mode(1)
    chain.servo(1, True)
    s.plant.qd[0, 1] = 4.6 * 2 * math.pi  # above 4.5 rev/s
    s.exchange(np.zeros(N_DAC, dtype=int))
    assert chain.alarms(1) == [ALARM_OVER_SPEED]
    assert s.last.status & (1 << 1)  # the alarm output's status bit
    assert not s.drive_on_axis(1).servo_on
    with pytest.raises(NskCommandError, match="COND. MISMATCH"):
        chain.clear_alarms(1)
    with pytest.raises(NskCommandError, match="COND. MISMATCH"):
        chain.servo(1, True)
    s.plant.qd[0, 1] = 0.0
    s.exchange(np.zeros(N_DAC, dtype=int))
    assert chain.alarms(1) == [ALARM_OVER_SPEED]  # latched
    chain.clear_alarms(1)
    assert chain.alarms(1) == []
    s.exchange(np.zeros(N_DAC, dtype=int))
    assert not s.last.status & (1 << 1)


def test_over_travel_latches_only_where_configured():
    s = lockstep()
    chain = NskChain(chain_line(s))
    chain.configure_torque_mode(0)
    chain.servo(0, True)
    hold_dac(s, 0, 200, 300)  # moving up, no limits set: no alarm
    assert chain.alarms(0) == []
    counts = s.drive_on_axis(0).position_counts
    chain.servo(0, False)
    chain.write_parameter(0, "OTP", counts + 2000)
    chain.write_parameter(0, "OTM", counts - 100000)
    chain.servo(0, True)
    hold_dac(s, 0, 200, 300)
    assert chain.alarms(0) == ["A3"]
    assert s.plant.tau[0, 0] == 0.0


def test_a_demand_held_beyond_the_torque_limit_latches_the_torque_limit_alarm():
    s = lockstep()
    chain = NskChain(chain_line(s))
    chain.configure_torque_mode(1)
    chain.write_parameter(1, "TL", 50)
    chain.servo(1, True)
    hold_dac(s, 1, 1600, 50)  # 78 % asked, 50 % given
    assert s.plant.tau[0, 1] == pytest.approx(0.5 * 9.8)
    assert chain.alarms(1) == []
    hold_dac(s, 1, 1600, 60)  # beyond OVERLOAD_S = 0.1 s
    assert chain.alarms(1) == [ALARM_TORQUE_LIMIT]

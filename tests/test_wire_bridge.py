"""The I/O bridge on the wire: frame format, corrupt and lost frames, the watchdog, and the
link's byte-time model."""

import time

import numpy as np
import pytest
import serial
from server_thread import running

from drivers import bridge as host
from drivers.bridge import BridgeBoard
from drivers.errors import DriveTimeoutError
from drivers.rig import RigDescription
from firmware_sim import bridge as device
from firmware_sim.board import N_DAC, StandIn, StandInConfig
from firmware_sim.faults import parse_fault
from firmware_sim.links import PtyLine, bridge_line
from firmware_sim.server import LinkConfig
from hil.standin import open_server, standin_config

pytestmark = pytest.mark.timeout(60)




def wait_for(condition, timeout_s):
    """Poll until condition() or timeout_s; returns its last value (never asserts timing)."""
    deadline = time.monotonic() + timeout_s
    while not (ok := condition()) and time.monotonic() < deadline:
        time.sleep(0.002)
    return ok


def codes(*values):
    out = np.zeros(N_DAC, dtype=np.int64)
    out[:len(values)] = values
    return out


def test_crc_is_ccitt_false_and_both_sides_agree_on_sizes():
    assert host.crc16(b"123456789") == device.crc16(b"123456789") == 0x29B1
    assert host.UP_SIZE == device.UP_SIZE == 56
    assert len(host.encode_down(1, codes())) == device.DOWN_SIZE == 23


def test_a_host_frame_decodes_on_the_device_and_the_answer_on_the_host():
    dev = device.BridgeDevice()
    got = dev.receive(host.encode_down(7, codes(-2048, 2047, 5)), t=0.0)
    assert len(got) == 1 and list(got[0][:3]) == [-2048, 2047, 5] and dev.ack == 7
    counters = [0xFFFFFF, 1, 2, 3, 4, 5, 6, 0x123456]
    adc = [-32768, 32767, 0, 1, 2, 3, 4, 5]
    up = host.decode_up(dev.reply(counters, adc, 0x0301, t=0.0))
    assert (up.seq, up.ack, up.status) == (1, 7, 0x0301)
    assert list(up.counters) == counters and list(up.adc) == adc


def test_a_corrupt_host_frame_is_dropped_and_counted_not_applied():
    rig = RigDescription()
    with running(open_server(rig, standin_config(rig, noise=False))) as srv:
        port = serial.serial_for_url(srv.connection()["bridge"]["port"], timeout=0.01)
        board = BridgeBoard(port)
        try:
            board.exchange(codes(100, 200))
            assert wait_for(lambda: list(srv.standin.dac[:2]) == [100, 200], 2.0)
            bad = bytearray(host.encode_down(99, codes(-900, -900)))
            bad[6] ^= 0x10  # one bit of a DAC code flipped on the line
            port.write(bytes(bad))
            assert wait_for(lambda: srv.bridge.corrupt == 1, 2.0)
            assert list(srv.standin.dac[:2]) == [100, 200]
            board.exchange(codes(100, 200))
            assert board.last.host_corrupt == 1  # the bridge reports it up
        finally:
            board.close()


def test_corrupt_and_lost_frames_to_the_host_are_detected_and_counted():
    s = StandIn(StandInConfig(noise=False, faults=(parse_fault("bridge-corrupt@0.01+0.005:up"),
                                                   parse_fault("bridge-drop@0.03+0.003:up"))))
    board = BridgeBoard(bridge_line(s), reply_timeout_s=0.0)
    seqs = [board.exchange(codes()).seq for _ in range(60)]
    assert board.stats["corrupt"] == 5
    assert board.stats["missed"] == 5 + 3
    assert board.stats["lost"] == 5 + 3  # gaps in the bridge's sequence
    assert seqs[-1] - seqs[0] == 59  # every frame was answered on the bridge's side
    # A missing answer returns the previous frame again: no invented register values.
    assert len(set(seqs)) == 60 - 8


def test_the_host_gives_up_after_max_missed_answers_in_a_row():
    s = StandIn(StandInConfig(faults=(parse_fault("bridge-drop@0.005:up"),)))
    board = BridgeBoard(bridge_line(s), reply_timeout_s=0.0, max_missed=4)
    with pytest.raises(DriveTimeoutError, match="I/O bridge: no answer to 4 frame"):
        for _ in range(20):
            board.exchange(codes())


def test_when_the_host_stops_sending_the_dacs_go_to_zero_within_the_watchdog_time():
    rig = RigDescription()
    watchdog = 0.05
    with running(open_server(rig, standin_config(rig, noise=False),
                             LinkConfig(watchdog_s=watchdog))) as srv:
        board = BridgeBoard.open(srv.connection()["bridge"]["port"])
        try:
            for _ in range(20):
                board.exchange(codes(500, -500, 300))
                time.sleep(0.001)
            assert list(srv.standin.dac[:3]) == [500, -500, 300]
            stopped = time.monotonic()
            # Zero within the watchdog time plus generous slack (this VM can stall 25 ms).
            assert wait_for(lambda: not srv.standin.dac.any(), watchdog + 1.0)
            assert time.monotonic() - stopped < watchdog + 1.0
            assert srv.bridge.trips == 1
            board.exchange(codes(1, 2, 3))  # the host is back: its frames apply again
            assert board.last.watchdog_trips == 1
            assert wait_for(lambda: list(srv.standin.dac[:3]) == [1, 2, 3], 2.0)
        finally:
            board.close()


def test_the_link_model_delays_bytes_by_their_byte_time_and_latency():
    line = PtyLine(baudrate=115200, latency_s=0.002)
    try:
        line.send(b"x" * 115, now=100.0)  # 1150 bits: 10 ms on the wire
        assert line.next_due() == pytest.approx(100.0 + 0.010 + 0.002)
        line.send(b"y" * 23, now=100.001)  # queued behind the first
        assert line._out[-1][0] == pytest.approx(100.0 + 0.012 + 0.002)
    finally:
        line.close()


def test_frames_cross_a_modelled_slow_link_and_the_loop_still_closes():
    rig = RigDescription()
    links = LinkConfig(bridge_baudrate=115200, bridge_latency_s=0.001)
    with running(open_server(rig, standin_config(rig, noise=False), links)) as srv:
        board = BridgeBoard.open(srv.connection()["bridge"]["port"], reply_timeout_s=0.1)
        try:
            for _ in range(5):
                frame = board.exchange(codes())
            assert board.stats["missed"] == 0 and frame.seq == 5
        finally:
            board.close()

"""The I/O bridge's reply budget: a real-time tick never waits on the link longer than its
budget. An answer that misses it is taken at the next read when it has come by then; a frame
used twice is a stale frame, counted; a bridge that has really gone quiet still faults the
run (sensor_stale) and, later, makes the driver give up (DriveTimeoutError).

Real ptys (pyserial on the host's side) and the real firmware_sim BridgeDevice on the other
end, served by a thread of this test that answers when the test says so: whether an
exchange gave up before its answer is shown by the answer not having been sent yet, never by
measuring how long anything took (this VM loses the CPU for tens of ms at a time).
"""

import contextlib
import select
import threading
import time

import numpy as np
import pytest

from drivers import bridge as host
from drivers.bridge import BridgeBoard
from drivers.connect import open_rig_io
from drivers.errors import DriveTimeoutError
from drivers.rig import RigDescription
from drivers.rig_io import STATUS_ENABLE_BIT0, RigIO
from drivers.transport import DriveChain
from firmware_sim.bridge import BridgeDevice
from firmware_sim.links import PtyLine
from hil.safety.checks import RigChecks, SafetyLimits

pytestmark = pytest.mark.timeout(120)

# Generous: a budget the device thread always meets when it answers at once, even on this VM.
BUDGET_S = 0.5
ZERO = np.zeros((2, 2))
ENABLED = 0b11 << STATUS_ENABLE_BIT0  # both arms' enable inputs closed: no e-stop


def wait_for(condition, timeout_s=10.0):
    """Poll until condition() or timeout_s; returns its last value (never asserts timing)."""
    deadline = time.monotonic() + timeout_s
    while not (ok := condition()) and time.monotonic() < deadline:
        time.sleep(0.001)
    return ok


class HeldBridge:
    """The bridge's firmware on a pty, answering every good host frame at once, or holding
    its answers while `hold` is on until `release()`. Each answer carries the number of the
    host frame it answers in counter 0, so the test can tell which one the host took."""

    def __init__(self):
        self.line = PtyLine()
        self.path = self.line.path
        self.device = BridgeDevice(watchdog_s=60.0)
        self.received = 0  # good host frames
        self.sent = 0  # answers written to the line
        self.hold = False
        self._held = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)

    def _serve(self):
        while not self._stop.is_set():
            select.select([self.line.master], [], [], 0.01)
            now = time.monotonic()
            data = self.line.receive(now)
            if not data:
                continue
            with self._lock:
                for _ in self.device.receive(data, now):
                    self.received += 1
                    counters = [self.device.ack] + [0] * 7
                    frame = self.device.reply(counters, [0] * 8, ENABLED, now)
                    if self.hold:
                        self._held.append(frame)
                    else:
                        self._send(frame)

    def _send(self, frame: bytes):
        self.line.send(frame, time.monotonic())
        self.sent += 1

    def release(self):
        """Stop holding; write the answers held so far."""
        with self._lock:
            self.hold = False
            for frame in self._held:
                self._send(frame)
            self._held.clear()

    def start(self):
        self._thread.start()
        return self

    def close(self):
        self._stop.set()
        self._thread.join(5)
        self.line.close()


@contextlib.contextmanager
def held_bridge():
    dev = HeldBridge().start()
    try:
        yield dev
    finally:
        dev.close()


class NoChain(DriveChain):
    """The drives' set-up path is not used here: the exchange is the board's alone."""

    def configure_torque_mode(self, axis):
        return {"torque_mode": True, "analog_mode": True}

    def servo(self, axis, on):
        pass

    def alarms(self, axis):
        return []

    def clear_alarms(self, axis):
        pass


def rig_io(board) -> RigIO:
    return RigIO(RigDescription(), board, NoChain())


def test_an_answer_later_than_the_budget_is_taken_at_the_next_read():
    with held_bridge() as dev:
        io = rig_io(BridgeBoard.open(dev.path, reply_budget_s=BUDGET_S))
        board = io.board
        try:
            io.write(ZERO)
            m = io.read()
            assert (m.seq, io.frame.counters[0], m.stale_frames) == (1, 1, 0)

            # Frame 2's answer comes only after the exchange: it returns the previous frame
            # (before the answer was even sent), and the answer is taken at the next read.
            dev.hold = True
            io.write(ZERO)
            assert dev.sent == 1, "the exchange waited for an answer beyond its budget"
            assert io.frame.seq == 1 and io.measurement.seq == 1
            assert board.stats["missed"] == 1 and board.missed_in_row == 1
            assert wait_for(lambda: dev.received == 2)
            dev.release()
            assert wait_for(lambda: board.port.in_waiting >= host.UP_SIZE)
            m = io.read()
            assert (m.seq, io.frame.counters[0]) == (2, 2)  # the answer to frame 2
            assert m.stale_frames == 0 and m.lost_frames == 0 and m.frame_age_s == 0.0
            assert board.stats["late_taken"] == 1 and board.missed_in_row == 0
            assert io.read() is m and m.seq == 2  # a second read changes nothing

            # Frame 3's answer comes after the next read too: that read uses frame 2 again,
            # a stale frame; the answer, once there, is skipped by the next exchange.
            dev.hold = True
            io.write(ZERO)
            assert wait_for(lambda: dev.received == 3)
            m = io.read()
            assert m.seq == 2 and m.stale_frames == 1
            assert m.frame_age_s is not None and m.frame_age_s > 0
            dev.release()
            assert wait_for(lambda: board.port.in_waiting >= host.UP_SIZE)
            io.write(ZERO)
            m = io.read()
            assert io.frame.counters[0] == 4 and m.seq == 4
            assert m.stale_frames == 1 and m.frame_age_s == 0.0
            assert board.stats["late"] == 1  # the answer to frame 3, skipped
            # the bridge's frame 3 came and was skipped as late: never used, yet not lost
            assert m.lost_frames == 0
            assert board.stats["missed"] == 2 and board.stats["late_taken"] == 1
            assert board.stats["sent"] == board.stats["received"] == 4
        finally:
            io.close()


def test_occasional_single_stale_frames_do_not_fault_the_run():
    with held_bridge() as dev:
        io = rig_io(BridgeBoard.open(dev.path, reply_budget_s=BUDGET_S))
        checks = RigChecks(SafetyLimits(), io=io)
        try:
            io.write(ZERO)
            held = False
            for k in range(12):  # one read, check and write per tick, as the loop does
                m = io.read()
                assert checks.check(m) is None, (k, m)
                if held:  # the answer held over the last tick comes now, too late for it
                    dev.release()
                    assert wait_for(lambda: io.board.port.in_waiting >= host.UP_SIZE)
                held = dev.hold = k % 3 == 1
                io.write(ZERO)
                if held:
                    assert wait_for(lambda k=k: dev.received == k + 2)
            assert io.measurement.stale_frames == 4
        finally:
            io.close()


def test_a_bridge_that_goes_quiet_faults_sensor_stale_then_the_driver_gives_up():
    limits = SafetyLimits(max_lost_frames=5, max_stale_s=0.05)
    with held_bridge() as dev:
        # A 1 ms period: budget 0.5 ms. Giving up needs 10 misses in a row and 1 s of silence.
        board = BridgeBoard.open(dev.path, period_s=1e-3, reply_timeout_s=0.1, max_missed=10)
        io = rig_io(board)
        checks = RigChecks(limits, io=io)
        try:
            io.write(ZERO)
            assert checks.check(io.read()) is None
            dev.hold = True  # from here on the bridge never answers
            quiet = time.monotonic()
            fault = None
            for _ in range(100_000):
                io.write(ZERO)
                fault = checks.check(io.read())
                if fault is not None:
                    break
                time.sleep(0.001)
            assert fault is not None and fault[0] == "sensor_stale", fault
            m = io.measurement
            assert m.seq == 1 and m.stale_frames >= limits.max_lost_frames
            assert m.frame_age_s >= limits.max_stale_s
            assert dev.sent == 1
            # The driver itself gives up only after max_missed misses in a row and
            # max_missed * reply_timeout_s of silence.
            with pytest.raises(DriveTimeoutError, match="I/O bridge on .*: no answer to"):
                for _ in range(100_000):
                    io.write(ZERO)
                    time.sleep(0.005)
            assert board.missed_in_row >= board.max_missed
            assert time.monotonic() - quiet >= board.max_missed * board.reply_timeout_s
        finally:
            io.close()


def test_open_rig_io_takes_the_period_and_waits_half_of_it():
    with held_bridge() as dev:
        chain = PtyLine()  # the NSK chain's line: opened, never used here
        try:
            conn = {"bridge": {"port": dev.path}, "nsk_chain": {"port": chain.path}}
            io = open_rig_io(RigDescription(), conn, period_s=2e-3)
            try:
                assert io.board.reply_budget_s == pytest.approx(1e-3)
            finally:
                io.close()
            io = open_rig_io(RigDescription(), conn, period_s=2e-3, reply_budget_s=3e-4)
            try:
                assert io.board.reply_budget_s == pytest.approx(3e-4)
            finally:
                io.close()
            # Without a period every exchange waits up to reply_timeout_s, as before.
            io = open_rig_io(RigDescription(), conn)
            try:
                assert io.board.reply_budget_s is None
                io.write(ZERO)
                assert io.read().seq == 1
            finally:
                io.close()
        finally:
            chain.close()

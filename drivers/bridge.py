"""Host driver of the I/O bridge: one binary frame down (DAC codes) and one up (counters,
ADC codes, status bits, sequence numbers, CRC) per tick over a serial link.

The frame format is the bridge's (docs/wire.md; firmware_sim/bridge.py is the device side,
written separately from this one as firmware and host would be). The port is anything with
pyserial's `write / read / in_waiting / reset_input_buffer / close`; `BridgeBoard.open(url)`
uses `serial.serial_for_url`.

An exchange sends the frame and waits for the answer to it: up to `reply_budget_s` when the
board has one (a real-time tick: by default half the control period, `period_s`), otherwise
up to `reply_timeout_s` (20 ms; also the first exchange, which has no frame to fall back on).
A corrupt up frame is dropped and counted; a late answer to an older frame is skipped; when
no answer comes in time the previous frame is returned again (its seq unchanged, so the gap
shows in the next one) and the miss is counted. An answer that missed its budget but has
arrived by the next tick is taken by `refresh()` (non-blocking; `drivers.rig_io.RigIO.read`
calls it), so the sample a tick uses is still the one the bridge latched on receiving the
previous tick's command. `max_missed` misses in a row raise DriveTimeoutError once the link
has also been silent for `max_missed * reply_timeout_s` (without a budget the misses
themselves take that long; with one, a VM stall of a few tens of ms is not a dead link).

The bridge latches its registers on its own clock and answers a frame at once, so a sample's
time is that of the host frame it answers: `sample_time` (monotonic s) is the send time of
the frame the newest answer acks, which the late-taken answer keeps too. An answer taken
more than a period and the budget after its frame went out may have been latched anywhere
in between (this host or the board stalled, or both, as a VM stall does): its
`sample_time` is NaN, not known. Answers skipped as late are not lost: after a stall of the
bridge it answers every frame it missed at once, and only the gaps in its sequence that no
answer filled count as lost.
"""

import binascii
import math
import os
import select
import struct
import time
from dataclasses import dataclass

import numpy as np
import serial

from drivers.errors import DriveTimeoutError, TransportError
from drivers.transport import BoardFrame, BoardTransport

SYNC = b"\xa5\x5a"
KIND_DOWN = 0x44
KIND_UP = 0x55
N_CHANNELS = 8
DOWN = struct.Struct("<2sBH8h")
UP_HEAD = struct.Struct("<2sBHHH")  # sync, kind, seq, ack, status
UP_TAIL = struct.Struct("<8hHHB")  # adc, lost, corrupt, trips
CRC = struct.Struct("<H")
UP_SIZE = UP_HEAD.size + 3 * N_CHANNELS + UP_TAIL.size + CRC.size
READ_SLICE_S = 0.002
# The share of the control period a tick may wait for the bridge's answer (CHOSEN: the rest
# of the period is the controller's and the loop's; over a pty a round trip takes a fraction
# of a 1 ms period, and a few take longer than the period: docs/bench.md).
BUDGET_SHARE = 0.5


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF."""
    return binascii.crc_hqx(data, 0xFFFF)


def encode_down(seq: int, dac_codes) -> bytes:
    """The host frame carrying 8 DAC codes (int, -2048..2047)."""
    body = DOWN.pack(SYNC, KIND_DOWN, seq & 0xFFFF, *(int(c) for c in dac_codes))
    return body + CRC.pack(crc16(body[2:]))


@dataclass
class UpFrame:
    """One decoded bridge frame."""

    seq: int
    ack: int
    status: int
    counters: np.ndarray
    adc: np.ndarray
    host_lost: int  # the bridge's counts of host frames lost / corrupt (wrapping)
    host_corrupt: int
    watchdog_trips: int


def decode_up(frame: bytes) -> UpFrame | None:
    """Decode an UP_SIZE-byte frame; None when kind or CRC are wrong."""
    _, kind, seq, ack, status = UP_HEAD.unpack_from(frame)
    if kind != KIND_UP or CRC.unpack_from(frame, UP_SIZE - 2)[0] != crc16(frame[2:-2]):
        return None
    o = UP_HEAD.size
    counters = np.array([int.from_bytes(frame[o + 3 * k:o + 3 * k + 3], "little")
                         for k in range(N_CHANNELS)], dtype=np.uint32)
    *adc, lost, corrupt, trips = UP_TAIL.unpack_from(frame, o + 3 * N_CHANNELS)
    return UpFrame(seq, ack, status, counters, np.array(adc, dtype=np.int16), lost, corrupt,
                   trips)


class BridgeBoard(BoardTransport):
    """The I/O bridge as the drivers' BoardTransport.

    period_s: the control period (s); with it the wait for an answer is bounded by
    BUDGET_SHARE of it. reply_budget_s: that bound (s) given directly (wins over period_s).
    Neither: every exchange waits up to reply_timeout_s (set-up, scripts, tests).
    """

    free_running = True  # its watchdog zeroes the DACs when frames stop (firmware_sim.bridge)

    def __init__(self, port, reply_timeout_s: float = 0.02, max_missed: int = 20,
                 name: str = "I/O bridge", period_s: float | None = None,
                 reply_budget_s: float | None = None):
        if reply_budget_s is None and period_s is not None:
            reply_budget_s = BUDGET_SHARE * period_s
        if reply_budget_s is not None and reply_budget_s < 0:
            raise ValueError(f"reply_budget_s must be >= 0, got {reply_budget_s}")
        self.port = port
        self.reply_timeout_s = reply_timeout_s
        self.reply_budget_s = reply_budget_s
        self.period_s = period_s
        self.max_missed = max_missed
        self.name = name
        self._fd = _fileno(port)
        self._seq = 0
        self._answered = True  # the last frame sent has had its answer taken
        self._buf = bytearray()
        self._synced = True
        self.last: UpFrame | None = None
        self._frame: BoardFrame | None = None
        self.rx_time: float | None = None  # monotonic time the newest answer was taken
        self._sent_time = 0.0  # monotonic time the last frame was sent
        # monotonic send time of the frame the newest answer taken acks: when its sample was
        # latched, to within the board's period and the line's latency; NaN when the answer
        # came too late to tell (module docstring)
        self.sample_time: float | None = None
        self._late_at_take = 0  # stats["late"] when the last answer was taken
        self.missed_in_row = 0
        # late: answers to an older frame, skipped; missed: exchanges that returned the
        # previous frame; late_taken: of those, answers taken afterwards by refresh().
        self.stats = {"sent": 0, "received": 0, "corrupt": 0, "late": 0, "missed": 0,
                      "lost": 0, "late_taken": 0}

    @classmethod
    def open(cls, url: str, baudrate: int = 2_000_000, **options) -> "BridgeBoard":
        """Open the link at `url` (a device path, pty or pyserial URL), 8N1."""
        # exclusive: a second host on this line would be a second controller of the drives
        # (pyserial flocks the device; a second open fails until this one is closed).
        port = serial.serial_for_url(url, baudrate=baudrate, timeout=READ_SLICE_S,
                                     exclusive=True)
        port.reset_input_buffer()
        return cls(port, name=f"I/O bridge on {url}", **options)

    def _exchange(self, dac_codes) -> BoardFrame:
        while True:
            # With nothing to fall back on, waiting is the only way to a frame.
            wait = (self.reply_timeout_s if self.reply_budget_s is None or self._frame is None
                    else self.reply_budget_s)
            deadline = time.monotonic() + wait
            self._seq = (self._seq + 1) & 0xFFFF
            try:
                self._sent_time = time.monotonic()
                self._send(encode_down(self._seq, dac_codes))
            except (OSError, serial.SerialException) as exc:
                raise TransportError(f"{self.name}: write failed: {exc}") from exc
            self._answered = False
            self.stats["sent"] += 1
            up = self._await(self._seq, deadline)
            if up is not None:
                return self._take(up)
            self.stats["missed"] += 1
            self.missed_in_row += 1
            if self.missed_in_row >= self.max_missed:
                silent = (math.inf if self.rx_time is None
                          else time.monotonic() - self.rx_time)
                if silent >= self.max_missed * self.reply_timeout_s:
                    raise DriveTimeoutError(
                        f"{self.name}: no answer to {self.missed_in_row} frame(s) in a row "
                        f"(timeout {self.reply_timeout_s} s, silent for {silent:.3g} s)")
            if self._frame is not None:
                return self._frame
            # No frame to fall back on yet (the first exchange): send again.

    @property
    def next_seq(self) -> int:
        """The seq the next frame down will carry (a stand-in told the run's tick 0 by it
        counts the run's ticks in the host's frames)."""
        return (self._seq + 1) & 0xFFFF

    @property
    def late_answers(self) -> int:
        return self.stats["late"]

    def refresh(self) -> BoardFrame | None:
        """The answer to the last frame sent when it missed the exchange's budget and has
        come since; None otherwise (nothing new, or already taken). Never waits."""
        if self._answered or self.closed:
            return None
        self._pull()
        for up in self._frames():
            if up.ack == self._seq:
                self.stats["late_taken"] += 1
                return self._take(up)
            self.stats["late"] += 1
        return None

    def _take(self, up: UpFrame) -> BoardFrame:
        self.missed_in_row = 0
        self._answered = True
        self.rx_time = time.monotonic()
        span = self.rx_time - self._sent_time
        self.sample_time = (self._sent_time if self.period_s is None
                            or span <= self.period_s + self.reply_budget_s else math.nan)
        late = self.stats["late"]
        if self.last is not None:
            gap = (up.seq - self.last.seq - 1) & 0xFFFF
            if gap < 0x8000:
                self.stats["lost"] += max(0, gap - (late - self._late_at_take))
        self._late_at_take = late
        self.last = up
        self._frame = BoardFrame(seq=up.seq, counters=up.counters, adc=up.adc, status=up.status)
        return self._frame

    def _await(self, seq: int, deadline: float) -> UpFrame | None:
        """The answer to host frame `seq`, or None at monotonic time `deadline`."""
        while True:
            self._pull()
            for up in self._frames():
                if up.ack == seq:
                    return up
                self.stats["late"] += 1  # the answer to an older frame
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            if self._fd is not None:
                # Sleep until bytes come or the wait is over: a read with the port's own
                # timeout (2 ms) would overshoot a budget of a fraction of a millisecond.
                select.select([self._fd], [], [], left)
            else:  # no descriptor (an in-process line, a URL handler): its read timeout
                self._buf += self.port.read(1)

    def _send(self, frame: bytes):
        # On a descriptor one write() is the whole job; pyserial's write adds a select for
        # writability after it, a second system call in every tick.
        if self._fd is not None:
            try:
                n = os.write(self._fd, frame)
            except BlockingIOError:  # pyserial opens ports non-blocking; the buffer is full
                n = 0
            if n == len(frame):
                return
            frame = frame[n:]
        self.port.write(frame)

    def _pull(self):
        """Whatever the receive buffer holds, without waiting."""
        if self._fd is not None:
            # One non-blocking read() instead of pyserial's ioctl, select and read.
            while True:
                try:
                    data = os.read(self._fd, 4096)
                except BlockingIOError:
                    return
                self._buf += data
                if len(data) < 4096:
                    return
        n = self.port.in_waiting
        if n:
            self._buf += self.port.read(n)

    def _frames(self):
        """Good frames in the receive buffer; damaged ones dropped and counted."""
        buf = self._buf
        while True:
            i = buf.find(SYNC)
            if i < 0:
                del buf[:-1 if buf[-1:] == SYNC[:1] else len(buf)]
                return
            if i > 0:
                self._synced = False  # bytes outside any frame: framing lost
                del buf[:i]
            if len(buf) < UP_SIZE:
                return
            up = decode_up(bytes(buf[:UP_SIZE]))
            if up is None:
                # In step with the frames, this is one damaged frame: count it, skip it.
                # Out of step, it is a sync pattern inside data: look one byte further.
                if self._synced:
                    self.stats["corrupt"] += 1
                    del buf[:UP_SIZE]
                else:
                    del buf[:1]
                continue
            del buf[:UP_SIZE]
            self._synced = True
            self.stats["received"] += 1
            yield up

    def close(self):
        super().close()
        self.port.close()


def _fileno(port) -> int | None:
    """The port's file descriptor when it is a non-blocking one (pyserial's ports on POSIX
    are), to wait on and read without blocking; None otherwise."""
    try:
        fd = port.fileno()
        return fd if not os.get_blocking(fd) else None
    except (AttributeError, OSError, ValueError):  # io.UnsupportedOperation is an OSError
        return None

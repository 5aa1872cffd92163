"""The stand-in's serial lines: a pty pair for the stand-in process, an in-process byte stream
for lockstep runs, and the faults that can be put on a line.

Both kinds carry the same bytes, so the host's NSK and bridge drivers run unchanged over
either: the pty's far end is opened with pyserial like a real port; the in-process stream
has pyserial's `write / read / in_waiting / reset_input_buffer / close` itself.
"""

import os
import tty
from collections import deque

import numpy as np

from firmware_sim.bridge import BridgeDevice
from firmware_sim.faults import FaultPlan

BITS_PER_BYTE = 10  # 8N1: start, 8 data, stop


class InProcessLine:
    """A line into a device in this process: each write is handed to `device(bytes) ->
    bytes` at once, and the device's answer waits in the receive buffer. A read never
    waits: nothing can arrive without a write, so an empty buffer is a timeout."""

    def __init__(self, device):
        self._device = device
        self._rx = bytearray()

    def write(self, data: bytes) -> int:
        self._rx += self._device(bytes(data))
        return len(data)

    def read(self, size: int = 1) -> bytes:
        out = bytes(self._rx[:size])
        del self._rx[:size]
        return out

    @property
    def in_waiting(self) -> int:
        return len(self._rx)

    def reset_input_buffer(self):
        self._rx.clear()

    def close(self):
        """Nothing to release: the device lives on in its stand-in."""


class ChainFaults:
    """Garbage or silence on the drive chain's line, at the stand-in's plant time."""

    def __init__(self, faults: FaultPlan, clock, seed: int = 0):
        self.faults = faults
        self.clock = clock  # () -> plant time, s
        self._rng = np.random.default_rng(seed)

    def __call__(self, data: bytes) -> bytes:
        t = self.clock()
        if self.faults.active("chain-silence", t):
            return b""
        if self.faults.active("chain-garbage", t) and data:
            return self._rng.integers(0, 256, len(data), dtype=np.uint8).tobytes()
        return data


def chain_line(standin, seed: int = 0) -> InProcessLine:
    """The stand-in's NSK drive chain on an in-process line (lockstep)."""
    faults = ChainFaults(standin.faults, lambda: standin.plant.t, seed)
    return InProcessLine(lambda data: faults(standin.chain.receive(data)))


class LockstepBridge:
    """The I/O bridge wired to a stand-in that it steps by one period per good host frame:
    the frame codec and its fault handling of the stand-in process, with the timing of
    lockstep."""

    def __init__(self, standin):
        self.standin = standin
        # No watchdog here: in lockstep a host frame is what makes time pass at all.
        self.device = BridgeDevice(faults=standin.faults, seed=standin.config.seed)

    def __call__(self, data: bytes) -> bytes:
        out = b""
        s = self.standin
        for codes in self.device.receive(data, s.plant.t):
            sample = s.exchange(codes)
            out += self.device.reply(sample.counters, sample.adc, sample.status, s.plant.t)
        return out


def bridge_line(standin) -> InProcessLine:
    """The stand-in's I/O bridge on an in-process line (lockstep)."""
    return InProcessLine(LockstepBridge(standin))


class PtyLine:
    """A pty pair: the stand-in keeps the master, the host opens `path` (the slave) with
    pyserial as it would a real port. Optionally models the link's byte time (baudrate,
    8N1) and a one-way latency (s) in both directions."""

    def __init__(self, baudrate: int | None = None, latency_s: float = 0.0):
        self.master, self._slave = os.openpty()
        # Raw from the start: no echo, no CR/LF translation by the kernel's line discipline
        # (pyserial sets the same when the host opens the port).
        tty.setraw(self._slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self._slave)
        self.byte_s = BITS_PER_BYTE / baudrate if baudrate else 0.0
        self.latency_s = latency_s
        self._out = deque()  # (due time, bytes) towards the host
        self._in = deque()  # (due time, bytes) from the host
        self._out_free = self._in_free = 0.0
        self.dropped = 0  # bytes the host did not take (its input buffer full)

    def _due(self, n: int, now: float, free: float) -> tuple[float, float]:
        end = max(now, free) + n * self.byte_s
        return end + self.latency_s, end

    def receive(self, now: float) -> bytes:
        """Bytes from the host that have arrived by monotonic time `now`."""
        try:
            data = os.read(self.master, 4096)
        except (BlockingIOError, OSError):
            data = b""
        if data:
            due, self._in_free = self._due(len(data), now, self._in_free)
            self._in.append((due, data))
        out = b""
        while self._in and self._in[0][0] <= now:
            out += self._in.popleft()[1]
        return out

    def send(self, data: bytes, now: float):
        """Queue bytes to the host; they leave when their byte time and latency are over."""
        if data:
            due, self._out_free = self._due(len(data), now, self._out_free)
            self._out.append((due, data))
        self.flush(now)

    def flush(self, now: float):
        while self._out and self._out[0][0] <= now:
            data = self._out.popleft()[1]
            try:
                os.write(self.master, data)
            except (BlockingIOError, OSError):
                self.dropped += len(data)

    def next_due(self) -> float | None:
        """Monotonic time of the next queued transfer, None when nothing is queued."""
        times = [q[0][0] for q in (self._in, self._out) if q]
        return min(times) if times else None

    def close(self):
        os.close(self.master)
        os.close(self._slave)

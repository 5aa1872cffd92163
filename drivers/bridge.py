"""Host driver of the I/O bridge: one binary frame down (DAC codes) and one up (counters,
ADC codes, status bits, sequence numbers, CRC) per tick over a serial link.

The frame format is the bridge's (docs/wire.md; firmware_sim/bridge.py is the device side,
written separately from this one as firmware and host would be). The port is anything with
pyserial's `write / read / in_waiting / reset_input_buffer / close`; `BridgeBoard.open(url)`
uses `serial.serial_for_url`.

An exchange sends the frame and waits up to `reply_timeout_s` for the answer to it. A corrupt
up frame is dropped and counted; a late answer to an older frame is skipped; when no answer
comes in time the previous frame is returned again (its seq unchanged, so the gap shows in
the next one) and the miss is counted; `max_missed` misses in a row raise DriveTimeoutError.
"""

import binascii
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
    """The I/O bridge as the drivers' BoardTransport."""

    def __init__(self, port, reply_timeout_s: float = 0.02, max_missed: int = 20,
                 name: str = "I/O bridge"):
        self.port = port
        self.reply_timeout_s = reply_timeout_s
        self.max_missed = max_missed
        self.name = name
        self._seq = 0
        self._buf = bytearray()
        self._synced = True
        self.last: UpFrame | None = None
        self._frame: BoardFrame | None = None
        self.missed_in_row = 0
        self.stats = {"sent": 0, "received": 0, "corrupt": 0, "late": 0, "missed": 0,
                      "lost": 0}

    @classmethod
    def open(cls, url: str, baudrate: int = 2_000_000, **options) -> "BridgeBoard":
        """Open the link at `url` (a device path, pty or pyserial URL), 8N1."""
        port = serial.serial_for_url(url, baudrate=baudrate, timeout=READ_SLICE_S)
        port.reset_input_buffer()
        return cls(port, name=f"I/O bridge on {url}", **options)

    def _exchange(self, dac_codes) -> BoardFrame:
        while True:
            self._seq = (self._seq + 1) & 0xFFFF
            try:
                self.port.write(encode_down(self._seq, dac_codes))
            except (OSError, serial.SerialException) as exc:
                raise TransportError(f"{self.name}: write failed: {exc}") from exc
            self.stats["sent"] += 1
            up = self._await(self._seq)
            if up is not None:
                break
            self.stats["missed"] += 1
            self.missed_in_row += 1
            if self.missed_in_row >= self.max_missed:
                raise DriveTimeoutError(f"{self.name}: no answer to {self.missed_in_row} "
                                        f"frame(s) in a row (timeout {self.reply_timeout_s} s)")
            if self._frame is not None:
                return self._frame
            # No frame to fall back on yet (the first exchange): send again.
        self.missed_in_row = 0
        if self.last is not None:
            gap = (up.seq - self.last.seq - 1) & 0xFFFF
            if gap < 0x8000:
                self.stats["lost"] += gap
        self.last = up
        self._frame = BoardFrame(seq=up.seq, counters=up.counters, adc=up.adc, status=up.status)
        return self._frame

    def _await(self, seq: int) -> UpFrame | None:
        """The answer to host frame `seq`, or None after reply_timeout_s."""
        deadline = time.monotonic() + self.reply_timeout_s
        while True:
            self._buf += self.port.read(max(1, self.port.in_waiting))
            for up in self._frames():
                if up.ack == seq:
                    return up
                self.stats["late"] += 1  # the answer to an older frame
            if time.monotonic() >= deadline:
                return None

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

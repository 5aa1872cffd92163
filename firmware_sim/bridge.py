"""The I/O bridge: the small microcontroller board that stands where the dSPACE DS2002 (ADC),
DS2101 (DAC) and DS3001 (counter) boards were, and trades one binary frame per tick with the
host over a serial link.

Frames (all integers little-endian; CRC-16/CCITT-FALSE, poly 0x1021, init 0xFFFF, over the
bytes from `kind` to the end of the payload):

    down, host -> bridge, 23 bytes
      0  2  sync A5 5A
      2  1  kind 'D' (0x44)
      3  2  seq       host frame counter, +1 per frame
      5 16  dac[8]    int16 DAC codes (12-bit signed, -2048..2047)
     21  2  crc

    up, bridge -> host, 56 bytes
      0  2  sync A5 5A
      2  1  kind 'U' (0x55)
      3  2  seq       bridge frame counter, +1 per frame sent
      5  2  ack       seq of the host frame this one answers
      7  2  status    bits 0..3 drive alarm outputs L1 L2 R1 R2, 8..9 enable inputs L R
      9 24  counter[8]  uint24 counter registers
     33 16  adc[8]    int16 ADC codes
     49  2  lost      host frames missing from the host's sequence (wrapping count)
     51  2  corrupt   host frames dropped for a bad CRC or kind (wrapping count)
     53  1  trips     watchdog trips (wrapping count)
     54  2  crc

The bridge answers every good host frame at once with the registers latched at the end of its
last tick, and applies the frame's DAC codes from then on. A corrupt frame is dropped and
counted, never applied. Its watchdog sets every DAC to zero by itself when no good host frame
has come for `watchdog_s`, because a dead host cannot command zero torque.
"""

import binascii
import struct

import numpy as np

from firmware_sim.faults import FaultPlan

SYNC = b"\xa5\x5a"
KIND_DOWN = 0x44
KIND_UP = 0x55
N_CHANNELS = 8
DOWN = struct.Struct("<2sBH8h")
UP_HEAD = struct.Struct("<2sBHHH")
UP_TAIL = struct.Struct("<8hHHB")
CRC = struct.Struct("<H")
DOWN_SIZE = DOWN.size + CRC.size  # 23
UP_SIZE = UP_HEAD.size + 3 * N_CHANNELS + UP_TAIL.size + CRC.size  # 56


def crc16(data: bytes) -> int:
    """CRC-16/CCITT-FALSE (check value 0x29B1 for b'123456789')."""
    return binascii.crc_hqx(data, 0xFFFF)


class BridgeDevice:
    """The bridge's firmware: frame decoding, counters of bad frames, the watchdog."""

    def __init__(self, watchdog_s: float = 0.05, faults: FaultPlan | None = None,
                 seed: int = 0):
        if watchdog_s <= 0:
            raise ValueError(f"watchdog_s must be > 0, got {watchdog_s}")
        self.watchdog_s = watchdog_s
        self.faults = faults or FaultPlan()
        self._rng = np.random.default_rng(seed)
        self._buf = bytearray()
        self._synced = True  # in step with the frame boundaries
        self.seq = 0  # last up frame sent
        self.ack = 0  # last good host frame
        self.lost = 0
        self.corrupt = 0
        self.trips = 0
        self.last_rx_t: float | None = None  # plant time of the last good host frame
        self.tripped = False
        self.trip_t: float | None = None  # plant time the outputs last went to zero

    def receive(self, data: bytes, t: float) -> list[np.ndarray]:
        """Decode bytes from the host at plant time t; returns the DAC codes of every good
        frame, oldest first."""
        if self.faults.active("bridge-drop", t, "down"):
            return []
        if self.faults.active("bridge-corrupt", t, "down") and data:
            data = _flip_one(data, self._rng)
        self._buf += data
        good = []
        while True:
            i = self._buf.find(SYNC)
            if i < 0:
                # Keep a last A5: it may be the first half of the next sync.
                del self._buf[:-1 if self._buf[-1:] == SYNC[:1] else len(self._buf)]
                break
            if i > 0:
                self._synced = False  # bytes outside any frame: framing lost
                del self._buf[:i]
            if len(self._buf) < DOWN_SIZE:
                break
            frame = bytes(self._buf[:DOWN_SIZE])
            fields = DOWN.unpack_from(frame)
            if fields[1] != KIND_DOWN or CRC.unpack_from(frame, DOWN.size)[0] != \
                    crc16(frame[2:DOWN.size]):
                # In step with the frames, this is one damaged frame: count it, skip it.
                # Out of step, it is a sync pattern inside data: look one byte further.
                if self._synced:
                    self.corrupt = (self.corrupt + 1) & 0xFFFF
                    del self._buf[:DOWN_SIZE]
                else:
                    del self._buf[:1]
                continue
            del self._buf[:DOWN_SIZE]
            self._synced = True
            seq = fields[2]
            if self.last_rx_t is not None:
                gap = (seq - self.ack - 1) & 0xFFFF
                if gap < 0x8000:
                    self.lost = (self.lost + gap) & 0xFFFF
            self.ack = seq
            self.last_rx_t = t
            self.tripped = False
            good.append(np.array(fields[3:], dtype=np.int64))
        return good

    def watchdog(self, t: float) -> bool:
        """True when the outputs must be zero at plant time t (no good host frame for
        watchdog_s; before the first frame the outputs are zero anyway)."""
        if self.last_rx_t is None:
            return True
        # Plant time is a float sum of periods: without the nanosecond of slack the trip
        # would come one tick late whenever the sum falls short of the watchdog time.
        if t - self.last_rx_t >= self.watchdog_s - 1e-9:
            if not self.tripped:
                self.tripped = True
                self.trip_t = t
                self.trips = (self.trips + 1) & 0xFF
            return True
        return False

    def reply(self, counters, adc, status: int, t: float) -> bytes:
        """The up frame answering the last good host frame (b'' when a fault drops it: it
        still counts in seq, as a frame lost on the line would)."""
        self.seq = (self.seq + 1) & 0xFFFF
        if self.faults.active("bridge-drop", t, "up"):
            return b""
        body = UP_HEAD.pack(SYNC, KIND_UP, self.seq, self.ack, status & 0xFFFF)
        body += b"".join((int(c) & 0xFFFFFF).to_bytes(3, "little") for c in counters)
        body += UP_TAIL.pack(*(int(a) for a in adc), self.lost, self.corrupt, self.trips)
        frame = body + CRC.pack(crc16(body[2:]))
        if self.faults.active("bridge-corrupt", t, "up"):
            frame = _flip_one(frame, self._rng)
        return frame


def _flip_one(data: bytes, rng) -> bytes:
    """The bytes with one bit of one byte after the sync flipped (a line error)."""
    out = bytearray(data)
    k = int(rng.integers(min(2, len(out) - 1), len(out)))
    out[k] ^= 1 << int(rng.integers(0, 8))
    return bytes(out)

"""Transports: how the drivers' register-level exchange reaches the hardware.

The drivers speak one language to the rig: DAC codes down; counter values, ADC codes and
status bits up, one frame per tick (`BoardTransport`); drive set-up on the chain
(`DriveChain`). Only the transport differs: a direct call into a stand-in object the caller
hands in (lockstep), a serial or CAN link to the stand-in process, or the real rig.
`hil.standin.open_lockstep` builds the lockstep ones; `drivers.connect.open_rig_io` opens the
wire ones (drivers.bridge, drivers.nsk, drivers.cia402) from the stand-in's connection line
or a rig's equivalent.
"""

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from drivers.errors import TransportError


@dataclass
class BoardFrame:
    """One frame up from the I/O board (register values at the end of a tick). A transport
    may update one frame object in place on every exchange (LockstepBoard): a consumer
    uses it before the next exchange and keeps what it needs later (the seq) as values."""

    seq: int  # 16-bit sequence number, +1 per frame
    counters: np.ndarray  # raw 24-bit counter values
    adc: np.ndarray  # signed 16-bit ADC codes
    status: int  # status bits (drive alarm outputs, enable inputs)


class BoardTransport(ABC):
    """The I/O board link: one exchange per tick."""

    # True when the board runs on its own clock and stops the drives by itself when frames
    # stop (the bridge's watchdog): the host must then exchange a frame every period, also
    # while it sets the drives up. A lockstep board moves only when exchanged with.
    free_running = False
    # The board's period (s) when it samples on a known clock, else None: the measurement's
    # sample time is then a whole number of these (drivers.rig_io.RigIO).
    period_s: float | None = None
    # Answers to older frames received and skipped so far (their sequence numbers are not
    # lost frames): a board that answers within its exchange has none.
    late_answers = 0

    def exchange(self, dac_codes: np.ndarray) -> BoardFrame:
        """Send the DAC codes for the next period; returns the board's newest frame."""
        if self.closed:
            raise TransportError("board transport is closed")
        return self._exchange(dac_codes)

    @abstractmethod
    def _exchange(self, dac_codes: np.ndarray) -> BoardFrame: ...

    def refresh(self) -> BoardFrame | None:
        """The answer to the last frame sent, when the exchange gave up waiting for it and it
        has come since; never waits. A board that always answers within its exchange
        (lockstep) has none to give."""
        return None

    closed = False

    def close(self):
        self.closed = True


class DriveChain(ABC):
    """The drives' set-up path, addressed by axis (the chain address or node id)."""

    @abstractmethod
    def configure_torque_mode(self, axis: int) -> dict:
        """Put a drive in torque mode with analog command; returns its read-back settings."""

    @abstractmethod
    def servo(self, axis: int, on: bool): ...

    @abstractmethod
    def alarms(self, axis: int) -> list[str]:
        """Latched alarm codes of a drive (empty when healthy)."""

    @abstractmethod
    def clear_alarms(self, axis: int): ...

    def close(self):  # noqa: B027 - optional hook: most chains have nothing to release
        """Release the link (nothing to release by default)."""


class LockstepBoard(BoardTransport):
    """Direct call into a stand-in object that has `exchange_frame(codes) -> (seq, status)`
    and the frame's registers as arrays `frame_counters`, `frame_adc`.

    The stand-in is stepped by exactly one control period per exchange, so a run is
    deterministic for a seed. drivers/ never imports the stand-in: the caller hands it in.
    The frame is one object, updated in place by every exchange: its arrays are the
    stand-in's own (no copy, no allocation per tick; RigIO converts them at once).
    """

    def __init__(self, standin):
        self._standin = standin
        self.period_s = standin.period_s
        self._frame = BoardFrame(seq=0, counters=standin.frame_counters,
                                 adc=standin.frame_adc, status=0)

    def _exchange(self, dac_codes):
        f = self._frame
        f.seq, f.status = self._standin.exchange_frame(dac_codes)
        return f


class LockstepChain(DriveChain):
    """Drive set-up by direct calls into the stand-in's drive models (`drive_on_axis`)."""

    def __init__(self, standin):
        self._standin = standin

    def configure_torque_mode(self, axis):
        d = self._standin.drive_on_axis(axis)
        d.torque_mode = True
        d.analog_mode = True
        return {"torque_mode": d.torque_mode, "analog_mode": d.analog_mode}

    def servo(self, axis, on):
        self._standin.drive_on_axis(axis).servo_on = bool(on)

    def alarms(self, axis):
        return list(self._standin.drive_on_axis(axis).alarms)

    def clear_alarms(self, axis):
        self._standin.drive_on_axis(axis).clear_alarms()

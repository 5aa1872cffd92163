"""The loop's view of the whole rig: joint angles and accelerations in, joint torques out,
in SI units. Counts, codes and volts stay in here and below.

A joint on an NSK drive takes its torque as a DAC code on the I/O board and gives its angle
through a board counter; a joint on a CiA-402 drive (`drive = "cia402"` in the rig
description) takes its torque and gives its angle through its PDOs on CAN.
"""

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from drivers.accel import AccelChannel
from drivers.encoder import EncoderChannel
from drivers.errors import DriveAlarmError, DriverError
from drivers.rig import ARMS, N_DAC, RigDescription
from drivers.transport import BoardFrame, BoardTransport, DriveChain

if TYPE_CHECKING:  # imported by whoever opens CAN; a rig without it needs no python-can
    from drivers.cia402 import Cia402Chain

DAC_HALF_CODES = 1 << 11  # 12-bit signed
DAC_FULL_SCALE_V = 10.0
STATUS_ALARM_BIT0 = 0  # bits 0..3: drive alarm outputs in joint order L1, L2, R1, R2
STATUS_ENABLE_BIT0 = 8  # bits 8, 9: Left / Right enable inputs (1 = enabled)


@dataclass
class Measurement:
    """What one tick reads, SI units; arrays are [arm, joint] or [arm, axis (x, y)]."""

    q: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))  # rad
    accel: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))  # m/s^2, link-2 frame
    drive_alarm: np.ndarray = field(default_factory=lambda: np.zeros((2, 2), dtype=bool))
    enabled: np.ndarray = field(default_factory=lambda: np.zeros(2, dtype=bool))
    seq: int = 0
    lost_frames: int = 0  # frames missing from the sequence so far


def torque_to_dac_code(tau: float, torque_at_10v: float) -> int:
    """12-bit signed DAC code commanding `tau` N m on a driver scaled +10 V = torque_at_10v."""
    code = round(tau / torque_at_10v * DAC_HALF_CODES)
    return min(max(code, -DAC_HALF_CODES), DAC_HALF_CODES - 1)


class RigIO:
    """Both arms through one I/O board, one drive chain and, for joints on CiA-402 drives,
    one CAN network (drivers.cia402.Cia402Chain)."""

    def __init__(self, rig: RigDescription, board: BoardTransport, chain: DriveChain | None,
                 cia402: "Cia402Chain | None" = None):
        self.rig = rig
        self.board = board
        self.chain = chain
        self.cia402 = cia402
        self._joints = [rig.joint(arm, j) for arm in ARMS for j in (1, 2)]
        self._chains = [cia402 if j.drive == "cia402" else chain for j in self._joints]
        for j, c in zip(self._joints, self._chains, strict=True):
            if c is None:
                raise DriverError(f"{j.arm} joint {j.joint} is on a {j.drive} drive but no "
                                  f"{'CiA-402 network' if j.drive == 'cia402' else 'drive chain'}"
                                  f" was given")
        self._encoders = [EncoderChannel(j.counts_per_rev, j.direction, j.zero_offset_rad)
                          for j in self._joints]
        self._accels = {(ARMS.index(a.arm), "xy".index(a.axis)): (a.adc_channel,
                                                                  AccelChannel(a.volts_at_zero(),
                                                                               a.sensitivity()))
                        for a in rig.accels}
        self._limit = np.array([j.torque_limit_nm for j in self._joints]).reshape(2, 2)
        self._codes = np.zeros(N_DAC, dtype=np.int64)
        self.measurement = Measurement()
        self.frame: BoardFrame | None = None
        self._feedback = {}  # node id -> DriveFeedback of the CiA-402 drives
        self.clamped = 0  # ticks where a command exceeded a torque limit

    # -- set-up ---------------------------------------------------------------------------
    def configure(self) -> dict:
        """Torque + analog-command mode on every drive, read back and checked."""
        readback = {}
        for j, chain in zip(self._joints, self._chains, strict=True):
            got = chain.configure_torque_mode(j.axis)
            if not (got.get("torque_mode") and (j.drive == "cia402" or got.get("analog_mode"))):
                raise DriverError(f"axis {j.axis} ({j.arm} joint {j.joint}): read-back "
                                  f"{got} is not torque mode with analog command")
            if j.drive == "cia402":
                chain.set_torque_limit(j.axis, j.torque_limit_nm)
            readback[(j.arm, j.joint)] = got
        return readback

    def enable(self):
        """Servo on for every drive; refused while any drive has an alarm latched."""
        for j, chain in zip(self._joints, self._chains, strict=True):
            alarms = chain.alarms(j.axis)
            if alarms:
                raise DriveAlarmError(f"axis {j.axis} ({j.arm} joint {j.joint}) has alarms "
                                      f"{alarms}; clear them first")
        for j, chain in zip(self._joints, self._chains, strict=True):
            chain.servo(j.axis, True)

    def disable(self):
        """Zero torque, then servo off on every drive."""
        self.write(np.zeros((2, 2)))
        for j, chain in zip(self._joints, self._chains, strict=True):
            chain.servo(j.axis, False)

    def alarms(self) -> dict:
        return {(j.arm, j.joint): chain.alarms(j.axis)
                for j, chain in zip(self._joints, self._chains, strict=True)}

    def clear_alarms(self):
        for j, chain in zip(self._joints, self._chains, strict=True):
            chain.clear_alarms(j.axis)

    def start(self) -> Measurement:
        """First exchange (zero torque), counters cleared at the home pose."""
        self.write(np.zeros((2, 2)))
        self.clear_counters()
        return self.read()

    def clear_counters(self):
        """Take the present counter values as each joint's zero offset."""
        for enc, j in zip(self._encoders, self._joints, strict=True):
            enc.clear(self._raw_position(j))
        self._convert()

    def _raw_position(self, j) -> int:
        if j.drive == "cia402":
            return self._feedback[j.axis].position_counts
        return int(self.frame.counters[j.counter_channel])

    def calibrate_accelerometers(self, ticks: int = 200) -> dict:
        """Bias of every accelerometer from `ticks` frames at rest with zero torque."""
        codes = {key: [] for key in self._accels}
        for _ in range(ticks):
            self.write(np.zeros((2, 2)))
            for key, (ch, _) in self._accels.items():
                codes[key].append(int(self.frame.adc[ch]))
        biases = {key: chan.calibrate(codes[key]) for key, (_, chan) in self._accels.items()}
        self._convert()
        return biases

    # -- every tick -----------------------------------------------------------------------
    def read(self) -> Measurement:
        """The newest measurement (from the frame of the last exchange)."""
        return self.measurement

    def write(self, tau: np.ndarray) -> Measurement:
        """Command joint torques (N m, [arm, joint]) for the next period, clamped to the
        description's limits; the board's answer becomes the next measurement."""
        tau = np.asarray(tau, dtype=np.float64)
        if np.any(np.abs(tau) > self._limit):
            self.clamped += 1
        for k, j in enumerate(self._joints):
            limit = self._limit[k // 2, k % 2]
            t = min(max(tau[k // 2, k % 2], -limit), limit)
            if j.drive == "cia402":
                self.cia402.set_torque(j.axis, t * j.direction)
            else:
                self._codes[j.dac_channel] = torque_to_dac_code(t * j.direction,
                                                                j.torque_at_10v_nm)
        if self.cia402 is not None:
            # SYNC first: in lockstep the board exchange steps the plant, and the drives
            # must have applied their new targets by then.
            self._feedback = self.cia402.sync()
        self._receive(self.board.exchange(self._codes))
        return self.measurement

    def _receive(self, frame: BoardFrame):
        m = self.measurement
        if self.frame is not None:
            gap = (frame.seq - self.frame.seq) % 65536
            m.lost_frames += max(0, gap - 1)
        self.frame = frame
        m.seq = frame.seq
        self._convert()

    def _convert(self):
        m, f = self.measurement, self.frame
        for k, (enc, j) in enumerate(zip(self._encoders, self._joints, strict=True)):
            m.q[k // 2, k % 2] = enc.update(self._raw_position(j))
            if j.drive == "cia402":
                m.drive_alarm[k // 2, k % 2] = self._feedback[j.axis].alarm
            else:
                m.drive_alarm[k // 2, k % 2] = bool(f.status >> (STATUS_ALARM_BIT0 + k) & 1)
        for (arm, axis), (ch, chan) in self._accels.items():
            m.accel[arm, axis] = chan.convert(int(f.adc[ch]))
        for arm in range(2):
            m.enabled[arm] = bool(f.status >> (STATUS_ENABLE_BIT0 + arm) & 1)

    def close(self):
        self.board.close()
        for chain in {id(c): c for c in self._chains}.values():
            chain.close()

"""The loop's view of the whole rig: joint angles and accelerations in, joint torques out,
in SI units. Counts, codes and volts stay in here and below.

A joint on an NSK drive takes its torque as a DAC code on the I/O board and gives its angle
through a board counter; a joint on a CiA-402 drive (`drive = "cia402"` in the rig
description) takes its torque and gives its angle through its PDOs on CAN.
"""

import math
import time
from typing import TYPE_CHECKING

import numpy as np
from numba import njit

from compiled.calls import INT, Kernel, array
from drivers.accel import ACC_FIELDS, AccelChannel, accel_convert
from drivers.encoder import COUNTER_BITS, ENC_FIELDS, ENC_LAST, EncoderChannel, encoder_update
from drivers.errors import DriveAlarmError, DriverError
from drivers.interface import Measurement, RigInterface
from drivers.rig import ARMS, N_DAC, RigDescription
from drivers.transport import BoardFrame, BoardTransport, DriveChain

if TYPE_CHECKING:  # imported by whoever opens CAN; a rig without it needs no python-can
    from drivers.cia402 import Cia402Chain

DAC_HALF_CODES = 1 << 11  # 12-bit signed
DAC_FULL_SCALE_V = 10.0
STATUS_ALARM_BIT0 = 0  # bits 0..3: drive alarm outputs in joint order L1, L2, R1, R2
STATUS_ENABLE_BIT0 = 8  # bits 8, 9: Left / Right enable inputs (1 = enabled)

# Columns of RigIO's joint table (rows in joint order L1, L2, R1, R2) and the wiring columns
# that follow each accelerometer channel's row (drivers.accel) in its accelerometer table.
JNT_LIMIT, JNT_DIRECTION, JNT_TORQUE_AT_10V, JNT_DAC, JNT_COUNTER, JNT_CIA402 = range(6)
ACC_ARM, ACC_AXIS, ACC_ADC = ACC_FIELDS, ACC_FIELDS + 1, ACC_FIELDS + 2


@njit(cache=True, error_model="numpy", inline="always")
def torque_to_dac_code(tau: float, torque_at_10v: float) -> int:
    """12-bit signed DAC code commanding `tau` N m on a driver scaled +10 V = torque_at_10v."""
    code = round(tau / torque_at_10v * DAC_HALF_CODES)
    return min(max(code, -DAC_HALF_CODES), DAC_HALF_CODES - 1)


@njit(cache=True, error_model="numpy")
def command_kernel(tau, joints, codes, drive_tau):
    """Torques (N m, [arm, joint]) clamped to each joint's limit and turned into what its
    drive takes: a DAC code (NSK, into codes at its channel) or a torque (CiA-402, into
    drive_tau at the joint's index), both in the drive's direction. Returns 1 when a command
    was clamped, 0 when not, -1 (nothing written) when a torque is NaN."""
    for k in range(4):
        if np.isnan(tau[k // 2, k % 2]):
            return -1
    clamped = 0
    for k in range(4):
        w = joints[k]
        limit = w[JNT_LIMIT]
        t = tau[k // 2, k % 2]
        if abs(t) > limit:
            clamped = 1
        t = min(max(t, -limit), limit) * w[JNT_DIRECTION]
        if w[JNT_CIA402] != 0.0:
            drive_tau[k] = t
        else:
            codes[int(w[JNT_DAC])] = torque_to_dac_code(t, w[JNT_TORQUE_AT_10V])
    return clamped


@njit(cache=True, error_model="numpy")
def convert_kernel(counters, adc, status, drive_counts, joints, encoders, accels, q, accel,
                   drive_alarm, enabled):
    """One frame into the measurement: each joint's counter (NSK; drive_counts[k] for a
    CiA-402 joint) unwrapped to rad, the drive alarm and enable bits of the status word (a
    CiA-402 joint's alarm is left to the caller), each ADC code to m/s^2."""
    for k in range(4):
        if joints[k, JNT_CIA402] != 0.0:
            raw = drive_counts[k]
        else:
            raw = np.int64(counters[int(joints[k, JNT_COUNTER])])
            drive_alarm[k // 2, k % 2] = (status >> (STATUS_ALARM_BIT0 + k)) & 1
        q[k // 2, k % 2] = encoder_update(encoders[k], raw)
    for c in range(accels.shape[0]):
        row = accels[c]
        code = np.int64(adc[int(row[ACC_ADC])])
        accel[int(row[ACC_ARM]), int(row[ACC_AXIS])] = accel_convert(row, code)
    for arm in range(2):
        enabled[arm] = (status >> (STATUS_ENABLE_BIT0 + arm)) & 1


# The two kernels through their entry points (compiled.calls): tau and the frame's registers
# (the bridge's are new every frame) are only read.
_F2 = array("float64", 2)
_COMMAND = Kernel(command_kernel, tau=array("float64", 2, readonly=True), joints=_F2,
                  codes=array("int64", 1), drive_tau=array("float64", 1))
_CONVERT = Kernel(convert_kernel, counters=array("uint32", 1, readonly=True),
                  adc=array("int16", 1, readonly=True), status=INT,
                  drive_counts=array("int64", 1), joints=_F2, encoders=_F2, accels=_F2, q=_F2,
                  accel=_F2, drive_alarm=array("bool", 2), enabled=array("bool", 1))


class RigIO(RigInterface):
    """Both arms through one I/O board, one drive chain and, for joints on CiA-402 drives,
    one CAN network (drivers.cia402.Cia402Chain); a context manager that closes them."""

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
        # Every channel's constants and state in one table each, converted in one compiled
        # call per tick; the channel objects are views of their rows.
        self._joint_table = np.array([[j.torque_limit_nm, j.direction, j.torque_at_10v_nm,
                                       j.dac_channel, j.counter_channel, j.drive == "cia402"]
                                      for j in self._joints], dtype=np.float64)
        self._encoder_table = np.zeros((len(self._joints), ENC_FIELDS))
        self._encoders = [EncoderChannel(j.counts_per_rev, j.direction, j.zero_offset_rad, row)
                          for j, row in zip(self._joints, self._encoder_table, strict=True)]
        self._accel_table = np.zeros((len(rig.accels), ACC_FIELDS + 3))
        self._accels = {}
        for a, row in zip(rig.accels, self._accel_table, strict=True):
            key = (ARMS.index(a.arm), "xy".index(a.axis))
            row[[ACC_ARM, ACC_AXIS, ACC_ADC]] = (*key, a.adc_channel)
            self._accels[key] = (a.adc_channel, AccelChannel(a.volts_at_zero(),
                                                             a.sensitivity(), row))
        self._codes = np.zeros(N_DAC, dtype=np.int64)
        self._drive_tau = np.zeros(len(self._joints))  # N m commanded to CiA-402 drives
        self._drive_counts = np.zeros(len(self._joints), dtype=np.int64)
        self.measurement = Measurement()
        self.frame: BoardFrame | None = None
        self._seq: int | None = None  # the seq of the frame in use
        self._repeat = False  # the last write got the frame before it again
        self._timed = hasattr(board, "rx_time")  # the board says when its answers came
        if self._timed:
            self.measurement.frame_age_s = 0.0
        self._period = board.period_s  # s, the board's sampling clock (None: unknown)
        self._sample_time = None  # the board's sample_time of the frame in use
        self._late = 0  # the board's late_answers when the frame in use came
        self._feedback = {}  # node id -> DriveFeedback of the CiA-402 drives
        self.clamped = 0  # ticks where a command exceeded a torque limit
        self._kept_homing: dict | None = None  # keep(): what start and calibration take
        self._kept_bias: dict | None = None
        # The kernels bound to the tables and the measurement's arrays, RigIO's own; write's
        # torque and the frame's registers (the same every tick in lockstep, new ones from
        # the bridge) when a new one comes.
        m = self.measurement
        self._measured = (m.q, m.accel, m.drive_alarm, m.enabled)
        self._command = _COMMAND.bind(joints=self._joint_table, codes=self._codes,
                                      drive_tau=self._drive_tau)
        self._commanded = None
        self._convert_kernel = _CONVERT.bind(
            drive_counts=self._drive_counts, joints=self._joint_table,
            encoders=self._encoder_table, accels=self._accel_table, q=m.q, accel=m.accel,
            drive_alarm=m.drive_alarm, enabled=m.enabled)
        self._registers = (None, None)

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
        """Servo on for every drive; refused while any drive has an alarm latched.

        Once frames flow to a free-running board, a zero-torque frame follows every drive
        command: one NSK command takes some 20-30 ms on its 9600 baud line, and eight of them
        in a row would trip the bridge's 50 ms watchdog and the CiA-402 drives' SYNC timeout."""
        keep_alive = self.frame is not None and getattr(self.board, "free_running", False)
        zero = np.zeros((2, 2))
        for j, chain in zip(self._joints, self._chains, strict=True):
            alarms = chain.alarms(j.axis)
            if alarms:
                raise DriveAlarmError(f"axis {j.axis} ({j.arm} joint {j.joint}) has alarms "
                                      f"{alarms}; clear them first")
            if keep_alive:
                self.write(zero)
        for j, chain in zip(self._joints, self._chains, strict=True):
            chain.servo(j.axis, True)
            if keep_alive:
                self.write(zero)

    def disable(self):
        """Zero torque, then servo off on every drive (NSK: `MO`; CiA-402: quick stop, a
        drive already in fault left as it is), each on its own: a failure (the board's link
        or one drive's) does not keep the others on. Raises DriverError naming every
        failure once all were tried."""
        failed = []
        try:
            self.write(np.zeros((2, 2)))
        except Exception as exc:  # the drives can still be switched off
            failed.append(f"zero torque: {type(exc).__name__}: {exc}")
        for j, chain in zip(self._joints, self._chains, strict=True):
            try:
                chain.servo(j.axis, False)
            except Exception as exc:  # the next drive is still switched off
                failed.append(f"servo off {j.arm} joint {j.joint} (axis {j.axis}): "
                              f"{type(exc).__name__}: {exc}")
        if failed:
            raise DriverError("disable incomplete: " + "; ".join(failed))

    def alarms(self) -> dict:
        return {(j.arm, j.joint): chain.alarms(j.axis)
                for j, chain in zip(self._joints, self._chains, strict=True)}

    def clear_alarms(self):
        for j, chain in zip(self._joints, self._chains, strict=True):
            chain.clear_alarms(j.axis)

    def keep(self, homing: dict | None = None, accel_bias: dict | None = None):
        """Before `start`: read the counters against `homing` (a `homing()` record of this
        rig, taken when it stood at its home pose) instead of clearing them where it stands,
        and take `accel_bias` (m/s^2 by "arm.axis", a `calibrate_accelerometers` result)
        instead of measuring. A persistent rig is homed once and every run after reads
        the angles it really has (docs/service.md "The rig")."""
        if homing is not None:
            counters = homing.get("counters") if isinstance(homing, dict) else None
            if not isinstance(counters, list) or len(counters) != len(self._joints):
                raise DriverError(f"a homing record has one counter reading per joint "
                                  f"({len(self._joints)}), got {homing!r}")
        self._kept_homing, self._kept_bias = homing, accel_bias

    def start(self) -> Measurement:
        """First exchange (zero torque); the counters cleared at the home pose, or read
        against the kept homing (`keep`)."""
        self.write(np.zeros((2, 2)))
        kept = self._kept_homing
        if kept is None:
            self.clear_counters()
        else:
            for enc, raw in zip(self._encoders, kept["counters"], strict=True):
                enc.clear(int(raw))
            self._convert()
        return self.read()

    def homing(self) -> dict:
        """The counters' readings where they were cleared (`start`), joint order L1, L2, R1,
        R2: the record `keep` takes back, kept as it is by whoever keeps it."""
        return {"counters": [(int(e.row[ENC_LAST]) - e.counts) % (1 << COUNTER_BITS)
                             for e in self._encoders]}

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
        """Bias of every accelerometer (m/s^2, by (arm, axis)) from `ticks` frames at rest
        with zero torque, or the kept ones (`keep`)."""
        kept = self._kept_bias
        if kept is not None:
            for (arm, axis), (_, chan) in self._accels.items():
                chan.bias = float(kept[f"{ARMS[arm]}.{'xy'[axis]}"])
            self._convert()
            return {key: chan.bias for key, (_, chan) in self._accels.items()}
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
        """The newest measurement: from the frame of the last exchange or, when that
        exchange gave up on its answer within its budget, from the answer if it has come
        since (taken without waiting); otherwise the frame is used again and counted in
        `stale_frames`."""
        if self._repeat:
            self._repeat = False
            frame = self.board.refresh()  # an answer that missed the exchange's budget
            if frame is not None:
                self._receive(frame)
            else:
                m = self.measurement
                m.stale_frames += 1
                m.sample_dt_s = 0.0
                if self._timed and self.board.rx_time is not None:
                    m.frame_age_s = time.monotonic() - self.board.rx_time
        return self.measurement

    def write(self, tau: np.ndarray) -> Measurement:
        """Command joint torques (N m, [arm, joint]) for the next period, clamped to the
        description's limits; the board's answer becomes the next measurement."""
        if tau is not self._commanded:  # a torque array not seen before: check it
            given = tau
            tau = np.ascontiguousarray(tau, dtype=np.float64)
            if tau.shape != (2, 2):
                raise ValueError(f"tau must be [arm, joint] of shape (2, 2), got {tau.shape}")
            _COMMAND.bind(tau=tau)
            # the caller's own array is recognised from now on; a converted copy is new
            self._commanded = given if given is tau else None
        clamped = self._command(tau, self._joint_table, self._codes, self._drive_tau)
        if clamped < 0:
            raise ValueError(f"torque command is not a number: {tau.tolist()}")
        self.clamped += clamped
        if self.cia402 is not None:
            for k, j in enumerate(self._joints):
                if j.drive == "cia402":
                    self.cia402.set_torque(j.axis, float(self._drive_tau[k]))
            # SYNC first: in lockstep the board exchange steps the plant, and the drives
            # must have applied their new targets by then.
            self._feedback = self.cia402.sync()
        frame = self.board.exchange(self._codes)
        self._repeat = self._seq is not None and frame.seq == self._seq
        self._receive(frame)
        return self.measurement

    def _receive(self, frame: BoardFrame):
        m = self.measurement
        late = self.board.late_answers
        if self._seq is None:
            m.sample_dt_s = self._period
            self._late = late
        else:  # kept as a number: the transport may reuse the frame
            gap = (frame.seq - self._seq) % 65536
            if gap:
                # answers the board skipped as late filled part of the gap: not lost (those
                # skipped while the frame was repeated count here too)
                m.lost_frames += max(0, gap - 1 - (late - self._late))
                self._late = late
                if self._timed:
                    m.frame_age_s = 0.0
            m.sample_dt_s = self._sample_dt() if gap else 0.0
        self._sample_time = getattr(self.board, "sample_time", None)
        self.frame = frame
        m.seq = self._seq = frame.seq
        self._convert()

    def _sample_dt(self) -> float | None:
        """The time of a new frame's sample after the last one's (s): the whole number of
        board periods (at least one) nearest the time between the frames they answer; one
        period when the board does not time its frames; NaN when the board does not know
        either sample's time; None without a period."""
        period = self._period
        if period is None:
            return None
        t, last = getattr(self.board, "sample_time", None), self._sample_time
        if t is None or last is None:
            return period
        if math.isnan(t) or math.isnan(last):
            return math.nan
        return period * max(1, round((t - last) / period))

    def _convert(self):
        m, f = self.measurement, self.frame
        if self.cia402 is not None:
            for k, j in enumerate(self._joints):
                if j.drive == "cia402":
                    self._drive_counts[k] = self._feedback[j.axis].position_counts
        counters, adc = f.counters, f.adc
        s_counters, s_adc = self._registers
        if counters is not s_counters or adc is not s_adc:  # another frame's registers
            _CONVERT.bind(counters=counters, adc=adc)
            self._registers = (counters, adc)
        q, accel, alarm, enabled = self._measured
        self._convert_kernel(counters, adc, f.status, self._drive_counts, self._joint_table,
                             self._encoder_table, self._accel_table, q, accel, alarm, enabled)
        if self.cia402 is not None:
            for k, j in enumerate(self._joints):
                if j.drive == "cia402":
                    m.drive_alarm[k // 2, k % 2] = self._feedback[j.axis].alarm

    def close(self):
        self.board.close()
        for chain in {id(c): c for c in self._chains}.values():
            chain.close()

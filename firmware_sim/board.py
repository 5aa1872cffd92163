"""The stand-in of the rig's hardware behind the host's drivers: plant, sensors, drives and
the I/O board that exchanges one frame of register values per control tick.

`StandIn.exchange(dac_codes)` is the whole register-level interface of the I/O board: the
host's DAC codes go in and are held for one period while the plant runs; the counters, ADC
codes and status bits at the end of the period come back. The drive chain (`chain`, the NSK
drives' line; `drive_on_axis(axis)` their models) is the drivers' set-up interface, and a
joint wired to a CiA-402 drive takes its torque from that drive on the CAN bus instead of
from a DAC. Both are what the host's drivers reach through a transport: a direct call
(lockstep), an in-process byte stream, or a wire (firmware_sim.server).
"""

import math
import weakref
from dataclasses import dataclass, field

import numpy as np
from numba import njit, typeof

from firmware_sim.drive import (
    ALARM_INJECTED,
    DRV_ALARMED,
    DRV_FIELDS,
    RAISED_BITS,
    DriveModel,
    drive_supervise,
    drive_torque,
)
from firmware_sim.dynamics import P_L1
from firmware_sim.faults import Fault, FaultPlan
from firmware_sim.nsk_chain import NskChain
from firmware_sim.plant import DualArmPlant, PlantConfig, advance_kernel
from firmware_sim.sensors import (
    ACCEL_TYPES,
    GRAVITY,
    AntiAliasFilter,
    accelerometer_output,
    adc_code,
    counter_value,
    dac_volts,
    link2_acceleration,
    sos_sample,
)

N_DAC = 8
N_COUNTERS = 8
N_ADC = 8

# Status word bits: 0..3 drive alarm outputs (L1, L2, R1, R2 in joint order),
# 8 and 9 the Left / Right enable inputs (1 = enabled, e-stop released).
STATUS_ALARM_BIT0 = 0
STATUS_ENABLE_BIT0 = 8

# Columns of the stand-in's accelerometer table (one row per channel): where the sensor sits,
# what it is (Table D-2 constants, its offset and noise) and the ADC channel it is wired to.
(ACC_ARM, ACC_RADIUS, ACC_ALONG_Y, ACC_ZERO_V, ACC_SENS, ACC_BIAS_G, ACC_V_MIN, ACC_V_MAX,
 ACC_NOISE_G, ACC_ADC) = range(10)
# Columns of its table of the joints on NSK drives (one row each, in joint order; row r is
# also the drive's row in the drives' table): the joint, its board counter (counts per rev,
# direction, power-up value), its DAC channel and its status bit (the joint's index).
(NSK_ARM, NSK_JOINT, NSK_COUNTER, NSK_COUNTS_PER_REV, NSK_DIRECTION, NSK_ORIGIN, NSK_DAC,
 NSK_STATUS_BIT) = range(8)
NSK_FIELDS = NSK_STATUS_BIT + 1
ACC_FIELDS = ACC_ADC + 1
NOISE_BLOCK_STEPS = 4096  # integration steps of accelerometer noise drawn per numpy call
MAX_NSK_JOINTS = 4  # both arms' joints

# Everything the board's compiled tick reads and writes besides the plant, the anti-aliasing
# filter and the noise stream, as the fields of one numpy record: like DualArmPlant.record,
# one argument costs a fraction of a dozen arrays. The shapes are the board's (its channels,
# at most four joints on NSK drives), so one compiled tick serves every wiring: n_nsk rows
# of nsk and drives and n_accel rows of accel and volts are wired. StandIn's arrays (_dac,
# _drive_table, _counters, ...) are views of these fields.
BOARD_FIELDS = (("dac", np.int64, (N_DAC,)),  # DAC codes held on the outputs
                ("tau_cmd", np.float64, (2, 2)),  # the joints' torques from their drives
                ("nsk", np.int64, (MAX_NSK_JOINTS, NSK_FIELDS)),  # NSK_* columns
                ("drives", np.float64, (MAX_NSK_JOINTS, DRV_FIELDS)),  # their drives, DRV_*
                ("n_nsk", np.int64, ()),
                ("accel", np.float64, (N_ADC, ACC_FIELDS)),  # ACC_* columns
                ("volts", np.float64, (N_ADC,)),  # each accelerometer's filtered output
                ("n_accel", np.int64, ()),
                ("vibration", np.float64, (2,)),  # structural vibration: m/s^2, Hz
                ("antialias", np.bool_, ()),  # the anti-aliasing filter in the chain
                ("counters", np.uint32, (N_COUNTERS,)), ("adc", np.int16, (N_ADC,)),
                # the frame's registers: the latched ones, then any injected sensor faults
                ("frame_counters", np.uint32, (N_COUNTERS,)), ("frame_adc", np.int16, (N_ADC,)))
BOARD_DTYPE = np.dtype(list(BOARD_FIELDS), align=True)


@dataclass(frozen=True)
class JointWiring:
    """How one joint (arm 0/1, joint 0/1) is wired to the board."""

    arm: int
    joint: int
    dac_channel: int
    counter_channel: int
    counts_per_rev: int
    axis: int = 0  # address on the drive chain (NSK) or CANopen node id (CiA-402)
    direction: int = 1  # +1: counts and motor torque positive with q
    origin_counts: int = 0  # counter value at q = 0 (power-up value, arbitrary on a rig)
    drive: str = "nsk"  # "nsk": DAC into an NSK driver; "cia402": a CAN drive at node `axis`

    @property
    def name(self) -> str:
        """left1 .. right2, the joint's name in fault specifications."""
        return ("left", "right")[self.arm] + str(self.joint + 1)


@dataclass(frozen=True)
class AccelWiring:
    """One accelerometer: on link 2 of `arm` at `radius` m from the elbow, measuring along
    link 2's x (along the link) or y axis."""

    arm: int
    axis: str  # "x" or "y"
    adc_channel: int
    sensor_type: str  # key of ACCEL_TYPES
    radius: float = 0.15  # m, CHOSEN: near the end-effector (l2 = 0.1603 m)
    bias_g: float = 0.0  # sensor offset, g


def thesis_joint_wiring() -> tuple[JointWiring, ...]:
    cpr = (614400, 409600)  # Table D-1
    # Power-up counter values are arbitrary on a rig: CHOSEN distinct non-zero origins.
    return tuple(JointWiring(arm=a, joint=j, dac_channel=2 * a + j, counter_channel=2 * a + j,
                             counts_per_rev=cpr[j], axis=2 * a + j,
                             origin_counts=(0x00F000 + 7919 * (2 * a + j)))
                 for a in range(2) for j in range(2))


def thesis_accel_wiring() -> tuple[AccelWiring, ...]:
    # 3.4: one accelerometer per Cartesian axis near each end-effector, NOVA and ACCESS.
    return (AccelWiring(0, "x", 0, "NOVA", bias_g=0.012), AccelWiring(0, "y", 1, "ACCESS",
                                                                        bias_g=-0.008),
            AccelWiring(1, "x", 2, "NOVA", bias_g=-0.005), AccelWiring(1, "y", 3, "ACCESS",
                                                                         bias_g=0.010))


@dataclass(frozen=True)
class StandInConfig:
    """Everything the stand-in is: plant, wiring, filter components, noise seed."""

    plant: PlantConfig = field(default_factory=PlantConfig)
    joints: tuple[JointWiring, ...] = field(default_factory=thesis_joint_wiring)
    accels: tuple[AccelWiring, ...] = field(default_factory=thesis_accel_wiring)
    antialias_r_ohm: float = 1000.0  # 3.4.4: 118 Hz for 1 kHz sampling
    antialias_c_farad: float = 0.1e-6
    antialias: bool = True
    seed: int = 0
    noise: bool = True
    # Structural vibration seen by the accelerometers (m/s^2 amplitude, Hz); links' first
    # natural frequencies are 270 and 876 Hz (Table D-3). Off unless asked for.
    vibration_amplitude: float = 0.0
    vibration_hz: float = 270.0
    faults: tuple[Fault, ...] = ()  # firmware_sim.faults; times in plant time from the clock's
    # origin: "standin" its power-up, "run" the run's tick 0 (StandIn.start_run_clock)
    fault_clock: str = "standin"
    can_channel: str = "standin"  # python-can virtual channel of the CiA-402 drives


@dataclass
class BoardSample:
    """One frame up from the board: register values at the end of a tick."""

    seq: int
    counters: np.ndarray  # uint32, N_COUNTERS
    adc: np.ndarray  # int16 codes, N_ADC
    status: int

@njit(cache=True, error_model="numpy", inline="always")
def _latch(q, volts, accel, nsk, counters, adc):
    """The registers at the end of a tick: each counter from its joint's angle, each ADC
    code from its accelerometer's filtered voltage (channels not wired read 0)."""
    for r in range(nsk.shape[0]):
        w = nsk[r]
        counters[w[NSK_COUNTER]] = counter_value(q[w[NSK_ARM], w[NSK_JOINT]],
                                                 w[NSK_COUNTS_PER_REV], w[NSK_DIRECTION],
                                                 w[NSK_ORIGIN])
    for c in range(accel.shape[0]):
        adc[int(accel[c, ACC_ADC])] = adc_code(volts[c])


@njit(cache=True, error_model="numpy")
def latch_registers(q, volts, accel, nsk, counters, adc):
    """`_latch` on its own (at power-up, before the first tick)."""
    _latch(q, volts, accel, nsk, counters, adc)


# The DAC's volts for a code, compiled from the sensors' own function (inlined where used).
_dac_volts = njit(error_model="numpy", inline="always")(dac_volts)


@njit(cache=True, error_model="numpy", inline="always")
def nsk_torques(dac, drives, nsk, enabled, tau):
    """Each NSK drive's torque (N m, joint frame) from the DAC voltage on its analog input,
    into tau (2 x 2); nothing on an arm whose enable input is open (bit `arm` of `enabled`
    clear), and its drives see no command at all then (they keep their last demand)."""
    for r in range(nsk.shape[0]):
        arm = nsk[r, NSK_ARM]
        motor = 0.0
        if enabled >> arm & 1:
            motor = drive_torque(drives, r, _dac_volts(dac[nsk[r, NSK_DAC]]))
        tau[arm, nsk[r, NSK_JOINT]] = nsk[r, NSK_DIRECTION] * motor


@njit(cache=True, error_model="numpy", inline="always")
def nsk_supervise(q, qd, drives, nsk, dt):
    """Show each NSK drive its joint's state (motor frame) after a step of dt s; returns the
    alarms raised, drive r's RAISED bits shifted by RAISED_BITS * r."""
    raised = 0
    for r in range(nsk.shape[0]):
        arm, joint, direction = nsk[r, NSK_ARM], nsk[r, NSK_JOINT], nsk[r, NSK_DIRECTION]
        raised |= drive_supervise(drives, r, direction * qd[arm, joint],
                                  direction * q[arm, joint], dt) << (RAISED_BITS * r)
    return raised


@njit(cache=True, error_model="numpy", inline="always")
def nsk_alarm_outputs(drives, nsk):
    """The status word's alarm bits of the NSK drives."""
    bits = 0
    for r in range(nsk.shape[0]):
        if drives[r, DRV_ALARMED] != 0.0:
            bits |= 1 << (STATUS_ALARM_BIT0 + nsk[r, NSK_STATUS_BIT])
    return bits


@njit(cache=True, error_model="numpy", inline="always")
def _accelerometers(P, hist, n_sub, accel, volts, noise, noise_row, vibration, t_end, duration,
                    sos, zi, antialias):
    """Every accelerometer channel through the tick at the plant rate: link 2's
    acceleration at the sensor, its volts (offset, noise, vibration, clipping) and the
    anti-aliasing filter; volts (out): each channel's filtered voltage at the end."""
    amplitude, hz = vibration[0], vibration[1]
    for c in range(accel.shape[0]):
        row = accel[c]
        a = int(row[ACC_ARM])
        along_y = row[ACC_ALONG_Y] != 0.0
        v = volts[c]
        state = zi[c]
        for k in range(n_sub):
            acc = link2_acceleration(P[a, P_L1], row[ACC_RADIUS], along_y, hist[0, k, a, 1],
                                     hist[1, k, a, 0], hist[1, k, a, 1], hist[2, k, a, 0],
                                     hist[2, k, a, 1])
            extra = noise[noise_row + k, c] * row[ACC_NOISE_G]
            if amplitude != 0.0:
                t = t_end - duration + (k + 1) * (duration / n_sub)
                extra += amplitude / GRAVITY * math.sin(2.0 * math.pi * hz * t)
            v = accelerometer_output(acc, row[ACC_ZERO_V], row[ACC_SENS], row[ACC_BIAS_G],
                                     extra, row[ACC_V_MIN], row[ACC_V_MAX])
            if antialias:
                v = sos_sample(sos, state, v)
        volts[c] = v


@njit(cache=True, error_model="numpy")
def tick_kernel(plant, board, enabled, h, n_sub, hist, noise, noise_row, t_end, duration,
                sos, zi):
    """One period of the rig behind the I/O board, in one compiled call: the NSK drives'
    torques from the DAC codes held (nsk_torques), the plant with the torques held
    (advance_kernel), the accelerometer chain at the plant rate (sensor, anti-aliasing
    filter), the registers latched at the end (counters, ADC codes), and the drives'
    supervision of the new state (nsk_supervise).

    plant: DualArmPlant.record; board: StandIn's record (BOARD_FIELDS), its tau_cmd holding
    the torques of joints on CiA-402 drives (from Python); enabled: the arms' enable inputs
    as bits (1 Left, 2 Right); noise[noise_row:noise_row + n_sub]: this tick's standard
    normals per step and channel (zeros without noise); t_end: plant time at the end of the
    tick, duration: its length (s); sos, zi: the anti-aliasing filter's sections and
    per-channel state. The filter runs on every integration step, so vibration above half
    the control rate is attenuated before the ADC samples it, as on the rig.

    Returns (alarms raised, as nsk_supervise; the NSK drives' alarm bits of the status word).
    """
    b = board[0]
    nsk, drives = b.nsk[:b.n_nsk], b.drives[:b.n_nsk]
    accel, volts = b.accel[:b.n_accel], b.volts[:b.n_accel]
    nsk_torques(b.dac, drives, nsk, enabled, b.tau_cmd)
    advance_kernel(plant, b.tau_cmd, h, n_sub, hist)
    q = plant[0].q
    _accelerometers(plant[0].P, hist, n_sub, accel, volts, noise, noise_row, b.vibration, t_end,
                    duration, sos, zi, b.antialias)
    _latch(q, volts, accel, nsk, b.counters, b.adc)
    b.frame_counters[:] = b.counters
    b.frame_adc[:] = b.adc
    raised = nsk_supervise(q, plant[0].qd, drives, nsk, duration)
    return raised, nsk_alarm_outputs(drives, nsk)


class StandIn:
    """The rig in software, stepped by `exchange` once per control period (lockstep)."""

    def __init__(self, config: StandInConfig | None = None, period_s: float = 1e-3):
        self.config = config or StandInConfig()
        self.period_s = period_s
        self.plant = DualArmPlant(self.config.plant)
        cfg = self.config
        self._rng = np.random.default_rng(cfg.seed)
        self.faults = FaultPlan.on_clock(cfg.faults, cfg.fault_clock)
        on_nsk = [w for w in cfg.joints if w.drive == "nsk"]
        if len(on_nsk) > MAX_NSK_JOINTS or len(cfg.accels) > N_ADC:
            raise ValueError(f"the board takes at most {MAX_NSK_JOINTS} joints on NSK drives "
                             f"and {N_ADC} accelerometers")
        self._board = np.zeros(1, dtype=BOARD_DTYPE)
        board = {name: self._board[name][0] for name, _, shape in BOARD_FIELDS if shape}
        self._board["n_nsk"], self._board["n_accel"] = len(on_nsk), len(cfg.accels)
        self._board["vibration"] = (cfg.vibration_amplitude, cfg.vibration_hz)
        self._board["antialias"] = cfg.antialias
        # Joints on NSK drives have a board counter and a DAC channel; CiA-402 drives report
        # their own angle and take their torque over the CAN bus.
        self._nsk = board["nsk"][:len(on_nsk)]
        self._nsk[:] = np.array([[w.arm, w.joint, w.counter_channel, w.counts_per_rev,
                                  w.direction, w.origin_counts, w.dac_channel,
                                  cfg.joints.index(w)] for w in on_nsk],
                                dtype=np.int64).reshape(-1, NSK_FIELDS)
        self._drive_table = board["drives"][:len(on_nsk)]
        self.drives = {}
        for w in cfg.joints:
            self.drives[(w.arm, w.joint)] = self._new_drive(w, on_nsk)
        self._nsk_drives = [self.drives[(w.arm, w.joint)] for w in on_nsk]
        nsk = {w.axis: self.drives[(w.arm, w.joint)] for w in on_nsk}
        self.chain = NskChain(nsk) if nsk else None
        # Per joint on a CiA-402 drive: (arm, joint, direction, drive), in joint order.
        self._cia402 = [(w.arm, w.joint, w.direction, self.drives[(w.arm, w.joint)])
                        for w in cfg.joints if w.drive == "cia402"]
        self.can_network = None
        if self._cia402:
            import can  # only a rig with CAN drives pays python-can's import (seconds)
            import canopen

            bus = can.Bus(interface="virtual", channel=cfg.can_channel)
            self.can_network = canopen.Network(bus)
            self.can_network.NOTIFIER_CYCLE = 0.05  # so close() takes 50 ms, not canopen's 1 s
            self.can_network.connect()
            # The drives leave the bus when the stand-in is closed or dropped.
            self._off_bus = weakref.finalize(self, self.can_network.disconnect)
            for _, _, _, d in self._cia402:
                d.attach(self.can_network)
        # Every drive's resolver reads the power-up pose.
        self._latch_raised(nsk_supervise(self.plant.q, self.plant.qd, self._drive_table,
                                         self._nsk, 0.0))
        self._supervise_cia402(self.plant.q, self.plant.qd, 0.0)
        self.enable_input = [True, True]
        self._log = None  # log_outputs' writer
        self._dac, self._tau_cmd = board["dac"], board["tau_cmd"]
        self._filter = AntiAliasFilter(cfg.antialias_r_ohm, cfg.antialias_c_farad,
                                       cfg.plant.rate_hz, len(cfg.accels))
        self._seq = 0
        specs = [ACCEL_TYPES[a.sensor_type] for a in cfg.accels]
        self._accel = board["accel"][:len(cfg.accels)]
        self._accel[:] = np.array([[a.arm, a.radius, a.axis == "y", s.zero_v,
                                    s.sensitivity_v_per_g, a.bias_g, s.v_min, s.v_max,
                                    s.noise_g, a.adc_channel]
                                   for a, s in zip(cfg.accels, specs, strict=True)],
                                  dtype=np.float64).reshape(-1, ACC_FIELDS)
        self._volts = board["volts"][:len(cfg.accels)]
        self._counters, self._adc = board["counters"], board["adc"]
        self.frame_counters, self.frame_adc = board["frame_counters"], board["frame_adc"]
        self._dac_source = None  # the caller's DAC array last checked by set_dac
        self._noise = np.zeros((0, len(cfg.accels)))
        self._noise_at = 0
        self._span = (None,)  # (duration, its integration steps, their length, their sum)
        for i, a in enumerate(cfg.accels):
            spec = ACCEL_TYPES[a.sensor_type]
            v0 = spec.zero_v + spec.sensitivity_v_per_g * a.bias_g
            self._volts[i] = v0
            self._filter.settle(i, v0)
        latch_registers(self.plant.q, self._volts, self._accel, self._nsk, self._counters,
                        self._adc)
        self._alarm_bits = self._alarm_outputs()
        self.frame_counters[:] = self._counters
        self.frame_adc[:] = self._adc
        self._frame()
        # tick_kernel through the entry point of its one compilation: every argument is the
        # stand-in's own, of a kind fixed here, so numba's per-call dispatch (typing twelve
        # arguments every tick) is not needed (docs/bench.md, "Compiled calls").
        n = self.plant.substeps(period_s)
        self._tick_kernel = tick_kernel.compile(tuple(typeof(a) for a in (
            self.plant.record, self._board, 0, 0.0, n, self.plant.history(n), self._noise, 0,
            0.0, 0.0, self._filter.sos, self._filter.state)))

    @property
    def cia402_drives(self) -> list:
        """The joints' CiA-402 drives (firmware_sim.cia402.Cia402Drive), in joint order."""
        return [d for _, _, _, d in self._cia402]

    def _new_drive(self, w: JointWiring, on_nsk: list[JointWiring]):
        """The drive of joint w: an NSK drive on its row of the drives' table, or a CiA-402
        drive."""
        arm = self.plant.params[w.arm]
        tau_max, qd_max = arm.tau_max[w.joint], arm.qd_max[w.joint]
        if w.drive == "cia402":
            from firmware_sim.cia402 import Cia402Drive  # canopen: only when needed

            return Cia402Drive(w.axis, tau_max, qd_max, w.counts_per_rev, w.direction,
                               w.origin_counts, self.faults, w.name)
        return DriveModel(tau_max=tau_max, qd_max=qd_max, counts_per_rev=w.counts_per_rev,
                          table=self._drive_table, row=on_nsk.index(w))

    # -- what reaches the drives, as events ------------------------------------------------
    def log_outputs(self, write):
        """Report what reaches the drives to `write(event dict)`: each NSK drive's servo
        switching on or off (`servo`, also when an alarm drops it), and the DAC outputs going
        to all zero after a tick that held a command (`dac_zero`). Each event has the plant
        time `t`, the stand-in's frame counter `frame_seq` (a lockstep host reads it as
        `rig.seq`), the DAC codes, the plant's applied torque over the last tick `tau` (N m)
        and its joint speeds `qd` (rad/s), [arm, joint]."""
        self._log = write
        self._dac_live = bool(np.any(self._dac))
        for w in self.config.joints:
            if w.drive == "nsk":
                self.drives[(w.arm, w.joint)].on_servo = (
                    lambda d, on, w=w: write(self._output_event(
                        "servo", joint=w.name, axis=w.axis, on=on)))

    def _output_event(self, kind: str, **fields) -> dict:
        p = self.plant
        return {"event": kind, "t": p.t, "frame_seq": self._seq, **fields,
                "dac": self._dac.tolist(), "tau": p.tau.tolist(), "qd": p.qd.tolist()}

    def _watch_dac(self):
        live = bool(np.any(self._dac))
        if self._dac_live and not live:
            self._log(self._output_event("dac_zero"))
        self._dac_live = live

    # -- the drive chain ------------------------------------------------------------------
    def drive(self, arm: int, joint: int) -> DriveModel:
        return self.drives[(arm, joint)]

    def drive_on_axis(self, axis: int) -> DriveModel:
        """The NSK drive at chain address `axis`."""
        for w in self.config.joints:
            if w.axis == axis and w.drive == "nsk":
                return self.drives[(w.arm, w.joint)]
        raise KeyError(f"no drive at axis {axis}")

    def start_run_clock(self):
        """The run's tick 0 reads the registers latched now (lockstep: the host steps the
        plant one period per tick): the faults of a plan on the `run` clock count from the
        plant's present time (on the `standin` clock nothing changes)."""
        if self.config.fault_clock == "run":
            self.faults.start(self.plant.t)

    def close(self):
        """Take the CiA-402 drives off the CAN bus (nothing else holds resources)."""
        if self.can_network is not None:
            self._off_bus()
            self.can_network = None

    # -- the I/O board --------------------------------------------------------------------
    def exchange(self, dac_codes) -> BoardSample:
        """Apply DAC codes for one period, run the plant, return the new register values."""
        self.set_dac(dac_codes)
        return self.tick()

    def exchange_frame(self, dac_codes) -> tuple[int, int]:
        """`exchange` without the copy, for a host in this process (lockstep): the new
        frame's (seq, status); its counter values and ADC codes are in `frame_counters` and
        `frame_adc`, the stand-in's own arrays, overwritten by the next tick."""
        self.set_dac(dac_codes)
        self._tick_frame()
        return self._seq, self._status

    def set_dac(self, dac_codes):
        """Hold these DAC codes on the outputs from now on."""
        if dac_codes is not self._dac_source:  # checked once while the caller reuses it
            codes = np.asarray(dac_codes, dtype=np.int64)
            if codes.shape != (N_DAC,):
                raise ValueError(f"dac_codes must have {N_DAC} channels, got shape "
                                 f"{codes.shape}")
            self._dac_source = dac_codes if codes is dac_codes else None
            dac_codes = codes
        self._dac[...] = dac_codes

    @property
    def dac(self) -> np.ndarray:
        """The DAC codes on the outputs now (a copy)."""
        return self._dac.copy()

    def tick(self) -> BoardSample:
        """Run one period with the present outputs; latch and return the new registers."""
        self._tick_frame()
        return self.last

    def _tick_frame(self):
        self.step(self.period_s)  # its compiled tick latches the frame's registers
        self._frame()
        if self._log is not None:
            self._watch_dac()

    def _frame(self):
        """The frame's injected sensor faults, status word and seq (after the latch)."""
        if self.faults.faults:
            self._sensor_faults(self.frame_counters, self.frame_adc)
        self._status = self._alarm_bits | self._enabled_arms() << STATUS_ENABLE_BIT0
        self._seq = (self._seq + 1) & 0xFFFF

    @property
    def last(self) -> BoardSample:
        """The registers of the last frame (a copy)."""
        return BoardSample(self._seq, self.frame_counters.copy(), self.frame_adc.copy(),
                           self._status)

    def answer(self) -> BoardSample:
        """The registers a host frame is answered with now (a copy): the last tick's latch
        with the injected faults due by now, drive alarms raised included. A stand-in
        process answers between its ticks, and on the run's clock (which counts the host's
        frames) a fault may come due between them; asked at the latch's own time, this is
        `last`."""
        if not self.faults.faults:
            return self.last
        counters, adc = self._counters.copy(), self._adc.copy()
        self._sensor_faults(counters, adc)
        self._inject_drive_alarms()
        self._alarm_bits = self._alarm_outputs()
        status = self._alarm_bits | self._enabled_arms() << STATUS_ENABLE_BIT0
        return BoardSample(self._seq, counters, adc, status)

    def enabled(self, arm: int) -> bool:
        """The arm's enable input (e-stop chain closed), after injected faults."""
        return self.enable_input[arm] and not (self.faults.faults and self.faults.active(
            "estop", self.plant.t, ("left", "right")[arm]))

    def _enabled_arms(self) -> int:
        """Both arms' enable inputs after injected faults as bits (1 Left, 2 Right)."""
        if self.faults.faults:
            return (1 if self.enabled(0) else 0) | (2 if self.enabled(1) else 0)
        left, right = self.enable_input
        return (1 if left else 0) | (2 if right else 0)

    def joint_torques(self) -> np.ndarray:
        """Torque (N m) on each joint: NSK drives from the DAC voltage on their analog
        input, CiA-402 drives from their own state; nothing while the arm's e-stop is open."""
        tau = np.zeros((2, 2))
        enabled = self._enabled_arms()
        self._cia402_torques(tau, enabled)
        nsk_torques(self._dac, self._drive_table, self._nsk, enabled, tau)
        return tau

    def _cia402_torques(self, tau: np.ndarray, enabled: int):
        """The CiA-402 drives' torques into tau (in place); enabled: _enabled_arms."""
        for arm, joint, direction, d in self._cia402:
            motor = d.torque() if enabled >> arm & 1 else 0.0
            tau[arm, joint] = direction * motor

    def step(self, duration: float):
        """Run drives, plant and analog sensor chain for `duration` s with the present
        outputs, latch the registers, and let the drives supervise the new state."""
        plant = self.plant
        if duration != self._span[0]:  # the integration steps of a tick, counted once
            n = plant.substeps(duration)
            self._span = (duration, n, duration / n, n * (duration / n))
        _, n, h, nh = self._span
        noise, row = self._noise_steps(n)
        enabled = self._enabled_arms()
        if self._cia402:
            self._cia402_torques(self._tau_cmd, enabled)
        raised, self._alarm_bits = self._tick_kernel(
            plant.record, self._board, enabled, h, n, plant.history(n), noise, row,
            plant.t + nh, float(duration), self._filter.sos, self._filter.state)
        plant.t += nh
        if raised:
            self._latch_raised(raised)
        if self._cia402 or self.faults.faults:  # Python's part; then recount the alarm bits
            self._supervise_cia402(plant.q.tolist(), plant.qd.tolist(), duration)
            self._inject_drive_alarms()
            self._alarm_bits = self._alarm_outputs()

    def _latch_raised(self, raised: int):
        """Put the alarms the compiled supervision raised on the NSK drives' lists."""
        for r, d in enumerate(self._nsk_drives):
            d.latch(raised >> (RAISED_BITS * r) & ((1 << RAISED_BITS) - 1))

    def _supervise_cia402(self, q, qd, duration: float):
        """Show the CiA-402 drives their joints' state (q, qd: 2 x 2) after a step of
        `duration` s."""
        for arm, joint, _, d in self._cia402:
            d.supervise(self.plant.t, q[arm][joint], qd[arm][joint], duration)

    def _inject_drive_alarms(self):
        """Injected drive alarms that are due, on the NSK drives."""
        if not self.faults.faults:
            return
        t = self.plant.t
        for w in self.config.joints:
            if w.drive == "nsk" and self.faults.fire_once("drive-alarm", t, w.name):
                self.drives[(w.arm, w.joint)].raise_alarm(ALARM_INJECTED)

    def _alarm_outputs(self) -> int:
        """The status word's alarm bits, from every drive's alarm output."""
        status = 0
        for k, w in enumerate(self.config.joints):
            if self.drives[(w.arm, w.joint)].alarm_output:
                status |= 1 << (STATUS_ALARM_BIT0 + k)
        return status

    def _noise_steps(self, n: int) -> tuple[np.ndarray, int]:
        """(block, row): block[row:row + n] are the next n steps (x channels) of the
        accelerometers' seeded noise stream, in standard deviations; zeros without noise.
        Drawn NOISE_BLOCK_STEPS at a time (one numpy call per block, not per tick): the
        stream, and so every run, is the same."""
        at = self._noise_at
        if at + n > self._noise.shape[0]:
            at = self._next_noise_block(n)
        self._noise_at = at + n
        return self._noise, at

    def _next_noise_block(self, n: int) -> int:
        """A new block that starts with what is left of the old one (at least n steps);
        returns 0, where the next steps now are."""
        rest = self._noise[self._noise_at:].copy()
        if self._noise.shape[0] < n:
            self._noise = np.empty((max(n, NOISE_BLOCK_STEPS), len(self.config.accels)))
        block = self._noise
        block[:len(rest)] = rest
        if self.config.noise:
            self._rng.standard_normal(out=block[len(rest):])
        else:
            block[len(rest):] = 0.0
        return 0

    def _sensor_faults(self, counters, adc):
        """Injected counter slips and ADC saturation, in place."""
        t = self.plant.t
        for w in self.config.joints:
            if w.drive == "nsk":
                for f in self.faults.active("encoder-glitch", t, w.name):
                    counters[w.counter_channel] = (int(counters[w.counter_channel])
                                                   + int(f.value)) % (1 << 24)
        for f in self.faults.active("adc-saturation", t):
            adc[int(f.target)] = 32767 if f.value >= 0 else -32768

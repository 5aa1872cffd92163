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

import can
import canopen
import numpy as np
from numba import njit

from firmware_sim.cia402 import Cia402Drive
from firmware_sim.drive import ALARM_INJECTED, DriveModel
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
# Columns of its counter table (one row per joint wired to a board counter).
CTR_ARM, CTR_JOINT, CTR_CHANNEL, CTR_COUNTS_PER_REV, CTR_DIRECTION, CTR_ORIGIN = range(6)
NOISE_BLOCK_STEPS = 4096  # integration steps of accelerometer noise drawn per numpy call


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
    faults: tuple[Fault, ...] = ()  # firmware_sim.faults; times in plant time
    can_channel: str = "standin"  # python-can virtual channel of the CiA-402 drives


@dataclass
class BoardSample:
    """One frame up from the board: register values at the end of a tick."""

    seq: int
    counters: np.ndarray  # uint32, N_COUNTERS
    adc: np.ndarray  # int16 codes, N_ADC
    status: int

@njit(cache=True, error_model="numpy", inline="always")
def _latch(q, volts, accel, counters_table, counters, adc):
    """The registers at the end of a tick: each counter from its joint's angle, each ADC
    code from its accelerometer's filtered voltage (channels not wired read 0)."""
    for r in range(counters_table.shape[0]):
        w = counters_table[r]
        counters[w[CTR_CHANNEL]] = counter_value(q[w[CTR_ARM], w[CTR_JOINT]],
                                                 w[CTR_COUNTS_PER_REV], w[CTR_DIRECTION],
                                                 w[CTR_ORIGIN])
    for c in range(accel.shape[0]):
        adc[int(accel[c, ACC_ADC])] = adc_code(volts[c])


@njit(cache=True, error_model="numpy")
def latch_registers(q, volts, accel, counters_table, counters, adc):
    """`_latch` on its own (at power-up, before the first tick)."""
    _latch(q, volts, accel, counters_table, counters, adc)


@njit(cache=True, error_model="numpy")
def tick_kernel(plant, tau_cmd, h, n_sub, hist, accel, noise, noise_row, vibration, sos, zi,
                volts, antialias, counters_table, counters, adc):
    """One period of the rig behind the I/O board, in one compiled call: the plant with the
    drives' torques held (plant = DualArmPlant.record, advance_kernel), the accelerometer
    chain at the plant rate (sensor, anti-aliasing filter), and the registers latched at
    the end (counters, ADC codes).

    accel: the accelerometer table (ACC_* columns); noise[noise_row:noise_row + n_sub]: this
    tick's standard normals per step and channel (zeros without noise); vibration:
    (amplitude g, Hz, plant time at the end of the tick, tick duration); sos, zi: the
    anti-aliasing filter's sections and per-channel state; volts (out): each channel's
    filtered voltage after the tick. The filter runs on every integration step, so
    vibration above half the control rate is attenuated before the ADC samples it, as on
    the rig.
    """
    advance_kernel(plant, tau_cmd, h, n_sub, hist)
    P, q = plant[0].P, plant[0].q
    amplitude, hz, t_end, duration = vibration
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
    _latch(q, volts, accel, counters_table, counters, adc)


class StandIn:
    """The rig in software, stepped by `exchange` once per control period (lockstep)."""

    def __init__(self, config: StandInConfig | None = None, period_s: float = 1e-3):
        self.config = config or StandInConfig()
        self.period_s = period_s
        self.plant = DualArmPlant(self.config.plant)
        cfg = self.config
        self._rng = np.random.default_rng(cfg.seed)
        arms = self.plant.params
        self.faults = FaultPlan(cfg.faults)
        self.drives = {}
        for w in cfg.joints:
            tau_max, qd_max = arms[w.arm].tau_max[w.joint], arms[w.arm].qd_max[w.joint]
            if w.drive == "cia402":
                drive = Cia402Drive(w.axis, tau_max, qd_max, w.counts_per_rev, w.direction,
                                    w.origin_counts, self.faults, w.name)
            else:
                drive = DriveModel(tau_max=tau_max, qd_max=qd_max, counts_per_rev=w.counts_per_rev)
            self.drives[(w.arm, w.joint)] = drive
        nsk = {w.axis: self.drives[(w.arm, w.joint)] for w in cfg.joints if w.drive == "nsk"}
        self.chain = NskChain(nsk) if nsk else None
        self.can_network = None
        if any(w.drive == "cia402" for w in cfg.joints):
            bus = can.Bus(interface="virtual", channel=cfg.can_channel)
            self.can_network = canopen.Network(bus)
            self.can_network.NOTIFIER_CYCLE = 0.05  # so close() takes 50 ms, not canopen's 1 s
            self.can_network.connect()
            # The drives leave the bus when the stand-in is closed or dropped.
            self._off_bus = weakref.finalize(self, self.can_network.disconnect)
            for w in cfg.joints:
                if w.drive == "cia402":
                    self.drives[(w.arm, w.joint)].attach(self.can_network)
        for w in cfg.joints:  # every drive's resolver reads the power-up pose
            self._supervise(w, 0.0)
        self.enable_input = [True, True]
        self._dac = np.zeros(N_DAC, dtype=np.int64)
        self._filter = AntiAliasFilter(cfg.antialias_r_ohm, cfg.antialias_c_farad,
                                       cfg.plant.rate_hz, len(cfg.accels))
        self._volts = np.zeros(len(cfg.accels))
        self._seq = 0
        specs = [ACCEL_TYPES[a.sensor_type] for a in cfg.accels]
        self._accel = np.array([[a.arm, a.radius, a.axis == "y", s.zero_v, s.sensitivity_v_per_g,
                                 a.bias_g, s.v_min, s.v_max, s.noise_g, a.adc_channel]
                                for a, s in zip(cfg.accels, specs, strict=True)],
                               dtype=np.float64).reshape(-1, ACC_ADC + 1)
        # Joints on NSK drives have a board counter; CiA-402 drives report their own angle.
        self._counter_table = np.array([[w.arm, w.joint, w.counter_channel, w.counts_per_rev,
                                         w.direction, w.origin_counts]
                                        for w in cfg.joints if w.drive == "nsk"],
                                       dtype=np.int64).reshape(-1, CTR_ORIGIN + 1)
        self._counters = np.zeros(N_COUNTERS, dtype=np.uint32)
        self._adc = np.zeros(N_ADC, dtype=np.int16)
        self._tau_cmd = np.zeros((2, 2))
        self._noise = np.zeros((0, len(cfg.accels)))
        self._noise_at = 0
        # Per joint: (arm, joint, direction, DAC channel, drive, on CiA-402), in joint order.
        self._wired = [(w.arm, w.joint, w.direction, w.dac_channel, self.drives[(w.arm, w.joint)],
                        w.drive == "cia402") for w in cfg.joints]
        for i, a in enumerate(cfg.accels):
            spec = ACCEL_TYPES[a.sensor_type]
            v0 = spec.zero_v + spec.sensitivity_v_per_g * a.bias_g
            self._volts[i] = v0
            self._filter.settle(i, v0)
        latch_registers(self.plant.q, self._volts, self._accel, self._counter_table,
                        self._counters, self._adc)
        self.last = self._sample()

    # -- the drive chain ------------------------------------------------------------------
    def drive(self, arm: int, joint: int) -> DriveModel:
        return self.drives[(arm, joint)]

    def drive_on_axis(self, axis: int) -> DriveModel:
        """The NSK drive at chain address `axis`."""
        for w in self.config.joints:
            if w.axis == axis and w.drive == "nsk":
                return self.drives[(w.arm, w.joint)]
        raise KeyError(f"no drive at axis {axis}")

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

    def set_dac(self, dac_codes):
        """Hold these DAC codes on the outputs from now on."""
        codes = np.asarray(dac_codes, dtype=np.int64)
        if codes.shape != (N_DAC,):
            raise ValueError(f"dac_codes must have {N_DAC} channels, got shape {codes.shape}")
        self._dac[:] = codes

    @property
    def dac(self) -> np.ndarray:
        """The DAC codes on the outputs now (a copy)."""
        return self._dac.copy()

    def tick(self) -> BoardSample:
        """Run one period with the present outputs; latch and return the new registers."""
        self.step(self.period_s)
        self.last = self._sample()
        return self.last

    def enabled(self, arm: int) -> bool:
        """The arm's enable input (e-stop chain closed), after injected faults."""
        return self.enable_input[arm] and not (self.faults.faults and self.faults.active(
            "estop", self.plant.t, ("left", "right")[arm]))

    def joint_torques(self) -> np.ndarray:
        """Torque (N m) on each joint: NSK drives from the DAC voltage on their analog
        input, CiA-402 drives from their own state; nothing while the arm's e-stop is open."""
        return self._drive_torques(np.zeros((2, 2)))

    def _drive_torques(self, tau: np.ndarray) -> np.ndarray:
        """joint_torques into tau (in place)."""
        dac = self._dac.tolist()
        enabled = (self.enabled(0), self.enabled(1))
        for arm, joint, direction, channel, d, cia402 in self._wired:
            motor = 0.0
            if enabled[arm]:
                motor = d.torque() if cia402 else d.torque(dac_volts(dac[channel]))
            tau[arm, joint] = direction * motor
        return tau

    def step(self, duration: float):
        """Run plant and analog sensor chain for `duration` s with the present outputs, and
        latch the registers."""
        plant, cfg = self.plant, self.config
        n = plant.substeps(duration)
        h = duration / n
        vibration = (float(cfg.vibration_amplitude), float(cfg.vibration_hz), plant.t + n * h,
                     float(duration))
        noise, row = self._noise_steps(n)
        tick_kernel(plant.record, self._drive_torques(self._tau_cmd), h, n, plant.history(n),
                    self._accel, noise, row, vibration, self._filter.sos, self._filter.state,
                    self._volts, cfg.antialias, self._counter_table, self._counters, self._adc)
        plant.t += n * h
        t = plant.t
        q, qd = plant.q.tolist(), plant.qd.tolist()
        for arm, joint, direction, _, d, cia402 in self._wired:
            if cia402:
                d.supervise(t, q[arm][joint], qd[arm][joint], duration)
            else:
                d.supervise(direction * qd[arm][joint], direction * q[arm][joint], duration)
        if self.faults.faults:
            for w in cfg.joints:
                if w.drive == "nsk" and self.faults.fire_once("drive-alarm", t, w.name):
                    self.drives[(w.arm, w.joint)].raise_alarm(ALARM_INJECTED)

    def _noise_steps(self, n: int) -> tuple[np.ndarray, int]:
        """(block, row): block[row:row + n] are the next n steps (x channels) of the
        accelerometers' seeded noise stream, in standard deviations; zeros without noise.
        Drawn NOISE_BLOCK_STEPS at a time (one numpy call per block, not per tick): the
        stream, and so every run, is the same."""
        channels = len(self.config.accels)
        if not self.config.noise:
            if self._noise.shape[0] < n:
                self._noise = np.zeros((n, channels))
            return self._noise, 0
        at, block = self._noise_at, self._noise
        if at + n > block.shape[0]:
            rest = block[at:].copy()
            if block.shape[0] < n:
                block = self._noise = np.empty((max(n, NOISE_BLOCK_STEPS), channels))
            block[:len(rest)] = rest
            self._rng.standard_normal(out=block[len(rest):])
            at = 0
        self._noise_at = at + n
        return block, at

    def _supervise(self, w: JointWiring, duration: float):
        """Show a joint's drive its state after a step of `duration` s."""
        d = self.drives[(w.arm, w.joint)]
        q, qd = self.plant.q[w.arm, w.joint], self.plant.qd[w.arm, w.joint]
        if w.drive == "cia402":
            d.supervise(self.plant.t, q, qd, duration)
        else:
            d.supervise(w.direction * qd, w.direction * q, duration)

    def _sample(self) -> BoardSample:
        counters, adc = self._counters.copy(), self._adc.copy()
        if self.faults.faults:
            self._sensor_faults(counters, adc)
        status = 0
        for k, (_, _, _, _, d, _) in enumerate(self._wired):
            if d.alarm_output:
                status |= 1 << (STATUS_ALARM_BIT0 + k)
        for arm in range(2):
            if self.enabled(arm):
                status |= 1 << (STATUS_ENABLE_BIT0 + arm)
        self._seq = (self._seq + 1) & 0xFFFF
        return BoardSample(self._seq, counters, adc, status)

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

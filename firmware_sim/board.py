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

import weakref
from dataclasses import dataclass, field

import can
import canopen
import numpy as np

from firmware_sim.cia402 import Cia402Drive
from firmware_sim.drive import ALARM_INJECTED, DriveModel
from firmware_sim.faults import Fault, FaultPlan
from firmware_sim.nsk_chain import NskChain
from firmware_sim.plant import DualArmPlant, PlantConfig
from firmware_sim.sensors import (
    ACCEL_TYPES,
    GRAVITY,
    AntiAliasFilter,
    accelerometer_volts,
    adc_code,
    counter_value,
    dac_volts,
)

N_DAC = 8
N_COUNTERS = 8
N_ADC = 8

# Status word bits: 0..3 drive alarm outputs (L1, L2, R1, R2 in joint order),
# 8 and 9 the Left / Right enable inputs (1 = enabled, e-stop released).
STATUS_ALARM_BIT0 = 0
STATUS_ENABLE_BIT0 = 8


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
        # Per-channel constants of accelerometer_volts, and the noise level (g rms).
        self._acc = (np.array([a.arm for a in cfg.accels], dtype=np.int64),
                     np.array([a.radius for a in cfg.accels]),
                     np.array([a.axis == "y" for a in cfg.accels]),
                     np.array([s.zero_v for s in specs]),
                     np.array([s.sensitivity_v_per_g for s in specs]),
                     np.array([a.bias_g for a in cfg.accels]),
                     np.array([s.v_min for s in specs]),
                     np.array([s.v_max for s in specs]),
                     np.array([s.noise_g for s in specs]))
        for i, a in enumerate(cfg.accels):
            spec = ACCEL_TYPES[a.sensor_type]
            v0 = spec.zero_v + spec.sensitivity_v_per_g * a.bias_g
            self._volts[i] = v0
            self._filter.settle(i, v0)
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
        tau = np.zeros((2, 2))
        for w in self.config.joints:
            if self.enabled(w.arm):
                d = self.drives[(w.arm, w.joint)]
                motor = (d.torque() if w.drive == "cia402"
                         else d.torque(dac_volts(self._dac[w.dac_channel])))
                tau[w.arm, w.joint] = w.direction * motor
        return tau

    def step(self, duration: float):
        """Run plant and analog sensor chain for `duration` s with the present outputs."""
        hq, hqd, hqdd = self.plant.advance(self.joint_torques(), duration)
        t = self.plant.t
        for w in self.config.joints:
            self._supervise(w, duration)
        if self.faults.faults:
            for w in self.config.joints:
                if w.drive == "nsk" and self.faults.fire_once("drive-alarm", t, w.name):
                    self.drives[(w.arm, w.joint)].raise_alarm(ALARM_INJECTED)
        self._run_accelerometers(hq, hqd, hqdd, duration)

    def _supervise(self, w: JointWiring, duration: float):
        """Show a joint's drive its state after a step of `duration` s."""
        d = self.drives[(w.arm, w.joint)]
        q, qd = self.plant.q[w.arm, w.joint], self.plant.qd[w.arm, w.joint]
        if w.drive == "cia402":
            d.supervise(self.plant.t, q, qd, duration)
        else:
            d.supervise(w.direction * qd, w.direction * q, duration)

    def _run_accelerometers(self, hq, hqd, hqdd, duration):
        cfg = self.config
        n = hq.shape[0]
        if cfg.noise:
            extra = self._rng.standard_normal((n, len(cfg.accels))) * self._acc[8]
        else:
            extra = np.zeros((n, len(cfg.accels)))
        if cfg.vibration_amplitude:
            t = self.plant.t - duration + np.arange(1, n + 1) * (duration / n)
            extra += (cfg.vibration_amplitude / GRAVITY
                      * np.sin(2 * np.pi * cfg.vibration_hz * t))[:, None]
        volts = np.empty((n, len(cfg.accels)))
        accelerometer_volts(self.plant._P, *self._acc[:8], extra, hq, hqd, hqdd, volts)
        for i in range(len(cfg.accels)):
            self._volts[i] = self._filter.run(i, volts[:, i]) if cfg.antialias else volts[-1, i]

    def _sample(self) -> BoardSample:
        counters = np.zeros(N_COUNTERS, dtype=np.uint32)
        for w in self.config.joints:
            if w.drive == "nsk":
                counters[w.counter_channel] = counter_value(self.plant.q[w.arm, w.joint],
                                                            w.counts_per_rev, w.direction,
                                                            w.origin_counts)
        adc = np.zeros(N_ADC, dtype=np.int16)
        for i, a in enumerate(self.config.accels):
            adc[a.adc_channel] = adc_code(self._volts[i])
        if self.faults.faults:
            self._sensor_faults(counters, adc)
        status = 0
        for k, w in enumerate(self.config.joints):
            if self.drives[(w.arm, w.joint)].alarm_output:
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

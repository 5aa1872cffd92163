"""The stand-in of the rig's hardware behind the host's drivers: plant, sensors, drives and
the I/O board that exchanges one frame of register values per control tick.

`StandIn.exchange(dac_codes)` is the whole register-level interface of the I/O board: the
host's DAC codes go in and are held for one period while the plant runs; the counters, ADC
codes and status bits at the end of the period come back. The drive chain (`drive(axis)`)
is the drivers' set-up interface. Both are what the host's drivers reach through a transport:
a direct call (lockstep) or a wire (see the wire issue).
"""

from dataclasses import dataclass, field

import numpy as np

from firmware_sim.drive import DriveModel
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
    axis: int = 0  # address on the drive chain
    direction: int = 1  # counter counts up for positive q when +1
    origin_counts: int = 0  # counter value at q = 0 (power-up value, arbitrary on a rig)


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
        self.drives = {}
        for w in cfg.joints:
            self.drives[(w.arm, w.joint)] = DriveModel(tau_max=arms[w.arm].tau_max[w.joint],
                                                       qd_max=arms[w.arm].qd_max[w.joint])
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
        """The drive at chain address `axis`."""
        for w in self.config.joints:
            if w.axis == axis:
                return self.drives[(w.arm, w.joint)]
        raise KeyError(f"no drive at axis {axis}")

    # -- the I/O board --------------------------------------------------------------------
    def exchange(self, dac_codes) -> BoardSample:
        """Apply DAC codes for one period, run the plant, return the new register values."""
        codes = np.asarray(dac_codes, dtype=np.int64)
        if codes.shape != (N_DAC,):
            raise ValueError(f"dac_codes must have {N_DAC} channels, got shape {codes.shape}")
        self._dac[:] = codes
        self.step(self.period_s)
        self.last = self._sample()
        return self.last

    def joint_torques(self) -> np.ndarray:
        """Torque (N m) each drive makes from the DAC voltage on its analog input."""
        tau = np.zeros((2, 2))
        for w in self.config.joints:
            if self.enable_input[w.arm]:
                tau[w.arm, w.joint] = self.drives[(w.arm, w.joint)].torque(
                    dac_volts(self._dac[w.dac_channel]))
        return tau

    def step(self, duration: float):
        """Run plant and analog sensor chain for `duration` s with the present outputs."""
        hq, hqd, hqdd = self.plant.advance(self.joint_torques(), duration)
        for w in self.config.joints:
            self.drives[(w.arm, w.joint)].supervise(self.plant.qd[w.arm, w.joint])
        self._run_accelerometers(hq, hqd, hqdd, duration)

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
            counters[w.counter_channel] = counter_value(self.plant.q[w.arm, w.joint],
                                                        w.counts_per_rev, w.direction,
                                                        w.origin_counts)
        adc = np.zeros(N_ADC, dtype=np.int16)
        for i, a in enumerate(self.config.accels):
            adc[a.adc_channel] = adc_code(self._volts[i])
        status = 0
        for k, w in enumerate(self.config.joints):
            if self.drives[(w.arm, w.joint)].alarm_output:
                status |= 1 << (STATUS_ALARM_BIT0 + k)
        for arm in range(2):
            if self.enable_input[arm]:
                status |= 1 << (STATUS_ENABLE_BIT0 + arm)
        self._seq = (self._seq + 1) & 0xFFFF
        return BoardSample(self._seq, counters, adc, status)

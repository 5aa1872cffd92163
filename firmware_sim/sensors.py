"""The rig's sensors and converters, as the I/O board sees them: resolver counters, the
accelerometers with their anti-aliasing filter, the 16-bit ADC and the 12-bit DAC.

Everything here is in counts, codes and volts at its outputs: the stand-in is hardware.
The compiled pieces are written per sample and inlined into the I/O board's tick
(firmware_sim.board), which runs the whole chain for every channel in one call.
"""

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from scipy import signal

from firmware_sim.params import GRAVITY

COUNTER_BITS = 24
COUNTER_MODULO = 1 << COUNTER_BITS

ADC_BITS = 16
ADC_FULL_SCALE_V = 10.0  # DS2002: +-10 V input range
DAC_BITS = 12
DAC_FULL_SCALE_V = 10.0  # DS2101: +-10 V output range


@njit(cache=True, error_model="numpy", inline="always")
def counter_value(q: float, counts_per_rev: int, direction: int, origin: int) -> int:
    """24-bit x4 counter register (wrapping) for a joint at q rad; origin = counts at q = 0."""
    counts = origin + direction * math.floor(q * counts_per_rev / (2.0 * math.pi) + 0.5)
    return counts % COUNTER_MODULO


@njit(cache=True, error_model="numpy", inline="always")
def adc_code(volts: float) -> int:
    """Signed 16-bit ADC code of a voltage, clipped to the converter's range."""
    half = 1 << (ADC_BITS - 1)
    code = math.floor(volts / ADC_FULL_SCALE_V * half + 0.5)
    return min(max(code, -half), half - 1)


def dac_volts(code: int) -> float:
    """Output voltage of the 12-bit DAC for a signed code (out-of-range codes saturate)."""
    half = 1 << (DAC_BITS - 1)
    code = min(max(int(code), -half), half - 1)
    return code * DAC_FULL_SCALE_V / half


@dataclass(frozen=True)
class AccelSpec:
    """An accelerometer type of Table D-2: output volts = zero_v + sensitivity * a / g."""

    name: str
    range_g: float
    zero_v: float  # V at 0 g
    sensitivity_v_per_g: float
    v_min: float  # output clips here
    v_max: float
    bandwidth_hz: float
    noise_g: float  # rms output noise; CHOSEN (not given in the thesis)


ACCEL_TYPES = {
    # NOVA: +-2 g, 0..5 V, 1.25 V/g -> 2.5 V at rest. Table D-2.
    "NOVA": AccelSpec("NOVA", 2.0, 2.5, 1.25, 0.0, 5.0, 200.0, 0.002),
    # ACCESS: +-1 g, 2.5 +- 2 V, 2 V/g. Table D-2.
    "ACCESS": AccelSpec("ACCESS", 1.0, 2.5, 2.0, 0.5, 4.5, 500.0, 0.001),
}


def antialias_cutoff_hz(r_ohm: float, c_farad: float) -> float:
    """Cut-off (Hz) of the switched-capacitor Butterworth (3.4.4).

    f_clk = 1/(1.69 R C), f_c = f_clk / 50.
    """
    return 1.0 / (1.69 * r_ohm * c_farad) / 50.0


class AntiAliasFilter:
    """4th-order Butterworth low-pass ahead of the ADC, run at the plant's integration rate.

    The switched-capacitor part is modelled as its continuous Butterworth prototype,
    discretised by the bilinear transform pre-warped at f_c (so the gain at f_c is exactly
    -3 dB); its clock (50 f_c, several kHz) is far above every signal we feed it.
    """

    def __init__(self, r_ohm: float, c_farad: float, rate_hz: float, channels: int):
        if r_ohm <= 0 or c_farad <= 0:
            raise ValueError(f"anti-aliasing R and C must be > 0, got R={r_ohm}, C={c_farad}")
        self.cutoff_hz = antialias_cutoff_hz(r_ohm, c_farad)
        if self.cutoff_hz >= rate_hz / 2:
            raise ValueError(f"anti-aliasing cut-off {self.cutoff_hz:.0f} Hz is above the "
                             f"plant's Nyquist rate {rate_hz / 2:.0f} Hz")
        self.sos = signal.butter(4, self.cutoff_hz, fs=rate_hz, output="sos")
        self.state = np.zeros((channels, self.sos.shape[0], 2))

    def settle(self, channel: int, value: float):
        """Start a channel at steady state for a constant input (power-on)."""
        self.state[channel] = signal.sosfilt_zi(self.sos) * value

    def run(self, channel: int, x: np.ndarray) -> float:
        """Filter a block of samples of one channel; returns the last output."""
        return sosfilt_last(self.sos, self.state[channel], x)


@njit(cache=True, error_model="numpy", inline="always")
def sos_sample(sos, zi, v):
    """One sample through second-order sections (direct form II transposed); zi, the
    channel's (sections x 2) state, is updated in place."""
    for s in range(sos.shape[0]):
        y = sos[s, 0] * v + zi[s, 0]
        zi[s, 0] = sos[s, 1] * v - sos[s, 4] * y + zi[s, 1]
        zi[s, 1] = sos[s, 2] * v - sos[s, 5] * y
        v = y
    return v


@njit(cache=True, error_model="numpy")
def sosfilt_last(sos, zi, x):
    """Filter the block x with state zi (updated in place); returns the last output."""
    y = 0.0
    for n in range(x.shape[0]):
        y = sos_sample(sos, zi, x[n])
    return y


@njit(cache=True, error_model="numpy", inline="always")
def link2_acceleration(l1, radius, along_y, q2, q1d, q2d, q1dd, q2dd):
    """Acceleration (m/s^2) of the point on link 2 at `radius` from the elbow, along link 2's
    x axis (along the link, away from the elbow) or, along_y, its y axis (90 deg
    counter-clockwise).

    With phi1 = q1, phi2 = q1 + q2, the point's acceleration is
    l1 (phi1dd e_perp(phi1) - phi1d^2 e(phi1)) + r (phi2dd e_perp(phi2) - phi2d^2 e(phi2)),
    written here in the frame rotated by phi2.
    """
    s2, c2 = math.sin(q2), math.cos(q2)
    if along_y:
        return l1 * (q1dd * c2 + q1d * q1d * s2) + radius * (q1dd + q2dd)
    w2 = q1d + q2d
    return l1 * (q1dd * s2 - q1d * q1d * c2) - radius * w2 * w2


@njit(cache=True, error_model="numpy", inline="always")
def accelerometer_output(acc, zero_v, sens, bias_g, extra_g, v_min, v_max):
    """Output volts of an accelerometer (Table D-2: zero_v + sensitivity x a / g) with its
    offset and extra_g (noise, vibration) in g, clipped at its output range."""
    v = zero_v + sens * (acc / GRAVITY + bias_g + extra_g)
    return min(max(v, v_min), v_max)

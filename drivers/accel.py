"""Accelerometer channels: ADC codes to m/s^2 in the sensor's frame, and bias calibration.

As with the encoders, a channel is one float64 row (`ACC_*` columns) so that RigIO converts
every channel of a frame in one compiled call; `AccelChannel` is one channel on its row.
"""

import numpy as np
from numba import njit

GRAVITY = 9.80665  # m/s^2 per g
ADC_FULL_SCALE_V = 10.0
ADC_HALF_CODES = 1 << 15

# Row of one channel: volts at 0 g, (m/s^2) per volt, bias (m/s^2, from calibration).
ACC_ZERO_V, ACC_SCALE, ACC_BIAS = range(3)
ACC_FIELDS = 3


@njit(cache=True, error_model="numpy", inline="always")
def adc_volts(code: int) -> float:
    """Input voltage of the signed 16-bit +-10 V ADC for a code."""
    return code * ADC_FULL_SCALE_V / ADC_HALF_CODES


@njit(cache=True, error_model="numpy", inline="always")
def accel_convert(row, code):
    """Acceleration (m/s^2) along the sensor axis for an ADC code, bias removed."""
    return (adc_volts(code) - row[ACC_ZERO_V]) * row[ACC_SCALE] - row[ACC_BIAS]


class AccelChannel:
    """One accelerometer axis behind the anti-aliasing filter and the ADC.

    row: where its constants and bias live (a float64 view of ACC_FIELDS entries, e.g. a row
    of RigIO's table); a new one by default.
    """

    def __init__(self, zero_v: float, sensitivity_v_per_g: float, row: np.ndarray | None = None):
        self.row = np.zeros(ACC_FIELDS) if row is None else row
        self.row[ACC_ZERO_V] = zero_v
        self.row[ACC_SCALE] = GRAVITY / sensitivity_v_per_g
        self.row[ACC_BIAS] = 0.0

    @property
    def zero_v(self) -> float:
        return float(self.row[ACC_ZERO_V])

    @property
    def scale(self) -> float:
        """(m/s^2) per V."""
        return float(self.row[ACC_SCALE])

    @property
    def bias(self) -> float:
        """m/s^2, from calibrate()."""
        return float(self.row[ACC_BIAS])

    @bias.setter
    def bias(self, value: float):
        self.row[ACC_BIAS] = value

    def convert(self, code: int) -> float:
        """Acceleration (m/s^2) along the sensor axis, bias removed."""
        return accel_convert(self.row, int(code))

    def calibrate(self, codes) -> float:
        """Set the bias from readings taken at rest (true acceleration zero); returns it."""
        codes = list(codes)
        if not codes:
            raise ValueError("bias calibration needs at least one reading at rest")
        self.bias = 0.0
        self.bias = sum(self.convert(c) for c in codes) / len(codes)
        return self.bias

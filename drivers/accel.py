"""Accelerometer channels: ADC codes to m/s^2 in the sensor's frame, and bias calibration."""

GRAVITY = 9.80665  # m/s^2 per g
ADC_FULL_SCALE_V = 10.0
ADC_HALF_CODES = 1 << 15


def adc_volts(code: int) -> float:
    """Input voltage of the signed 16-bit +-10 V ADC for a code."""
    return code * ADC_FULL_SCALE_V / ADC_HALF_CODES


class AccelChannel:
    """One accelerometer axis behind the anti-aliasing filter and the ADC."""

    def __init__(self, zero_v: float, sensitivity_v_per_g: float):
        self.zero_v = zero_v
        self.scale = GRAVITY / sensitivity_v_per_g  # (m/s^2) per V
        self.bias = 0.0  # m/s^2, from calibrate()

    def convert(self, code: int) -> float:
        """Acceleration (m/s^2) along the sensor axis, bias removed."""
        return (adc_volts(code) - self.zero_v) * self.scale - self.bias

    def calibrate(self, codes) -> float:
        """Set the bias from readings taken at rest (true acceleration zero); returns it."""
        codes = list(codes)
        if not codes:
            raise ValueError("bias calibration needs at least one reading at rest")
        self.bias = 0.0
        self.bias = sum(self.convert(c) for c in codes) / len(codes)
        return self.bias

"""Sensors and converters of the stand-in against hand-computed cases."""

import dataclasses
import math

import numpy as np
import pytest

from firmware_sim.board import N_DAC, StandIn, StandInConfig
from firmware_sim.params import GRAVITY, ArmParams
from firmware_sim.plant import PlantConfig
from firmware_sim.sensors import (
    ACCEL_TYPES,
    AntiAliasFilter,
    adc_code,
    antialias_cutoff_hz,
    counter_value,
    dac_volts,
)


def test_counter_counts_and_wraps_at_24_bits():
    # A quarter turn of the shoulder is 614400 / 4 counts.
    assert counter_value(math.pi / 2, 614400, 1, 0) == 153600
    assert counter_value(-math.pi / 2, 409600, 1, 0) == (1 << 24) - 102400
    assert counter_value(0.0, 614400, 1, 0xFFFFFF) == 0xFFFFFF
    assert counter_value(2 * math.pi / 614400, 614400, 1, 0xFFFFFF) == 0
    assert counter_value(math.pi / 2, 614400, -1, 1000) == (1000 - 153600) % (1 << 24)


def test_adc_codes_and_clipping():
    assert adc_code(0.0) == 0
    assert adc_code(5.0) == 16384
    assert adc_code(-10.0) == -32768
    assert adc_code(10.0) == 32767  # full scale clips to the largest code
    assert adc_code(12.0) == 32767
    assert adc_code(10.0 / 32768) == 1


def test_dac_volts_and_quantisation():
    assert dac_volts(2047) == pytest.approx(10.0 * 2047 / 2048)
    assert dac_volts(-2048) == -10.0
    assert dac_volts(5000) == dac_volts(2047)
    assert dac_volts(1) - dac_volts(0) == pytest.approx(10.0 / 2048)


def standin(**options):
    cfg = StandInConfig(plant=PlantConfig(friction=False), **options)
    return StandIn(cfg, period_s=1e-3)


def adc_to_g(code, sensor):
    spec = ACCEL_TYPES[sensor]
    return (code * 10.0 / 32768 - spec.zero_v) / spec.sensitivity_v_per_g


def test_accelerometers_see_the_centripetal_acceleration_of_a_spinning_shoulder():
    """Shoulder turning at constant w with the elbow straight (q2 = 0): the sensor at radius r
    on link 2 is at distance l1 + r from the axis and feels -(l1 + r) w^2 along link 2's x,
    nothing along y."""
    arm = ArmParams()
    s = standin(noise=False, antialias=False)
    s.plant.q[0] = (0.3, 0.0)
    w = 3.0
    s.plant.qd[0] = (w, 0.0)
    sample = s.exchange(np.zeros(N_DAC, dtype=int))
    r = s.config.accels[0].radius
    ax_g = -(arm.l1 + r) * w * w / GRAVITY + s.config.accels[0].bias_g
    ay_g = s.config.accels[1].bias_g
    # One ADC count is 10/32768 V, i.e. 2.4e-4 g on NOVA and 1.5e-4 g on ACCESS.
    assert adc_to_g(sample.adc[0], "NOVA") == pytest.approx(ax_g, abs=3e-4)
    assert adc_to_g(sample.adc[1], "ACCESS") == pytest.approx(ay_g, abs=3e-4)


def test_accelerometer_output_clips_at_its_range():
    s = standin(noise=False, antialias=False)
    s.plant.q[0] = (0.0, 0.0)
    s.plant.qd[0] = (12.0, 0.0)  # 0.31 m x 144 = 45 m/s^2, beyond NOVA's 2 g
    sample = s.exchange(np.zeros(N_DAC, dtype=int))
    assert sample.adc[0] == adc_code(ACCEL_TYPES["NOVA"].v_min)


def test_antialias_cutoff_from_r_and_c():
    # 3.4.4 / 5.5.3.1: R = 1000 ohm gives about 118 Hz, R = 1559 ohm gives 75.9 Hz.
    assert antialias_cutoff_hz(1000, 0.1e-6) == pytest.approx(118.3, abs=0.1)
    assert antialias_cutoff_hz(1559, 0.1e-6) == pytest.approx(75.9, abs=0.05)


def sine_gain(filt, freq, rate=10_000.0, seconds=0.5):
    t = np.arange(round(seconds * rate)) / rate
    x = np.sin(2 * np.pi * freq * t)
    y = np.array([filt.run(0, x[k:k + 1]) for k in range(len(t))])
    tail = len(t) // 2  # after the transient: amplitude by least squares on sin and cos
    basis = np.stack([np.sin(2 * np.pi * freq * t[tail:]), np.cos(2 * np.pi * freq * t[tail:])])
    coef = np.linalg.lstsq(basis.T, y[tail:], rcond=None)[0]
    return float(np.hypot(*coef))


def test_antialias_filter_is_minus_3_db_at_its_cutoff_and_4th_order_beyond():
    filt = AntiAliasFilter(1000, 0.1e-6, 10_000.0, 1)
    fc = filt.cutoff_hz
    assert 20 * np.log10(sine_gain(filt, fc)) == pytest.approx(-3.01, abs=0.05)
    filt = AntiAliasFilter(1000, 0.1e-6, 10_000.0, 1)
    # 4th order: about -24 dB per octave well above f_c (Butterworth |H| = 1/sqrt(1+(f/fc)^8)).
    expected = 1 / math.sqrt(1 + 4.0 ** 8)
    assert sine_gain(filt, 4 * fc) == pytest.approx(expected, rel=0.15)


def vibration_amplitude_seen(antialias: bool) -> float:
    """A 300 Hz structural vibration sampled every 6 ms (167 Hz) through the ADC."""
    cfg = StandInConfig(plant=PlantConfig(friction=False), noise=False, antialias=antialias,
                        antialias_r_ohm=1559.0, vibration_amplitude=5.0, vibration_hz=300.0)
    s = StandIn(cfg, period_s=6e-3)
    codes = [s.exchange(np.zeros(N_DAC, dtype=int)).adc[1] for _ in range(400)]
    g = adc_to_g(np.array(codes[50:], dtype=float), "ACCESS")
    return float(np.ptp(g) / 2 * GRAVITY)


def test_300_hz_vibration_aliases_at_167_hz_without_the_filter_and_not_with_it():
    unfiltered = vibration_amplitude_seen(antialias=False)
    filtered = vibration_amplitude_seen(antialias=True)
    # Without the filter the samples swing by about the full 5 m/s^2 (the vibration folded
    # to |300 - 2 x 166.7| = 33 Hz, well inside the band the controller uses).
    assert unfiltered > 4.0
    # With 75.9 Hz 4th-order Butterworth, 300 Hz is attenuated 1/sqrt(1 + (300/75.9)^8).
    gain = 1 / math.sqrt(1 + (300 / 75.9) ** 8)
    assert filtered < 5.0 * gain * 1.5 + 0.01
    assert filtered < unfiltered / 50


def test_a_drive_makes_torque_only_when_set_up_and_scales_volts_to_its_maximum():
    s = standin(noise=False)
    codes = np.zeros(N_DAC, dtype=int)
    codes[1] = 1024  # 5 V on the Left elbow's analog input
    s.exchange(codes)
    assert s.plant.tau[0, 1] == 0.0  # servo off, not in torque mode: no torque
    d = s.drive(0, 1)
    d.torque_mode = d.analog_mode = d.servo_on = True
    s.exchange(codes)
    assert s.plant.tau[0, 1] == pytest.approx(9.8 * 5.0 / 10.0)
    s.enable_input[0] = False  # e-stop opened: drives lose power
    s.exchange(codes)
    assert s.plant.tau[0, 1] == 0.0
    assert not (s.last.status >> 8) & 1


def test_same_seed_same_run_and_other_seed_other_noise():
    def adc_trace(seed):
        s = StandIn(dataclasses.replace(StandInConfig(), seed=seed))
        return [tuple(s.exchange(np.zeros(N_DAC, dtype=int)).adc[:4]) for _ in range(50)]

    assert adc_trace(7) == adc_trace(7)
    assert adc_trace(7) != adc_trace(8)

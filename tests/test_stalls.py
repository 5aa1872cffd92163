"""Estimators across a gap in the samples (a stall): each estimate over the sample's own time
(`Measurement.sample_dt_s`), against independent computations, and beside it the
fixed-period formula, which reads the gap's motion as if it had happened in one period.

A known motion is sampled every period T with a gap of GAP periods (the samples of the gap
never come); a repeated sample has dt 0, one whose time is not known dt NaN. The bank runs
on a lockstep recording of the stand-in (tests/estimation_data.py) with samples taken out,
against the plant's true velocity. The runs with real processes (a 50 ms SIGSTOP of the
loop, and of `hil sim`) are in tests/test_profile_stall.py.
"""

import math

import numpy as np
import pytest
from estimation_data import record
from scipy.signal import lfilter

from drivers.rig import RigDescription
from hil.control.observer import PerturbationObserver
from hil.control.predictor import AdamsMoultonPredictor
from hil.estimation.estimators import EstimatorBank
from hil.estimation.sources import SecondDifferenceSource
from hil.maths.filters import MAX_GAP_STEPS, biquad_gap, biquad_step, butterworth2, gap_steps
from hil.maths.model import controller_model
from hil.maths.velocity import BackwardDifference, second_difference_rate
from hil.standin import open_lockstep

T = 1e-3
GAP = 50  # periods: a 50 ms stall at 1 ms


def sine(t):
    """A known motion per joint [arm, joint]: angle (rad) and velocity (rad/s) at t (s)."""
    amp = np.array([[0.2, 0.3], [0.25, 0.15]])
    w = np.array([[3.0, 5.0], [4.0, 6.0]])
    return amp * np.sin(w * t), amp * w * np.cos(w * t)


def gapped_ticks(n_before=20, n_after=20):
    """Tick numbers sampled: 0 .. n_before - 1, then GAP periods later on."""
    last = n_before - 1
    return list(range(n_before)) + [last + GAP + i for i in range(n_after)]


def test_gap_steps_counts_the_nominal_periods_of_a_sample():
    assert gap_steps(T, T) == 1
    assert gap_steps(GAP * T, T) == GAP
    assert gap_steps(0.4 * T, T) == 1  # a sample is at least one period after the last
    assert gap_steps(0.0, T) == 0
    assert gap_steps(math.nan, T) == -1
    assert gap_steps(10.0, T) == MAX_GAP_STEPS


def test_a_filter_across_a_gap_is_the_filter_on_the_line_through_it():
    coef = butterworth2(20.0, T)
    rng = np.random.default_rng(3)
    xs = list(rng.normal(0.0, 1.0, 30))
    state = np.zeros(4)
    for x in xs:
        biquad_step(np.array(coef), state, x)
    n, x_new = 7, 5.0
    y = biquad_gap(np.array(coef), state, x_new, n)
    # scipy's direct form over the same inputs, the gap's filled in on the line
    line = [xs[-1] + (x_new - xs[-1]) * i / n for i in range(1, n + 1)]
    b, a = coef[:3], (1.0, coef[3], coef[4])
    assert y == pytest.approx(lfilter(b, a, xs + line)[-1], rel=1e-12, abs=1e-12)
    held = state.copy()
    for steps in (0, -1):  # a repeated sample, one of unknown time: the output holds
        assert biquad_gap(np.array(coef), state, 100.0, steps) == held[2]
        np.testing.assert_array_equal(state, held)


@pytest.mark.parametrize("h1, h2", [(T, T), (GAP * T, T), (T, GAP * T), (3 * T, 7 * T)])
def test_the_second_difference_is_exact_for_a_quadratic_on_any_spacing(h1, h2):
    c0, c1, c2 = 0.3, -1.2, 4.0  # q = c0 + c1 t + c2 t^2 / 2: acceleration c2
    t = 0.2
    q = [c0 + c1 * s + 0.5 * c2 * s * s for s in (t, t - h1, t - h1 - h2)]
    assert second_difference_rate(q[0], q[1], q[2], h1, h2) == pytest.approx(c2, rel=1e-6)
    if h1 == h2:  # the uniform formula, term for term (lockstep stays bit for bit)
        assert second_difference_rate(q[0], q[1], q[2], h1, h2) == \
            (q[0] - 2.0 * q[1] + q[2]) / (h1 * h1)


def test_the_backward_difference_across_a_gap_stays_with_the_motion():
    bd = BackwardDifference(T)
    ticks = gapped_ticks()
    fixed = None
    for i, k in enumerate(ticks):
        q, _ = sine(k * T)
        dt = (k - ticks[i - 1]) * T if i else T
        qd = bd.update(q, dt).copy()
        if i and k - ticks[i - 1] == GAP:
            q0, _ = sine(ticks[i - 1] * T)
            fixed = (q - q0) / T  # the counterfactual: the gap read as one period
            after_gap = qd
    # the chord of a motion over the gap is bounded by its fastest speed over it
    speed = np.max(np.abs([sine(s)[1] for s in np.arange(19, 19 + GAP + 1) * T]), axis=0)
    assert np.all(np.abs(after_gap) <= speed + 1e-12)
    assert np.all(np.abs(fixed) > 10 * speed)  # the spike the fixed period makes


def test_a_repeated_sample_holds_and_one_of_unknown_time_starts_the_difference_again():
    bd = BackwardDifference(T)
    for k in range(5):
        qd = bd.update(sine(k * T)[0], T).copy()
    np.testing.assert_array_equal(bd.update(sine(4 * T)[0], 0.0), qd)  # no new sample
    q_unknown = sine(40 * T)[0]
    np.testing.assert_array_equal(bd.update(q_unknown, math.nan), qd)  # held, no NaN
    q_next = sine(41 * T)[0]
    np.testing.assert_allclose(bd.update(q_next, T), (q_next - q_unknown) / T, rtol=1e-12)


@pytest.mark.parametrize("filter_hz", [None, 20.0])
def test_the_second_difference_source_across_a_gap(filter_hz):
    """Constant acceleration: the estimate is that acceleration at every sample, the gap's
    included; the fixed period spikes."""
    accel, v0 = np.array([[2.0, -3.0], [1.5, 0.5]]), np.array([[0.4, -0.2], [0.1, 0.3]])

    def angle(t):
        return v0 * t + 0.5 * accel * t * t

    ticks = gapped_ticks(200, 30)
    est, fixed = SecondDifferenceSource(T, filter_hz), SecondDifferenceSource(T, filter_hz)
    peak_fixed = 0.0
    for i, k in enumerate(ticks):
        q = angle(k * T)
        dt = (k - ticks[i - 1]) * T if i else T
        est.update(q, dt_s=dt)
        fixed.update(q)
        if i >= (150 if filter_hz else 2):  # the filter settled on its start-up
            np.testing.assert_allclose(est.qdd, accel, rtol=1e-3 if filter_hz else 1e-6)
            chord = (q - angle(ticks[i - 1] * T)) / dt
            np.testing.assert_allclose(est.qd, chord, rtol=1e-9)
        if i >= 200:
            peak_fixed = max(peak_fixed, np.max(np.abs(fixed.qdd) / np.abs(accel)))
    assert peak_fixed > 10  # the gap read as one period: tens of times the acceleration


def test_the_estimator_bank_across_a_gap_against_the_plant():
    """A lockstep recording with GAP samples taken out: every velocity and acceleration
    estimate after the gap against the plant's truth, and the fixed period beside it."""
    rec = record(0.6, T)
    k0 = 300
    keep = list(range(k0 + 1)) + list(range(k0 + GAP, len(rec.q)))
    banks = {}
    for name, timed in (("timed", True), ("fixed", False)):
        bank = EstimatorBank(T, radius=(rec.radius, rec.radius), base_angle=rec.base_angle)
        sd = SecondDifferenceSource(T)
        err_qd, peak_qdd = 0.0, 0.0
        tau = rec.tau_before
        for i, k in enumerate(keep):
            dt = (k - keep[i - 1]) * T if i and timed else None
            q, acc = np.ascontiguousarray(rec.q[k]), np.ascontiguousarray(rec.accel[k])
            bank.step(q, acc, np.ascontiguousarray(tau[k]), dt)
            sd.update(q, dt_s=dt)
            if k > k0 + GAP + 5:  # after the gap, past the one sample that spans it
                true = rec.qd_true[k]
                err_qd = max(err_qd, *(np.max(np.abs(v - true)) for v in
                                       (sd.qd, bank.ekf_k.x[:, 2:4], bank.ekf_d.x[:, 2:4])))
            if k >= k0 + GAP:
                peak_qdd = max(peak_qdd, *(np.max(np.abs(v)) for v in (
                    bank.second_difference.qdd, bank.accelerometer.qdd, bank.ekf_k.qdd,
                    bank.ekf_d.qdd)))
        banks[name] = err_qd, peak_qdd
    speed = np.max(np.abs(rec.qd_true))
    true_qdd = np.max(np.abs(rec.qdd_true))
    err_qd, peak_qdd = banks["timed"]
    assert err_qd < 0.25 * speed, (err_qd, speed)
    assert peak_qdd < 3 * true_qdd, (peak_qdd, true_qdd)
    fixed_err, fixed_qdd = banks["fixed"]
    assert fixed_qdd > 10 * true_qdd and fixed_err > err_qd  # the fixed period's spike


def test_the_predictor_across_a_gap_extrapolates_the_line_not_the_gap():
    slope, y0 = 0.7, 0.1  # y = y0 + slope k: the scheme is exact on lines
    timed, fixed = AdamsMoultonPredictor((1,)), AdamsMoultonPredictor((1,))
    for k in range(10):
        timed.update([y0 + slope * k])
        fixed.update([y0 + slope * k])
    k = 9 + GAP
    out = timed.update([y0 + slope * k], steps=GAP)[0]
    assert out == pytest.approx(y0 + slope * (k + 1), rel=1e-12)
    counterfactual = fixed.update([y0 + slope * k])[0] - (y0 + slope * (k + 1))
    assert abs(counterfactual) > 10 * slope  # the gap's rise read as one period's slope
    held = timed.history.copy()
    assert timed.update([123.0], steps=0)[0] == pytest.approx(out)  # a repeat holds
    np.testing.assert_array_equal(timed.history, held)


def test_the_observer_holds_on_a_repeated_sample_and_steps_its_filter_across_a_gap():
    models = [controller_model("physical") for _ in range(2)]
    # g = 0: the signal is not fed back into the commands, so d is the perturbation itself
    obs = PerturbationObserver(models, np.zeros(3), T, gain=0.0, filter_hz=20.0, lag=1.0)
    q, qdd_c = np.array([[0.3, 1.2], [0.5, 1.0]]), np.zeros((2, 2))
    perturbation = np.array([[1.0, -2.0], [0.5, 3.0]])
    for _ in range(300):  # the filter settles on a constant perturbation
        obs.update(q, -perturbation, qdd_c, T)
    np.testing.assert_allclose(obs.delta, perturbation, rtol=1e-6)
    held = obs.delta.copy()
    obs.update(q, np.full((2, 2), 50.0), qdd_c, 0.0)  # a repeated sample: nothing new
    np.testing.assert_array_equal(obs.delta, held)
    obs.update(q, np.full((2, 2), 50.0), qdd_c, math.nan)  # nor one of unknown time
    np.testing.assert_array_equal(obs.delta, held)
    obs.update(q, -perturbation, qdd_c, GAP * T)  # the same perturbation after a gap
    np.testing.assert_allclose(obs.delta, perturbation, rtol=1e-6)


def test_lockstep_measurements_are_exactly_one_period_apart():
    io, _ = open_lockstep(RigDescription(), period_s=T)
    with io:
        io.configure()
        io.start()
        for _ in range(5):
            m = io.write(np.zeros((2, 2)))
            assert m.sample_dt_s == T


def test_after_samples_of_unknown_time_the_second_differences_hold_then_go_on():
    """Constant acceleration; two samples of unknown time (as RigIO gives after an answer it
    cannot place) in the middle of a gap: every estimate stays the acceleration."""
    accel = np.array([[2.0, -3.0], [1.5, 0.5]])

    def angle(k):
        t = k * T
        return 0.3 * t + 0.5 * accel * t * t

    rec_bank = EstimatorBank(T)
    source = SecondDifferenceSource(T)
    ticks = list(range(300)) + [310, 311] + list(range(312, 330))
    for i, k in enumerate(ticks):
        dt = math.nan if k in (310, 311) else T if i == 0 else (k - ticks[i - 1]) * T
        q = np.ascontiguousarray(angle(k))
        source.update(q, dt_s=dt)
        rec_bank.step(q, np.zeros((2, 2)), np.zeros((2, 2)), dt)
        if i >= 2:
            np.testing.assert_allclose(source.qdd, accel, rtol=1e-6)
            chord = (angle(k) - angle(ticks[i - 1])) / T
            if k not in (310, 311):
                np.testing.assert_allclose(source.qd, chord, rtol=1e-9)
        if i >= 250:  # the bank's second difference is filtered: settled on its start-up
            np.testing.assert_allclose(rec_bank.second_difference.qdd, accel, rtol=1e-3)

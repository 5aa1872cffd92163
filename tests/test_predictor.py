"""The Adams-Moulton predictor-corrector exactly as eqs 5-77..5-80, and its real order."""

from fractions import Fraction

import numpy as np
import pytest

from hil.control.predictor import (
    AdamsMoultonPredictor,
    am_correct,
    am_predict,
    am_predict_correct,
)


def test_predictor_and_corrector_against_hand_computed_values():
    # y_n .. y_{n-4} = 5, 3, 2, 7, 11
    # eq. 5-79: 5 + (55*5 - 114*3 + 96*2 - 46*7 + 9*11)/24 = 5 + (275-342+192-322+99)/24
    #         = 5 - 98/24 = 11/12
    ystar = Fraction(5) + Fraction(275 - 342 + 192 - 322 + 99, 24)
    assert ystar == Fraction(11, 12)
    assert am_predict(5.0, 3.0, 2.0, 7.0, 11.0) == pytest.approx(float(ystar), abs=1e-15)
    # eq. 5-80: 5 + (9*11/12 + 10*5 - 24*3 + 6*2 - 7)/24 = 5 + (33/4 - 17)/24 = 5 - 35/96
    corrected = Fraction(5) + (9 * ystar + 50 - 72 + 12 - 7) / 24
    assert corrected == Fraction(445, 96)
    assert am_correct(float(ystar), 5.0, 3.0, 2.0, 7.0) == pytest.approx(445 / 96, abs=1e-15)
    assert am_predict_correct(np.array([5.0, 3.0, 2.0, 7.0, 11.0])) == pytest.approx(445 / 96)


def test_eqs_5_79_5_80_are_eqs_5_77_5_78_with_backward_differences():
    """The collected weights equal the Adams formulas with y'_k = (y_k - y_{k-1}) / h for
    any h (the step cancels)."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        y = rng.standard_normal(5)  # y_n .. y_{n-4}
        h = rng.uniform(1e-4, 1e-2)
        d = [(y[k] - y[k + 1]) / h for k in range(4)]  # y'_n .. y'_{n-3}
        pred = y[0] + h / 24 * (55 * d[0] - 59 * d[1] + 37 * d[2] - 9 * d[3])  # eq. 5-77
        assert am_predict(*y) == pytest.approx(pred, rel=1e-9, abs=1e-12)
        dnext = (pred - y[0]) / h
        corr = y[0] + h / 24 * (9 * dnext + 19 * d[0] - 5 * d[1] + d[2])  # eq. 5-76
        assert am_correct(pred, *y[:4]) == pytest.approx(corr, rel=1e-9, abs=1e-12)


def test_exact_on_linear_signals():
    rng = np.random.default_rng(4)
    for _ in range(20):
        a, b = rng.uniform(-10, 10, 2)
        n = 7
        hist = np.array([a + b * (n - k) for k in range(5)])
        assert am_predict(*hist) == pytest.approx(a + b * (n + 1), rel=1e-12, abs=1e-12)
        assert am_predict_correct(hist) == pytest.approx(a + b * (n + 1), rel=1e-12, abs=1e-12)


def test_not_exact_on_a_quadratic_the_real_order():
    """y = c t^2 sampled at h: the predictor is low by c h^2, the corrector by 11/8 c h^2
    (docs/control.md): with backward differences the scheme is first order."""
    c, h, n = 3.0, 1e-3, 10
    hist = np.array([c * ((n - k) * h) ** 2 for k in range(5)])
    true = c * ((n + 1) * h) ** 2
    assert am_predict(*hist) - true == pytest.approx(-c * h * h, rel=1e-6)
    assert am_predict_correct(hist) - true == pytest.approx(-11 / 8 * c * h * h, rel=1e-6)


def test_streaming_predictor_leads_a_ramp_by_one_sample():
    p = AdamsMoultonPredictor(shape=(2, 2))
    slope = np.array([[1.0, -2.0], [0.5, 3.0]])
    for k in range(10):
        out = p.update(slope * k).copy()
    np.testing.assert_allclose(out, slope * 10, rtol=1e-12)

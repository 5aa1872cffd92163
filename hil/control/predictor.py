"""The Adams-Moulton predictor-corrector of the perturbation observer (thesis 5.4).

The thesis writes the Adams-Bashforth/Adams-Moulton pair (eqs 5-75, 5-76) for the observer
signal y = Delta qdd with the derivatives replaced by backward differences,
y'_k = (y_k - y_{k-1}) / h (eq. 5-78). The step h then cancels, leaving (n: newest sample):

    predictor (5-79):  y*_{n+1} = y_n + (55 y_n - 114 y_{n-1} + 96 y_{n-2} - 46 y_{n-3}
                                          + 9 y_{n-4}) / 24
    corrector (5-80):  y_{n+1}  = y_n + (9 y*_{n+1} + 10 y_n - 24 y_{n-1} + 6 y_{n-2}
                                          - y_{n-3}) / 24

Its real order: the Adams formulas are exact for polynomials of degree 3 *in the derivative*,
but a backward difference is itself exact only when y is linear. So the scheme extrapolates
linear signals exactly (the weights of each formula sum to one step of the slope) and is
wrong already for a quadratic: for y = c t^2 the predictor is low by c h^2 and the corrector
by 11/8 c h^2 (plain linear extrapolation 2 y_n - y_{n-1} is low by 2 c h^2). It is a
first-order predictor with a large noise gain: the predictor's weights
(79, -114, 96, -46, 9)/24 amplify white noise by 7.3, predictor + corrector
(2.651, -2.781, 1.750, -0.760, 0.141) by 4.3, so it is meant for the filtered observer
signal. We implement it exactly as printed; the tests check eqs 5-79/5-80 by hand
and the exactness on linear signals, and show the quadratic error.

The history is one sample per period. A sample that comes n periods after the last (a
stall) enters as the n samples the period would have given on the straight line from the
last one to it (the newest HISTORY of them): the scheme, exact on lines, then extrapolates
that line's slope, not n times it; a repeated sample (n = 0) leaves the history as it is
(docs/estimation.md).
"""

import numpy as np
from numba import njit

HISTORY = 5  # samples the predictor needs: y_n .. y_{n-4}


@njit(cache=True, error_model="numpy")
def am_predict(y0, y1, y2, y3, y4):
    """Eq. 5-79: y*_{n+1} from y_n = y0, y_{n-1} = y1, ... y_{n-4} = y4."""
    return y0 + (55.0 * y0 - 114.0 * y1 + 96.0 * y2 - 46.0 * y3 + 9.0 * y4) / 24.0


@njit(cache=True, error_model="numpy")
def am_correct(ystar, y0, y1, y2, y3):
    """Eq. 5-80: y_{n+1} from the prediction ystar and y_n = y0 .. y_{n-3} = y3."""
    return y0 + (9.0 * ystar + 10.0 * y0 - 24.0 * y1 + 6.0 * y2 - y3) / 24.0


@njit(cache=True, error_model="numpy", inline="always")
def am_predict_correct(h):
    """Predict then correct from a history h[0] = y_n (newest) .. h[4] = y_{n-4}."""
    ystar = am_predict(h[0], h[1], h[2], h[3], h[4])
    return am_correct(ystar, h[0], h[1], h[2], h[3])


@njit(cache=True, error_model="numpy", inline="always")
def push_history(h, y):
    """Shift the history one sample back and put y in front (h[0] newest)."""
    for i in range(h.shape[0] - 1, 0, -1):
        h[i] = h[i - 1]
    h[0] = y


@njit(cache=True, error_model="numpy", inline="always")
def push_history_gap(h, y, n):
    """y comes n periods after h[0]: push the samples of those periods on the line from h[0]
    to y (y last); n = 1 is push_history, n <= 0 pushes nothing."""
    if n == 1:
        push_history(h, y)
        return
    y0 = h[0]
    for i in range(max(1, n - h.shape[0] + 1), n):
        push_history(h, y0 + (y - y0) * (i / n))
    if n > 0:
        push_history(h, y)


@njit(cache=True, error_model="numpy")
def predictor_block(hist, y, out, steps):
    """For every channel i: push y[i], `steps` periods after the last sample, into hist[i]
    and write the one-step-ahead value."""
    for i in range(y.shape[0]):
        push_history_gap(hist[i], y[i], steps)
        out[i] = am_predict_correct(hist[i])


class AdamsMoultonPredictor:
    """One-step-ahead prediction of every element of an array signal (e.g. [arm, joint]).

    The history starts at zero (the observer's own initial value), so the first outputs
    extrapolate a step from zero. `update(y)` returns the prediction of the next sample.
    """

    def __init__(self, shape=(2, 2)):
        self.shape = tuple(shape)
        n = int(np.prod(self.shape))
        self.history = np.zeros((n, HISTORY))
        self._y = np.zeros(n)
        self.out = np.zeros(self.shape)
        self._out = self.out.reshape(-1)

    def update(self, y, steps: int = 1) -> np.ndarray:
        """The prediction one period after the sample y, which came `steps` periods after
        the last one (hil.maths.filters.gap_steps: 0 for a repeated sample)."""
        self._y[:] = np.asarray(y, dtype=np.float64).reshape(-1)
        predictor_block(self.history, self._y, self._out, steps)
        return self.out

"""Second-order Butterworth low-pass filters in the thesis's convention (3.4.3, eq. 3-3):

    y(n) = b1 x(n) + b2 x(n-1) + b3 x(n-2) - a2 y(n-1) - a3 y(n-2)

designed from a cut-off f_c (Hz) and a sampling *period* T (s) by the bilinear transform
with the cut-off pre-warped (so the gain at f_c is exactly 1/sqrt 2). With k = tan(pi f_c T):

    b1 = b3 = k^2 / d,  b2 = 2 b1,  a2 = 2 (k^2 - 1) / d,  a3 = (1 - sqrt2 k + k^2) / d,
    d = 1 + sqrt2 k + k^2.

This reproduces Table 3-2 (T = 1 ms) and Table 5-2 (T = 6 ms: the table's "167 Hz" is
1/6 ms = 166.67 Hz, and only the period reproduces its digits) to their printed precision.

Across a gap in the samples (a stall: docs/estimation.md, "Samples with their own time") a
filter with these fixed coefficients steps once per nominal period the gap spans
(`gap_steps`), its input taken on the straight line from its last input to the new one
(`biquad_gap`); a repeated sample (dt 0), or one whose time is not known (dt NaN), steps
nothing and the output holds.
"""

import math

import numpy as np
from numba import njit

# Biquad state per channel: x(n-1), x(n-2), y(n-1), y(n-2).
S_X1, S_X2, S_Y1, S_Y2 = range(4)


def butterworth2(cutoff_hz: float, period_s: float) -> tuple[float, float, float, float, float]:
    """(b1, b2, b3, a2, a3) of a second-order Butterworth low-pass (module docstring)."""
    if not period_s > 0:
        raise ValueError(f"period_s must be > 0, got {period_s}")
    nyquist = 0.5 / period_s
    if not 0 < cutoff_hz < nyquist:
        raise ValueError(f"cutoff_hz must be in (0, {nyquist:g}) Hz (Nyquist for a "
                         f"{period_s * 1e3:g} ms period), got {cutoff_hz}")
    k = math.tan(math.pi * cutoff_hz * period_s)
    d = 1.0 + math.sqrt(2.0) * k + k * k
    b1 = k * k / d
    return b1, 2.0 * b1, b1, 2.0 * (k * k - 1.0) / d, (1.0 - math.sqrt(2.0) * k + k * k) / d


@njit(cache=True, error_model="numpy", inline="always")
def biquad_step(coef, state, x):
    """One sample through eq. 3-3; coef = (b1, b2, b3, a2, a3), state updated in place."""
    y = (coef[0] * x + coef[1] * state[S_X1] + coef[2] * state[S_X2]
         - coef[3] * state[S_Y1] - coef[4] * state[S_Y2])
    state[S_X2] = state[S_X1]
    state[S_X1] = x
    state[S_Y2] = state[S_Y1]
    state[S_Y1] = y
    return y


# Steps of the nominal period a fixed-coefficient recursion makes across one gap at most
# (CHOSEN: the 20 Hz filters of 3.4.3 have forgotten their state after a few tens of
# periods at 1 ms, and a gap this long faults the stale or deadline checks first).
MAX_GAP_STEPS = 128


@njit(cache=True, error_model="numpy", inline="always")
def gap_steps(dt, period):
    """How many nominal periods (`period`, s) a sample's time dt (s) spans for a recursion
    discretised at that period: 0 for a repeated sample (dt <= 0), -1 for a sample whose
    time is not known (dt NaN: the rates hold, the positions start again from it), else the
    nearest whole number, at least 1 and at most MAX_GAP_STEPS."""
    if dt != dt:
        return -1
    if dt <= 0.0:
        return 0
    if dt == period:
        return 1
    n = int(round(dt / period))
    return min(max(n, 1), MAX_GAP_STEPS)


@njit(cache=True, error_model="numpy", inline="always")
def biquad_gap(coef, state, x, n):
    """n periods of eq. 3-3 ending with input x, the inputs in between on the line from the
    last input to x; n = 1 is biquad_step, n <= 0 returns the held output."""
    if n == 1:
        return biquad_step(coef, state, x)
    if n <= 0:
        return state[S_Y1]
    x0 = state[S_X1]
    for i in range(1, n):
        biquad_step(coef, state, x0 + (x - x0) * (i / n))
    return biquad_step(coef, state, x)


@njit(cache=True, error_model="numpy")
def biquad_block(coef, state, x, y):
    """Filter each channel of the flat arrays x -> y (one sample each); state is n x 4."""
    for i in range(x.shape[0]):
        y[i] = biquad_step(coef, state[i], x[i])


@njit(cache=True, error_model="numpy")
def biquad_settle(state, value):
    """Put every channel at steady state for a constant input `value`."""
    for i in range(state.shape[0]):
        state[i, S_X1] = state[i, S_X2] = value[i]
        state[i, S_Y1] = state[i, S_Y2] = value[i]


class Butterworth2Filter:
    """A streaming second-order Butterworth on every element of an array (e.g. [arm, joint]).

    `update(x)` filters one sample per element and returns the filter's own output array
    (overwritten on the next call: copy it to keep it).
    """

    def __init__(self, cutoff_hz: float, period_s: float, shape=(2, 2)):
        self.cutoff_hz = cutoff_hz
        self.period_s = period_s
        self.coef = np.array(butterworth2(cutoff_hz, period_s))
        self.shape = tuple(shape)
        n = int(np.prod(self.shape))
        self.state = np.zeros((n, 4))
        self._x = np.zeros(n)
        self.y = np.zeros(self.shape)
        self._y = self.y.reshape(-1)

    def reset(self, value=0.0):
        """Start at steady state for a constant input (0 by default)."""
        self._x[:] = np.broadcast_to(np.asarray(value, dtype=np.float64), self.shape).ravel()
        biquad_settle(self.state, self._x)
        self._y[:] = self._x

    def update(self, x) -> np.ndarray:
        self._x[:] = np.asarray(x, dtype=np.float64).reshape(-1)
        biquad_block(self.coef, self.state, self._x, self._y)
        return self.y

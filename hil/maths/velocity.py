"""Joint velocity and acceleration from resolver positions: the backward and second
differences the thesis uses, over each sample's own time."""

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy", inline="always")
def second_difference_rate(q, q1, q2, h1, h2):
    """The second difference (rad/s^2) of q sampled h1 after q1, and q1 sampled h2 after q2
    (s): 2 ((q - q1) / h1 - (q1 - q2) / h2) / (h1 + h2), the rate of change of the backward
    difference at the middle of the two spans; for h1 = h2 the uniform formula
    (q - 2 q1 + q2) / h1^2, term for term."""
    if h1 == h2:
        return (q - 2.0 * q1 + q2) / (h1 * h1)
    return 2.0 * ((q - q1) / h1 - (q1 - q2) / h2) / (h1 + h2)


class BackwardDifference:
    """qd(k) = (q(k) - q(k-1)) / dt(k), element-wise, dt(k) the time of sample k after
    sample k-1 (s; the period T when not given); zero on the first sample; held on a
    repeated sample (dt = 0: no new information) and on one whose time is not known (dt
    NaN), from which the next difference is taken."""

    def __init__(self, period_s: float, shape=(2, 2)):
        if period_s <= 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.period_s = period_s
        self._last = None
        self.qd = np.zeros(shape)

    def update(self, q: np.ndarray, dt_s: float | None = None) -> np.ndarray:
        """The velocity (rad/s) at the angles q (rad) sampled dt_s (s) after the last ones."""
        dt = self.period_s if dt_s is None else dt_s
        if self._last is None:
            self._last = np.array(q, dtype=np.float64)
            dt = self.period_s
        elif dt != dt:
            self._last[...] = q
            return self.qd
        elif dt <= 0.0:
            return self.qd
        np.subtract(q, self._last, out=self.qd)
        self.qd /= dt
        self._last[...] = q
        return self.qd

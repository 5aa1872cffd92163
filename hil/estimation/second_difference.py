"""Joint acceleration from the resolvers alone (thesis eq. 5-72 / 5-81): the second backward
difference of the measured angle, then the 2nd-order Butterworth low-pass of 3.4.3:

    qdd_raw(n) = (q(n) - 2 q(n-1) + q(n-2)) / T^2,    qdd(n) = butter(qdd_raw)(n)

The raw difference is centred on n-1 (one period late) and amplifies the resolver's
quantisation by sqrt(6)/T^2; the filter takes that out at the price of its group delay
(about sqrt(2)/(2 pi f_c) at low frequency). The first two ticks give zero. Samples with
their own time (a stall): the non-uniform second difference (hil.maths.velocity), the
filter stepped once per period of a gap, a repeated sample held (docs/estimation.md).
"""

import numpy as np
from numba import njit

from hil.estimation.butterworth import coefficients
from hil.maths.filters import biquad_gap, gap_steps
from hil.maths.velocity import second_difference_rate

DEFAULT_CUTOFF_HZ = 20.0  # 5.5.3.1, test 1


@njit(cache=True, error_model="numpy", inline="always")
def second_difference_step(Q, count, C, S, q, T, out, dt, h):
    """One tick for every arm and joint: Q [arm, joint, 2] holds q(n-1), q(n-2); count: ticks
    seen (capped at 2); C (5) the filter coefficients; S [arm, joint, 4] the filter states;
    q [arm, joint] rad, sampled dt (s) after q(n-1); h (1,): the time of q(n-1) after
    q(n-2) (s); out [arm, joint] rad/s^2. A repeated sample (dt <= 0) changes nothing; after
    one whose time is not known (dt NaN: h becomes NaN) the estimate holds until both
    spacings are known again."""
    if count[0] == 0:
        dt = T
    elif dt != dt:  # its time not known: the rate holds until the spacings are known again
        for a in range(q.shape[0]):
            for j in range(q.shape[1]):
                Q[a, j, 0] = q[a, j]
        h[0] = dt
        return
    elif dt <= 0.0:
        return
    steps = gap_steps(dt, T)
    inv = 1.0 / (T * T)
    for a in range(q.shape[0]):
        for j in range(q.shape[1]):
            raw = 0.0
            if count[0] >= 2:
                if dt == T and h[0] == T:
                    raw = (q[a, j] - 2.0 * Q[a, j, 0] + Q[a, j, 1]) * inv
                else:
                    raw = second_difference_rate(q[a, j], Q[a, j, 0], Q[a, j, 1], dt, h[0])
            elif count[0] == 0:
                Q[a, j, 0] = q[a, j]
            Q[a, j, 1] = Q[a, j, 0]
            Q[a, j, 0] = q[a, j]
            if raw == raw:  # NaN after a sample of unknown time: the estimate holds
                out[a, j] = biquad_gap(C, S[a, j], raw, steps)
    h[0] = dt
    if count[0] < 2:
        count[0] += 1


class SecondDifference:
    """Filtered second difference of the joint angles [arm, joint]: update(q) per tick."""

    def __init__(self, period_s: float, cutoff_hz: float = DEFAULT_CUTOFF_HZ, n_arms: int = 2):
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.period_s = period_s
        self.cutoff_hz = cutoff_hz
        self.coefficients = coefficients(cutoff_hz, period_s)
        self._q = np.zeros((n_arms, 2, 2))
        self._count = np.zeros(1)  # ticks seen, capped (float: packs with the rest)
        self._filter = np.zeros((n_arms, 2, 4))
        self.qdd = np.zeros((n_arms, 2))
        self._h = np.array([period_s])  # time of the last sample after the one before (s)

    def update(self, q, dt_s: float | None = None) -> np.ndarray:
        """Feed the measured angles (rad), sampled dt_s (s; None: one period) after the last
        ones; returns the filtered acceleration (rad/s^2)."""
        q = np.asarray(q, dtype=np.float64)
        if q.shape != self.qdd.shape:
            raise ValueError(f"q: must be [arm, joint] of shape {self.qdd.shape}, got {q.shape}")
        second_difference_step(self._q, self._count, self.coefficients, self._filter, q,
                               self.period_s, self.qdd,
                               self.period_s if dt_s is None else float(dt_s), self._h)
        return self.qdd

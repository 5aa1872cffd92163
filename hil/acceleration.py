"""Joint velocity and acceleration from the resolver angles alone (5.3.3.1, eq. 5-72).

    qd(k)  = (q(k) - q(k-1)) / T                       (backward difference)
    qdd(k) = (q(k) - 2 q(k-1) + q(k-2)) / T^2          (second difference)

optionally through a second-order Butterworth (3.4.3): the second difference of 1e-5 rad
resolver counts at 1 ms is noisy by about 10 rad/s^2 per count. For motion under a torque
held over each period the second difference is the mean acceleration of the last two
periods, so its `lag` for the observer is 1.5 ticks (hil.control.observer).

This is the estimate stage of the loop until the EKFs (5.5) arrive: an estimator is any
object with `update(q) -> None` that fills `qd` and `qdd` ([arm, joint] arrays) and has a
`lag` in ticks; `ACCELERATION_SOURCES` maps setup names to factories.
"""

import numpy as np
from numba import njit

from hil.filters import biquad_step, butterworth2


@njit(cache=True, error_model="numpy")
def second_difference_kernel(q, q1, q2, n_seen, period, filt, filt_state, qd, qdd):
    """qd, qdd from q and the two previous samples q1, q2 (updated in place); until there
    are three samples the missing ones are taken equal to the first (zero rates)."""
    for a in range(2):
        for j in range(2):
            if n_seen == 0:
                q1[a, j] = q[a, j]
                q2[a, j] = q[a, j]
            elif n_seen == 1:
                q2[a, j] = q1[a, j]
            qd[a, j] = (q[a, j] - q1[a, j]) / period
            raw = (q[a, j] - 2.0 * q1[a, j] + q2[a, j]) / (period * period)
            if filt.shape[0]:
                raw = biquad_step(filt, filt_state[2 * a + j], raw)
            qdd[a, j] = raw
            q2[a, j] = q1[a, j]
            q1[a, j] = q[a, j]


class SecondDifference:
    """Backward-difference velocity and (optionally filtered) second-difference acceleration
    of both arms' joints."""

    lag = 1.5

    def __init__(self, period_s: float, filter_hz: float | None = None):
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.period_s = float(period_s)
        self.filt = np.array(butterworth2(filter_hz, period_s)) if filter_hz else np.zeros(0)
        self.filt_state = np.zeros((4, 4))
        self._q1 = np.zeros((2, 2))
        self._q2 = np.zeros((2, 2))
        self._seen = 0
        self.qd = np.zeros((2, 2))
        self.qdd = np.zeros((2, 2))

    def update(self, q):
        """Feed the measured angles of this tick (rad)."""
        second_difference_kernel(q, self._q1, self._q2, self._seen, self.period_s, self.filt,
                                 self.filt_state, self.qd, self.qdd)
        self._seen = min(self._seen + 1, 2)


ACCELERATION_SOURCES = {"second-difference": SecondDifference}

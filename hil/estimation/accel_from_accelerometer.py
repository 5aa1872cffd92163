"""Joint acceleration from the accelerometers (thesis eq. 5-73 / 5-83):

    qdd = J^-1 (X_dd - J_d qd)

X_dd is the sensors' reading less their bias, rotated from link 2's frame to the base frame
(accel_model.joint_accel_from_accelerometers); qd is the backward difference of the resolver
angles, as in the thesis's 5.3.3.2; the result goes through the 2nd-order Butterworth of
3.4.3 (5.5.3.1 filtered methods 1 and 2 alike, 20 Hz in test 1). Near the straight elbow
(|sin q2| < 1e-3) J has no inverse and the last raw value is held. qd is over each sample's
own time; a repeated sample (dt 0) holds the estimate, and across a gap the filter steps
once per period it spans (hil.maths.filters, docs/estimation.md).
"""

import numpy as np
from numba import njit

from hil.estimation.accel_model import joint_accel_from_accelerometers
from hil.estimation.butterworth import coefficients
from hil.estimation.ekf_kinematic import G_BX, G_BY, G_L1, G_RX, G_RY, arm_geometry
from hil.maths.filters import biquad_gap, gap_steps

DEFAULT_CUTOFF_HZ = 20.0  # 5.5.3.1, test 1


@njit(cache=True, error_model="numpy", inline="always")
def accelerometer_step(G, base_angle, Qprev, count, C, S, raw, q, accel, T, out, dt):
    """One tick for every arm: G [arm] geometry rows (l1, r_x, r_y, b_x, b_y); Qprev [arm,
    joint] the last angles; raw [arm, joint] the last unfiltered estimate (held at the
    singularity); q [arm, joint] rad, sampled dt (s) after Qprev; accel [arm, (x, y)] m/s^2;
    out [arm, joint] rad/s^2. A repeated sample (dt <= 0) changes nothing; one whose time is
    not known (dt NaN) only becomes Qprev."""
    if count[0] == 0:
        dt = T
    elif dt != dt:  # its time not known: the estimate holds, the next qd is from here
        Qprev[:, :] = q
        return
    elif dt <= 0.0:
        return
    steps = gap_steps(dt, T)
    for a in range(q.shape[0]):
        g = G[a]
        if count[0] == 0:
            Qprev[a, 0] = q[a, 0]
            Qprev[a, 1] = q[a, 1]
        q1d = (q[a, 0] - Qprev[a, 0]) / dt
        q2d = (q[a, 1] - Qprev[a, 1]) / dt
        r1, r2 = joint_accel_from_accelerometers(g[G_L1], g[G_RX], g[G_RY], base_angle[a],
                                                 q[a, 0], q[a, 1], q1d, q2d,
                                                 accel[a, 0] - g[G_BX], accel[a, 1] - g[G_BY])
        if np.isfinite(r1) and np.isfinite(r2):
            raw[a, 0] = r1
            raw[a, 1] = r2
        Qprev[a, 0] = q[a, 0]
        Qprev[a, 1] = q[a, 1]
        for j in range(2):
            out[a, j] = biquad_gap(C, S[a, j], raw[a, j], steps)
    count[0] = 1


class AccelerometerAcceleration:
    """Eq. 5-73 for every arm: update(q, accel) per tick.

    l1, radius_x, radius_y, bias: as EkfKinematic's; base_angle: each arm's base-frame angle
    of its q1 = 0 direction (rad; the result does not depend on it, the rotation does).
    """

    def __init__(self, period_s: float, l1, radius_x, radius_y, bias=None, base_angle=0.0,
                 cutoff_hz: float = DEFAULT_CUTOFF_HZ, n_arms: int = 2):
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.period_s = period_s
        self.geometry = arm_geometry(l1, radius_x, radius_y, bias, n_arms)
        self.base_angle = np.ascontiguousarray(np.broadcast_to(
            np.asarray(base_angle, dtype=np.float64), (n_arms,)))
        self.coefficients = coefficients(cutoff_hz, period_s)
        self._q = np.zeros((n_arms, 2))
        self._count = np.zeros(1)  # ticks seen, capped (float: packs with the rest)
        self._filter = np.zeros((n_arms, 2, 4))
        self.raw = np.zeros((n_arms, 2))
        self.qdd = np.zeros((n_arms, 2))

    def update(self, q, accel, dt_s: float | None = None) -> np.ndarray:
        """Feed angles [arm, joint] (rad) and readings [arm, (x, y)] (m/s^2) sampled dt_s (s;
        None: one period) after the last ones; returns qdd."""
        q = np.asarray(q, dtype=np.float64)
        accel = np.asarray(accel, dtype=np.float64)
        if q.shape != self.qdd.shape or accel.shape != self.qdd.shape:
            raise ValueError(f"q and accel: must be of shape {self.qdd.shape}, got {q.shape} "
                             f"and {accel.shape}")
        accelerometer_step(self.geometry, self.base_angle, self._q, self._count,
                           self.coefficients, self._filter, self.raw, q, accel,
                           self.period_s, self.qdd,
                           self.period_s if dt_s is None else float(dt_s))
        return self.qdd

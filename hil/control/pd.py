"""Joint PD (proportional + velocity feedback) controller, thesis appendix C.

For an inertia J, a damping ratio zeta and a 5 % settling time ts (eq. C-4, ts = 3/(zeta wn)):
wn = 3/(zeta ts), K = wn^2 J, B = 2 zeta sqrt(K J)  (eqs C-5..C-7).
"""

import math
from dataclasses import dataclass

import numpy as np


def pd_gains(inertia: float, zeta: float, settling_time: float) -> tuple[float, float]:
    """(K in N m/rad, B in N m s/rad) for one joint of inertia kg m^2."""
    if inertia <= 0 or zeta <= 0 or settling_time <= 0:
        raise ValueError(f"inertia, zeta and settling_time must be > 0, got "
                         f"{inertia}, {zeta}, {settling_time}")
    wn = 3.0 / (zeta * settling_time)
    k = wn * wn * inertia
    return k, 2.0 * zeta * math.sqrt(k * inertia)


def pd_torque(k, b, q, qd, q_d, qd_d):
    """tau = K (q_d - q) + B (qd_d - qd), element-wise (N m)."""
    return k * (q_d - q) + b * (qd_d - qd)


@dataclass
class JointPD:
    """PD on every joint of both arms; K and B are [arm, joint] arrays."""

    k: np.ndarray
    b: np.ndarray

    @classmethod
    def design(cls, inertia: np.ndarray, zeta: float, settling_time: float) -> "JointPD":
        """Gains from each joint's inertia ([arm, joint], kg m^2) by appendix C."""
        gains = [pd_gains(float(j), zeta, settling_time) for j in np.ravel(inertia)]
        k = np.array([g[0] for g in gains]).reshape(np.shape(inertia))
        b = np.array([g[1] for g in gains]).reshape(np.shape(inertia))
        return cls(k, b)

    def torque(self, q, qd, q_d, qd_d=0.0) -> np.ndarray:
        return pd_torque(self.k, self.b, q, qd, q_d, qd_d)

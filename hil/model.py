"""The controller's model of an arm: its own estimate of the physical parameters.

This is deliberately separate from the stand-in's true parameters (firmware_sim.params):
the controller knows only what the lab measured (Table D-3, D-1), and the gap between the
two is what the perturbation observer compensates.
"""

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ArmModel:
    """Physical parameters as the controller believes them (SI units)."""

    l1: float = 0.2207  # m, Table D-3
    l2: float = 0.1603
    m1: float = 5.38  # kg
    m2: float = 4.05
    a1: float = 0.173  # m
    a2: float = 0.0984
    I1: float = 0.138841  # kg m^2
    I2: float = 0.039523
    Jr1: float = 0.084  # rotor inertias, Table D-1
    Jr2: float = 0.009
    tau_max: tuple[float, float] = (88.2, 9.8)  # N m
    f_coulomb: tuple[float, float] = (4.41, 0.98)  # N m, Table D-1's maximum friction

    def inertia_constants(self) -> tuple[float, float, float]:
        """(alpha, beta, gamma): M11 = alpha + beta + 2 gamma cos q2, M12 = beta + gamma cos q2,
        M22 = beta."""
        alpha = self.I1 + self.Jr1 + self.m1 * self.a1 ** 2 + self.m2 * self.l1 ** 2
        beta = self.I2 + self.Jr2 + self.m2 * self.a2 ** 2
        return alpha, beta, self.m2 * self.l1 * self.a2

    def joint_inertia(self, q2: float) -> tuple[float, float]:
        """Diagonal of M(q) (kg m^2): the inertia each joint sees with the other one held."""
        alpha, beta, gamma = self.inertia_constants()
        return alpha + beta + 2 * gamma * math.cos(q2), beta

    def worst_case_joint_inertia(self) -> tuple[float, float]:
        """The largest diagonal of M over all poses (elbow straight, q2 = 0)."""
        return self.joint_inertia(0.0)

"""True physical parameters of the rig, as the stand-in's plant uses them.

Every number is from the thesis (reference text, appendix D) unless marked CHOSEN; the
choices are explained in docs/standin.md. The controller in `hil` keeps its own, separate,
*estimated* model: the difference between the two is what the perturbation observer is for.
"""

from dataclasses import dataclass, field, replace

import numpy as np

GRAVITY = 9.80665  # m/s^2, used only to express accelerometer ranges in g


@dataclass(frozen=True)
class ArmParams:
    """Rigid-body, rotor and friction parameters of one 2-DOF planar arm (SI units).

    Link i: kinematic length l_i (joint axis to next joint axis / end-effector), mass m_i,
    centre of mass at a_i from its own joint along the link, inertia I_i about its centre
    of mass. Jr1 turns with link 1 (absolute angle q1); Jr2, the elbow rotor, turns with
    link 2 (absolute angle q1 + q2), its stator rides on link 1.
    """

    l1: float = 0.2207  # m, Table D-3
    l2: float = 0.1603  # m, Table D-3
    length1: float = 0.387  # m, physical length, Table D-3 (collision checks)
    length2: float = 0.251  # m, physical length, Table D-3
    m1: float = 5.38  # kg, Table D-3 (CHOSEN: includes the elbow motor's stator)
    m2: float = 4.05  # kg, Table D-3
    a1: float = 0.173  # m, Table D-3
    a2: float = 0.0984  # m, Table D-3
    I1: float = 0.138841  # kg m^2, Table D-3 (CHOSEN: excludes the elbow rotor's spin)
    I2: float = 0.039523  # kg m^2, Table D-3
    Jr1: float = 0.084  # kg m^2, RS0810 rotor, Table D-1 (printed "kgf m^2")
    Jr2: float = 0.009  # kg m^2, RS0408 rotor, Table D-1
    tau_max: tuple[float, float] = (88.2, 9.8)  # N m, Table D-1
    qd_max: tuple[float, float] = (3 * 2 * np.pi, 4.5 * 2 * np.pi)  # rad/s, Table D-1
    # Friction: Table D-1 gives only the maximum friction torque; we take it as the
    # stiction (breakaway) level, Coulomb at 80 % of it (CHOSEN) and a viscous term (CHOSEN).
    f_stiction: tuple[float, float] = (4.41, 0.98)  # N m, Table D-1
    f_coulomb: tuple[float, float] = (3.53, 0.78)  # N m, CHOSEN: 0.8 x stiction
    f_viscous: tuple[float, float] = (0.5, 0.05)  # N m s/rad, CHOSEN

    def with_payload_mass(self, mass: float) -> "ArmParams":
        """The arm with a point mass (kg) rigidly fixed at its end-effector (5.4.1, test 3)."""
        if mass < 0:
            raise ValueError(f"payload mass must be >= 0 kg, got {mass}")
        m2 = self.m2 + mass
        a2 = (self.m2 * self.a2 + mass * self.l2) / m2
        # Parallel-axis theorem: both bodies' inertia about the new centre of mass.
        i2 = self.I2 + self.m2 * (self.a2 - a2) ** 2 + mass * (self.l2 - a2) ** 2
        return replace(self, m2=m2, a2=a2, I2=i2)

    def without_friction(self) -> "ArmParams":
        return replace(self, f_stiction=(0.0, 0.0), f_coulomb=(0.0, 0.0), f_viscous=(0.0, 0.0))

    def vector(self) -> np.ndarray:
        """Packed parameters for the compiled dynamics (see dynamics.P_* indices)."""
        return np.array([self.l1, self.l2, self.m1, self.m2, self.a1, self.a2,
                         self.I1, self.I2, self.Jr1, self.Jr2], dtype=np.float64)


@dataclass(frozen=True)
class ArmPlacement:
    """Where an arm's base (joint-1 axis) sits in the common base frame; CHOSEN values."""

    base_xy: tuple[float, float]
    # Base-frame angle of the arm's q1 = 0 direction (rad).
    base_angle: float = 0.0


# CHOSEN: bases 0.40 m apart on x, the common origin midway, both arms' q1 = 0 along +x.
LEFT_PLACEMENT = ArmPlacement(base_xy=(-0.20, 0.0))
RIGHT_PLACEMENT = ArmPlacement(base_xy=(0.20, 0.0))


@dataclass(frozen=True)
class RigParams:
    """Both arms with their placement; index 0 is the Left arm, 1 the Right arm."""

    left: ArmParams = field(default_factory=ArmParams)
    right: ArmParams = field(default_factory=ArmParams)
    left_placement: ArmPlacement = LEFT_PLACEMENT
    right_placement: ArmPlacement = RIGHT_PLACEMENT

    @property
    def arms(self) -> tuple[ArmParams, ArmParams]:
        return (self.left, self.right)

    @property
    def placements(self) -> tuple[ArmPlacement, ArmPlacement]:
        return (self.left_placement, self.right_placement)

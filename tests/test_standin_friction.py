"""Stiction, Coulomb and viscous friction of the stand-in's joints (Table D-1 levels)."""

import numpy as np

from firmware_sim.params import ArmParams
from firmware_sim.plant import DualArmPlant, PlantConfig

ARM = ArmParams()


def run(tau, seconds=0.5):
    plant = DualArmPlant(PlantConfig())
    start = plant.q.copy()
    for _ in range(round(seconds / 1e-3)):
        plant.advance(tau, 1e-3)
    return plant, plant.q - start


def test_torque_below_stiction_leaves_every_joint_at_rest():
    # 95 % of each joint's stiction, on both joints of both arms at once.
    tau = 0.95 * np.array([ARM.f_stiction, [-ARM.f_stiction[0], -ARM.f_stiction[1]]])
    plant, moved = run(tau)
    np.testing.assert_array_equal(moved, 0.0)
    np.testing.assert_array_equal(plant.qd, 0.0)


def test_torque_above_stiction_moves_the_joint_in_its_direction():
    tau = np.zeros((2, 2))
    tau[0, 0] = 1.05 * ARM.f_stiction[0]
    tau[1, 1] = -1.05 * ARM.f_stiction[1]
    _, moved = run(tau)
    assert moved[0, 0] > 1e-3
    assert moved[1, 1] < -1e-3


def test_a_slipping_joint_decelerates_by_friction_and_sticks():
    """Spinning elbow, no torque: friction stops it, then it stays stopped."""
    plant = DualArmPlant(PlantConfig())
    plant.qd[1, 1] = 2.0
    for _ in range(3000):
        plant.advance(np.zeros((2, 2)), 1e-3)
    assert plant.qd[1, 1] == 0.0
    q_stop = plant.q[1, 1]
    for _ in range(200):
        plant.advance(np.zeros((2, 2)), 1e-3)
    assert plant.q[1, 1] == q_stop


def test_coulomb_deceleration_matches_the_closed_form():
    """Elbow alone (shoulder held by its stiction): qdd = -(Fc + b qd) / M22 until it stops.

    Closed form of m w' = -Fc - b w: w(t) = (w0 + Fc/b) e^(-b t/m) - Fc/b, stopping at
    t* = (m/b) ln(1 + b w0 / Fc).
    """
    plant = DualArmPlant(PlantConfig())
    w0 = 1.0
    plant.qd[0, 1] = w0
    m22 = ARM.I2 + ARM.Jr2 + ARM.m2 * ARM.a2 ** 2
    fc, b = ARM.f_coulomb[1], ARM.f_viscous[1]
    t_stop = m22 / b * np.log(1 + b * w0 / fc)
    t = 0.0
    while plant.qd[0, 1] > 0:
        plant.advance(np.zeros((2, 2)), 1e-4)
        t += 1e-4
    assert abs(t - t_stop) < 2e-4
    # The shoulder's holding torque stayed within stiction: it never moved.
    assert plant.qd[0, 0] == 0.0

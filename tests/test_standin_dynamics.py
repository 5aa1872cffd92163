"""The plant's rigid-body dynamics against independent computations: energy conservation,
finite differences of a Lagrangian written here from the links' geometry, and round trips."""

import math

import numpy as np
import pytest

from firmware_sim.dynamics import (
    forward_dynamics,
    inverse_dynamics,
    kinetic_energy,
    rigid_inverse,
)
from firmware_sim.params import ArmParams
from firmware_sim.plant import DualArmPlant, PlantConfig, StringPayload

ARM = ArmParams()


def lagrangian(q, qd, arm=ARM):
    """Kinetic energy from the centres of mass and absolute link angles (no M(q) used)."""
    phi1, phi2 = q[0], q[0] + q[1]
    w1, w2 = qd[0], qd[0] + qd[1]
    # Velocity of each centre of mass, differentiated by hand from its position.
    v1 = arm.a1 * w1 * np.array([-math.sin(phi1), math.cos(phi1)])
    v2 = (arm.l1 * w1 * np.array([-math.sin(phi1), math.cos(phi1)])
          + arm.a2 * w2 * np.array([-math.sin(phi2), math.cos(phi2)]))
    return (0.5 * arm.m1 * v1 @ v1 + 0.5 * arm.m2 * v2 @ v2
            + 0.5 * (arm.I1 + arm.Jr1) * w1 ** 2 + 0.5 * (arm.I2 + arm.Jr2) * w2 ** 2)


def euler_lagrange_torque(q0, qd0, qdd0, h=1e-6, dt=1e-5):
    """tau_i = d/dt dL/dqd_i - dL/dq_i along q(t) = q0 + qd0 t + qdd0 t^2 / 2, by central
    differences."""

    def dl_dqd(q, qd, i):
        e = np.eye(2)[i] * h
        return (lagrangian(q, qd + e) - lagrangian(q, qd - e)) / (2 * h)

    tau = np.zeros(2)
    for i in range(2):
        ahead = dl_dqd(q0 + qd0 * dt + 0.5 * qdd0 * dt ** 2, qd0 + qdd0 * dt, i)
        behind = dl_dqd(q0 - qd0 * dt + 0.5 * qdd0 * dt ** 2, qd0 - qdd0 * dt, i)
        e = np.eye(2)[i] * h
        dl_dq = (lagrangian(q0 + e, qd0) - lagrangian(q0 - e, qd0)) / (2 * h)
        tau[i] = (ahead - behind) / (2 * dt) - dl_dq
    return tau


def test_inverse_dynamics_matches_finite_differences_of_the_lagrangian():
    rng = np.random.default_rng(1)
    p = ARM.vector()
    for _ in range(20):
        q = rng.uniform(-math.pi, math.pi, 2)
        qd = rng.uniform(-4, 4, 2)
        qdd = rng.uniform(-30, 30, 2)
        expected = euler_lagrange_torque(q, qd, qdd)
        got = np.array(rigid_inverse(p, q[1], qd[0], qd[1], qdd[0], qdd[1]))
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


def test_kinetic_energy_matches_the_geometric_lagrangian():
    rng = np.random.default_rng(2)
    p = ARM.vector()
    for _ in range(20):
        q, qd = rng.uniform(-3, 3, 2), rng.uniform(-5, 5, 2)
        assert kinetic_energy(p, q[1], qd[0], qd[1]) == pytest.approx(lagrangian(q, qd),
                                                                      rel=1e-12)


def test_forward_then_inverse_returns_the_torque():
    rng = np.random.default_rng(3)
    for _ in range(20):
        q, qd, tau = rng.uniform(-3, 3, 2), rng.uniform(-5, 5, 2), rng.uniform(-20, 20, 2)
        qdd = forward_dynamics(ARM, q, qd, tau)
        np.testing.assert_allclose(inverse_dynamics(ARM, q, qd, qdd), tau, rtol=1e-12,
                                   atol=1e-12)


def total_energy(plant):
    return sum(kinetic_energy(plant._P[a], plant.q[a, 1], *plant.qd[a]) for a in range(2))


def test_energy_is_conserved_without_friction_or_torque_over_10_s():
    plant = DualArmPlant(PlantConfig(friction=False))
    plant.qd[:] = [[2.0, -3.0], [-1.5, 4.0]]
    e0 = total_energy(plant)
    zero = np.zeros((2, 2))
    for _ in range(10_000):
        plant.advance(zero, 1e-3)
    assert plant.t == pytest.approx(10.0)
    assert abs(total_energy(plant) - e0) / e0 < 1e-6
    # And it really moved: the joints swung through several turns.
    assert np.abs(plant.q - np.array(PlantConfig().q0)).max() > 10.0


def test_energy_balance_with_a_stretched_string_payload():
    """The string is a spring-damper: without damping, kinetic + spring energy is conserved."""
    payload = StringPayload(stiffness=50.0, damping=0.0, rest_length=0.30)
    plant = DualArmPlant(PlantConfig(friction=False, payload=payload))
    plant.qd[:] = [[1.0, -2.0], [0.5, 1.5]]

    def energy():
        d = np.linalg.norm(plant.ee_position(1) - plant.ee_position(0))
        stretch = max(0.0, d - payload.rest_length)
        return total_energy(plant) + 0.5 * payload.stiffness * stretch ** 2

    e0 = energy()
    stretched = 0
    for _ in range(3000):
        plant.advance(np.zeros((2, 2)), 1e-3)
        stretched += np.linalg.norm(plant.ee_position(1) - plant.ee_position(0)) > 0.30
        assert energy() == pytest.approx(e0, rel=1e-5)
    assert stretched > 100  # the string did pull


def test_extra_mass_at_the_end_effector_adds_its_point_inertia():
    """Parallel-axis check: with q2 = 0 the elbow sees I2 + Jr2 + m2 a2^2 + m l2^2."""
    mass = 1.5
    heavy = ARM.with_payload_mass(mass)
    p0, p1 = ARM.vector(), heavy.vector()
    qd = (0.0, 1.0)  # elbow spinning alone: T = 1/2 M22 w^2
    extra = 2 * (kinetic_energy(p1, 0.0, *qd) - kinetic_energy(p0, 0.0, *qd))
    assert extra == pytest.approx(mass * ARM.l2 ** 2, rel=1e-12)


def test_torque_saturates_at_the_motor_maxima():
    plant = DualArmPlant(PlantConfig(friction=False))
    plant.advance(np.array([[500.0, -500.0], [-500.0, 500.0]]), 1e-3)
    np.testing.assert_array_equal(plant.tau, [[88.2, -9.8], [-88.2, 9.8]])

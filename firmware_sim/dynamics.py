"""Rigid-body dynamics of one planar 2-DOF direct-drive arm, derived from its Lagrangian.

Generalised coordinates: q1 (shoulder, absolute) and q2 (elbow, relative to link 1).
With the absolute link angles phi1 = q1 and phi2 = q1 + q2 the kinetic energy is

    T = 1/2 (I1 + Jr1 + m1 a1^2) q1d^2
      + 1/2 m2 |v_c2|^2 + 1/2 (I2 + Jr2) (q1d + q2d)^2,
    |v_c2|^2 = l1^2 q1d^2 + a2^2 (q1d + q2d)^2 + 2 l1 a2 q1d (q1d + q2d) cos q2,

(Jr1 the shoulder rotor, Jr2 the elbow rotor, which turns with link 2). Gravity acts out of
the plane, so there is no potential energy. Lagrange's equations give tau = M(q) qdd + V(q, qd):

    alpha = I1 + Jr1 + m1 a1^2 + m2 l1^2,  beta = I2 + Jr2 + m2 a2^2,  gamma = m2 l1 a2
    M = [[alpha + beta + 2 gamma c2, beta + gamma c2],
         [beta + gamma c2,           beta          ]]
    V = [-gamma s2 (2 q1d q2d + q2d^2),  gamma s2 q1d^2]

Thesis eq. A-21/A-24 prints the m2 l1^2 term of M11 as "l1^2 m1": a misprint (a point mass
at the elbow must carry link 2's mass); the tests check M against finite differences of T.

The compiled functions are inlined into their callers (`inline="always"`): the plant calls
them a hundred times per control tick, and a numba call that passes arrays costs more than
the few multiplications inside. The `*_at` forms take the elbow's cosine and sine, so an
integrator that needs both M and V at one pose evaluates the trigonometry once.
"""

import math

import numpy as np
from numba import njit

# Indices into the packed parameter vector of ArmParams.vector().
P_L1, P_L2, P_M1, P_M2, P_A1, P_A2, P_I1, P_I2, P_JR1, P_JR2 = range(10)


@njit(cache=True, error_model="numpy", inline="always")
def inertia_constants(p):
    """(alpha, beta, gamma) of the module docstring, kg m^2."""
    alpha = p[P_I1] + p[P_JR1] + p[P_M1] * p[P_A1] ** 2 + p[P_M2] * p[P_L1] ** 2
    beta = p[P_I2] + p[P_JR2] + p[P_M2] * p[P_A2] ** 2
    gamma = p[P_M2] * p[P_L1] * p[P_A2]
    return alpha, beta, gamma


@njit(cache=True, error_model="numpy", inline="always")
def mass_matrix_at(alpha, beta, gamma, c2):
    """M(q) entries (m11, m12, m22) in kg m^2 from the inertia constants and cos q2."""
    return alpha + beta + 2.0 * gamma * c2, beta + gamma * c2, beta


@njit(cache=True, error_model="numpy", inline="always")
def mass_matrix(p, q2):
    """M(q) entries (m11, m12, m22) in kg m^2; depends on the elbow angle q2 only."""
    alpha, beta, gamma = inertia_constants(p)
    return mass_matrix_at(alpha, beta, gamma, math.cos(q2))


@njit(cache=True, error_model="numpy", inline="always")
def coriolis_centrifugal_at(gamma, s2, q1d, q2d):
    """V(q, qd) = (v1, v2) in N m from gamma and sin q2."""
    return -gamma * s2 * (2.0 * q1d * q2d + q2d * q2d), gamma * s2 * q1d * q1d


@njit(cache=True, error_model="numpy", inline="always")
def coriolis_centrifugal(p, q2, q1d, q2d):
    """V(q, qd) = (v1, v2) in N m."""
    return coriolis_centrifugal_at(p[P_M2] * p[P_L1] * p[P_A2], math.sin(q2), q1d, q2d)


@njit(cache=True, error_model="numpy", inline="always")
def rigid_forward(p, q2, q1d, q2d, tau1, tau2):
    """qdd solving M qdd = tau - V (rad/s^2); tau is every torque acting on the joints."""
    m11, m12, m22 = mass_matrix(p, q2)
    v1, v2 = coriolis_centrifugal(p, q2, q1d, q2d)
    r1 = tau1 - v1
    r2 = tau2 - v2
    det = m11 * m22 - m12 * m12
    return (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det


@njit(cache=True, error_model="numpy", inline="always")
def rigid_inverse(p, q2, q1d, q2d, q1dd, q2dd):
    """tau = M qdd + V (N m)."""
    m11, m12, m22 = mass_matrix(p, q2)
    v1, v2 = coriolis_centrifugal(p, q2, q1d, q2d)
    return m11 * q1dd + m12 * q2dd + v1, m12 * q1dd + m22 * q2dd + v2


@njit(cache=True, error_model="numpy", inline="always")
def kinetic_energy(p, q2, q1d, q2d):
    """T = 1/2 qd^T M qd (J)."""
    m11, m12, m22 = mass_matrix(p, q2)
    return 0.5 * (m11 * q1d * q1d + 2.0 * m12 * q1d * q2d + m22 * q2d * q2d)


@njit(cache=True, error_model="numpy", inline="always")
def point_on_link2(p, base_x, base_y, base_angle, q1, q2, r):
    """Base-frame position (x, y) of the point at distance r along link 2 from the elbow."""
    phi1 = base_angle + q1
    phi2 = phi1 + q2
    return (base_x + p[P_L1] * math.cos(phi1) + r * math.cos(phi2),
            base_y + p[P_L1] * math.sin(phi1) + r * math.sin(phi2))


@njit(cache=True, error_model="numpy", inline="always")
def point_jacobian(p, base_angle, q1, q2, r):
    """Jacobian (j11, j12, j21, j22) of point_on_link2 with respect to (q1, q2)."""
    phi1 = base_angle + q1
    phi2 = phi1 + q2
    s1, c1 = math.sin(phi1), math.cos(phi1)
    s12, c12 = math.sin(phi2), math.cos(phi2)
    l1 = p[P_L1]
    return -l1 * s1 - r * s12, -r * s12, l1 * c1 + r * c12, r * c12


def forward_dynamics(params, q, qd, tau):
    """qdd (rad/s^2) of an arm with parameters `params` (ArmParams) under joint torques tau.

    Rigid body only: friction is a separate torque (see friction.py); add it to tau.
    """
    p = params.vector()
    return np.array(rigid_forward(p, q[1], qd[0], qd[1], tau[0], tau[1]))


def inverse_dynamics(params, q, qd, qdd):
    """Joint torques (N m) that give acceleration qdd at (q, qd), rigid body only."""
    p = params.vector()
    return np.array(rigid_inverse(p, q[1], qd[0], qd[1], qdd[0], qdd[1]))

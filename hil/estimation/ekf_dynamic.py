"""EKF-D: joint acceleration from resolvers and accelerometers with the jerk taken from the
dynamic model and the commanded torque (thesis 5.5.2 and appendix I.2).

The state and outputs are EKF-K's. The acceleration states follow the model's jerk instead
of white noise: with tau = M(q2) qdd + N(q2, qd) (N: Coriolis, centrifugal, Coulomb friction)

    jerk = d/dt [M^-1 (tau - N)] = M^-1 (tau_d - M' a_m q2d - N_q q2d - N_v qdd),
    a_m = M^-1 (tau - N),   M' = dM/dq2,   N_q = dN/dq2,   N_v = dN/dqd,

where qdd is the state's acceleration (as in the thesis's I-59) and tau_d the torque rate,
taken as the backward difference of the commanded torque over one period (so T M^-1 tau_d is
exactly the step M^-1 (tau(n) - tau(n-1)) that a torque change makes in the acceleration).
Coulomb friction has no derivative away from zero velocity. The model is the regressor form
of eq. 4-18 / I-44 with a parameter row per joint (k for joint 1, n for joint 2):

    M = [[k1 + k2 + 2 k3 c2, k2 + k3 c2], [n1 + n2 c2, n1]]
    N = [-s2 (2 k4 q1d q2d + k5 q2d^2) + k6 sgn q1d,  n3 s2 q1d^2 + n4 sgn q2d]

(k = phi[0, :6], (n1, n2, n3, n4) = phi[1, (1, 2, 4, 5)]); M need not be symmetric, as
identified rows are not. Transition over a period with the jerk held:
x(n+1) = Phi(T) x + Gamma(T) jerk(x, u), Jacobian F = Phi + Gamma djerk/dx, which this module
derives (jerk_jacobian) in place of the thesis's I-47..I-68. A sample dt = n T after the last
is predicted over n such periods (the torque held after the first), a repeated one not at all
(docs/estimation.md). Misprints found there: I-50
dmdx2 (sign of the first term), I-51 (dmdx2 for mdx2 in all four entries, 2 k1 for k1 + k2 in
m22ix2), I-63 dn2x2 (s2 for c2 in the second term), I-58 (the minus sign of e dropped),
I-70 (T Mdot^-1 twice, the second is T M^-1), I-77 (P propagated with a, not p(n)).
"""

import math

import numpy as np
from numba import njit

from hil.estimation.ekf import predict_covariance
from hil.estimation.ekf_kinematic import (
    DEFAULT_P0,
    N_STATES,
    THESIS_Q,
    THESIS_R,
    EkfKinematic,
    gather_output,
    initialise,
    jerk_input,
    output_update,
)


@njit(cache=True, error_model="numpy", inline="always")
def _sgn(v):
    return 1.0 if v > 0.0 else (-1.0 if v < 0.0 else 0.0)


@njit(cache=True, error_model="numpy", inline="always")
def model_acceleration(phi, q2, q1d, q2d, tau1, tau2):
    """a_m = M^-1 (tau - N) (rad/s^2) of the regressor model phi (2 x 6, eq. 4-18 layout)."""
    k1, k2, k3, k4, k5, k6 = phi[0, 0], phi[0, 1], phi[0, 2], phi[0, 3], phi[0, 4], phi[0, 5]
    n1, n2, n3, n4 = phi[1, 1], phi[1, 2], phi[1, 4], phi[1, 5]
    s2, c2 = math.sin(q2), math.cos(q2)
    m11, m12, m21, m22 = k1 + k2 + 2.0 * k3 * c2, k2 + k3 * c2, n1 + n2 * c2, n1
    r1 = tau1 - (-s2 * (2.0 * k4 * q1d * q2d + k5 * q2d * q2d) + k6 * _sgn(q1d))
    r2 = tau2 - (n3 * s2 * q1d * q1d + n4 * _sgn(q2d))
    det = m11 * m22 - m12 * m21
    return (m22 * r1 - m12 * r2) / det, (m11 * r2 - m21 * r1) / det


@njit(cache=True, error_model="numpy", inline="always")
def model_jerk(phi, x, tau1, tau2, taud1, taud2):
    """The model's jerk (rad/s^3) at state x under torque tau and torque rate taud."""
    k2, k3, k4, k5 = phi[0, 1], phi[0, 2], phi[0, 3], phi[0, 4]
    k1, n1, n2, n3 = phi[0, 0], phi[1, 1], phi[1, 2], phi[1, 4]
    q2, v1, v2, a1, a2 = x[1], x[2], x[3], x[4], x[5]
    s2, c2 = math.sin(q2), math.cos(q2)
    m11, m12, m21, m22 = k1 + k2 + 2.0 * k3 * c2, k2 + k3 * c2, n1 + n2 * c2, n1
    det = m11 * m22 - m12 * m21
    am1, am2 = model_acceleration(phi, q2, v1, v2, tau1, tau2)
    p1 = 2.0 * k4 * v1 * v2 + k5 * v2 * v2
    w1 = (taud1 - (-2.0 * k3 * s2 * am1 - k3 * s2 * am2) * v2 + c2 * p1 * v2
          - (-2.0 * k4 * s2 * v2 * a1 - s2 * (2.0 * k4 * v1 + 2.0 * k5 * v2) * a2))
    w2 = taud2 + n2 * s2 * am1 * v2 - n3 * c2 * v1 * v1 * v2 - 2.0 * n3 * s2 * v1 * a1
    return (m22 * w1 - m12 * w2) / det, (m11 * w2 - m21 * w1) / det


@njit(cache=True, error_model="numpy", inline="always")
def jerk_jacobian(phi, x, tau1, tau2, taud1, taud2, Jx):
    """d jerk / dx into Jx (2 x 6); returns the jerk too. Derivation in the module docstring:
    dj/dz = M^-1 (dw/dz - dM/dz j), with w = tau_d - M' a_m q2d - N_q q2d - N_v qdd."""
    k1, k2, k3, k4, k5 = phi[0, 0], phi[0, 1], phi[0, 2], phi[0, 3], phi[0, 4]
    n1, n2, n3 = phi[1, 1], phi[1, 2], phi[1, 4]
    q2, v1, v2, a1, a2 = x[1], x[2], x[3], x[4], x[5]
    s2, c2 = math.sin(q2), math.cos(q2)
    m11, m12, m21, m22 = k1 + k2 + 2.0 * k3 * c2, k2 + k3 * c2, n1 + n2 * c2, n1
    det = m11 * m22 - m12 * m21
    i11, i12, i21, i22 = m22 / det, -m12 / det, -m21 / det, m11 / det
    d11, d12, d21 = -2.0 * k3 * s2, -k3 * s2, -n2 * s2  # M' (d22 = 0)
    e11, e12, e21 = -2.0 * k3 * c2, -k3 * c2, -n2 * c2  # M''
    p1 = 2.0 * k4 * v1 * v2 + k5 * v2 * v2
    nq1, nq2 = -c2 * p1, n3 * c2 * v1 * v1  # dN/dq2
    nqq1, nqq2 = s2 * p1, -n3 * s2 * v1 * v1  # d2N/dq2^2
    nv11, nv12, nv21 = -2.0 * k4 * s2 * v2, -s2 * (2.0 * k4 * v1 + 2.0 * k5 * v2), \
        2.0 * n3 * s2 * v1  # dN/dqd (nv22 = 0)
    nvq11, nvq12, nvq21 = -2.0 * k4 * c2 * v2, -c2 * (2.0 * k4 * v1 + 2.0 * k5 * v2), \
        2.0 * n3 * c2 * v1  # d2N/dqd dq2
    am1, am2 = model_acceleration(phi, q2, v1, v2, tau1, tau2)
    w1 = taud1 - (d11 * am1 + d12 * am2) * v2 - nq1 * v2 - (nv11 * a1 + nv12 * a2)
    w2 = taud2 - d21 * am1 * v2 - nq2 * v2 - nv21 * a1
    j1, j2 = i11 * w1 + i12 * w2, i21 * w1 + i22 * w2
    # q2: a_m and M depend on it.
    t1 = -nq1 - (d11 * am1 + d12 * am2)
    t2 = -nq2 - d21 * am1
    daq1, daq2 = i11 * t1 + i12 * t2, i21 * t1 + i22 * t2
    g1 = (-(e11 * am1 + e12 * am2) * v2 - (d11 * daq1 + d12 * daq2) * v2 - nqq1 * v2
          - (nvq11 * a1 + nvq12 * a2) - (d11 * j1 + d12 * j2))
    g2 = -e21 * am1 * v2 - d21 * daq1 * v2 - nqq2 * v2 - nvq21 * a1 - d21 * j1
    Jx[0, 1], Jx[1, 1] = i11 * g1 + i12 * g2, i21 * g1 + i22 * g2
    # q1d.
    dav1, dav2 = -(i11 * nv11 + i12 * nv21), -(i21 * nv11 + i22 * nv21)
    g1 = -(d11 * dav1 + d12 * dav2) * v2 - nvq11 * v2 - (-2.0 * k4 * s2 * a2)
    g2 = -d21 * dav1 * v2 - nvq21 * v2 - 2.0 * n3 * s2 * a1
    Jx[0, 2], Jx[1, 2] = i11 * g1 + i12 * g2, i21 * g1 + i22 * g2
    # q2d.
    dav1, dav2 = -i11 * nv12, -i21 * nv12
    g1 = (-(d11 * dav1 + d12 * dav2) * v2 - (d11 * am1 + d12 * am2) - nvq12 * v2 - nq1
          - (-2.0 * k4 * s2 * a1 - 2.0 * k5 * s2 * a2))
    g2 = -d21 * dav1 * v2 - d21 * am1 - nq2
    Jx[0, 3], Jx[1, 3] = i11 * g1 + i12 * g2, i21 * g1 + i22 * g2
    # q1dd, q2dd: w is linear in them.
    Jx[0, 4], Jx[1, 4] = -(i11 * nv11 + i12 * nv21), -(i21 * nv11 + i22 * nv21)
    Jx[0, 5], Jx[1, 5] = -i11 * nv12, -i21 * nv12
    Jx[0, 0], Jx[1, 0] = 0.0, 0.0
    return j1, j2


@njit(cache=True, error_model="numpy", inline="always")
def dynamic_transition(phi, gam, x, tau1, tau2, taud1, taud2, out):
    """out = Phi(T) x + Gamma(T) jerk(x, u): the model's state one period ahead."""
    j1, j2 = model_jerk(phi, x, tau1, tau2, taud1, taud2)
    T = gam[2]
    for i in range(2):
        j = j1 if i == 0 else j2
        out[i] = x[i] + T * x[2 + i] + 0.5 * T * T * x[4 + i] + gam[0] * j
        out[2 + i] = x[2 + i] + T * x[4 + i] + gam[1] * j
        out[4 + i] = x[4 + i] + gam[2] * j


@njit(cache=True, error_model="numpy", inline="always")
def dynamic_transition_jacobian(phi, gam, x, tau1, tau2, taud1, taud2, F, Jx):
    """F = d(dynamic_transition)/dx (6 x 6); Jx: 2 x 6 scratch."""
    jerk_jacobian(phi, x, tau1, tau2, taud1, taud2, Jx)
    T = gam[2]
    for i in range(N_STATES):
        for j in range(N_STATES):
            F[i, j] = 1.0 if i == j else 0.0
    for i in range(2):
        F[i, 2 + i] = T
        F[i, 4 + i] = 0.5 * T * T
        F[2 + i, 4 + i] = T
        for j in range(N_STATES):
            F[i, j] += gam[0] * Jx[i, j]
            F[2 + i, j] += gam[1] * Jx[i, j]
            F[4 + i, j] += gam[2] * Jx[i, j]


@njit(cache=True, error_model="numpy", inline="always")
def ekfd_predict_arm(phi, gam, x, P, tau, tau_prev, Q, work):
    """x(n+1)-, P(n+1)- of one arm from x(n)+ under the torque tau held over the period
    (tau_prev: the one before, for the torque rate)."""
    T = gam[2]
    taud1 = (tau[0] - tau_prev[0]) / T
    taud2 = (tau[1] - tau_prev[1]) / T
    F = work[4]
    dynamic_transition_jacobian(phi, gam, x, tau[0], tau[1], taud1, taud2, F, work[5, :2])
    tmp = work[3, 3]
    dynamic_transition(phi, gam, x, tau[0], tau[1], taud1, taud2, tmp)
    x[:] = tmp
    predict_covariance(P, F, Q, work[0])


@njit(cache=True, error_model="numpy", inline="always")
def ekfd_step(X, XP, P, NIS, started, Qm, Am, TAU, TAUP, G, PHI, gam, Q, W, P0, work, steps):
    """One tick for every arm: predict under TAU[arm] (the torque applied over the last
    period; TAUP the one before) over `steps` periods (the periods since the last sample:
    the torque rate in the first, TAU held in the others, as the drives hold it), update
    with z = (Qm[arm], Am[arm]) = (q1, q2, a_x, a_y), then the one-step prediction XP with
    TAU held (torque rate zero) for the observer's predictor. steps = 0 (a repeated sample)
    changes nothing of a started arm, steps < 0 (a sample whose time is not known) only
    moves its angle states to the resolvers'."""
    z = work[3, 4, :4]
    for a in range(X.shape[0]):
        x = X[a]
        if started[a] and steps <= 0:
            if steps < 0:
                x[0] = Qm[a, 0]
                x[1] = Qm[a, 1]
                dynamic_transition(PHI[a], gam, x, TAU[a, 0], TAU[a, 1], 0.0, 0.0, XP[a])
            continue
        gather_output(Qm[a], Am[a], z)
        if started[a]:
            ekfd_predict_arm(PHI[a], gam, x, P[a], TAU[a], TAUP[a], Q, work)
            for _ in range(1, steps):
                ekfd_predict_arm(PHI[a], gam, x, P[a], TAU[a], TAU[a], Q, work)
        else:
            initialise(x, P[a], z, P0)
            started[a] = 1
        NIS[a] = output_update(G[a], x, P[a], z, W, work)
        dynamic_transition(PHI[a], gam, x, TAU[a, 0], TAU[a, 1], 0.0, 0.0, XP[a])
        TAUP[a, 0] = TAU[a, 0]
        TAUP[a, 1] = TAU[a, 1]


def check_model(phi, n_arms: int) -> np.ndarray:
    """Validated model parameters [arm, joint row, 6] (eq. 4-18 layout); a 2 x 6 applies to
    every arm. The inertia matrix must be invertible at every elbow angle."""
    p = np.asarray(phi, dtype=np.float64)
    if p.shape == (2, 6):
        p = np.broadcast_to(p, (n_arms, 2, 6))
    if p.shape != (n_arms, 2, 6) or not np.all(np.isfinite(p)):
        raise ValueError(f"phi: must be finite [arm, joint, 6] (eq. 4-18 rows) of shape "
                         f"({n_arms}, 2, 6) or (2, 6), got {np.shape(phi)}")
    c2 = np.cos(np.linspace(-np.pi, np.pi, 721))
    for a in range(n_arms):
        k, n = p[a, 0], p[a, 1]
        det = (k[0] + k[1] + 2 * k[2] * c2) * n[1] - (k[1] + k[2] * c2) * (n[1] + n[2] * c2)
        if np.any(det <= 0):
            raise ValueError(f"phi[{a}]: the model's inertia matrix is singular or not "
                             f"positive at some elbow angle (det min {det.min():g})")
    return np.ascontiguousarray(p)


class EkfDynamic(EkfKinematic):
    """EKF-D for every arm: predict(tau), update(z), or step(z, tau) once per tick.

    phi: the dynamic model, [arm, joint, 6] or 2 x 6 in the eq. 4-18 layout (e.g.
    identification.physical_parameters(ArmModel()) or THESIS_METHOD2_FINAL). The other
    arguments are EkfKinematic's. tau is always the torque applied over the period being
    predicted, [arm, joint] N m.
    """

    def __init__(self, period_s: float, l1, radius_x, radius_y, phi, bias=None, Q=THESIS_Q,
                 R=THESIS_R, P0=DEFAULT_P0, n_arms: int = 2):
        super().__init__(period_s, l1, radius_x, radius_y, bias=bias, Q=Q, R=R, P0=P0,
                         n_arms=n_arms)
        self.phi = check_model(phi, n_arms)
        self.gamma = jerk_input(period_s)
        self.tau_prev = np.zeros((n_arms, 2))  # torque of the period before (N m)
        self._tau = np.zeros((n_arms, 2))
        self._work = np.zeros((6, N_STATES, N_STATES))

    def _check_tau(self, tau) -> np.ndarray:
        tau = np.asarray(tau, dtype=np.float64)
        if tau.shape != (self.n_arms, 2):
            raise ValueError(f"tau: must be [arm, joint] of shape ({self.n_arms}, 2), "
                             f"got {tau.shape}")
        return tau

    def predict(self, u=None):
        """x(n+1)-, P(n+1)- under the torque u [arm, joint] held over the coming period."""
        tau = self._check_tau(u)
        for a in range(self.n_arms):
            if not self.started[a]:
                self.tau_prev[a] = tau[a]
            ekfd_predict_arm(self.phi[a], self.gamma, self.x[a], self.P[a], tau[a],
                             self.tau_prev[a], self.Q, self._work)
            self.tau_prev[a] = tau[a]

    def step(self, z, u=None, dt_s: float | None = None):
        """The per-tick call with z, the torque u applied over the period just ended and
        dt_s (s), the time of z after the last sample (None: one period)."""
        self._tau[:] = self._check_tau(u)
        z = self._check_z(z)
        ekfd_step(self.x, self.x_pred, self.P, self.nis, self.started, z[:, :2], z[:, 2:],
                  self._tau, self.tau_prev, self.geometry, self.phi, self.gamma, self.Q,
                  self.W, self.P0, self._work, self._steps(dt_s))

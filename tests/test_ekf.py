"""EKF core, EKF-K and EKF-D: the maths against independent computations."""

import math

import numpy as np
import pytest

from firmware_sim.dynamics import point_on_link2, rigid_forward
from firmware_sim.params import ArmParams
from hil.estimation.accel_model import accel_output, joint_accel_from_accelerometers
from hil.estimation.ekf import ExtendedKalmanFilter, covariance_matrix
from hil.estimation.ekf_dynamic import (
    EkfDynamic,
    dynamic_transition,
    dynamic_transition_jacobian,
    jerk_jacobian,
    model_acceleration,
    model_jerk,
)
from hil.estimation.ekf_kinematic import (
    THESIS_Q,
    THESIS_R,
    EkfKinematic,
    ekf_output,
    transition_matrix,
)
from hil.estimation.identification import THESIS_FINAL, physical_parameters

L1, RX, RY = 0.2207, 0.15, 0.13


def closed_form_kf(F, B, H, Q, R, x, P, us, zs):
    """The textbook linear Kalman filter with the explicit inverse, x, P after each step."""
    out = []
    for u, z in zip(us, zs, strict=True):
        x = F @ x + B @ u
        P = F @ P @ F.T + Q
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ (z - H @ x)
        P = (np.eye(len(x)) - K @ H) @ P
        out.append((x, P))
    return out


def test_ekf_on_a_linear_model_is_the_kalman_filter():
    rng = np.random.default_rng(4)
    n, m, p = 5, 3, 2
    F = np.eye(n) + 0.1 * rng.standard_normal((n, n))
    B = rng.standard_normal((n, p))
    H = rng.standard_normal((m, n))
    a = rng.standard_normal((n, n))
    Q = 0.01 * a @ a.T
    b = rng.standard_normal((m, m))
    R = 0.1 * b @ b.T + 0.05 * np.eye(m)  # full, correlated output noise
    x0 = rng.standard_normal(n)
    P0 = np.eye(n)
    us = rng.standard_normal((40, p))
    zs = rng.standard_normal((40, m))
    ekf = ExtendedKalmanFilter(n, m, lambda x, u: F @ x + B @ u, lambda x, u: F,
                               lambda x: H @ x, lambda x: H, Q, R, x0, P0)
    ref = closed_form_kf(F, B, H, Q, R, x0, P0, us, zs)
    for (x_ref, P_ref), u, z in zip(ref, us, zs, strict=True):
        ekf.predict(u)
        ekf.update(z)
        np.testing.assert_allclose(ekf.x, x_ref, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(ekf.P, P_ref, rtol=1e-9, atol=1e-12)


def random_state(rng):
    """A state away from zero velocity (sgn terms have no derivative there)."""
    x = rng.uniform(-2.5, 2.5, 6)
    x[1] = rng.uniform(0.3, 2.8) * rng.choice([-1, 1])
    x[2:4] = rng.uniform(0.3, 3.0, 2) * rng.choice([-1, 1], 2)
    x[4:6] = rng.uniform(-20, 20, 2)
    return x


def numeric_jacobian(f, x, h=1e-6):
    cols = []
    for i in range(len(x)):
        d = np.zeros_like(x)
        d[i] = h
        cols.append((np.asarray(f(x + d)) - np.asarray(f(x - d))) / (2 * h))
    return np.array(cols).T


def test_output_jacobian_against_finite_differences():
    rng = np.random.default_rng(1)
    g = np.array([L1, RX, RY, 0.03, -0.02])
    for _ in range(20):
        x = random_state(rng)
        h, H = np.zeros(4), np.zeros((4, 6))
        ekf_output(g, x, h, H)

        def hx(x):
            out, _ = np.zeros(4), np.zeros((4, 6))
            ekf_output(g, x, out, _)
            return out

        np.testing.assert_allclose(H, numeric_jacobian(hx, x), rtol=1e-6, atol=1e-6)


def test_output_equation_against_differentiated_positions():
    """a_x, a_y are the point's acceleration (second difference of its base-frame position,
    from the stand-in's kinematics) resolved along link 2's axes, at each sensor's radius."""
    p = ArmParams().vector()
    t0, h = 0.37, 1e-4

    def q_of(t):
        return (0.8 + 0.6 * math.sin(2.1 * t), 1.4 + 0.9 * math.cos(3.3 * t))

    def qd_of(t):
        return (1.26 * math.cos(2.1 * t), -2.97 * math.sin(3.3 * t))

    def qdd_of(t):
        return (-2.646 * math.sin(2.1 * t), -9.801 * math.cos(3.3 * t))

    base_angle = 0.4
    q1, q2 = q_of(t0)
    phi2 = base_angle + q1 + q2
    ex, ey = np.array([math.cos(phi2), math.sin(phi2)]), np.array([-math.sin(phi2),
                                                                   math.cos(phi2)])
    acc = {}
    for r in (RX, RY):
        pts = [np.array(point_on_link2(p, 0.1, -0.2, base_angle, *q_of(t0 + k * h), r))
               for k in (-1, 0, 1)]
        acc[r] = (pts[0] - 2 * pts[1] + pts[2]) / h ** 2
    ax, ay = accel_output(p[0], RX, RY, q2, *qd_of(t0), *qdd_of(t0))
    np.testing.assert_allclose([ax, ay], [acc[RX] @ ex, acc[RY] @ ey], rtol=1e-5, atol=1e-5)
    # eq. 5-73 inverts it, through the rotation to the base frame.
    qdd = joint_accel_from_accelerometers(p[0], RX, RY, base_angle, q1, q2, *qd_of(t0),
                                          acc[RX] @ ex, acc[RY] @ ey)
    np.testing.assert_allclose(qdd, qdd_of(t0), rtol=1e-5, atol=1e-4)


def controller_phi():
    a = ArmParams()
    alpha = a.I1 + a.Jr1 + a.m1 * a.a1 ** 2 + a.m2 * a.l1 ** 2
    beta = a.I2 + a.Jr2 + a.m2 * a.a2 ** 2
    return physical_parameters(alpha, beta, a.m2 * a.l1 * a.a2, (0.0, 0.0))


def test_model_acceleration_is_the_rigid_body_dynamics():
    """The eq. 4-18 model with physical parameters is the stand-in's derived M, V."""
    rng = np.random.default_rng(2)
    phi, p = controller_phi(), ArmParams().vector()
    for _ in range(10):
        q2, v1, v2, t1, t2 = rng.uniform(-3, 3, 5)
        np.testing.assert_allclose(model_acceleration(phi, q2, v1, v2, t1, t2),
                                   rigid_forward(p, q2, v1, v2, t1, t2), rtol=1e-12)


def test_model_jerk_is_the_time_derivative_of_the_model_acceleration():
    """Along a trajectory of the model itself, d/dt a_m(t) by central differences equals
    model_jerk(x(t), tau(t), tau_d(t)), with the state acceleration x5, x6 = a_m."""
    phi = THESIS_FINAL["4-18"].copy()
    phi[:, 5] = 0.0  # smooth: no Coulomb switch on this stretch

    def tau(t):
        return np.array([2.0 * math.sin(3 * t) + 0.5, 0.4 * math.cos(5 * t)])

    def taud(t):
        return np.array([6.0 * math.cos(3 * t), -2.0 * math.sin(5 * t)])

    def f(t, y):
        a = model_acceleration(phi, y[1], y[2], y[3], *tau(t))
        return np.array([y[2], y[3], a[0], a[1]])

    y, t, h = np.array([0.2, 1.1, 1.5, -2.0]), 0.0, 1e-4
    for _ in range(3000):  # RK4 to t = 0.3 s
        k1 = f(t, y)
        k2 = f(t + h / 2, y + h / 2 * k1)
        k3 = f(t + h / 2, y + h / 2 * k2)
        k4 = f(t + h, y + h * k3)
        y, t = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), t + h
    a_minus, a0, a_plus = (np.array(f(t + s, y + s * f(t, y))[2:]) for s in (-1e-6, 0, 1e-6))
    x = np.array([y[0], y[1], y[2], y[3], a0[0], a0[1]])
    numeric = (a_plus - a_minus) / 2e-6
    np.testing.assert_allclose(model_jerk(phi, x, *tau(t), *taud(t)), numeric, rtol=1e-4)


def test_jerk_and_transition_jacobians_against_finite_differences():
    rng = np.random.default_rng(3)
    gam = np.array([1e-3 ** 3 / 6, 1e-3 ** 2 / 2, 1e-3])
    for phi in (THESIS_FINAL["4-18"], controller_phi()):
        for _ in range(20):
            x = random_state(rng)
            t1, t2, d1, d2 = rng.uniform(-5, 5, 4)
            Jx = np.zeros((2, 6))
            j = jerk_jacobian(phi, x, t1, t2, d1, d2, Jx)
            np.testing.assert_allclose(j, model_jerk(phi, x, t1, t2, d1, d2), rtol=1e-12)
            u = (t1, t2, d1, d2)
            num = numeric_jacobian(lambda x, phi=phi, u=u: model_jerk(phi, x, *u), x)
            np.testing.assert_allclose(Jx, num, rtol=1e-6, atol=1e-6 * np.abs(num).max())
            F, scratch = np.zeros((6, 6)), np.zeros((2, 6))
            dynamic_transition_jacobian(phi, gam, x, t1, t2, d1, d2, F, scratch)

            def fx(x, phi=phi, u=u):
                out = np.zeros(6)
                dynamic_transition(phi, gam, x, *u, out)
                return out

            np.testing.assert_allclose(F, numeric_jacobian(fx, x), rtol=1e-6, atol=1e-8)


def test_kinematic_transition_is_the_triple_integrator():
    F = transition_matrix(0.006)
    x = np.array([1.0, 2.0, 0.5, -0.4, 3.0, -2.0])
    t = 0.006
    np.testing.assert_allclose(F @ x, [1 + 0.5 * t + 1.5 * t * t, 2 - 0.4 * t - t * t,
                                       0.5 + 3 * t, -0.4 - 2 * t, 3.0, -2.0])


def reference_ekf(est, phi=None):
    """The generic EKF class on EKF-K's (phi None) or EKF-D's model, for one arm."""
    g = est.geometry[0]
    T = est.period_s

    def hx(x):
        h, H = np.zeros(4), np.zeros((4, 6))
        ekf_output(g, x, h, H)
        return h

    def Hx(x):
        h, H = np.zeros(4), np.zeros((4, 6))
        ekf_output(g, x, h, H)
        return H

    if phi is None:
        F = transition_matrix(T)
        fx, Fx = (lambda x, u: F @ x), (lambda x, u: F)
    else:
        gam = np.array([T ** 3 / 6, T * T / 2, T])

        def fx(x, u):
            out = np.zeros(6)
            dynamic_transition(phi, gam, x, *u[0], *((u[0] - u[1]) / T), out)
            return out

        def Fx(x, u):
            F, s = np.zeros((6, 6)), np.zeros((2, 6))
            dynamic_transition_jacobian(phi, gam, x, *u[0], *((u[0] - u[1]) / T), F, s)
            return F

    return ExtendedKalmanFilter(6, 4, fx, Fx, hx, Hx, est.Q, est.R)


@pytest.mark.parametrize("dynamic", [False, True])
def test_compiled_step_agrees_with_the_generic_filter(dynamic):
    """step(z, tau) of both arms == the generic class's predict/update on the same model,
    and the class's own predict()/update() == its step()."""
    rng = np.random.default_rng(5)
    T = 1e-3
    phi = THESIS_FINAL["4-18"]
    args = (T, L1, RX, RY)
    a = EkfDynamic(*args, phi) if dynamic else EkfKinematic(*args)
    b = EkfDynamic(*args, phi) if dynamic else EkfKinematic(*args)
    ref = reference_ekf(a, phi if dynamic else None)
    t = np.arange(60) * T
    q = np.stack([0.5 + 0.3 * np.sin(4 * t), 1.2 + 0.2 * np.cos(5 * t)], axis=1)
    tau = np.stack([2 * np.sin(3 * t), 0.5 * np.cos(2 * t)], axis=1)
    tau_prev = tau[0]
    for k in range(len(t)):
        z1 = np.concatenate([q[k], rng.normal(0, 0.5, 2)])
        z = np.stack([z1, z1 + 0.01])
        u = np.stack([tau[k], tau[k]])
        if dynamic:
            a.step(z, u)
            if k:
                b.predict(u)
            else:
                b.tau_prev[:] = u  # the class learns the previous torque from predict()
        else:
            a.step(z)
            if k:
                b.predict()
        b.update(z)
        if k == 0:
            ref.x = np.array([z1[0], z1[1], 0.0, 0.0, 0.0, 0.0])
            ref.P = a.P0.copy()
            ref.update(z1)
        else:
            ref.predict((tau[k], tau_prev))
            ref.update(z1)
        tau_prev = tau[k]
        np.testing.assert_allclose(a.x[0], ref.x, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(a.P[0], ref.P, rtol=1e-7, atol=1e-15)
        np.testing.assert_allclose(b.x, a.x, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(b.P, a.P, rtol=1e-12, atol=1e-18)


def test_noise_defaults_are_those_of_5_5_3_1():
    np.testing.assert_array_equal(np.diag(THESIS_R), [1e-12, 1e-12, 0.8, 0.8])
    np.testing.assert_array_equal(np.diag(THESIS_Q), [0, 0, 0, 0, 5e-5, 5e-5])
    e = EkfKinematic(6e-3, L1, RX, RY)
    np.testing.assert_array_equal(e.R, THESIS_R)
    np.testing.assert_array_equal(e.Q, THESIS_Q)


def test_settings_are_validated_with_the_name():
    with pytest.raises(ValueError, match="Q: must be positive semi-definite"):
        EkfKinematic(1e-3, L1, RX, RY, Q=np.diag([0, 0, 0, 0, -1, 1]))
    with pytest.raises(ValueError, match="R: must be positive definite"):
        EkfKinematic(1e-3, L1, RX, RY, R=[1e-12, 0, 0.8, 0.8])
    with pytest.raises(ValueError, match="R: must be 4 x 4"):
        EkfKinematic(1e-3, L1, RX, RY, R=np.eye(3))
    with pytest.raises(ValueError, match="P0: must be symmetric"):
        covariance_matrix("P0", [[1, 2], [0, 1]], 2)
    with pytest.raises(ValueError, match="radius_x"):
        EkfKinematic(1e-3, L1, -0.1, RY)
    with pytest.raises(ValueError, match="phi"):
        EkfDynamic(1e-3, L1, RX, RY, np.zeros((2, 5)))
    with pytest.raises(ValueError, match="singular"):
        EkfDynamic(1e-3, L1, RX, RY, np.zeros((2, 6)))
    with pytest.raises(ValueError, match="z: must be"):
        EkfKinematic(1e-3, L1, RX, RY).update(np.zeros(4))

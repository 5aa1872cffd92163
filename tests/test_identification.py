"""Identification: SRCUA against the Kalman update, the regressors against the rigid-body
model, parameter recovery on the stand-in, and float32 behaviour of RLSM vs SRCUA."""

import numpy as np
import pytest
from estimation_data import record

from firmware_sim.dynamics import rigid_inverse
from firmware_sim.params import ArmParams
from hil.estimation.identification import (
    RegressorIdentifier,
    identify_trace,
    physical_parameters,
    regressor_rows,
    rlsm_update,
    srcua_update,
    trace_rows,
)


def upper_factor(P):
    """S upper triangular with S S^T = P."""
    return np.linalg.cholesky(P[::-1, ::-1])[::-1, ::-1].copy()


@pytest.mark.parametrize("lam", [1.0, 0.98])
def test_srcua_equals_the_kalman_measurement_update(lam):
    rng = np.random.default_rng(11)
    n = 6
    a0 = rng.standard_normal((n, n))
    P = a0 @ a0.T + 0.1 * np.eye(n)
    S = upper_factor(P)
    theta = rng.standard_normal(n)
    x = theta.copy()
    f, b = np.zeros(n), np.zeros(n)
    for _ in range(50):
        a = rng.standard_normal(n) * rng.uniform(0.1, 10, n)
        z = rng.standard_normal()
        r = rng.uniform(0.01, 2.0)
        # Plain Kalman measurement update, written out here.
        s = a @ P @ a + r
        K = P @ a / s
        x = x + K * (z - a @ x)
        P = (P - np.outer(K, a @ P)) / lam
        srcua_update(theta, S, a, z, r, lam, f, b)
        assert np.allclose(np.tril(S, -1), 0.0)
        np.testing.assert_allclose(theta, x, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(S @ S.T, P, rtol=0, atol=1e-10 * np.abs(P).max())


def test_rlsm_is_the_same_update():
    rng = np.random.default_rng(12)
    n = 4
    P = np.eye(n) * 3.0
    theta = np.zeros(n)
    x, Pk = theta.copy(), P.copy()
    for _ in range(20):
        a, z = rng.standard_normal(n), rng.standard_normal()
        K = Pk @ a / (a @ Pk @ a + 0.5)
        x, Pk = x + K * (z - a @ x), Pk - np.outer(K, a @ Pk)
        rlsm_update(theta, P, a, z, 0.5, 1.0, np.zeros(n), np.zeros(n))
    np.testing.assert_allclose(theta, x, rtol=1e-12)
    np.testing.assert_allclose(P, Pk, rtol=1e-12, atol=1e-14)


def true_parameters(regressor="4-18", arm=None):
    arm = arm or ArmParams()
    alpha = arm.I1 + arm.Jr1 + arm.m1 * arm.a1 ** 2 + arm.m2 * arm.l1 ** 2
    beta = arm.I2 + arm.Jr2 + arm.m2 * arm.a2 ** 2
    return physical_parameters(alpha, beta, arm.m2 * arm.l1 * arm.a2, arm.f_coulomb, regressor)


@pytest.mark.parametrize("regressor, kind, n", [("4-15", 0, 4), ("4-18", 1, 6)])
def test_regressors_give_the_rigid_body_torque(regressor, kind, n):
    """phi^T Phi == M qdd + V (the stand-in's derived dynamics) + Coulomb sgn(qd)."""
    rng = np.random.default_rng(13)
    arm = ArmParams()
    phi_true = true_parameters(regressor, arm)
    rows = np.zeros((2, n))
    for _ in range(20):
        q2, v1, v2, a1, a2 = rng.uniform(-3, 3, 5)
        regressor_rows(kind, q2, v1, v2, a1, a2, rows)
        tau = np.array(rigid_inverse(arm.vector(), q2, v1, v2, a1, a2))
        tau += np.array(arm.f_coulomb) * np.sign([v1, v2])
        np.testing.assert_allclose([rows[0] @ phi_true[0], rows[1] @ phi_true[1]], tau,
                                   rtol=1e-12, atol=1e-12)


@pytest.fixture(scope="module")
def exciting():
    """20 s of multi-sine motion at 1 ms on the stand-in, viscous friction off (eq. 4-18 has
    no viscous term: with it on, the Coulomb estimate absorbs b E|qd|, see the docs)."""
    rec = record(20.0, 1e-3, viscous=False, seed=3)
    T = rec.period_s
    qd = np.empty_like(rec.q)  # central difference of the measured angles (offline)
    qd[1:-1] = (rec.q[2:] - rec.q[:-2]) / (2 * T)
    qd[0], qd[-1] = qd[1], qd[-2]
    s = slice(1, None)  # tau_before[0] is not known
    return rec.q[s], qd[s], rec.qdd_true[s], rec.tau_before[s]


def batch_least_squares(q, qd, qdd, tau, arm, joint, cols):
    """Independent check: numpy least squares on the same usable samples, with the standard
    errors sigma^2 (A^T A)^-1 from its residual."""
    rows = np.zeros((len(q), q.shape[1], 2, 6))
    trace_rows(1, q, qd, qdd, 0.02, rows)
    A = rows[:, arm, joint][:, cols]
    ok = np.all(np.isfinite(A), axis=1)
    A, z = A[ok], tau[ok, arm, joint]
    th = np.linalg.lstsq(A, z, rcond=None)[0]
    res = z - A @ th
    return th, np.sqrt(np.diag(res.var() * np.linalg.inv(A.T @ A))), res.std()


COLUMNS = ([0, 1, 2, 3, 4, 5], [1, 2, 4, 5])  # joint 2's row has two zero columns


@pytest.mark.parametrize("algorithm", ["rlsm", "srcua"])
def test_recovers_the_plants_parameters(exciting, algorithm):
    """Tolerance: 5 standard errors of the least-squares estimate on these samples. The
    residual is the 12-bit DAC's quantisation (88.2/2048/sqrt(12) = 0.0124 N m, joint 2
    0.0014 N m: checked), so the standard errors are what the excitation buys; a vague prior
    (P0 = 1e4) leaves the recursive estimate at the least-squares one."""
    q, qd, qdd, tau = exciting
    ident, _ = identify_trace(q, qd, qdd, tau, algorithm=algorithm, P0=1e4, every=1000)
    true = true_parameters()
    for arm in range(2):
        for joint, cols in enumerate(COLUMNS):
            _, sd, resid = batch_least_squares(q, qd, qdd, tau, arm, joint, cols)
            assert resid < 1.5 * (88.2, 9.8)[joint] / 2048 / np.sqrt(12)
            err = ident.theta[arm, joint, cols] - true[joint, cols]
            assert np.all(np.abs(err) < 5 * sd), (arm, joint, err / sd)
            assert np.all(np.abs(err) < 0.01 * np.abs(true[joint, cols]))


def test_float32_srcua_stays_definite_and_steady_where_rlsm_does_not(exciting):
    """On the TMS320C30's precision: both algorithms in float32 against the same estimator
    in float64 (where RLSM and SRCUA agree), vague prior P0 = 1e4, checked every 10 samples.
    SRCUA's P = S S^T stays positive definite and its estimates within 2e-4 of the exact ones
    throughout; RLSM's P loses definiteness and its estimates wander far from the exact ones
    early on (the thesis: SRCUA "converged faster and produced more stable estimations")."""
    q, qd, qdd, tau = exciting
    rows = np.zeros((len(q), 2, 2, 6))
    trace_rows(1, q, qd, qdd, 0.02, rows)
    n = 12_000
    hist, definite = {}, {}
    for alg in ("rlsm", "srcua"):
        for dt in (np.float64, np.float32):
            idn = RegressorIdentifier("4-18", alg, P0=1e4, dtype=dt)
            h, ok = [], []
            for k in range(0, n, 10):
                idn.feed(rows[k:k + 10], tau[k:k + 10])
                h.append(idn.theta[0, 0].astype(np.float64))
                C = idn.C[0, 0].astype(np.float64)
                if alg == "srcua":
                    ok.append(bool(np.all(np.diag(C) > 0)))
                else:
                    ok.append(bool(np.linalg.eigvalsh(0.5 * (C + C.T))[0] > 0
                                   and np.allclose(C, C.T, rtol=1e-3, atol=0)))
            hist[alg, dt], definite[alg, dt] = np.array(h), np.array(ok)
    np.testing.assert_allclose(hist["rlsm", np.float64], hist["srcua", np.float64], rtol=1e-6,
                               atol=1e-8)
    dev = {alg: np.abs(hist[alg, np.float32] - hist[alg, np.float64]).max(axis=1)
           for alg in ("rlsm", "srcua")}
    assert definite["srcua", np.float32].all()
    assert dev["srcua"].max() < 2e-4
    assert not definite["rlsm", np.float32].all()
    assert dev["rlsm"].max() > 0.1  # early on
    assert dev["rlsm"][100:].max() > 10 * dev["srcua"][100:].max()  # after 1000 samples


def test_online_updates_equal_the_offline_run(exciting):
    q, qd, qdd, tau = (v[:3000] for v in exciting)
    online = RegressorIdentifier("4-15", "srcua")
    snapshots = []
    for k in range(len(q)):
        online.update(q[k], qd[k], qdd[k], tau[k])
        if k % 7 == 0:
            snapshots.append(online.theta.copy())
    offline, hist = identify_trace(q, qd, qdd, tau, regressor="4-15", chunk=700, every=7)
    np.testing.assert_array_equal(online.theta, offline.theta)
    assert online.samples == offline.samples
    np.testing.assert_array_equal(hist, np.array(snapshots))


def test_offline_progress_is_reported(exciting, capsys):
    q, qd, qdd, tau = (v[:5000] for v in exciting)
    seen = []
    identify_trace(q, qd, qdd, tau, chunk=2000, progress=lambda d, t: seen.append((d, t)))
    assert seen == [(2000, 5000), (4000, 5000), (5000, 5000)]
    identify_trace(q, qd, qdd, tau, chunk=2500, long_run=5000)
    err = capsys.readouterr().err
    assert "50% (2500/5000 samples)" in err and "100% (5000/5000 samples)" in err


def test_settings_are_checked():
    with pytest.raises(ValueError, match="regressor"):
        RegressorIdentifier("4-16")
    with pytest.raises(ValueError, match="algorithm"):
        RegressorIdentifier(algorithm="lms")
    with pytest.raises(ValueError, match="P0: must be positive definite"):
        RegressorIdentifier(P0=np.zeros(6))
    with pytest.raises(ValueError, match="forgetting"):
        RegressorIdentifier(forgetting=1.5)
    with pytest.raises(ValueError, match="dtype"):
        RegressorIdentifier(dtype=np.float16)
    with pytest.raises(ValueError, match="theta0"):
        RegressorIdentifier(theta0=np.zeros((2, 4)))

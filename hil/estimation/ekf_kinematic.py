"""EKF-K: joint acceleration from resolvers and accelerometers with a kinematic model
(thesis 5.5.1 and appendix I.1).

State of each arm x = (q1, q2, q1d, q2d, q1dd, q2dd); the jerk is white noise. Transition
over one period T (exact for a jerk held at zero; the thesis's I + T A, eq. I-11, drops the
T^2/2 terms and so makes the velocity a forward difference):

    q(n+1) = q + T qd + T^2/2 qdd,   qd(n+1) = qd + T qdd,   qdd(n+1) = qdd  (+ noise Q)

Outputs z = (q1, q2, a_x, a_y): the two resolver angles and the two accelerometer readings in
link 2's frame (accel_model), plus a constant sensor bias b (what the rest calibration left).
The output Jacobian H (rows 3, 4 from accel_output_jacobian) replaces the thesis's I-36,
whose entries I-17 carry sign misprints (dJd21/dx1 and dJd21/dx2 printed with + for -).

Noise defaults are those of 5.5.3.1: R = diag(1e-12, 1e-12, 0.8, 0.8) (rad^2, rad^2,
(m/s^2)^2), Q = diag(0, 0, 0, 0, 5e-5, 5e-5) ((rad/s^2)^2 per period, on the acceleration
states, added as V_d in eq. 5-106). The thesis tuned them at 6 ms.

All arms of the rig are filtered together: arrays carry a leading arm index.

Samples with their own time: a sample dt after the last is predicted over the n = dt / T
periods it spans (F(T)^n = F(n T) for this model, Q added once per period as its definition
is), then updated; a repeated sample (n = 0) changes nothing, one whose time is not known
only moves the angle states to it (docs/estimation.md).
"""

import numpy as np
from numba import njit

from hil.estimation.accel_model import accel_output, accel_output_jacobian
from hil.estimation.ekf import covariance_matrix, predict_covariance, update_whitened, whitening
from hil.maths.filters import gap_steps

N_STATES = 6
N_OUTPUTS = 4
THESIS_R = np.diag([1e-12, 1e-12, 0.8, 0.8])  # 5.5.3.1, test 1 (test 3: 8 for 0.8)
THESIS_Q = np.diag([0.0, 0.0, 0.0, 0.0, 5e-5, 5e-5])  # 5.5.3.1
# CHOSEN: positions known to the resolver's resolution, the arm near rest at start-up.
DEFAULT_P0 = np.diag([1e-10, 1e-10, 1.0, 1.0, 100.0, 100.0])
# Per-arm geometry packed for the kernels: l1, r_x, r_y, bias_x, bias_y.
G_L1, G_RX, G_RY, G_BX, G_BY = range(5)


def transition_matrix(period_s: float) -> np.ndarray:
    """Phi(T) of the triple integrator per joint, x = (q1, q2, q1d, q2d, q1dd, q2dd)."""
    T = period_s
    F = np.eye(N_STATES)
    for j in range(2):
        F[j, 2 + j] = T
        F[j, 4 + j] = 0.5 * T * T
        F[2 + j, 4 + j] = T
    return F


def jerk_input(period_s: float) -> np.ndarray:
    """Gamma(T): how a jerk held over one period enters (rows q, qd, qdd): T^3/6, T^2/2, T."""
    T = period_s
    return np.array([T ** 3 / 6.0, T * T / 2.0, T])


@njit(cache=True, error_model="numpy", inline="always")
def ekf_output(g, x, h, H):
    """h(x) (4) and H = dh/dx (4 x 6) of the resolver + accelerometer outputs."""
    ax, ay = accel_output(g[G_L1], g[G_RX], g[G_RY], x[1], x[2], x[3], x[4], x[5])
    h[0] = x[0]
    h[1] = x[1]
    h[2] = ax + g[G_BX]
    h[3] = ay + g[G_BY]
    for i in range(2):
        for j in range(N_STATES):
            H[i, j] = 1.0 if i == j else 0.0
    accel_output_jacobian(g[G_L1], g[G_RX], g[G_RY], x[1], x[2], x[3], x[4], x[5], H[2:])


@njit(cache=True, error_model="numpy", inline="always")
def output_update(g, x, P, z, W, work):
    """EKF measurement update of one arm with z = (q1, q2, a_x, a_y); returns the NIS."""
    h = work[3, 0, :N_OUTPUTS]
    H = work[1, :N_OUTPUTS]
    ekf_output(g, x, h, H)
    for i in range(N_OUTPUTS):
        h[i] = z[i] - h[i]
    return update_whitened(x, P, h, H, W, work[2, :N_OUTPUTS], work[3, 1], work[3, 2])


@njit(cache=True, error_model="numpy", inline="always")
def linear_transition(F, x, out):
    """out = F x (6 x 6 times 6)."""
    for i in range(N_STATES):
        s = 0.0
        for k in range(N_STATES):
            s += F[i, k] * x[k]
        out[i] = s


@njit(cache=True, error_model="numpy", inline="always")
def initialise(x, P, z, P0):
    """Start from the first resolver reading at rest: q = z, qd = qdd = 0, P = P0."""
    x[0] = z[0]
    x[1] = z[1]
    for j in range(2, N_STATES):
        x[j] = 0.0
    P[:, :] = P0


@njit(cache=True, error_model="numpy", inline="always")
def gather_output(q, accel, z):
    """z = (q1, q2, a_x, a_y) of one arm from its angles and accelerometer readings."""
    z[0] = q[0]
    z[1] = q[1]
    z[2] = accel[0]
    z[3] = accel[1]


@njit(cache=True, error_model="numpy", inline="always")
def ekfk_step(X, XP, P, NIS, started, Qm, Am, G, F, Q, W, P0, work, steps):
    """One tick for every arm: predict from the last tick (x(n)- = F x(n-1)+; F applied
    `steps` times, the periods since the last sample), update with
    z = (Qm[arm], Am[arm]) = (q1, q2, a_x, a_y), then the one-step prediction XP = F x(n)+
    for the observer's predictor. started[arm] = 0 initialises that arm from z instead;
    steps = 0 (a repeated sample) changes nothing of a started arm, steps < 0 (a sample
    whose time is not known) only moves its angle states to the resolvers'."""
    z = work[3, 4, :N_OUTPUTS]
    for a in range(X.shape[0]):
        x = X[a]
        if started[a] and steps <= 0:
            if steps < 0:
                x[0] = Qm[a, 0]
                x[1] = Qm[a, 1]
                linear_transition(F, x, XP[a])
            continue
        gather_output(Qm[a], Am[a], z)
        if started[a]:
            tmp = work[3, 3]
            for _ in range(steps):
                linear_transition(F, x, tmp)
                x[:] = tmp
                predict_covariance(P[a], F, Q, work[0])
        else:
            initialise(x, P[a], z, P0)
            started[a] = 1
        NIS[a] = output_update(G[a], x, P[a], z, W, work)
        linear_transition(F, x, XP[a])


def arm_geometry(l1, radius_x, radius_y, bias, n_arms: int) -> np.ndarray:
    """Validated per-arm geometry rows (l1, r_x, r_y, b_x, b_y); scalars apply to every arm."""
    g = np.zeros((n_arms, 5))
    for col, name, v in ((G_L1, "l1", l1), (G_RX, "radius_x", radius_x),
                         (G_RY, "radius_y", radius_y)):
        arr = np.broadcast_to(np.asarray(v, dtype=np.float64), (n_arms,))
        if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
            raise ValueError(f"{name}: must be finite and > 0 m, got {v!r}")
        g[:, col] = arr
    b = np.zeros((n_arms, 2)) if bias is None else np.asarray(bias, dtype=np.float64)
    if b.shape == (2,):
        b = np.broadcast_to(b, (n_arms, 2))
    if b.shape != (n_arms, 2) or not np.all(np.isfinite(b)):
        raise ValueError(f"bias: must be finite, [arm, (x, y)] m/s^2 of shape ({n_arms}, 2), "
                         f"got {np.shape(bias)}")
    g[:, G_BX:] = b
    return g


class EkfKinematic:
    """EKF-K for every arm: predict(), update(z), or step(z) once per tick.

    l1: link-1 length (m); radius_x / radius_y: the accelerometers' distances from the elbow
    along link 2 (m); bias: residual sensor bias [arm, (x, y)] (m/s^2); Q (6 x 6 PSD), R
    (4 x 4 PD), P0 (6 x 6 PSD): the noise settings. Scalars apply to every arm.
    """

    def __init__(self, period_s: float, l1, radius_x, radius_y, bias=None, Q=THESIS_Q,
                 R=THESIS_R, P0=DEFAULT_P0, n_arms: int = 2):
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        if n_arms < 1:
            raise ValueError(f"n_arms must be >= 1, got {n_arms}")
        self.period_s = period_s
        self.n_arms = n_arms
        self.geometry = arm_geometry(l1, radius_x, radius_y, bias, n_arms)
        self.Q = covariance_matrix("Q", Q, N_STATES)
        self.R = covariance_matrix("R", R, N_OUTPUTS, definite=True)
        self.P0 = covariance_matrix("P0", P0, N_STATES)
        self.W = whitening(self.R)
        self.F = transition_matrix(period_s)
        self.x = np.zeros((n_arms, N_STATES))  # x(n)+ after update, x(n+1)- after predict
        self.x_pred = np.zeros((n_arms, N_STATES))  # one-step prediction made by step()
        self.P = np.tile(self.P0, (n_arms, 1, 1))
        self.nis = np.zeros(n_arms)  # normalised innovation squared of the last update
        self.started = np.zeros(n_arms)  # 1.0 once an arm has its first measurement
        self._work = np.zeros((4, N_STATES, N_STATES))

    def _check_z(self, z) -> np.ndarray:
        z = np.asarray(z, dtype=np.float64)
        if z.shape != (self.n_arms, N_OUTPUTS):
            raise ValueError(f"z: must be [arm, (q1, q2, a_x, a_y)] of shape "
                             f"({self.n_arms}, {N_OUTPUTS}), got {z.shape}")
        return z

    def predict(self, u=None):
        """x(n+1)- = F x(n)+, P- = F P F^T + Q (u unused: the jerk is noise here)."""
        for a in range(self.n_arms):
            self.x[a] = self.F @ self.x[a]
            predict_covariance(self.P[a], self.F, self.Q, self._work[0])

    def update(self, z):
        """Correct with z [arm, (q1, q2, a_x, a_y)] (rad, rad, m/s^2, m/s^2)."""
        z = self._check_z(z)
        for a in range(self.n_arms):
            if not self.started[a]:
                initialise(self.x[a], self.P[a], z[a], self.P0)
                self.started[a] = 1
            self.nis[a] = output_update(self.geometry[a], self.x[a], self.P[a], z[a], self.W,
                                        self._work)

    def step(self, z, dt_s: float | None = None):
        """The per-tick call: predict from the last tick (over dt_s, s, the time of z after
        the last sample; None: one period), update with z, one-step prediction."""
        z = self._check_z(z)
        ekfk_step(self.x, self.x_pred, self.P, self.nis, self.started, z[:, :2], z[:, 2:],
                  self.geometry, self.F, self.Q, self.W, self.P0, self._work,
                  self._steps(dt_s))

    def _steps(self, dt_s) -> int:
        return 1 if dt_s is None else gap_steps(float(dt_s), self.period_s)

    @property
    def qdd(self) -> np.ndarray:
        """Estimated joint accelerations [arm, joint] (rad/s^2), a view."""
        return self.x[:, 4:6]

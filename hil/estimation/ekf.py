"""The extended Kalman filter core shared by EKF-K and EKF-D (thesis 5.5.1.3, eqs 5-102..106).

Pure functions on preallocated float64 arrays (compiled, no allocation) and a thin stateful
class for models given as Python callables (tests, offline work). The per-tick estimators
(ekf_kinematic, ekf_dynamic) call the same two kernels from their own compiled step.

Conventions (filterpy's): `predict` maps x(n)+ to x(n+1)- with P- = F P+ F^T + Q, where F
is the Jacobian of the state transition at x(n)+ (the thesis propagates P with the linear
part `a` only, eq. I-77, even in EKF-D whose transition Jacobian is p(n), I-68: we use the
Jacobian, as an EKF must); `update` applies the measurement z with the output Jacobian H at
x-. The measurement noise R must be positive definite: the update whitens the outputs with
W = L^-1 (R = L L^T), and then takes them one scalar at a time with the linearisation held
fixed, which equals the batch gain K = P H^T (H P H^T + R)^-1 without a matrix inverse and
keeps P symmetric.
"""

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy", inline="always")
def predict_covariance(P, F, Q, work):
    """P <- F P F^T + Q in place (work: n x n scratch)."""
    n = P.shape[0]
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += F[i, k] * P[k, j]
            work[i, j] = s
    for i in range(n):
        for j in range(i, n):
            s = Q[i, j]
            for k in range(n):
                s += work[i, k] * F[j, k]
            P[i, j] = s
            P[j, i] = s


@njit(cache=True, error_model="numpy", inline="always")
def update_whitened(x, P, innovation, H, W, hw, ph, dx):
    """Measurement update in place: innovation = z - h(x-), H = dh/dx at x-, W = L^-1.

    Scratch: hw (m x n), ph (n), dx (n). Returns the normalised innovation squared
    (y^T S^-1 y), a consistency figure for the loop to log.
    """
    m, n = H.shape
    for i in range(m):
        for j in range(n):
            s = 0.0
            for k in range(i + 1):
                s += W[i, k] * H[k, j]
            hw[i, j] = s
    for j in range(n):
        dx[j] = 0.0
    nis = 0.0
    for i in range(m):
        e = 0.0
        for k in range(i + 1):
            e += W[i, k] * innovation[k]
        for j in range(n):
            e -= hw[i, j] * dx[j]
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += P[j, k] * hw[i, k]
            ph[j] = s
        s = 1.0
        for j in range(n):
            s += hw[i, j] * ph[j]
        nis += e * e / s
        g = e / s
        for j in range(n):
            dx[j] += ph[j] * g
        for j in range(n):
            pj = ph[j] / s
            for k in range(j, n):
                v = P[j, k] - pj * ph[k]
                P[j, k] = v
                P[k, j] = v
    for j in range(n):
        x[j] += dx[j]
    return nis


def covariance_matrix(name: str, value, n: int, definite: bool = False) -> np.ndarray:
    """A validated n x n covariance (float64): a scalar or length-n vector means a diagonal.

    Raises ValueError naming `name` unless it is finite, symmetric and positive
    semi-definite (positive definite with definite=True).
    """
    m = np.asarray(value, dtype=np.float64)
    if m.ndim == 0:
        m = np.eye(n) * float(m)
    elif m.ndim == 1:
        if m.shape != (n,):
            raise ValueError(f"{name}: a diagonal needs {n} entries, got {m.shape[0]}")
        m = np.diag(m)
    if m.shape != (n, n):
        raise ValueError(f"{name}: must be {n} x {n}, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{name}: must be finite")
    if not np.allclose(m, m.T, rtol=1e-12, atol=0.0):
        raise ValueError(f"{name}: must be symmetric")
    m = 0.5 * (m + m.T)
    eig = np.linalg.eigvalsh(m)
    scale = max(float(np.max(np.abs(eig))), np.finfo(float).tiny)
    if definite and eig[0] <= 0:
        raise ValueError(f"{name}: must be positive definite, smallest eigenvalue {eig[0]:g}")
    if eig[0] < -1e-12 * scale:
        raise ValueError(f"{name}: must be positive semi-definite, smallest eigenvalue "
                         f"{eig[0]:g}")
    return np.ascontiguousarray(m)


def whitening(R: np.ndarray) -> np.ndarray:
    """W = L^-1 with R = L L^T (lower triangular), so that W R W^T = I."""
    L = np.linalg.cholesky(R)
    return np.ascontiguousarray(np.linalg.solve(L, np.eye(R.shape[0])))


class ExtendedKalmanFilter:
    """An EKF for a model given as callables (filterpy style: predict(u), update(z)).

    fx(x, u) -> x_next and F_jacobian(x, u) -> n x n; hx(x) -> m and H_jacobian(x) -> m x n.
    Q (n x n) is added at every prediction, R (m x m, positive definite) is the output noise.
    """

    def __init__(self, dim_x: int, dim_z: int, fx, F_jacobian, hx, H_jacobian, Q, R,
                 x0=None, P0=None):
        if dim_x < 1 or dim_z < 1:
            raise ValueError(f"dim_x and dim_z must be >= 1, got {dim_x}, {dim_z}")
        self.dim_x, self.dim_z = dim_x, dim_z
        self.fx, self.F_jacobian, self.hx, self.H_jacobian = fx, F_jacobian, hx, H_jacobian
        self.Q = covariance_matrix("Q", Q, dim_x)
        self.R = covariance_matrix("R", R, dim_z, definite=True)
        self._W = whitening(self.R)
        self.x = np.zeros(dim_x) if x0 is None else np.array(x0, dtype=np.float64)
        if self.x.shape != (dim_x,):
            raise ValueError(f"x0: must have {dim_x} entries, got shape {self.x.shape}")
        self.P = covariance_matrix("P0", np.eye(dim_x) if P0 is None else P0, dim_x)
        self.y = np.zeros(dim_z)  # last innovation
        self.nis = 0.0
        self._work = np.zeros((dim_x, dim_x))
        self._hw = np.zeros((dim_z, dim_x))
        self._ph = np.zeros(dim_x)
        self._dx = np.zeros(dim_x)

    def predict(self, u=None):
        """x <- fx(x, u), P <- F P F^T + Q with F the Jacobian at the old x."""
        F = np.ascontiguousarray(self.F_jacobian(self.x, u), dtype=np.float64)
        self.x = np.asarray(self.fx(self.x, u), dtype=np.float64).copy()
        predict_covariance(self.P, F, self.Q, self._work)

    def update(self, z):
        """Correct x, P with the measurement z (dim_z)."""
        z = np.asarray(z, dtype=np.float64)
        if z.shape != (self.dim_z,):
            raise ValueError(f"z: must have {self.dim_z} entries, got shape {z.shape}")
        H = np.ascontiguousarray(self.H_jacobian(self.x), dtype=np.float64)
        self.y = z - np.asarray(self.hx(self.x), dtype=np.float64)
        self.nis = update_whitened(self.x, self.P, self.y, H, self._W, self._hw, self._ph,
                                   self._dx)

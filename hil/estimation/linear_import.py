"""Linear controller import (what IMPEX did, thesis 3.3.1.4 and appendix C.2): a continuous
state-space model (A, B, C, D) or transfer function, discretised step-invariantly (zero-order
hold on the input) at the sampling period, then run as a block:

    x(n+1) = Ad x(n) + Bd u(n),   y(n) = Cd x(n) + Dd u(n),
    Ad = e^(A T),  Bd = (int_0^T e^(A s) ds) B,  Cd = C,  Dd = D.

Design uses scipy.signal.cont2discrete; the run is a compiled loop on plain arrays.
"""

import numpy as np
from numba import njit
from scipy import signal


def _matrix(name, m, rows=None, cols=None):
    a = np.atleast_2d(np.asarray(m, dtype=np.float64))
    if a.ndim != 2 or not np.all(np.isfinite(a)):
        raise ValueError(f"{name}: must be a finite 2-D matrix, got shape {np.shape(m)}")
    if (rows is not None and a.shape[0] != rows) or (cols is not None and a.shape[1] != cols):
        raise ValueError(f"{name}: must be {rows} x {cols}, got {a.shape[0]} x {a.shape[1]}")
    return a


def check_state_space(A, B, C, D):
    """(A, B, C, D) as float64 matrices with consistent dimensions, or ValueError naming one."""
    A = np.asarray(A, dtype=np.float64)
    n = 0 if A.size == 0 else np.atleast_2d(A).shape[0]
    A = np.zeros((0, 0)) if n == 0 else _matrix("A", A, n, n)
    B, C, D = (np.atleast_2d(np.asarray(v, dtype=np.float64)) for v in (B, C, D))
    m = D.shape[1] if n == 0 else B.shape[1]
    p = D.shape[0] if n == 0 else C.shape[0]
    B = np.zeros((0, m)) if n == 0 else _matrix("B", B, n, None)
    C = np.zeros((p, 0)) if n == 0 else _matrix("C", C, None, n)
    D = _matrix("D", D, p, m)
    return A, B, C, D


def discretize(A, B, C, D, period_s: float):
    """Zero-order-hold (step-invariant) discretisation at period_s: (Ad, Bd, Cd, Dd)."""
    if not period_s > 0:
        raise ValueError(f"period_s must be > 0, got {period_s}")
    A, B, C, D = check_state_space(A, B, C, D)
    if A.shape[0] == 0:
        return A, B, C, D
    Ad, Bd, Cd, Dd, _ = signal.cont2discrete((A, B, C, D), period_s, method="zoh")
    return Ad, Bd, Cd, Dd


def transfer_function_to_state_space(num, den):
    """A proper continuous transfer function num(s)/den(s) (descending powers) as (A, B, C, D);
    a list of numerators for one common denominator gives several outputs."""
    den = np.atleast_1d(np.asarray(den, dtype=np.float64))
    num = np.atleast_1d(np.asarray(num, dtype=np.float64))
    if den.ndim != 1 or den.size == 0 or den[0] == 0 or not np.all(np.isfinite(den)):
        raise ValueError(f"den: must be a finite polynomial with a non-zero leading "
                         f"coefficient, got {den}")
    if num.shape[-1] > den.size:
        raise ValueError(f"num: the transfer function must be proper (degree {num.shape[-1] - 1}"
                         f" > {den.size - 1})")
    return signal.tf2ss(num, den)


@njit(cache=True, error_model="numpy")
def linear_step(A, B, C, D, x, u, y, tmp):
    """y = C x + D u, then x <- A x + B u (tmp: n scratch)."""
    n, m = B.shape
    for i in range(y.shape[0]):
        s = 0.0
        for k in range(n):
            s += C[i, k] * x[k]
        for k in range(m):
            s += D[i, k] * u[k]
        y[i] = s
    for i in range(n):
        s = 0.0
        for k in range(n):
            s += A[i, k] * x[k]
        for k in range(m):
            s += B[i, k] * u[k]
        tmp[i] = s
    for i in range(n):
        x[i] = tmp[i]


class LinearBlock:
    """A discrete linear block: step(u) -> y per tick (u: m inputs, y: p outputs)."""

    def __init__(self, Ad, Bd, Cd, Dd, period_s: float, x0=None):
        self.A, self.B, self.C, self.D = check_state_space(Ad, Bd, Cd, Dd)
        self.period_s = period_s
        n, m, p = self.A.shape[0], self.D.shape[1], self.D.shape[0]
        self.n_states, self.n_inputs, self.n_outputs = n, m, p
        self.x0 = np.zeros(n) if x0 is None else np.asarray(x0, dtype=np.float64).copy()
        if self.x0.shape != (n,):
            raise ValueError(f"x0: must have {n} entries, got shape {self.x0.shape}")
        self.x = self.x0.copy()
        self.y = np.zeros(p)
        self._u = np.zeros(m)
        self._tmp = np.zeros(n)

    @classmethod
    def from_state_space(cls, A, B, C, D, period_s: float, x0=None) -> "LinearBlock":
        """Import a continuous (A, B, C, D), discretised by zero-order hold at period_s."""
        return cls(*discretize(A, B, C, D, period_s), period_s, x0)

    @classmethod
    def from_transfer_function(cls, num, den, period_s: float) -> "LinearBlock":
        """Import a continuous transfer function, discretised by zero-order hold."""
        return cls.from_state_space(*transfer_function_to_state_space(num, den), period_s)

    def reset(self):
        self.x[:] = self.x0

    def step(self, u) -> np.ndarray:
        """Outputs for the inputs u of this tick; the state moves on one period."""
        self._u[:] = u
        linear_step(self.A, self.B, self.C, self.D, self.x, self._u, self.y, self._tmp)
        return self.y

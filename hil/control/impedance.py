"""Model-based impedance control of each arm (thesis 5.1.2, 5.1.3).

Desired impedance between the end-effector X and its target X_d (eq. 5-7), M, B, K
symmetric positive definite 2 x 2 matrices (the condition of the stability theorem, 5.2.1):

    -F_ext = M Xdd + B (Xd - Xd_d) + K (X - X_d)

F_ext is the force the end-effector exerts on its environment (eq. 5-6's sign); a *virtual*
force f_v acting on the end-effector (obstacle repulsion, the virtual impedance between the
end-effectors, 5.2) enters the linear law only, as f_v = -F_ext would, and never the joint
decoupling: there is no real force there to cancel.

Three-part scheme (5.1.3), what the thesis runs:
    (a) linear Cartesian law      Xdd_c = M^-1 (K (X_d - X) + B (Xd_d - Xd) - F_ext + f_v)  (5-24)
    (b) Cartesian decoupling of a joint-decoupled arm
                                  qdd_c = J^-1 (Xdd_c - Jdot qd)                          (5-25)
    (c) joint decoupling          tau = M^(q) qdd_c + V^(q, qd) + F^(qd) + J^T F_ext      (5-26)

Two-part scheme (5.1.2, fig. 5-1): the same law (a), then the Cartesian decoupling in
Cartesian space, F = M_x Xdd_c + v_x + F_x + F_ext and tau = J^T F (eq. 5-23) with
M_x = J^-T M^ J^-1, v_x = J^-T (V^ - M^ J^-1 Jdot qd), F_x = J^-T F^ (eqs 5-17..5-20).
Multiplied out the two are the same torque for any M; with M = M_x(q) the F_ext terms
cancel as well (eq. 5-21's remark: the force does not move the arm). The tests check both.

The compensation terms of (c) switch one by one: inertia (off: the constant part of M^,
cos q2 = 0, instead of M^(q)), centrifugal + Coriolis V^, Coulomb friction F^ (with the sign
of the measured velocity). M^ is row-wise as the model gives it (hil.maths.model).

The constant M (5.1.3: "selected for the worst conditions ... calculated once") is either
configured or `worst_case_mass`: the largest eigenvalue of the symmetric M_x(q) over the
poses of the task, times the identity (an isotropic M keeps the Cartesian error dynamics
of isotropic K, B on the straight line from start to target).
"""

import numpy as np
from numba import njit

from compiled.calls import Kernel, array
from hil.control.packed import field, pack, starts
from hil.maths.kinematics import fk, jacobian, jdot_qd
from hil.maths.model import (
    N_COEF,
    constant_mass_matrix,
    coriolis_centrifugal,
    coulomb_friction,
    mass_matrix_rows,
)

# Switches of the joint-decoupling compensation terms, in the `comp` vector.
COMP_INERTIA, COMP_CORIOLIS_CENTRIFUGAL, COMP_FRICTION = range(3)
COMPENSATION_TERMS = ("inertia", "coriolis_centrifugal", "friction")


# -- the three parts, one arm, scalars --------------------------------------------------------
@njit(cache=True, error_model="numpy")
def linear_cartesian_law(Minv, K, B, ex, ey, evx, evy, fx, fy):
    """(a) Xdd_c = M^-1 (K e + B e_dot + f) (m/s^2); e = X_d - X, f = f_v - F_ext (N)."""
    rx = K[0, 0] * ex + K[0, 1] * ey + B[0, 0] * evx + B[0, 1] * evy + fx
    ry = K[1, 0] * ex + K[1, 1] * ey + B[1, 0] * evx + B[1, 1] * evy + fy
    return Minv[0, 0] * rx + Minv[0, 1] * ry, Minv[1, 0] * rx + Minv[1, 1] * ry


@njit(cache=True, error_model="numpy")
def cartesian_decoupling(j11, j12, j21, j22, ax, ay, jx, jy):
    """(b) qdd_c = J^-1 (Xdd_c - Jdot qd) (rad/s^2); (jx, jy) = Jdot qd."""
    det = j11 * j22 - j12 * j21
    rx = ax - jx
    ry = ay - jy
    return (j22 * rx - j12 * ry) / det, (j11 * ry - j21 * rx) / det


@njit(cache=True, error_model="numpy")
def decoupling_inertia(c, comp, q2):
    """The inertia (m11, m12, m21, m22) the joint decoupling multiplies qdd_c by."""
    if comp[COMP_INERTIA] != 0.0:
        return mass_matrix_rows(c, q2)
    return constant_mass_matrix(c)


@njit(cache=True, error_model="numpy")
def joint_decoupling(c, comp, q2, q1d, q2d, q1dd, q2dd):
    """(c) without the F_ext term: M^ qdd_c + V^ + F^ with the switched terms (N m)."""
    m11, m12, m21, m22 = decoupling_inertia(c, comp, q2)
    t1 = m11 * q1dd + m12 * q2dd
    t2 = m21 * q1dd + m22 * q2dd
    if comp[COMP_CORIOLIS_CENTRIFUGAL] != 0.0:
        v1, v2 = coriolis_centrifugal(c, q2, q1d, q2d)
        t1 += v1
        t2 += v2
    if comp[COMP_FRICTION] != 0.0:
        f1, f2 = coulomb_friction(c, q1d, q2d)
        t1 += f1
        t2 += f2
    return t1, t2


@njit(cache=True, error_model="numpy")
def _arm_state(kin, q1, q2, q1d, q2d):
    x, y = fk(kin, q1, q2)
    j11, j12, j21, j22 = jacobian(kin, q1, q2)
    return x, y, j11 * q1d + j12 * q2d, j21 * q1d + j22 * q2d, j11, j12, j21, j22


@njit(cache=True, error_model="numpy", inline="always")
def three_part_kernel(kin, coef, comp, Minv, K, B, q, qd, x_d, xd_d, f_ext, f_v,
                      tau, qdd_c, x, xd):
    """Both arms through eqs 5-24..5-26. Inputs [arm, ...]: kin 2x5, coef 2xN, Minv, K, B
    2x2x2, q, qd, x_d, xd_d, f_ext, f_v 2x2. Outputs written in place: tau (N m), qdd_c
    (rad/s^2), x, xd (end-effector position m and velocity m/s)."""
    for a in range(2):
        q1, q2, q1d, q2d = q[a, 0], q[a, 1], qd[a, 0], qd[a, 1]
        px, py, vx, vy, j11, j12, j21, j22 = _arm_state(kin[a], q1, q2, q1d, q2d)
        fx, fy = f_ext[a, 0], f_ext[a, 1]
        ax, ay = linear_cartesian_law(Minv[a], K[a], B[a], x_d[a, 0] - px, x_d[a, 1] - py,
                                      xd_d[a, 0] - vx, xd_d[a, 1] - vy,
                                      f_v[a, 0] - fx, f_v[a, 1] - fy)
        jx, jy = jdot_qd(kin[a], q1, q2, q1d, q2d)
        q1dd, q2dd = cartesian_decoupling(j11, j12, j21, j22, ax, ay, jx, jy)
        t1, t2 = joint_decoupling(coef[a], comp, q2, q1d, q2d, q1dd, q2dd)
        # Outputs last: were they stored earlier, the compiler would have to assume they
        # alias the inputs and re-read q, qd (and redo their sines) after every store.
        tau[a, 0] = t1 + j11 * fx + j21 * fy
        tau[a, 1] = t2 + j12 * fx + j22 * fy
        qdd_c[a, 0], qdd_c[a, 1] = q1dd, q2dd
        x[a, 0], x[a, 1], xd[a, 0], xd[a, 1] = px, py, vx, vy


@njit(cache=True, error_model="numpy", inline="always")
def two_part_kernel(kin, coef, comp, Minv, K, B, q, qd, x_d, xd_d, f_ext, f_v,
                    tau, qdd_c, x, xd):
    """Both arms through eqs 5-17..5-23 (Cartesian decoupling in Cartesian space); the same
    arguments as `three_part_kernel`."""
    for a in range(2):
        q1, q2, q1d, q2d = q[a, 0], q[a, 1], qd[a, 0], qd[a, 1]
        px, py, vx, vy, j11, j12, j21, j22 = _arm_state(kin[a], q1, q2, q1d, q2d)
        fex, fey = f_ext[a, 0], f_ext[a, 1]
        ax, ay = linear_cartesian_law(Minv[a], K[a], B[a], x_d[a, 0] - px, x_d[a, 1] - py,
                                      xd_d[a, 0] - vx, xd_d[a, 1] - vy,
                                      f_v[a, 0] - fex, f_v[a, 1] - fey)
        det = j11 * j22 - j12 * j21
        # J^-1 = [[i11, i12], [i21, i22]]; J^-T is its transpose.
        i11, i12, i21, i22 = j22 / det, -j12 / det, -j21 / det, j11 / det
        m11, m12, m21, m22 = decoupling_inertia(coef[a], comp, q2)
        # M_x = J^-T M^ J^-1 (eq. 5-17): first P = M^ J^-1, then J^-T P.
        p11 = m11 * i11 + m12 * i21
        p12 = m11 * i12 + m12 * i22
        p21 = m21 * i11 + m22 * i21
        p22 = m21 * i12 + m22 * i22
        mx11 = i11 * p11 + i21 * p21
        mx12 = i11 * p12 + i21 * p22
        mx21 = i12 * p11 + i22 * p21
        mx22 = i12 * p12 + i22 * p22
        # v_x = J^-T (V^ - M^ J^-1 Jdot qd) (eq. 5-18); F_x = J^-T F^ (eq. 5-20).
        jx, jy = jdot_qd(kin[a], q1, q2, q1d, q2d)
        w1 = -(p11 * jx + p12 * jy)
        w2 = -(p21 * jx + p22 * jy)
        if comp[COMP_CORIOLIS_CENTRIFUGAL] != 0.0:
            v1, v2 = coriolis_centrifugal(coef[a], q2, q1d, q2d)
            w1 += v1
            w2 += v2
        if comp[COMP_FRICTION] != 0.0:
            f1, f2 = coulomb_friction(coef[a], q1d, q2d)
            w1 += f1
            w2 += f2
        # F = M_x Xdd_c + v_x + F_x + F_ext (eq. 5-23); tau = J^T F.
        fx = mx11 * ax + mx12 * ay + i11 * w1 + i21 * w2 + fex
        fy = mx21 * ax + mx22 * ay + i12 * w1 + i22 * w2 + fey
        tau[a, 0] = j11 * fx + j21 * fy
        tau[a, 1] = j12 * fx + j22 * fy
        qdd_c[a, 0] = i11 * (ax - jx) + i12 * (ay - jy)
        qdd_c[a, 1] = i21 * (ax - jx) + i22 * (ay - jy)
        x[a, 0], x[a, 1], xd[a, 0], xd[a, 1] = px, py, vx, vy


# -- the controller's packed state -------------------------------------------------------------
# One buffer (hil.control.packed) for the arrays the kernels read and write.
STATE_FIELDS = (("kin", (2, 5)), ("coef", (2, N_COEF)), ("Minv", (2, 2, 2)), ("K", (2, 2, 2)),
                ("B", (2, 2, 2)), ("tau", (2, 2)), ("qdd_c", (2, 2)), ("x", (2, 2)),
                ("xd", (2, 2)))
(_KIN, _COEF, _MINV, _K, _B, _TAU, _QDD_C, _X, _XD) = starts(STATE_FIELDS)


@njit(cache=True, error_model="numpy", inline="always")
def _fields(s):
    """The views of STATE_FIELDS in the packed state s."""
    return (field(s, _KIN, (2, 5)), field(s, _COEF, (2, N_COEF)), field(s, _MINV, (2, 2, 2)),
            field(s, _K, (2, 2, 2)), field(s, _B, (2, 2, 2)), field(s, _TAU, (2, 2)),
            field(s, _QDD_C, (2, 2)), field(s, _X, (2, 2)), field(s, _XD, (2, 2)))


@njit(cache=True, error_model="numpy")
def three_part_update(s, comp, q, qd, x_d, xd_d, f_ext, f_v):
    """three_part_kernel on the packed state s (STATE_FIELDS)."""
    kin, coef, Minv, K, B, tau, qdd_c, x, xd = _fields(s)
    three_part_kernel(kin, coef, comp, Minv, K, B, q, qd, x_d, xd_d, f_ext, f_v, tau, qdd_c,
                      x, xd)


@njit(cache=True, error_model="numpy")
def two_part_update(s, comp, q, qd, x_d, xd_d, f_ext, f_v):
    """two_part_kernel on the packed state s (STATE_FIELDS)."""
    kin, coef, Minv, K, B, tau, qdd_c, x, xd = _fields(s)
    two_part_kernel(kin, coef, comp, Minv, K, B, q, qd, x_d, xd_d, f_ext, f_v, tau, qdd_c, x,
                    xd)


# -- set-up helpers (numpy, not per tick) ----------------------------------------------------
def cartesian_mass(model, kin, q) -> np.ndarray:
    """M_x(q) = J^-T M^ J^-1 (kg) with the model's symmetric inertia (eqs 5-17, 5-27)."""
    jinv = np.linalg.inv(kin.jacobian(q))
    return jinv.T @ model.M(q) @ jinv


def worst_case_mass(model, kin, poses) -> float:
    """The largest apparent Cartesian mass (kg) over joint poses: max eigenvalue of M_x."""
    worst = 0.0
    for q in poses:
        worst = max(worst, float(np.linalg.eigvalsh(cartesian_mass(model, kin, q))[-1]))
    return worst


def spd_matrix(value, name: str) -> np.ndarray:
    """A 2 x 2 symmetric positive definite matrix from a scalar (times identity) or a 2 x 2
    array; ValueError naming `name` otherwise."""
    m = np.asarray(value, dtype=np.float64)
    if m.ndim == 0:
        m = m * np.eye(2)
    if m.shape != (2, 2) or not np.all(np.isfinite(m)):
        raise ValueError(f"{name} must be a finite number or 2 x 2 matrix, got {value!r}")
    if abs(m[0, 1] - m[1, 0]) > 1e-12 * max(1.0, float(np.abs(m).max())):
        raise ValueError(f"{name} must be symmetric, got {m.tolist()}")
    if np.linalg.eigvalsh(m)[0] <= 0:
        raise ValueError(f"{name} must be positive definite, got eigenvalues "
                         f"{np.linalg.eigvalsh(m).tolist()}")
    return m


def _per_arm(value, name):
    m = np.asarray(value, dtype=np.float64)
    if m.ndim == 3:
        return np.stack([spd_matrix(m[a], f"{name}[{a}]") for a in range(2)])
    return np.stack([spd_matrix(m, name)] * 2)


# The laws through their entry points (compiled.calls): the inputs are only read, in any
# layout (the estimators' outputs are views).
_INPUT = array("float64", 2, "A", readonly=True)
_INPUTS = ("comp", "q", "qd", "x_d", "xd_d", "f_ext", "f_v")


def _law(update) -> Kernel:
    return Kernel(update, s=array("float64", 1), comp=array("float64", 1, readonly=True),
                  q=_INPUT, qd=_INPUT, x_d=_INPUT, xd_d=_INPUT, f_ext=_INPUT, f_v=_INPUT)


class ImpedanceController:
    """Both arms' impedance controllers; state lives in preallocated [arm, ...] arrays.

    kinematics, models: one `ArmKinematics` and one `DynamicModel` per arm. M, K, B: scalar
    (isotropic), 2 x 2, or 2 x 2 x 2 (per arm). compensation: dict of COMPENSATION_TERMS ->
    bool (all on by default). `update` returns `tau` (N m) and leaves the commanded joint
    acceleration in `qdd_c`, the end-effector state in `x`, `xd`. Those arrays and `kin`,
    `coef`, `Minv`, `K`, `B` are views of one buffer (STATE_FIELDS): change them in place.
    """

    kernel: Kernel  # set by the subclasses: the per-tick law on the packed state

    def __init__(self, kinematics, models, M, K, B, compensation=None):
        self.M = _per_arm(M, "M")
        self._state, views = pack(STATE_FIELDS, {
            "kin": np.stack([k.vector() for k in kinematics]),
            "coef": np.stack([np.asarray(m.coefficients, dtype=np.float64) for m in models]),
            "Minv": np.linalg.inv(self.M), "K": _per_arm(K, "K"), "B": _per_arm(B, "B")})
        for name, view in views.items():
            setattr(self, name, view)
        compensation = dict(compensation or {})
        unknown = set(compensation) - set(COMPENSATION_TERMS)
        if unknown:
            raise ValueError(f"unknown compensation terms {sorted(unknown)}; "
                             f"known: {COMPENSATION_TERMS}")
        self.comp = np.array([1.0 if compensation.get(t, True) else 0.0
                              for t in COMPENSATION_TERMS])
        self._zero = np.zeros((2, 2))
        # The law bound to the state it owns; the inputs when new ones come.
        self._kernel = type(self).kernel.bind(s=self._state)
        self._inputs = (None,) * 7

    def update(self, q, qd, x_d, xd_d=None, f_ext=None, f_v=None) -> np.ndarray:
        """Torques (N m, [arm, joint]) for measured q, qd and targets x_d (m), xd_d (m/s);
        f_ext: force each end-effector exerts on its environment, f_v: virtual force on it
        (N, base frame). Missing inputs are zero."""
        z = self._zero
        xd_d = z if xd_d is None else xd_d
        f_ext = z if f_ext is None else f_ext
        f_v = z if f_v is None else f_v
        comp = self.comp  # an attribute others may replace (hil.experiment.controller)
        s_c, s_q, s_qd, s_x, s_xd, s_f, s_fv = self._inputs
        if (q is not s_q or qd is not s_qd or x_d is not s_x or xd_d is not s_xd
                or f_ext is not s_f or f_v is not s_fv or comp is not s_c):
            self._inputs = type(self).kernel.rebind(_INPUTS, self._inputs,
                                                    (comp, q, qd, x_d, xd_d, f_ext, f_v))
        self._kernel(self._state, comp, q, qd, x_d, xd_d, f_ext, f_v)
        return self.tau


class ThreePartImpedance(ImpedanceController):
    """Linear Cartesian law, Cartesian decoupling of a joint-decoupled arm, joint decoupling
    (5.1.3, eqs 5-24..5-26)."""

    kernel = _law(three_part_update)


class TwoPartImpedance(ImpedanceController):
    """Linear Cartesian law and Cartesian decoupling in Cartesian space (5.1.2, eqs
    5-17..5-23): the original scheme the three-part one is compared with (Table 5-1)."""

    kernel = _law(two_part_update)


"""The dual-arm plant: both arms' rigid-body dynamics, friction and payload, integrated with
a fixed step at a multiple of the control rate while the commanded torque is held.

Friction per joint is Coulomb + viscous while the joint slips and stiction while it sticks
(a Karnopp-style switch): a joint at rest stays at rest while the torque needed to hold it is
within its stiction level; a slipping joint whose velocity crosses zero stops there and is
tested for sticking on the next step. The mode of each joint is chosen at the start of every
integration step and held over that step's four RK4 stages.
"""

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from firmware_sim.dynamics import (
    P_L2,
    coriolis_centrifugal,
    mass_matrix,
    point_jacobian,
    point_on_link2,
)
from firmware_sim.params import ArmParams, RigParams


@dataclass(frozen=True)
class StringPayload:
    """An elastic string between the two end-effectors (thesis 4.2.4.1, eqs 4-42..45).

    Slack (distance <= rest_length): no force. Stretched: a spring-damper whose tension
    k (d - L0) + b d_dot pulls the end-effectors together; it never pushes (tension >= 0).
    """

    stiffness: float  # N/m
    damping: float  # N s/m
    rest_length: float  # m

    def __post_init__(self):
        for name in ("stiffness", "damping", "rest_length"):
            if getattr(self, name) < 0:
                raise ValueError(f"payload.{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class PlantConfig:
    """What the stand-in's plant is: parameters, integration rate and optional extras."""

    rig: RigParams = field(default_factory=RigParams)
    rate_hz: float = 10_000.0  # internal integration rate (a multiple of the control rate)
    friction: bool = True
    payload: StringPayload | None = None
    extra_mass_kg: tuple[float, float] = (0.0, 0.0)  # point mass at each end-effector (5.4.1)
    q0: tuple[tuple[float, float], tuple[float, float]] = ((0.6, 1.2), (2.5, -1.2))  # rad

    def arm_params(self) -> tuple[ArmParams, ArmParams]:
        arms = [a.with_payload_mass(m) for a, m in zip(self.rig.arms, self.extra_mass_kg,
                                                        strict=True)]
        if not self.friction:
            arms = [a.without_friction() for a in arms]
        return arms[0], arms[1]


@njit(cache=True, error_model="numpy")
def _sign(x):
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


@njit(cache=True, error_model="numpy")
def _external_torques(P, place, payload, ee_force, q, qd):
    """Joint torques (tl1, tl2, tr1, tr2) from the string and applied end-effector forces."""
    if payload[0] == 0.0 and not ee_force.any():
        return 0.0, 0.0, 0.0, 0.0
    jl = point_jacobian(P[0], place[0, 2], q[0, 0], q[0, 1], P[0, P_L2])
    jr = point_jacobian(P[1], place[1, 2], q[1, 0], q[1, 1], P[1, P_L2])
    flx, fly = ee_force[0, 0], ee_force[0, 1]
    frx, fry = ee_force[1, 0], ee_force[1, 1]
    if payload[0] > 0.0:
        xl, yl = point_on_link2(P[0], place[0, 0], place[0, 1], place[0, 2],
                                q[0, 0], q[0, 1], P[0, P_L2])
        xr, yr = point_on_link2(P[1], place[1, 0], place[1, 1], place[1, 2],
                                q[1, 0], q[1, 1], P[1, P_L2])
        dx, dy = xr - xl, yr - yl
        d = math.sqrt(dx * dx + dy * dy)
        if d > payload[3] and d > 0.0:
            ux, uy = dx / d, dy / d
            vxl = jl[0] * qd[0, 0] + jl[1] * qd[0, 1]
            vyl = jl[2] * qd[0, 0] + jl[3] * qd[0, 1]
            vxr = jr[0] * qd[1, 0] + jr[1] * qd[1, 1]
            vyr = jr[2] * qd[1, 0] + jr[3] * qd[1, 1]
            d_dot = (vxr - vxl) * ux + (vyr - vyl) * uy
            tension = max(0.0, payload[1] * (d - payload[3]) + payload[2] * d_dot)
            flx += tension * ux
            fly += tension * uy
            frx -= tension * ux
            fry -= tension * uy
    return (jl[0] * flx + jl[2] * fly, jl[1] * flx + jl[3] * fly,
            jr[0] * frx + jr[2] * fry, jr[1] * frx + jr[3] * fry)


@njit(cache=True, error_model="numpy")
def _friction_modes(p, fr, q, qd, tau0, tau1, stuck, fsign):
    """Choose stick or slip for both joints of one arm at the start of a step.

    fr rows: stiction, Coulomb, viscous. A joint at exactly zero velocity with a stiction
    level is a candidate to stick; it stays stuck while the torque needed to hold it is
    within stiction, else it breaks away with Coulomb friction opposing that torque.
    """
    for j in range(2):
        if qd[j] != 0.0 or fr[0, j] <= 0.0:
            stuck[j] = False
            fsign[j] = _sign(qd[j])
        else:
            stuck[j] = True
            fsign[j] = 0.0
    for _ in range(2):
        m11, m12, m22 = mass_matrix(p, q[1])
        v1, v2 = coriolis_centrifugal(p, q[1], qd[0], qd[1])
        req0 = 0.0
        req1 = 0.0
        if stuck[0] and stuck[1]:
            req0 = tau0 - v1
            req1 = tau1 - v2
        elif stuck[0]:
            qdd2 = (tau1 - v2 - fr[1, 1] * fsign[1] - fr[2, 1] * qd[1]) / m22
            req0 = tau0 - v1 - m12 * qdd2
        elif stuck[1]:
            qdd1 = (tau0 - v1 - fr[1, 0] * fsign[0] - fr[2, 0] * qd[0]) / m11
            req1 = tau1 - v2 - m12 * qdd1
        r0 = abs(req0) / fr[0, 0] if stuck[0] else 0.0
        r1 = abs(req1) / fr[0, 1] if stuck[1] else 0.0
        if r0 <= 1.0 and r1 <= 1.0:
            return
        if r0 >= r1:
            stuck[0] = False
            fsign[0] = _sign(req0)
        else:
            stuck[1] = False
            fsign[1] = _sign(req1)


@njit(cache=True, error_model="numpy")
def _arm_accel(p, fr, q, qd, tau0, tau1, stuck, fsign):
    """qdd of one arm with its friction modes fixed (rad/s^2)."""
    if stuck[0] and stuck[1]:
        return 0.0, 0.0
    ff0 = fr[1, 0] * fsign[0] + fr[2, 0] * qd[0]
    ff1 = fr[1, 1] * fsign[1] + fr[2, 1] * qd[1]
    m11, m12, m22 = mass_matrix(p, q[1])
    v1, v2 = coriolis_centrifugal(p, q[1], qd[0], qd[1])
    r1 = tau0 - ff0 - v1
    r2 = tau1 - ff1 - v2
    if stuck[0]:
        return 0.0, r2 / m22
    if stuck[1]:
        return r1 / m11, 0.0
    det = m11 * m22 - m12 * m12
    return (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det


@njit(cache=True, error_model="numpy")
def _deriv(P, F, place, payload, ee_force, tau_cmd, q, qd, stuck, fsign, qdd):
    te = _external_torques(P, place, payload, ee_force, q, qd)
    for a in range(2):
        qdd[a, 0], qdd[a, 1] = _arm_accel(P[a], F[a], q[a], qd[a], tau_cmd[a, 0] + te[2 * a],
                                          tau_cmd[a, 1] + te[2 * a + 1], stuck[a], fsign[a])


@njit(cache=True, error_model="numpy")
def _axpy(x, a, y, out):
    for i in range(2):
        for j in range(2):
            out[i, j] = x[i, j] + a * y[i, j]


@njit(cache=True, error_model="numpy")
def advance_kernel(P, F, place, payload, ee_force, tau_cmd, h, n_sub, q, qd, qdd,
                   hist_q, hist_qd, hist_qdd):
    """Integrate both arms n_sub RK4 steps of h seconds with tau_cmd held.

    q, qd, qdd (2 arms x 2 joints) are updated in place; hist_* receive the state at the end
    of every step (for the sensors, which sample and filter at the integration rate).
    """
    stuck = np.zeros((2, 2), dtype=np.bool_)
    fsign = np.zeros((2, 2))
    k1q, k2q, k3q, k4q = np.empty((2, 2)), np.empty((2, 2)), np.empty((2, 2)), np.empty((2, 2))
    k1v, k2v, k3v, k4v = np.empty((2, 2)), np.empty((2, 2)), np.empty((2, 2)), np.empty((2, 2))
    qs, vs = np.empty((2, 2)), np.empty((2, 2))
    for k in range(n_sub):
        te = _external_torques(P, place, payload, ee_force, q, qd)
        for a in range(2):
            _friction_modes(P[a], F[a], q[a], qd[a], tau_cmd[a, 0] + te[2 * a],
                            tau_cmd[a, 1] + te[2 * a + 1], stuck[a], fsign[a])
        k1q[:] = qd
        _deriv(P, F, place, payload, ee_force, tau_cmd, q, qd, stuck, fsign, k1v)
        _axpy(q, 0.5 * h, k1q, qs)
        _axpy(qd, 0.5 * h, k1v, vs)
        k2q[:] = vs
        _deriv(P, F, place, payload, ee_force, tau_cmd, qs, vs, stuck, fsign, k2v)
        _axpy(q, 0.5 * h, k2q, qs)
        _axpy(qd, 0.5 * h, k2v, vs)
        k3q[:] = vs
        _deriv(P, F, place, payload, ee_force, tau_cmd, qs, vs, stuck, fsign, k3v)
        _axpy(q, h, k3q, qs)
        _axpy(qd, h, k3v, vs)
        k4q[:] = vs
        _deriv(P, F, place, payload, ee_force, tau_cmd, qs, vs, stuck, fsign, k4v)
        for a in range(2):
            for j in range(2):
                q[a, j] += h / 6.0 * (k1q[a, j] + 2.0 * k2q[a, j] + 2.0 * k3q[a, j] + k4q[a, j])
                new_v = qd[a, j] + h / 6.0 * (k1v[a, j] + 2.0 * k2v[a, j] + 2.0 * k3v[a, j]
                                              + k4v[a, j])
                # A slipping joint whose velocity crosses zero stops: stiction decides next.
                if F[a, 0, j] > 0.0 and fsign[a, j] != 0.0 and new_v * fsign[a, j] < 0.0:
                    new_v = 0.0
                qd[a, j] = new_v
        _deriv(P, F, place, payload, ee_force, tau_cmd, q, qd, stuck, fsign, qdd)
        hist_q[k] = q
        hist_qd[k] = qd
        hist_qdd[k] = qdd


class DualArmPlant:
    """Both arms' true dynamics; stepped by the stand-in's I/O board once per control tick."""

    def __init__(self, config: PlantConfig | None = None):
        self.config = config or PlantConfig()
        if self.config.rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {self.config.rate_hz}")
        arms = self.config.arm_params()
        self.params = arms
        self._P = np.stack([a.vector() for a in arms])
        self._F = np.array([[a.f_stiction, a.f_coulomb, a.f_viscous] for a in arms])
        self._tau_max = np.array([a.tau_max for a in arms])
        self._place = np.array([[*pl.base_xy, pl.base_angle] for pl in self.config.rig.placements])
        pl = self.config.payload
        self._payload = (np.zeros(4) if pl is None
                         else np.array([1.0, pl.stiffness, pl.damping, pl.rest_length]))
        self.ee_force = np.zeros((2, 2))  # N, applied at each end-effector, base frame
        self.q = np.array(self.config.q0, dtype=np.float64)
        self.qd = np.zeros((2, 2))
        self.qdd = np.zeros((2, 2))
        self.tau = np.zeros((2, 2))  # torque actually applied (after saturation), N m
        self.t = 0.0
        self._hist = None

    def substeps(self, duration: float) -> int:
        """How many integration steps make up `duration` seconds (at least one)."""
        return max(1, round(duration * self.config.rate_hz))

    def advance(self, tau_cmd, duration: float):
        """Hold tau_cmd (2 x 2, N m, saturated at the motors' maxima) for `duration` s.

        Returns the history (q, qd, qdd), each n_sub x 2 x 2, at the integration rate.
        """
        n = self.substeps(duration)
        h = duration / n
        if self._hist is None or self._hist[0].shape[0] != n:
            self._hist = tuple(np.empty((n, 2, 2)) for _ in range(3))
        np.clip(np.asarray(tau_cmd, dtype=np.float64), -self._tau_max, self._tau_max,
                out=self.tau)
        advance_kernel(self._P, self._F, self._place, self._payload, self.ee_force, self.tau,
                       h, n, self.q, self.qd, self.qdd, *self._hist)
        self.t += n * h
        return self._hist

    def ee_position(self, arm: int) -> np.ndarray:
        """Base-frame end-effector position of arm 0 (Left) or 1 (Right), m."""
        p, pl = self._P[arm], self._place[arm]
        return np.array(point_on_link2(p, pl[0], pl[1], pl[2], self.q[arm, 0], self.q[arm, 1],
                                       p[P_L2]))

    def base_pose(self, arm: int) -> tuple[float, float, float]:
        """(x, y, angle) of an arm's base in the common frame."""
        return tuple(self._place[arm])

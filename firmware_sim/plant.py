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
    coriolis_centrifugal_at,
    inertia_constants,
    mass_matrix_at,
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


# Everything the integrator reads and writes, as the fields of one numpy record: a compiled
# caller (the stand-in's board) passes the whole plant as one argument, which costs a
# fraction of passing ten arrays. DualArmPlant's attributes are views of these fields.
PLANT_FIELDS = (("P", (2, 10)),  # each arm's ArmParams.vector()
                ("F", (2, 3, 2)),  # each arm's stiction, Coulomb, viscous friction per joint
                ("tau_max", (2, 2)),  # motor maxima, N m
                ("place", (2, 3)),  # each base's x, y (m) and angle (rad)
                ("payload", (4,)),  # string: on (1) / off (0), stiffness, damping, rest length
                ("ee_force", (2, 2)),  # N, applied at each end-effector, base frame
                ("tau", (2, 2)),  # torque applied (after saturation), N m
                ("q", (2, 2)), ("qd", (2, 2)), ("qdd", (2, 2)))
PLANT_DTYPE = np.dtype([(name, np.float64, shape) for name, shape in PLANT_FIELDS], align=True)


# The integrator works on scalars and tuples: one arm's state is the tuple y = (q1, q2, q1d,
# q2d), its constants c = (alpha, beta, gamma, stiction 1, 2, Coulomb 1, 2, viscous 1, 2),
# its friction modes (stuck 1, stuck 2, sign 1, sign 2). Every helper is inlined into
# advance_kernel. Array views passed between compiled functions cost a reference-count
# update each (an atomic operation); with 10 RK4 steps of both arms per control tick those
# cost more than the dynamics themselves, so no array appears inside a step.
@njit(cache=True, error_model="numpy", inline="always")
def _sign(x):
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


@njit(cache=True, error_model="numpy", inline="always")
def _arm_constants(P, F, a):
    """The tuple c of arm a (see above): inertia constants and friction levels."""
    alpha, beta, gamma = inertia_constants(P[a])
    return (alpha, beta, gamma, F[a, 0, 0], F[a, 0, 1], F[a, 1, 0], F[a, 1, 1],
            F[a, 2, 0], F[a, 2, 1])


@njit(cache=True, error_model="numpy", inline="always")
def _external_torques(P, place, payload, ee_force, left, right):
    """Joint torques (tl1, tl2, tr1, tr2) from the string and applied end-effector forces;
    left, right: the arms' states."""
    jl = point_jacobian(P[0], place[0, 2], left[0], left[1], P[0, P_L2])
    jr = point_jacobian(P[1], place[1, 2], right[0], right[1], P[1, P_L2])
    flx, fly = ee_force[0, 0], ee_force[0, 1]
    frx, fry = ee_force[1, 0], ee_force[1, 1]
    if payload[0] > 0.0:
        xl, yl = point_on_link2(P[0], place[0, 0], place[0, 1], place[0, 2], left[0], left[1],
                                P[0, P_L2])
        xr, yr = point_on_link2(P[1], place[1, 0], place[1, 1], place[1, 2], right[0], right[1],
                                P[1, P_L2])
        dx, dy = xr - xl, yr - yl
        d = math.sqrt(dx * dx + dy * dy)
        if d > payload[3] and d > 0.0:
            ux, uy = dx / d, dy / d
            vxl = jl[0] * left[2] + jl[1] * left[3]
            vyl = jl[2] * left[2] + jl[3] * left[3]
            vxr = jr[0] * right[2] + jr[1] * right[3]
            vyr = jr[2] * right[2] + jr[3] * right[3]
            d_dot = (vxr - vxl) * ux + (vyr - vyl) * uy
            tension = max(0.0, payload[1] * (d - payload[3]) + payload[2] * d_dot)
            flx += tension * ux
            fly += tension * uy
            frx -= tension * ux
            fry -= tension * uy
    return (jl[0] * flx + jl[2] * fly, jl[1] * flx + jl[3] * fly,
            jr[0] * frx + jr[2] * fry, jr[1] * frx + jr[3] * fry)


@njit(cache=True, error_model="numpy", inline="always")
def _friction_modes(c, y, tau1, tau2, c2, s2):
    """Stick or slip for both joints of one arm at the start of a step: (stuck 1, stuck 2,
    sign 1, sign 2), the signs being those of the Coulomb friction's direction of motion.

    c2, s2: cos and sin of the elbow angle. A joint at exactly zero velocity with a stiction
    level is a candidate to stick; it stays stuck while the torque needed to hold it is
    within stiction, else it breaks away with Coulomb friction opposing that torque.
    """
    q1d, q2d = y[2], y[3]
    stuck1 = q1d == 0.0 and c[3] > 0.0
    stuck2 = q2d == 0.0 and c[4] > 0.0
    sgn1 = 0.0 if stuck1 else _sign(q1d)
    sgn2 = 0.0 if stuck2 else _sign(q2d)
    if not (stuck1 or stuck2):
        return stuck1, stuck2, sgn1, sgn2
    m11, m12, m22 = mass_matrix_at(c[0], c[1], c[2], c2)
    v1, v2 = coriolis_centrifugal_at(c[2], s2, q1d, q2d)
    for _ in range(2):
        req1 = 0.0
        req2 = 0.0
        if stuck1 and stuck2:
            req1 = tau1 - v1
            req2 = tau2 - v2
        elif stuck1:
            qdd2 = (tau2 - v2 - c[6] * sgn2 - c[8] * q2d) / m22
            req1 = tau1 - v1 - m12 * qdd2
        elif stuck2:
            qdd1 = (tau1 - v1 - c[5] * sgn1 - c[7] * q1d) / m11
            req2 = tau2 - v2 - m12 * qdd1
        r1 = abs(req1) / c[3] if stuck1 else 0.0
        r2 = abs(req2) / c[4] if stuck2 else 0.0
        if r1 <= 1.0 and r2 <= 1.0:
            break
        if r1 >= r2:
            stuck1 = False
            sgn1 = _sign(req1)
        else:
            stuck2 = False
            sgn2 = _sign(req2)
    return stuck1, stuck2, sgn1, sgn2


@njit(cache=True, error_model="numpy", inline="always")
def _arm_accel(c, mode, y, tau1, tau2, c2, s2):
    """qdd (q1dd, q2dd) of one arm at state y with its friction modes fixed (rad/s^2)."""
    stuck1, stuck2, sgn1, sgn2 = mode
    if stuck1 and stuck2:
        return 0.0, 0.0
    m11, m12, m22 = mass_matrix_at(c[0], c[1], c[2], c2)
    v1, v2 = coriolis_centrifugal_at(c[2], s2, y[2], y[3])
    r1 = tau1 - (c[5] * sgn1 + c[7] * y[2]) - v1
    r2 = tau2 - (c[6] * sgn2 + c[8] * y[3]) - v2
    if stuck1:
        return 0.0, r2 / m22
    if stuck2:
        return r1 / m11, 0.0
    det = m11 * m22 - m12 * m12
    return (m22 * r1 - m12 * r2) / det, (m11 * r2 - m12 * r1) / det


@njit(cache=True, error_model="numpy", inline="always")
def _slopes(P, place, payload, ee_force, external, cl, cr, ml, mr, tau, yl, yr, csl, csr):
    """dy/dt of both arms at (yl, yr); csl, csr: (cos, sin) of each elbow angle there."""
    tl1, tl2, tr1, tr2 = tau
    if external:
        el1, el2, er1, er2 = _external_torques(P, place, payload, ee_force, yl, yr)
        tl1, tl2, tr1, tr2 = tl1 + el1, tl2 + el2, tr1 + er1, tr2 + er2
    al = _arm_accel(cl, ml, yl, tl1, tl2, csl[0], csl[1])
    ar = _arm_accel(cr, mr, yr, tr1, tr2, csr[0], csr[1])
    return (yl[2], yl[3], al[0], al[1]), (yr[2], yr[3], ar[0], ar[1])


@njit(cache=True, error_model="numpy", inline="always")
def _along(y, h, k):
    """The state y + h k."""
    return (y[0] + h * k[0], y[1] + h * k[1], y[2] + h * k[2], y[3] + h * k[3])


@njit(cache=True, error_model="numpy", inline="always")
def _elbow_trig(y):
    """(cos, sin) of the elbow angle: all the trigonometry M and V need."""
    return math.cos(y[1]), math.sin(y[1])


@njit(cache=True, error_model="numpy", inline="always")
def _crossing_stops(v, stiction, sgn):
    """A slipping joint whose velocity crosses zero stops there; stiction decides next."""
    return 0.0 if stiction > 0.0 and sgn != 0.0 and v * sgn < 0.0 else v


@njit(cache=True, error_model="numpy", inline="always")
def _rk4_step(c, mode, y, k1, k2, k3, k4, h):
    """The state after one RK4 step from y with slopes k1..k4."""
    w = h / 6.0
    return (y[0] + w * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0]),
            y[1] + w * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1]),
            _crossing_stops(y[2] + w * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2]), c[3],
                            mode[2]),
            _crossing_stops(y[3] + w * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3]), c[4],
                            mode[3]))


@njit(cache=True, error_model="numpy", inline="always")
def _saturate(x, limit):
    return -limit if x < -limit else (limit if x > limit else x)


@njit(cache=True, error_model="numpy")
def advance_kernel(plant, tau_cmd, h, n_sub, hist):
    """Integrate both arms n_sub RK4 steps of h seconds with tau_cmd held.

    plant: `DualArmPlant.record` (PLANT_FIELDS). Its tau receives tau_cmd saturated at
    tau_max (the torque applied); q, qd, qdd (2 arms x 2 joints) are updated in place;
    hist[0], hist[1], hist[2] (each n_sub x 2 x 2) receive q, qd, qdd at the end of every
    step (for the sensors, which sample and filter at the integration rate).
    """
    r = plant[0]
    P, F, place, payload, ee_force = r.P, r.F, r.place, r.payload, r.ee_force
    tau, tau_max, q, qd, qdd = r.tau, r.tau_max, r.q, r.qd, r.qdd
    for a in range(2):
        for j in range(2):
            tau[a, j] = _saturate(tau_cmd[a, j], tau_max[a, j])
    cl, cr = _arm_constants(P, F, 0), _arm_constants(P, F, 1)
    # Nothing outside the arms (the string, applied end-effector forces) pushes on them:
    # then each arm's slopes need only its own state.
    external = (payload[0] > 0.0 or ee_force[0, 0] != 0.0 or ee_force[0, 1] != 0.0
                or ee_force[1, 0] != 0.0 or ee_force[1, 1] != 0.0)
    torques = (tau[0, 0], tau[0, 1], tau[1, 0], tau[1, 1])
    yl = (q[0, 0], q[0, 1], qd[0, 0], qd[0, 1])
    yr = (q[1, 0], q[1, 1], qd[1, 0], qd[1, 1])
    # The elbow's cos / sin at the start of a step are those at the end of the step before.
    csl, csr = _elbow_trig(yl), _elbow_trig(yr)
    dl = (0.0, 0.0, qdd[0, 0], qdd[0, 1])
    dr = (0.0, 0.0, qdd[1, 0], qdd[1, 1])
    for k in range(n_sub):
        tl1, tl2, tr1, tr2 = torques
        if external:
            el1, el2, er1, er2 = _external_torques(P, place, payload, ee_force, yl, yr)
            tl1, tl2, tr1, tr2 = tl1 + el1, tl2 + el2, tr1 + er1, tr2 + er2
        ml = _friction_modes(cl, yl, tl1, tl2, csl[0], csl[1])
        mr = _friction_modes(cr, yr, tr1, tr2, csr[0], csr[1])
        k1l, k1r = _slopes(P, place, payload, ee_force, external, cl, cr, ml, mr, torques,
                           yl, yr, csl, csr)
        sl, sr = _along(yl, 0.5 * h, k1l), _along(yr, 0.5 * h, k1r)
        k2l, k2r = _slopes(P, place, payload, ee_force, external, cl, cr, ml, mr, torques,
                           sl, sr, _elbow_trig(sl), _elbow_trig(sr))
        sl, sr = _along(yl, 0.5 * h, k2l), _along(yr, 0.5 * h, k2r)
        k3l, k3r = _slopes(P, place, payload, ee_force, external, cl, cr, ml, mr, torques,
                           sl, sr, _elbow_trig(sl), _elbow_trig(sr))
        sl, sr = _along(yl, h, k3l), _along(yr, h, k3r)
        k4l, k4r = _slopes(P, place, payload, ee_force, external, cl, cr, ml, mr, torques,
                           sl, sr, _elbow_trig(sl), _elbow_trig(sr))
        yl = _rk4_step(cl, ml, yl, k1l, k2l, k3l, k4l, h)
        yr = _rk4_step(cr, mr, yr, k1r, k2r, k3r, k4r, h)
        csl, csr = _elbow_trig(yl), _elbow_trig(yr)
        # The acceleration at the step's end (with the step's modes), for the accelerometers.
        dl, dr = _slopes(P, place, payload, ee_force, external, cl, cr, ml, mr, torques,
                         yl, yr, csl, csr)
        for a, y, d in ((0, yl, dl), (1, yr, dr)):
            hist[0, k, a, 0], hist[0, k, a, 1] = y[0], y[1]
            hist[1, k, a, 0], hist[1, k, a, 1] = y[2], y[3]
            hist[2, k, a, 0], hist[2, k, a, 1] = d[2], d[3]
    for a, y, d in ((0, yl, dl), (1, yr, dr)):
        q[a, 0], q[a, 1], qd[a, 0], qd[a, 1] = y
        qdd[a, 0], qdd[a, 1] = d[2], d[3]


@njit(cache=True, error_model="numpy")
def ee_positions_kernel(plant, out):
    """Both end-effectors' common-frame positions (out[arm] = x, y; m) from the plant's
    record: one compiled call, for ground truth every tick."""
    r = plant[0]
    P, place, q = r.P, r.place, r.q
    for a in range(2):
        out[a, 0], out[a, 1] = point_on_link2(P[a], place[a, 0], place[a, 1], place[a, 2],
                                              q[a, 0], q[a, 1], P[a, P_L2])


class DualArmPlant:
    """Both arms' true dynamics; stepped by the stand-in's I/O board once per control tick."""

    def __init__(self, config: PlantConfig | None = None):
        self.config = config or PlantConfig()
        if self.config.rate_hz <= 0:
            raise ValueError(f"rate_hz must be > 0, got {self.config.rate_hz}")
        arms = self.config.arm_params()
        self.params = arms
        self.record = np.zeros(1, dtype=PLANT_DTYPE)
        fields = {name: self.record[name][0] for name, _ in PLANT_FIELDS}
        self._P, self._F, self._tau_max = fields["P"], fields["F"], fields["tau_max"]
        self._place, self._payload = fields["place"], fields["payload"]
        self._P[:] = [a.vector() for a in arms]
        self._F[:] = [[a.f_stiction, a.f_coulomb, a.f_viscous] for a in arms]
        self._tau_max[:] = [a.tau_max for a in arms]
        self._place[:] = [[*pl.base_xy, pl.base_angle] for pl in self.config.rig.placements]
        pl = self.config.payload
        if pl is not None:
            self._payload[:] = (1.0, pl.stiffness, pl.damping, pl.rest_length)
        self.ee_force = fields["ee_force"]  # N, applied at each end-effector, base frame
        self.q = fields["q"]
        self.q[:] = self.config.q0
        self.qd = fields["qd"]
        self.qdd = fields["qdd"]
        self.tau = fields["tau"]  # torque actually applied (after saturation), N m
        self.t = 0.0
        self._hist = np.empty((3, 0, 2, 2))

    def substeps(self, duration: float) -> int:
        """How many integration steps make up `duration` seconds (at least one)."""
        return max(1, round(duration * self.config.rate_hz))

    def history(self, n_sub: int) -> np.ndarray:
        """The buffer advance_kernel writes each step's q, qd, qdd into (3 x n_sub x 2 x 2)."""
        if self._hist.shape[1] != n_sub:
            self._hist = np.empty((3, n_sub, 2, 2))
        return self._hist

    def advance(self, tau_cmd, duration: float):
        """Hold tau_cmd (2 x 2, N m, saturated at the motors' maxima) for `duration` s.

        Returns the history (q, qd, qdd), each n_sub x 2 x 2, at the integration rate.
        """
        n = self.substeps(duration)
        h = duration / n
        hist = self.history(n)
        advance_kernel(self.record, np.asarray(tau_cmd, dtype=np.float64), h, n, hist)
        self.t += n * h
        return hist[0], hist[1], hist[2]

    def ee_position(self, arm: int) -> np.ndarray:
        """Base-frame end-effector position of arm 0 (Left) or 1 (Right), m."""
        p, pl = self._P[arm], self._place[arm]
        return np.array(point_on_link2(p, pl[0], pl[1], pl[2], self.q[arm, 0], self.q[arm, 1],
                                       p[P_L2]))

    def ee_positions_into(self, out: np.ndarray) -> np.ndarray:
        """Both end-effector positions into out (2 x 2, m; row = arm), as ee_position."""
        ee_positions_kernel(self.record, out)
        return out

    def base_pose(self, arm: int) -> tuple[float, float, float]:
        """(x, y, angle) of an arm's base in the common frame."""
        return tuple(self._place[arm])

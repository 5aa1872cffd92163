"""The estimator bank: all four joint-acceleration estimators of 5.5.3.1 in the same tick
(second difference, accelerometers, EKF-K, EKF-D), one of them feeding the observer and the
others only logged, as the thesis's comparison program did; optionally the online
identification. Every estimate is a named signal in one float64 block (`values`, which may
be a view into the loop's shared memory).

Per tick, after reading the measurement and before the controller:

    bank.step(q, accel, tau_applied, dt_s)   # tau_applied: torque over the period just
                                             # ended; dt_s: the sample's own time (s)
    bank.qdd, bank.qdd_pred            # [arm, joint] views: the observer's input and the
                                       # EKF's one-step prediction (5.5.3.4)

Signals (arm = left/right, j = 1/2): est.<method>.<arm>.qdd<j> for the four methods,
est.ekf_k|ekf_d.<arm>.q<j>, .qd<j>, .qdd<j>_pred, .nis; est.<arm>.qdd<j> and
est.<arm>.qdd<j>_pred (the feed); ident.<arm>.joint<j>.phi<i> when identification is on.
"""

import numpy as np
from numba import njit

from compiled.calls import FLOAT, INT, Kernel, array
from drivers.rig import ARMS, RigDescription
from hil.control.packed import field
from hil.estimation.accel_from_accelerometer import AccelerometerAcceleration, accelerometer_step
from hil.estimation.ekf_dynamic import EkfDynamic, ekfd_step
from hil.estimation.ekf_kinematic import EkfKinematic, ekfk_step
from hil.estimation.identification import (
    THESIS_FINAL,
    RegressorIdentifier,
    identify_step,
    model_phi,
)
from hil.estimation.second_difference import SecondDifference, second_difference_step
from hil.estimation.settings import FEEDS, EstimationSettings
from hil.maths.filters import gap_steps
from hil.maths.model import ArmModel

PER_JOINT = ("second_difference.qdd", "accelerometer.qdd", "ekf_k.q", "ekf_k.qd", "ekf_k.qdd",
             "ekf_k.qdd_pred", "ekf_d.q", "ekf_d.qd", "ekf_d.qdd", "ekf_d.qdd_pred", "qdd",
             "qdd_pred")
PER_ARM = len(PER_JOINT) * 2 + 2


def signal_names(n_arms: int = 2) -> list[str]:
    """Names of `values`, in order (see the module docstring)."""
    names = []
    for a in range(n_arms):
        arm = ARMS[a]
        for j in (1, 2):
            for s in PER_JOINT:
                method, _, quantity = s.rpartition(".")
                prefix = f"est.{method}.{arm}" if method else f"est.{arm}"
                suffix = quantity.replace("_pred", f"{j}_pred") if "_pred" in quantity \
                    else f"{quantity}{j}"
                names.append(f"{prefix}.{suffix}")
        names += [f"est.ekf_k.{arm}.nis", f"est.ekf_d.{arm}.nis"]
    return names


@njit(cache=True, error_model="numpy", inline="always")
def publish(values, sd, acc, kx, kxp, knis, dx, dxp, dnis, feed):
    """Copy every estimate into values (layout of signal_names); feed: index into FEEDS."""
    for a in range(sd.shape[0]):
        base = a * 26
        for j in range(2):
            b = base + 12 * j
            values[b] = sd[a, j]
            values[b + 1] = acc[a, j]
            values[b + 2] = kx[a, j]
            values[b + 3] = kx[a, 2 + j]
            values[b + 4] = kx[a, 4 + j]
            values[b + 5] = kxp[a, 4 + j]
            values[b + 6] = dx[a, j]
            values[b + 7] = dx[a, 2 + j]
            values[b + 8] = dx[a, 4 + j]
            values[b + 9] = dxp[a, 4 + j]
            if feed == 0:
                values[b + 10] = sd[a, j]
                values[b + 11] = sd[a, j]
            elif feed == 1:
                values[b + 10] = acc[a, j]
                values[b + 11] = acc[a, j]
            elif feed == 2:
                values[b + 10] = kx[a, 4 + j]
                values[b + 11] = kxp[a, 4 + j]
            else:
                values[b + 10] = dx[a, 4 + j]
                values[b + 11] = dxp[a, 4 + j]
        values[base + 24] = knis[a]
        values[base + 25] = dnis[a]


# The bank's whole state in one float64 buffer (one compiled call with few arguments: each
# array argument costs its unboxing). (object, attribute, shape) in buffer order;
# the estimators' attributes become views into the buffer, bank_step takes the same views
# (hil.control.packed.field). The estimators' per-tick functions are compiled into bank_step
# (inline="always"): called, each array view they take costs a reference count update.
# Editing one of them recompiles bank_step (numba's cache keyed by what it reaches:
# compiled.cache).
def state_fields(n):
    """The packed layout for n arms (see bank_step, which reads it in this order)."""
    return (("second_difference", "_q", (n, 2, 2)), ("second_difference", "_count", (1,)),
            ("second_difference", "_h", (1,)),
            ("second_difference", "coefficients", (5,)),
            ("second_difference", "_filter", (n, 2, 4)), ("second_difference", "qdd", (n, 2)),
            ("accelerometer", "geometry", (n, 5)), ("accelerometer", "base_angle", (n,)),
            ("accelerometer", "_q", (n, 2)), ("accelerometer", "_count", (1,)),
            ("accelerometer", "coefficients", (5,)), ("accelerometer", "_filter", (n, 2, 4)),
            ("accelerometer", "raw", (n, 2)), ("accelerometer", "qdd", (n, 2)),
            ("ekf_k", "x", (n, 6)), ("ekf_k", "x_pred", (n, 6)), ("ekf_k", "P", (n, 6, 6)),
            ("ekf_k", "nis", (n,)), ("ekf_k", "started", (n,)), ("ekf_k", "geometry", (n, 5)),
            ("ekf_k", "F", (6, 6)), ("ekf_k", "Q", (6, 6)), ("ekf_k", "W", (4, 4)),
            ("ekf_k", "P0", (6, 6)), ("ekf_k", "_work", (4, 6, 6)),
            ("ekf_d", "x", (n, 6)), ("ekf_d", "x_pred", (n, 6)), ("ekf_d", "P", (n, 6, 6)),
            ("ekf_d", "nis", (n,)), ("ekf_d", "started", (n,)), ("ekf_d", "tau_prev", (n, 2)),
            ("ekf_d", "geometry", (n, 5)), ("ekf_d", "phi", (n, 2, 6)), ("ekf_d", "gamma", (3,)),
            ("ekf_d", "Q", (6, 6)), ("ekf_d", "W", (4, 4)), ("ekf_d", "P0", (6, 6)),
            ("ekf_d", "_work", (6, 6, 6)))


@njit(cache=True, error_model="numpy")
def bank_step(buf, off, values, q, accel, tau, T, feed, dt):
    """The four estimators and publish in one compiled call, state in buf (state_fields);
    dt (s): the time of this sample after the last one (0: a repeated sample)."""
    n = q.shape[0]
    sd_q = field(buf, off[0], (n, 2, 2))
    sd_count = field(buf, off[1], (1,))
    sd_h = field(buf, off[2], (1,))
    sd_c = field(buf, off[3], (5,))
    sd_s = field(buf, off[4], (n, 2, 4))
    sd_out = field(buf, off[5], (n, 2))
    ac_g = field(buf, off[6], (n, 5))
    ac_base = field(buf, off[7], (n,))
    ac_q = field(buf, off[8], (n, 2))
    ac_count = field(buf, off[9], (1,))
    ac_c = field(buf, off[10], (5,))
    ac_s = field(buf, off[11], (n, 2, 4))
    ac_raw = field(buf, off[12], (n, 2))
    ac_out = field(buf, off[13], (n, 2))
    k_x = field(buf, off[14], (n, 6))
    k_xp = field(buf, off[15], (n, 6))
    k_p = field(buf, off[16], (n, 6, 6))
    k_nis = field(buf, off[17], (n,))
    k_started = field(buf, off[18], (n,))
    k_g = field(buf, off[19], (n, 5))
    k_f = field(buf, off[20], (6, 6))
    k_q = field(buf, off[21], (6, 6))
    k_w = field(buf, off[22], (4, 4))
    k_p0 = field(buf, off[23], (6, 6))
    k_work = field(buf, off[24], (4, 6, 6))
    d_x = field(buf, off[25], (n, 6))
    d_xp = field(buf, off[26], (n, 6))
    d_p = field(buf, off[27], (n, 6, 6))
    d_nis = field(buf, off[28], (n,))
    d_started = field(buf, off[29], (n,))
    d_taup = field(buf, off[30], (n, 2))
    d_g = field(buf, off[31], (n, 5))
    d_phi = field(buf, off[32], (n, 2, 6))
    d_gam = field(buf, off[33], (3,))
    d_q = field(buf, off[34], (6, 6))
    d_w = field(buf, off[35], (4, 4))
    d_p0 = field(buf, off[36], (6, 6))
    d_work = field(buf, off[37], (6, 6, 6))
    steps = gap_steps(dt, T)
    second_difference_step(sd_q, sd_count, sd_c, sd_s, q, T, sd_out, dt, sd_h)
    accelerometer_step(ac_g, ac_base, ac_q, ac_count, ac_c, ac_s, ac_raw, q, accel, T, ac_out,
                       dt)
    ekfk_step(k_x, k_xp, k_p, k_nis, k_started, q, accel, k_g, k_f, k_q, k_w, k_p0, k_work,
              steps)
    ekfd_step(d_x, d_xp, d_p, d_nis, d_started, q, accel, tau, d_taup, d_g, d_phi, d_gam, d_q,
              d_w, d_p0, d_work, steps)
    publish(values, sd_out, ac_out, k_x, k_xp, k_nis, d_x, d_xp, d_nis, feed)


def pack_state(owner, n):
    """Move the estimators' arrays into one buffer; their attributes become views of it.
    Returns (buffer, offsets)."""
    fields = state_fields(n)
    sizes = [int(np.prod(shape)) for _, _, shape in fields]
    off = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    buf = np.zeros(int(off[-1]))
    for i, (obj, attr, shape) in enumerate(fields):
        est = getattr(owner, obj)
        old = np.asarray(getattr(est, attr), dtype=np.float64)
        if old.shape != shape:
            raise AssertionError(f"{obj}.{attr}: shape {old.shape}, layout {shape}")
        view = buf[off[i]:off[i + 1]].reshape(shape)
        view[...] = old
        setattr(est, attr, view)
    return buf, off


def ekf_d_model(setting, models) -> np.ndarray:
    """EKF-D's model parameters [arm, joint, 6] from the ekf_d.model setting."""
    if isinstance(setting, str):
        if setting == "thesis":
            return np.stack([THESIS_FINAL["4-18"]] * len(models))
        return np.stack([model_phi(m) for m in models])
    return np.stack([np.asarray(setting, dtype=np.float64)] * len(models))


# bank_step through its entry point (compiled.calls): the readings are only read.
_READING = array("float64", 2, readonly=True)
_STEP = Kernel(bank_step, buf=array("float64", 1), off=array("int64", 1),
               values=array("float64", 1), q=_READING, accel=_READING, tau=_READING, T=FLOAT,
               feed=INT, dt=FLOAT)


class EstimatorBank:
    """Both arms' estimators, stepped together once per tick.

    models: the controller's ArmModel per arm (default ArmModel() for both; l1 and, for
    EKF-D's "controller" model, the dynamics); radius: [arm, (x, y)] accelerometer distances
    from the elbow (m); base_angle: per arm (rad); values: where to put the signals (a
    float64 block of len(signal_names)).
    """

    def __init__(self, period_s: float, settings: EstimationSettings | None = None,
                 models=None, radius=((0.15, 0.15), (0.15, 0.15)), base_angle=(0.0, 0.0),
                 values=None):
        settings = settings or EstimationSettings()
        models = models or (ArmModel(), ArmModel())
        settings.check_period(period_s)
        if settings.feed not in FEEDS:
            raise ValueError(f"estimation.feed: must be one of {FEEDS}, got {settings.feed!r}")
        self.period_s = period_s
        self.settings = settings
        n = len(models)
        radius = np.asarray(radius, dtype=np.float64)
        if radius.shape != (n, 2):
            raise ValueError(f"radius: must be [arm, (x, y)] of shape ({n}, 2), got "
                             f"{radius.shape}")
        l1 = [m.l1 for m in models]
        self.second_difference = SecondDifference(period_s, settings.second_difference_cutoff_hz,
                                                  n_arms=n)
        self.accelerometer = AccelerometerAcceleration(
            period_s, l1, radius[:, 0], radius[:, 1], bias=settings.accelerometer_bias[:n],
            base_angle=base_angle, cutoff_hz=settings.accelerometer_cutoff_hz, n_arms=n)
        k, d = settings.ekf_k, settings.ekf_d
        self.ekf_k = EkfKinematic(period_s, l1, radius[:, 0], radius[:, 1], Q=k.Q, R=k.R,
                                  P0=k.P0, n_arms=n)
        self.ekf_d = EkfDynamic(period_s, l1, radius[:, 0], radius[:, 1],
                                ekf_d_model(settings.ekf_d_model, models), Q=d.Q, R=d.R,
                                P0=d.P0, n_arms=n)
        self._state, self._offsets = pack_state(self, n)
        self.feed = FEEDS.index(settings.feed)
        self.qdd, self.qdd_pred = self._views(self.feed)
        self.names = signal_names(n)
        ident = settings.identification
        self.identifier = None
        if ident.enabled:
            self.identifier = RegressorIdentifier(ident.regressor, ident.algorithm, None,
                                                  ident.P0, ident.r, ident.forgetting,
                                                  np.dtype(ident.dtype), n_arms=n,
                                                  min_speed=ident.min_speed)
            self._ident_source = FEEDS.index(ident.source)
            self._qd = np.zeros((n, 2))
            self._q_last = np.zeros((n, 2))
            for a in range(n):
                for j in range(2):
                    for i in range(self.identifier.n):
                        self.names.append(f"ident.{ARMS[a]}.joint{j + 1}.phi{i + 1}")
        size = len(self.names)
        self.values = np.zeros(size) if values is None else values
        if self.values.shape != (size,) or self.values.dtype != np.float64:
            raise ValueError(f"values: must be a float64 block of {size} entries")
        self.index = {name: i for i, name in enumerate(self.names)}
        self._ticks = 0
        # The step bound to the state and signals the bank owns; the readings when new ones
        # come.
        self._bank_step = _STEP.bind(buf=self._state, off=self._offsets, values=self.values)
        self._inputs = (None, None, None)
        if self.identifier is not None:
            idn = self.identifier
            out = self.values[size - idn.theta.size:].reshape(idn.theta.shape)
            out[...] = idn.theta
            if idn.dtype == np.float64:  # the estimates are their own signals
                idn.theta = out
            self._ident_out = out
            if self._ident_source >= 2:
                est = self.ekf_k if self._ident_source == 2 else self.ekf_d
                self._ident_qd, self._ident_qdd = est.x[:, 2:4], est.x[:, 4:6]
            else:
                self._ident_qd, self._ident_qdd = self._qd, self._views(self._ident_source)[0]

    @classmethod
    def from_rig(cls, rig: RigDescription, period_s: float,
                 settings: EstimationSettings | None = None, models=None,
                 base_angle=(0.0, 0.0), values=None) -> "EstimatorBank":
        """A bank with the accelerometer radii of a rig description."""
        radius = np.full((len(ARMS), 2), np.nan)
        for a in rig.accels:
            radius[ARMS.index(a.arm), "xy".index(a.axis)] = a.radius_m
        if np.any(np.isnan(radius)):
            raise ValueError("rig: every arm needs an x and a y accelerometer for the "
                             "estimators")
        return cls(period_s, settings, models, radius, base_angle, values)

    def _views(self, feed):
        return [(self.second_difference.qdd, self.second_difference.qdd),
                (self.accelerometer.qdd, self.accelerometer.qdd),
                (self.ekf_k.x[:, 4:6], self.ekf_k.x_pred[:, 4:6]),
                (self.ekf_d.x[:, 4:6], self.ekf_d.x_pred[:, 4:6])][feed]

    def step(self, q: np.ndarray, accel: np.ndarray, tau_applied: np.ndarray,
             dt_s: float | None = None):
        """One tick: q [arm, joint] rad, accel [arm, (x, y)] m/s^2 (bias-calibrated, sensor
        frame), tau_applied [arm, joint] N m over the period that just ended (float64,
        C-contiguous; checked when a new array comes: another kind is refused), dt_s the time of
        this sample after the last one (s; None: one period; 0: a repeated sample, which
        changes no estimate; NaN: not known, the estimates hold and the differences start
        again from it)."""
        dt = self.period_s if dt_s is None else float(dt_s)
        seen_q, seen_accel, seen_tau = self._inputs
        if q is not seen_q or accel is not seen_accel or tau_applied is not seen_tau:
            self._inputs = _STEP.rebind(("q", "accel", "tau"), self._inputs,
                                        (q, accel, tau_applied))
        self._bank_step(self._state, self._offsets, self.values, q, accel, tau_applied,
                        self.period_s, self.feed, dt)
        if self.identifier is not None:
            if dt > 0.0 or not self._ticks:
                self._identify(q, tau_applied, dt)
            elif dt != dt:  # its time not known: the next velocity is taken from it
                self._q_last[:] = q
        self._ticks += 1

    def _identify(self, q, tau, dt):
        idn = self.identifier
        if self._ident_source < 2:  # backward-difference velocity for the non-EKF sources
            if self._ticks:
                np.subtract(q, self._q_last, out=self._qd)
                self._qd /= dt
            self._q_last[:] = q
        idn.samples += identify_step(idn._kind, idn._alg, idn.theta, idn.C, q, self._ident_qd,
                                     self._ident_qdd, tau, idn.r, idn.forgetting,
                                     idn.min_speed, idn._rows, idn._tmp, idn._work)
        if idn.theta is not self._ident_out:
            np.copyto(self._ident_out, idn.theta)

    def signal(self, name: str) -> float:
        """The latest value of one signal by name."""
        return float(self.values[self.index[name]])

"""The acceleration perturbation observer of the three-part impedance controller (5.3).

Eq. 5-50 estimates the perturbation as the acceleration the last command should have made
on the model minus the acceleration the arm really had,

    Delta qdd(t-1) = M^-1(q) tau(t-1) - qdd(t-1),

and eq. 5-53 adds it to the next command, tau = M(q) (qdd_c + Delta qdd). With any
model-based compensation terms switched on as well (5.3.3.2 test 5) only the inertial share
of the torque belongs in that difference, and M^-1 of the inertial share is exactly the
acceleration the command intended, a = qdd_c + g Delta qdd. So the observer works in
accelerations, as 5.3.1 writes it,

    d(k)       = a_lagged - qdd_meas,          a(k) = qdd_c(k) + g Delta(k),
    Delta(k)   = Butterworth(d)(k)  [optional: Adams-Moulton one step ahead, 5.4],
    tau_obs(k) = M_s(q) g Delta(k),

which equals eq. 5-50 whenever the observer's inertia is the decoupling's. M_s is the
model's *symmetric* inertia (hil.maths.model: physical, or the identified rows symmetrised) or,
with inertia compensation off, the symmetric constant part. g in [0, 1] is the share of the
observer signal used (5.4.1 tests 3-6: "only a partial feedback signal").

Timing. `qdd_meas` is the joint-acceleration estimate at this tick and `lag` says which
commands it reflects: a second difference (q(k) - 2 q(k-1) + q(k-2)) / T^2 of held-torque
motion is the mean acceleration of the last two periods, so it is paired with
(a(k-1) + a(k-2)) / 2 (lag = 1.5); an estimate of the last period alone uses a(k-1)
(lag = 1). The thesis pairs tau(t-1) with qdd(t-1); the half tick matters little at 1 ms.

Samples with their own time: on a repeated sample (dt 0), or one whose time is not known
(dt NaN), the estimate holds and so does the observer (d, the filter, the predictor's
history; its torque is the held signal's); a sample n periods after the last steps the
filter and the predictor's history over the n periods, their input on the line from the
last one (hil.maths.filters.biquad_gap,
hil.control.predictor.push_history_gap; docs/estimation.md). The lagged commands advance
every tick either way: each is what the arm was driven with over its period.
"""

import numpy as np
from numba import njit

from compiled.calls import BOOL, FLOAT, Kernel, array
from hil.control.impedance import COMP_INERTIA
from hil.control.packed import field, pack, starts
from hil.control.predictor import HISTORY, am_predict_correct, push_history_gap
from hil.maths.filters import biquad_gap, butterworth2, gap_steps
from hil.maths.model import N_COEF, constant_mass_matrix, mass_matrix_sym

# Weights of a(k-1), a(k-2) for the estimate's lag (ticks).
LAG_WEIGHTS = {1.0: (1.0, 0.0), 1.5: (0.5, 0.5)}


@njit(cache=True, error_model="numpy")
def observer_inertia(c, inertia_on, q2):
    """Symmetric (m11, m12, m22) the observer converts accelerations to torques with."""
    if inertia_on:
        return mass_matrix_sym(c, q2)
    m11, m12, m21, m22 = constant_mass_matrix(c)
    return m11, 0.5 * (m12 + m21), m22


@njit(cache=True, error_model="numpy", inline="always")
def observer_kernel(coef, comp, q, qdd_meas, qdd_c, weights, gain, filt, filt_state,
                    predict, hist, a_prev, d, delta, delta_used, tau_obs, steps):
    """One tick of the observer for both arms, state in place.

    coef 2xN, comp (3,), q, qdd_meas, qdd_c 2x2; weights (w1, w2) of a(k-1), a(k-2); gain g;
    filt (b1, b2, b3, a2, a3) or an empty array for no filter, filt_state 4x4; predict
    (bool), hist 4 x HISTORY; a_prev 2x2x2 (a(k-1), a(k-2)); steps: periods since the last
    sample (0: a repeated one, -1: one whose time is not known; the signal held). Outputs:
    d (raw), delta (filtered), delta_used (g times the filtered or predicted value),
    rad/s^2, tau_obs N m.
    """
    inertia_on = comp[COMP_INERTIA] != 0.0
    for a in range(2):
        for j in range(2):
            if steps <= 0:
                continue
            i = 2 * a + j
            d[a, j] = weights[0] * a_prev[0, a, j] + weights[1] * a_prev[1, a, j] \
                - qdd_meas[a, j]
            y = biquad_gap(filt, filt_state[i], d[a, j], steps) if filt.shape[0] else d[a, j]
            delta[a, j] = y
            if predict:
                push_history_gap(hist[i], y, steps)
                y = am_predict_correct(hist[i])
            delta_used[a, j] = gain * y
        m11, m12, m22 = observer_inertia(coef[a], inertia_on, q[a, 1])
        tau_obs[a, 0] = m11 * delta_used[a, 0] + m12 * delta_used[a, 1]
        tau_obs[a, 1] = m12 * delta_used[a, 0] + m22 * delta_used[a, 1]
        for j in range(2):
            a_prev[1, a, j] = a_prev[0, a, j]
            a_prev[0, a, j] = qdd_c[a, j] + delta_used[a, j]


# The observer's arrays in one buffer (hil.control.packed); `filtered` is 1.0 with the filter
# (coefficients in `filt`), 0.0 without.
STATE_FIELDS = (("coef", (2, N_COEF)), ("weights", (2,)), ("filtered", (1,)), ("filt", (5,)),
                ("filt_state", (4, 4)), ("hist", (4, HISTORY)), ("a_prev", (2, 2, 2)),
                ("d", (2, 2)), ("delta", (2, 2)), ("delta_used", (2, 2)), ("tau", (2, 2)))
(_COEF, _WEIGHTS, _FILTERED, _FILT, _FILT_STATE, _HIST, _A_PREV, _D, _DELTA, _DELTA_USED,
 _TAU) = starts(STATE_FIELDS)


@njit(cache=True, error_model="numpy")
def observer_update(s, comp, gain, predict, q, qdd_meas, qdd_c, dt, period):
    """observer_kernel on the packed state s (STATE_FIELDS), for a sample dt (s) after the
    last one at the nominal period (s)."""
    filt = field(s, _FILT, (5 if s[_FILTERED] != 0.0 else 0,))
    observer_kernel(field(s, _COEF, (2, N_COEF)), comp, q, qdd_meas, qdd_c,
                    field(s, _WEIGHTS, (2,)), gain, filt, field(s, _FILT_STATE, (4, 4)), predict,
                    field(s, _HIST, (4, HISTORY)), field(s, _A_PREV, (2, 2, 2)),
                    field(s, _D, (2, 2)), field(s, _DELTA, (2, 2)), field(s, _DELTA_USED, (2, 2)),
                    field(s, _TAU, (2, 2)), gap_steps(dt, period))


# observer_update through its entry point (compiled.calls): the inputs are only read, in any
# layout (the EKF's acceleration is a column view of its state).
_INPUT = array("float64", 2, "A", readonly=True)
_UPDATE = Kernel(observer_update, s=array("float64", 1),
                 comp=array("float64", 1, readonly=True), gain=FLOAT, predict=BOOL, q=_INPUT,
                 qdd_meas=_INPUT, qdd_c=_INPUT, dt=FLOAT, period=FLOAT)
_INPUTS = ("comp", "q", "qdd_meas", "qdd_c")


class PerturbationObserver:
    """The observer for both arms (module docstring); state in preallocated arrays.

    models: one DynamicModel per arm (the controller's); compensation: the impedance
    controller's switch vector `comp` (its inertia switch picks the observer's inertia);
    gain g in [0, 1]; filter_hz: Butterworth cut-off on the observer signal (None: none);
    predictor: the Adams-Moulton predictor-corrector (5.4); lag: of the acceleration
    estimate, 1 or 1.5 ticks. The arrays (`coef`, `weights`, `filt`, `filt_state`, `hist`,
    `a_prev`, `d`, `delta`, `delta_used`, `tau`) are views of one buffer (STATE_FIELDS):
    change them in place.
    """

    def __init__(self, models, comp, period_s: float, gain: float = 1.0,
                 filter_hz: float | None = 20.0, predictor: bool = False, lag: float = 1.5):
        if not 0.0 <= gain <= 1.0:
            raise ValueError(f"observer gain must be in [0, 1], got {gain}")
        if lag not in LAG_WEIGHTS:
            raise ValueError(f"lag must be one of {sorted(LAG_WEIGHTS)} ticks, got {lag}")
        values = {"coef": np.stack([np.asarray(m.coefficients, dtype=np.float64)
                                    for m in models]), "weights": LAG_WEIGHTS[lag]}
        if filter_hz:
            values.update(filtered=(1.0,), filt=butterworth2(filter_hz, period_s))
        self._state, views = pack(STATE_FIELDS, values)
        for name, view in views.items():
            if name != "filtered":
                setattr(self, name, view)
        if not filter_hz:
            self.filt = np.zeros(0)
        self.comp = np.asarray(comp, dtype=np.float64)
        self.period_s = float(period_s)
        self.gain = float(gain)
        self.predictor = bool(predictor)
        # The update bound to the state it owns; the inputs when new ones come.
        self._update = _UPDATE.bind(s=self._state, period=self.period_s)
        self._inputs = (None,) * 4

    def update(self, q, qdd_meas, qdd_c, dt_s: float | None = None) -> np.ndarray:
        """Observer torque (N m, [arm, joint]) to add to the controller's for this tick.

        q: measured angles; qdd_meas: joint-acceleration estimate (see `lag`); qdd_c: the
        controller's commanded joint acceleration of this tick (rad/s^2); dt_s: the time of
        this tick's sample after the last one (s; None: one period; 0: a repeated sample).
        """
        dt = self.period_s if dt_s is None else float(dt_s)
        comp = self.comp  # an attribute others may replace (hil.experiment.controller)
        s_comp, s_q, s_meas, s_qdd_c = self._inputs
        if q is not s_q or qdd_meas is not s_meas or qdd_c is not s_qdd_c or comp is not s_comp:
            self._inputs = _UPDATE.rebind(_INPUTS, self._inputs, (comp, q, qdd_meas, qdd_c))
        self._update(self._state, comp, self.gain, self.predictor, q, qdd_meas, qdd_c, dt,
                     self.period_s)
        return self.tau

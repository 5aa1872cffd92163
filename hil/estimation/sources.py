"""Joint velocity and acceleration from the resolver angles alone (5.3.3.1, eq. 5-72).

    qd(k)  = (q(k) - q(k-1)) / T                       (backward difference)
    qdd(k) = (q(k) - 2 q(k-1) + q(k-2)) / T^2          (second difference)

over each sample's own time: with h1, h2 the times of samples k and k-1 after the ones
before them (`Measurement.sample_dt_s`), qd(k) = (q(k) - q(k-1)) / h1 and qdd(k) =
2 ((q(k) - q(k-1)) / h1 - (q(k-1) - q(k-2)) / h2) / (h1 + h2), the formulas above when
h1 = h2 = T; a repeated sample (dt 0) holds both, and so does a sample whose time is not
known (dt NaN), from which the next differences are taken (docs/estimation.md).

optionally through a second-order Butterworth (3.4.3): the second difference of 1e-5 rad
resolver counts at 1 ms is noisy by about 10 rad/s^2 per count. For motion under a torque
held over each period the second difference is the mean acceleration of the last two
periods, so its `lag` for the observer is 1.5 ticks (hil.control.observer).

The estimate stage of the loop: an estimator is any object with
`update(q, accel, tau_applied, dt_s=None) -> None` (resolver angles [arm, joint] rad,
accelerometer readings [arm, (x, y)] m/s^2, the torque applied over the period that just ended
[arm, joint] N m, the sample's time after the last one, s: None for one period) that fills
`qd` and `qdd` ([arm, joint] arrays) and has a `lag` in ticks (how many ticks older than this
tick's commanded acceleration its `qdd` is, for the observer);
`ACCELERATION_SOURCES` maps setup names to factories `(period_s, filter_hz, settings, models,
radius, base_angle)`.

Besides the second difference, the sources of 5.5 run the whole estimator bank
(`hil.estimation.EstimatorBank`: second difference, accelerometers, EKF-K, EKF-D in the same
tick, as the thesis's comparison program did, 5.5.3.1); one of them feeds the observer, the
others are only logged (`est.*` signals, `values` / `names`). `ekf-d-prediction` feeds EKF-D's
one-step prediction x(n+1|n) (5.5.3.4): the acceleration one tick ahead with the last applied
torque held, paired like the estimate with the command behind that torque (lag 1), so the
observer sees its perturbation one tick ahead. See docs/estimation.md.
"""

import numpy as np
from numba import njit

from compiled.calls import FLOAT, INT, Kernel, array
from hil.control.packed import field, pack, starts
from hil.maths.filters import biquad_gap, butterworth2, gap_steps
from hil.maths.velocity import second_difference_rate

# The second difference's arrays, one buffer (hil.control.packed: one argument, not five).
SD_FIELDS = (("q1", (2, 2)), ("q2", (2, 2)), ("filt_state", (4, 4)), ("qd", (2, 2)),
             ("qdd", (2, 2)), ("h2", (1,)))
_SD_Q1, _SD_Q2, _SD_FILT, _SD_QD, _SD_QDD, _SD_H2 = starts(SD_FIELDS)


@njit(cache=True, error_model="numpy")
def second_difference_kernel(q, state, n_seen, period, filt, dt):
    """qd, qdd from q and the two previous samples q1, q2 (the fields of `state`, SD_FIELDS,
    updated in place), q sampled dt (s) after q1; until there are three samples the missing
    ones are taken equal to the first (zero rates). A repeated sample (dt <= 0) changes
    nothing; after one whose time is not known (dt NaN) the rates hold until the samples
    around them have known spacings again; across a gap the filter steps once per period it
    spans (hil.maths.filters)."""
    q1, q2 = field(state, _SD_Q1, (2, 2)), field(state, _SD_Q2, (2, 2))
    filt_state = field(state, _SD_FILT, (4, 4))
    qd, qdd = field(state, _SD_QD, (2, 2)), field(state, _SD_QDD, (2, 2))
    h2 = field(state, _SD_H2, (1,))
    if n_seen == 0:
        dt = period
        h2[0] = period
    elif dt != dt:  # its time not known: the rates hold, the next qd is taken from it
        for a in range(2):
            for j in range(2):
                q1[a, j] = q[a, j]
        h2[0] = dt  # and the next qdd waits for a known spacing on both sides
        return
    elif dt <= 0.0:
        return
    elif n_seen == 1:
        h2[0] = dt
    steps = gap_steps(dt, period)
    for a in range(2):
        for j in range(2):
            if n_seen == 0:
                q1[a, j] = q[a, j]
                q2[a, j] = q[a, j]
            elif n_seen == 1:
                q2[a, j] = q1[a, j]
            qd[a, j] = (q[a, j] - q1[a, j]) / dt
            if h2[0] == h2[0]:
                raw = second_difference_rate(q[a, j], q1[a, j], q2[a, j], dt, h2[0])
                if filt.shape[0]:
                    raw = biquad_gap(filt, filt_state[2 * a + j], raw, steps)
                qdd[a, j] = raw
            q2[a, j] = q1[a, j]
            q1[a, j] = q[a, j]
    h2[0] = dt


# second_difference_kernel through its entry point (compiled.calls): q is only read.
_UPDATE = Kernel(second_difference_kernel, q=array("float64", 2, "A", readonly=True),
                 state=array("float64", 1), n_seen=INT, period=FLOAT,
                 filt=array("float64", 1, readonly=True), dt=FLOAT)


class SecondDifferenceSource:
    """Backward-difference velocity and (optionally filtered) second-difference acceleration
    of both arms' joints: the `second-difference` source of the estimate stage (the bank's
    own filtered second difference is hil.estimation.second_difference.SecondDifference)."""

    lag = 1.5

    def __init__(self, period_s: float, filter_hz: float | None = None):
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.period_s = float(period_s)
        self.filt = np.array(butterworth2(filter_hz, period_s)) if filter_hz else np.zeros(0)
        # qd, qdd, filt_state and the previous samples are views of one buffer.
        self._state, views = pack(SD_FIELDS, {})
        self._q1, self._q2 = views["q1"], views["q2"]
        self.filt_state, self.qd, self.qdd = views["filt_state"], views["qd"], views["qdd"]
        self._seen = 0
        # The update bound to the state it owns; q when a new one comes.
        self._kernel = _UPDATE.bind(state=self._state, filt=self.filt)
        self._q = None

    def update(self, q, accel=None, tau_applied=None, dt_s=None):
        """Feed the measured angles of this tick (rad), sampled dt_s (s; None: one period)
        after the last ones; the other readings are not used."""
        dt = self.period_s if dt_s is None else float(dt_s)
        if q is not self._q:
            _UPDATE.bind(q=q)
            self._q = q
        self._kernel(q, self._state, self._seen, self.period_s, self.filt, dt)
        if self._seen == 0 or dt > 0.0:
            self._seen = min(self._seen + 1, 2)


def second_difference(period_s, filter_hz=None, settings=None, models=None, radius=None,
                      base_angle=(0.0, 0.0)) -> SecondDifferenceSource:
    """The plain second difference (no bank): `[acceleration] filter_hz` is its filter."""
    return SecondDifferenceSource(period_s, filter_hz)


class BankSource:
    """The estimator bank as the loop's estimate stage: `qdd` is the feed (`bank.qdd`, or
    `bank.qdd_pred` with `prediction`), `qd` the backward difference of the resolvers (as
    for the second difference, 5.3.3.2), every estimate a signal in `values` (`names`)."""

    def __init__(self, period_s, settings, models=None, radius=((0.15, 0.15), (0.15, 0.15)),
                 base_angle=(0.0, 0.0), prediction=False):
        from hil.estimation import EstimatorBank

        self.bank = EstimatorBank(period_s, settings, models, radius, base_angle)
        self.names, self.values = self.bank.names, self.bank.values
        self.lag = 1.0
        self.qdd = self.bank.qdd_pred if prediction else self.bank.qdd
        self._vel = SecondDifferenceSource(period_s)
        self.qd = self._vel.qd

    def update(self, q, accel, tau_applied, dt_s=None):
        """One tick of every estimator (units as in the module docstring)."""
        self._vel.update(q, dt_s=dt_s)
        self.bank.step(q, accel, tau_applied, dt_s)


def _bank(feed, prediction=False):
    def factory(period_s, filter_hz=None, settings=None, models=None,
                radius=((0.15, 0.15), (0.15, 0.15)), base_angle=(0.0, 0.0)) -> BankSource:
        from hil.estimation import EstimationSettings

        s = settings or EstimationSettings()
        if s.feed != feed:
            raise ValueError(f"estimation.feed: {s.feed!r} does not match the source "
                             f"(feeds {feed!r})")
        return BankSource(period_s, s, models, radius, base_angle, prediction)
    return factory


ACCELERATION_SOURCES = {"second-difference": second_difference,
                        "accelerometer": _bank("accelerometer"),
                        "ekf-k": _bank("ekf_k"),
                        "ekf-d": _bank("ekf_d"),
                        "ekf-d-prediction": _bank("ekf_d", prediction=True)}
BANK_FEEDS = {"accelerometer": "accelerometer", "ekf-k": "ekf_k", "ekf-d": "ekf_d",
              "ekf-d-prediction": "ekf_d"}

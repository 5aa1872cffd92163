"""What a run is judged by (thesis ch. 5: "a straight line trajectory is a desired
trajectory"): per arm and phase, the final error, whether the target was reached, the
largest distance of the path from the straight segment between the phase's initial
position and its target, the peak speed, and the largest distance from the reference
impedance response (eq. 5-7 with no external force, from the phase's initial state).
Run-wide, where they apply: the distance between the end-effectors and the sag of the string
payload (hil.experiment.dual_arm adds the clearances).
"""

import math

import numpy as np
from scipy.linalg import expm

from hil.maths.collision import point_segment_distances
from hil.maths.payload import string_sag


class ReferenceResponse:
    """The linear impedance Xdd = Km (X_d - X) - Bm Xd (eq. 5-24 with F_ext = 0,
    Km = M^-1 K, Bm = M^-1 B) from x0, v0 at the first time it is given, sampled at times
    given in consecutive blocks (`positions`); the step is that of the first two times."""

    def __init__(self, x0, v0, target, Km, Bm):
        self._A = np.zeros((4, 4))
        self._A[:2, 2:] = np.eye(2)
        self._A[2:, :2] = -np.asarray(Km)
        self._A[2:, 2:] = -np.asarray(Bm)
        self.target = np.asarray(target, dtype=np.float64)
        self._z = np.concatenate([np.asarray(x0, dtype=np.float64) - self.target, v0])
        self._t0 = None
        self._step = None

    def positions(self, t) -> np.ndarray:
        """Positions (len(t) x 2, m) at the next times t."""
        out = np.empty((len(t), 2))
        for k in range(len(t)):
            if self._t0 is None:
                self._t0 = t[k]
            else:
                if self._step is None:
                    self._step = expm(self._A * (t[k] - self._t0))
                self._z = self._step @ self._z
            out[k] = self._z[:2] + self.target
        return out


def reference_response(x0, v0, target, Km, Bm, t) -> np.ndarray:
    """Positions (n x 2, m) of the linear impedance (ReferenceResponse) from x0, v0 at t[0],
    at the times t."""
    return ReferenceResponse(x0, v0, target, Km, Bm).positions(t)


class PhaseMetrics:
    """`phase_metrics` of one arm over one phase fed in consecutive blocks of ticks (`add`),
    in memory independent of the phase's length; `result()` gives the metrics."""

    def __init__(self, start, target, tolerance_m, Km=None, Bm=None, v0=None):
        self.start, self.target, self.tolerance_m = start, target, tolerance_m
        self._target = np.asarray(target)
        self._ref = None if Km is None else ReferenceResponse(
            start, np.zeros(2) if v0 is None else v0, target, Km, Bm)
        self._t0 = None
        self._last_err = self._t_after_outside = None
        self._outside = self._pending = False
        self._path = self._speed = self._track = -np.inf

    def add(self, t, x, xd):
        """The phase's next ticks: t (n), x, xd (n x 2)."""
        if not len(t):
            return
        if self._t0 is None:
            self._t0 = t[0]
        err = np.linalg.norm(x - self._target[None, :], axis=1)
        self._last_err = err[-1]
        if self._pending:  # the tick after the last one outside was the block's first
            self._t_after_outside, self._pending = t[0], False
        outside = np.nonzero(~(err <= self.tolerance_m))[0]
        if outside.size:
            self._outside = True
            last = outside[-1]
            self._pending = last + 1 == len(t)
            if not self._pending:
                self._t_after_outside = t[last + 1]
        # np.maximum, as the max over the whole phase, keeps a NaN.
        self._path = np.maximum(
            self._path, point_segment_distances(x, self.start, self.target).max())
        self._speed = np.maximum(self._speed, np.linalg.norm(xd, axis=1).max())
        if self._ref is not None:
            self._track = np.maximum(
                self._track, np.linalg.norm(x - self._ref.positions(t), axis=1).max())

    def result(self) -> dict:
        # Reached: within tolerance at the end; reach time: from when it stayed inside.
        reached = bool(self._last_err <= self.tolerance_m)
        reach_time = (None if not reached else
                      float(self._t_after_outside - self._t0) if self._outside else 0.0)
        return {
            "start": [float(v) for v in self.start],
            "target": [float(v) for v in self.target],
            "length_m": float(math.dist(self.start, self.target)),
            "final_error_m": float(self._last_err),
            "reached": reached,
            "reach_tolerance_m": float(self.tolerance_m),
            "reach_time_s": reach_time,
            "path_deviation_m": float(self._path),
            "peak_speed_mps": float(self._speed),
            "tracking_error_m": None if self._ref is None else float(self._track),
        }


def phase_metrics(t, x, xd, start, target, tolerance_m, Km=None, Bm=None, v0=None) -> dict:
    """Metrics of one arm over one phase: t (n), x, xd (n x 2) from the phase's first tick."""
    acc = PhaseMetrics(start, target, tolerance_m, Km, Bm, v0)
    acc.add(t, x, xd)
    return acc.result()


def reach_tolerance(expect: dict, arm: str, tolerance_m: float) -> float:
    """The distance (m) within which `arm`'s target counts as reached: the largest final error
    the setup's `[expect]` allows the arm (its own table's `final_error_max_m` first, then the
    run-wide one), else the phase's `tolerance_m`. "reached" and the expectations then judge a
    phase by the same limit: a final error they pass is a target reached."""
    own = expect.get(arm)
    if isinstance(own, dict) and own.get("final_error_max_m") is not None:
        return float(own["final_error_max_m"])
    if expect.get("final_error_max_m") is not None:
        return float(expect["final_error_max_m"])
    return tolerance_m


def evaluate_expectations(expect: dict, summary: dict, keys: dict,
                          arm: str | None = None) -> list[dict]:
    """Each `[expect]` entry against the summary: a list of {key, metric, limit, value,
    passed}. keys maps an expect key to (metric, "max" | "min" | "equal"). Arm metrics take
    the worst value over every arm and phase that had a target (over one arm's phases for
    the entries of an `expect.left` / `expect.right` table, keys "left.<key>"); `saturated_ticks`,
    `fault` and the dual-arm metrics (summary["dual_arm"], hil.experiment.dual_arm) are run-wide."""
    results = []
    dual = summary.get("dual_arm", {})
    for key, limit in expect.items():
        if isinstance(limit, dict):  # [expect.left] or [expect.right]
            results += [dict(r, key=f"{key}.{r['key']}")
                        for r in evaluate_expectations(limit, summary, keys, key)]
            continue
        metric, kind = keys[key]
        if metric in ("saturated_ticks", "fault"):
            value = summary[metric]
            if metric == "fault":
                value = False if value is None else value["code"]
        elif metric in dual:
            value = dual[metric]
        else:
            values = [m[metric] for phase in summary["phases"]
                      for name, m in phase["arms"].items() if arm in (None, name)]
            values = [v for v in values if v is not None]
            if not values:
                value = None
            elif kind == "equal":
                value = all(values) if limit is True else any(values)
            else:
                value = max(values) if kind == "max" else min(values)
        if value is None:
            passed = False
        elif kind == "max":
            passed = value <= limit
        elif kind == "min":
            passed = value >= limit
        else:
            passed = value == limit
        results.append({"key": key, "metric": metric, "limit": limit, "value": value,
                        "passed": bool(passed)})
    return results


def ee_distance_stats(d) -> dict:
    """min, max, mean (m) of the distances d (n) between the end-effectors."""
    d = np.asarray(d)
    return {"min": float(d.min()), "max": float(d.max()), "mean": float(d.mean())}


def max_string_sag(distances, length: float) -> float:
    """Largest mid-span sag (m) of a string of `length` m between points the given distances
    apart (hil.maths.payload.string_sag; the sag only grows as the span shrinks, so it is the sag at
    the smallest distance)."""
    return string_sag(float(np.min(distances)), length)


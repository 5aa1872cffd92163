"""A stop's way to rest: while the run is `stopping`, the pose holder holds the pose where the
stop came and the loop watches the joints' speeds; the stop ends at rest (every joint slower
than `rest_speed_rad_s` for `rest_dwell_s` in a row) or at the bound (`stop_to_rest_s`),
whichever comes first, and then the loop writes zero torque and disables the drives. The
limits are the safety profile's (hil.safety.profiles, through LoopConfig).

A joint's speed here is its angle's change over the last WINDOW_S divided by that time: one
resolver count over 10 ms is 1e-3 rad/s on joint 1, so the counters' quantisation stays far
below the rest speed, where a one-tick difference would be ten times coarser. Until the window
has filled after the stop the speed is taken over the ticks since the stop, and the arms are
not yet at rest.
"""

import math

import numpy as np

WINDOW_S = 0.01  # s: the angle change a joint's speed is taken over


class StopToRest:
    """The watch of one stop: `begin(tick, q)` at the stop, `step(tick, q)` every stopping
    tick; `ended` is None while it goes, else "rest" or "bound"."""

    def __init__(self, period_s: float, stop_to_rest_s: float, rest_speed_rad_s: float,
                 rest_dwell_s: float):
        self.period_s = period_s
        self.rest_speed = rest_speed_rad_s
        self.window = max(1, round(WINDOW_S / period_s))
        self.bound_ticks = max(1, round(stop_to_rest_s / period_s))
        self.dwell_ticks = max(1, round(rest_dwell_s / period_s))
        self._q = np.zeros((self.window + 1, 2, 2))
        self.begun_at: int | None = None
        self.ticks = 0  # stopping ticks run so far
        self.speed = math.inf  # rad/s, the fastest joint's (inf before the first step)
        self._rest_ticks = 0
        self.ended: str | None = None

    def begin(self, tick: int, q: np.ndarray):
        """The stop came at `tick`, the joints at q ([arm, joint] rad)."""
        self.begun_at = tick
        self._q[0] = q
        self.ticks, self._rest_ticks, self.speed, self.ended = 0, 0, math.inf, None

    def step(self, q: np.ndarray) -> float:
        """One stopping tick with the joints at q ([arm, joint] rad): the fastest joint's speed
        (rad/s); `ended` says whether the stop has ended."""
        self.ticks += 1
        w = self.window
        self._q[self.ticks % (w + 1)] = q
        span = min(self.ticks, w)  # ticks back to the oldest angle kept
        oldest = self._q[(self.ticks - span) % (w + 1)]
        self.speed = float(np.max(np.abs(q - oldest))) / (span * self.period_s)
        if self.ticks >= w:
            self._rest_ticks = self._rest_ticks + 1 if self.speed < self.rest_speed else 0
        if self._rest_ticks >= self.dwell_ticks:
            self.ended = "rest"
        elif self.ticks >= self.bound_ticks:
            self.ended = "bound"
        return self.speed

    def report(self) -> dict:
        """What the stop did: at rest or not, how long it took (ticks, s), the last speed."""
        return {"at_rest": self.ended == "rest", "ticks": self.ticks,
                "s": self.ticks * self.period_s,
                "speed_rad_s": None if math.isinf(self.speed) else self.speed,
                "rest_speed_rad_s": self.rest_speed,
                "rest_dwell_s": self.dwell_ticks * self.period_s,
                "bound_s": self.bound_ticks * self.period_s}

    def sentence(self) -> str:
        """The loop result's `safe_stop` for a stop that went through stopping."""
        r = self.report()
        if r["at_rest"]:
            return (f"brought to rest by the pose holder in {r['s']:.3f} s (every joint "
                    f"below {self.rest_speed:g} rad/s for {r['rest_dwell_s']:g} s), then zero "
                    "torque, drives disabled")
        speed = "not known" if r["speed_rad_s"] is None else f"{r['speed_rad_s']:.3g} rad/s"
        return (f"not at rest after the {r['bound_s']:g} s bound (fastest joint {speed}): "
                "zero torque, drives disabled")

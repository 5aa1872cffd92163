"""The rig as the loop sees it: one measurement in, joint torques out, in SI units, and the
set-up around a run. `RigInterface` is the contract (as python-can's `BusABC`): `read` and
`write` are required, every set-up step has a default for a rig that has nothing to do in it.
`drivers.rig_io.RigIO` is the rig's own; a stand-in for tests or benchmarks subclasses it too.
"""

from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np


@dataclass
class Measurement:
    """What one tick reads, SI units; arrays are [arm, joint] or [arm, axis (x, y)]."""

    q: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))  # rad
    accel: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))  # m/s^2, link-2 frame
    drive_alarm: np.ndarray = field(default_factory=lambda: np.zeros((2, 2), dtype=bool))
    enabled: np.ndarray = field(default_factory=lambda: np.zeros(2, dtype=bool))
    seq: int = 0
    lost_frames: int = 0  # frames missing from the sequence so far
    # Ticks that used the previous tick's frame again: the board's answer missed the
    # exchange's budget and had not come by the next read either (cumulative).
    stale_frames: int = 0
    # While the frame in use is a repeat, how long ago the board's newest answer came (s);
    # 0.0 while frames are fresh; None when the board does not say (lockstep).
    frame_age_s: float | None = None
    # The time of this sample after the one before it (s): a whole number of control periods
    # (the periods between the frames the two samples answer; exactly one period per
    # exchange in lockstep); 0.0 when the frame is the previous one again (no new sample);
    # NaN when the time of this sample or of the one before is not known (docs/estimation.md);
    # None when the rig does not say (one nominal period).
    sample_dt_s: float | None = None


class RigInterface(ABC):
    """The rig I/O of one run. The loop calls, in order: `configure`, `start`,
    `calibrate_accelerometers`, `enable` while configuring; `read` and `write` every tick;
    `disable` for the safe stop; `close` (or the `with` block's end) releases the links."""

    @abstractmethod
    def read(self) -> Measurement:
        """The newest measurement (taken by the last `write`'s exchange)."""

    @abstractmethod
    def write(self, tau: np.ndarray) -> Measurement:
        """Command joint torques (N m, [arm, joint]) for the next period."""

    def configure(self) -> dict:
        """Put every drive in torque mode; returns each drive's read-back by (arm, joint)."""
        return {}

    def start(self) -> Measurement:
        """The first exchange (zero torque); the measurement it gives."""
        return self.read()

    def homing(self) -> dict | None:
        """What the drivers keep of where `start` cleared the counters (their own record,
        which a persistent rig's keeper gives back to read the counters against), or None
        for a rig that powers up at its home pose every time."""
        return None

    def calibrate_accelerometers(self, ticks: int = 200) -> dict:
        """Every accelerometer's bias (m/s^2) by (arm, axis), from `ticks` frames at rest."""
        return {}

    def enable(self):  # noqa: B027 - a rig without drives to switch on has nothing to do
        """Servo on for every drive."""

    def disable(self):
        """Zero torque, then servo off on every drive, each on its own; raises, after trying
        them all, with what failed."""
        self.write(np.zeros((2, 2)))

    def close(self):  # noqa: B027 - a rig without links has nothing to release
        """Release the links."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

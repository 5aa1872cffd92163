"""The rig's measurement and command as symbols, and the loop's generic checks on them.

Works with any measurement object that has the attributes of drivers.rig_io.Measurement it
finds (q, accel, drive_alarm, enabled, seq, lost_frames); a missing one is simply not published.
"""

import numpy as np

from hil.loop.symbols import ARM_PREFIXES, SymbolTable, arm_axis_names, arm_joint_names


class RigSignals:
    """Registers `left.q1 ... right.tau2`, `rig.*`; copies a measurement in, checks it."""

    def __init__(self, max_lost_frames_in_row: int | None = 20):
        self.max_lost_in_row = max_lost_frames_in_row
        self._lost_in_row = 0
        self._last_lost = None

    def register(self, table: SymbolTable):
        self._slots = {
            "q": table.add_array(arm_joint_names("q"), (2, 2), unit="rad",
                                 description="joint angle from the resolver counters"),
            "accel": table.add_array(arm_axis_names("a"), (2, 2), unit="m/s^2",
                                     description="accelerometer, link-2 frame, bias removed"),
            "tau": table.add_array(arm_joint_names("tau"), (2, 2), unit="N m",
                                   description="joint torque commanded this tick"),
        }
        self._i_alarm = table.add("rig.drive_alarms", description="drives with an alarm")
        self._i_enabled = table.add("rig.enabled", description="arms with enable on (0..2)")
        self._i_seq = table.add("rig.seq", description="I/O board frame sequence number")
        self._i_lost = table.add("rig.lost_frames", description="frames lost so far")

    def bind(self, table: SymbolTable):
        self.values = table.values
        self.q = table.view(self._slots["q"])
        self.accel = table.view(self._slots["accel"])
        self.tau = table.view(self._slots["tau"])

    def publish(self, m):
        """Copy a measurement into the table (every tick)."""
        v = self.values
        q = getattr(m, "q", None)
        if q is not None:
            np.copyto(self.q, q)
        a = getattr(m, "accel", None)
        if a is not None:
            np.copyto(self.accel, a)
        alarm = getattr(m, "drive_alarm", None)
        if alarm is not None:
            v[self._i_alarm] = np.count_nonzero(alarm)
        en = getattr(m, "enabled", None)
        if en is not None:
            v[self._i_enabled] = np.count_nonzero(en)
        v[self._i_seq] = getattr(m, "seq", 0)
        v[self._i_lost] = getattr(m, "lost_frames", 0)

    def check(self, m) -> str | None:
        """Why this measurement must stop the run (None: it need not): a drive alarm, an arm's
        enable input off (e-stop), N frames lost in a row, a non-finite angle."""
        alarm = getattr(m, "drive_alarm", None)
        if alarm is not None and alarm.any():
            joints = [f"{ARM_PREFIXES[a]} joint {j + 1}" for a, j in np.argwhere(alarm)]
            return f"drive alarm on {', '.join(joints)}"
        en = getattr(m, "enabled", None)
        if en is not None and not en.all():
            arms = [ARM_PREFIXES[a] for a in np.flatnonzero(~np.asarray(en, dtype=bool))]
            return f"enable input off (e-stop) on {', '.join(arms)}"
        lost = getattr(m, "lost_frames", None)
        if lost is not None and self.max_lost_in_row:
            if self._last_lost is not None and lost > self._last_lost:
                self._lost_in_row += lost - self._last_lost
            else:
                self._lost_in_row = 0
            self._last_lost = lost
            if self._lost_in_row >= self.max_lost_in_row:
                return f"{self._lost_in_row} frames from the I/O board lost in a row"
        q = getattr(m, "q", None)
        if q is not None and not np.isfinite(q).all():
            return "joint angle is not finite"
        return None

    def publish_tau(self, tau):
        np.copyto(self.tau, tau)


def torque_reason(tau) -> str | None:
    """Why a commanded torque cannot be written (shape or finiteness), None if it can."""
    if getattr(tau, "shape", None) != (2, 2):
        return f"torque must be a (2, 2) [arm, joint] array, got {getattr(tau, 'shape', tau)!r}"
    if not np.isfinite(tau).all():
        return "torque is not finite"
    return None


"""The rig's measurement and command as symbols (the checks on them: hil.safety.RigChecks).

Works with any measurement object that has the attributes of drivers.rig_io.Measurement it
finds (q, accel, drive_alarm, enabled, seq, lost_frames); a missing one is simply not published.
"""

import numpy as np

from hil.loop.symbols import SymbolTable, arm_axis_names, arm_joint_names


class RigSignals:
    """Registers `left.q1 ... right.tau2`, `rig.*`; copies a measurement in."""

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

    def publish_tau(self, tau):
        np.copyto(self.tau, tau)


def torque_reason(tau) -> str | None:
    """Why a commanded torque cannot be written (shape or finiteness), None if it can."""
    if getattr(tau, "shape", None) != (2, 2):
        return f"torque must be a (2, 2) [arm, joint] array, got {getattr(tau, 'shape', tau)!r}"
    if not np.isfinite(tau).all():
        return "torque is not finite"
    return None


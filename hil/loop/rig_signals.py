"""The rig's measurement and command as symbols (the checks on them: hil.safety.checks.RigChecks).

Works with any measurement object that has the attributes of drivers.rig_io.Measurement it
finds (q, accel, drive_alarm, enabled, seq, lost_frames, stale_frames); a missing one is
simply not published. A drivers.rig_io.Measurement, which has them all, is copied in by one
compiled call: the numpy calls on 2 x 2 arrays it replaces cost a tenth of the loop's own
time (docs/bench.md, "Figures behind the code").
"""

import numpy as np
from numba import njit

from compiled.calls import INT, Kernel, array
from hil.loop.symbols import SymbolTable, arm_axis_names, arm_joint_names

_MEASUREMENT_ARRAYS = ("q", "accel", "drive_alarm", "enabled")


@njit(cache=True)
def _publish_kernel(values, index, q, accel, drive_alarm, enabled, seq, lost, stale):
    """Angles and accelerations into their slots, alarms and enabled arms counted, the frame
    counts copied; index: the slots of q, accel, alarms, enabled, seq, lost, stale."""
    i_q, i_accel = index[0], index[1]
    n_alarm = 0
    for a in range(2):
        for j in range(2):
            values[i_q + 2 * a + j] = q[a, j]
            values[i_accel + 2 * a + j] = accel[a, j]
            n_alarm += drive_alarm[a, j]
    values[index[2]] = n_alarm
    values[index[3]] = enabled[0] + enabled[1]
    values[index[4]] = seq
    values[index[5]] = lost
    values[index[6]] = stale


@njit(cache=True)
def _copy_if_finite(dst, src) -> bool:
    """dst[...] = src (2 x 2) when every element of src is finite: True; else False."""
    for a in range(2):
        for j in range(2):
            if not np.isfinite(src[a, j]):
                return False
    for a in range(2):
        for j in range(2):
            dst[a, j] = src[a, j]
    return True


# The two copies through their entry points (compiled.calls): everything they copy from is
# only read.
_READ = array("float64", 2, readonly=True)
_PUBLISH = Kernel(_publish_kernel, values=array("float64", 1),
                  index=array("int64", 1, readonly=True), q=_READ, accel=_READ,
                  drive_alarm=array("bool", 2, readonly=True),
                  enabled=array("bool", 1, readonly=True), seq=INT, lost=INT, stale=INT)
_COPY = Kernel(_copy_if_finite, dst=array("float64", 2), src=_READ)


@njit(cache=True)
def all_finite(x) -> bool:
    """True when every element of the 2-D array x is finite (no NaN, no Inf)."""
    for a in range(x.shape[0]):
        for j in range(x.shape[1]):
            if not np.isfinite(x[a, j]):
                return False
    return True


class RigSignals:
    """Registers `left.q1 ... right.tau2`, `rig.*`; copies a measurement in."""

    _kind = None  # the measurement type last seen, and whether it takes the compiled copy
    _fast = False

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
        self._i_stale = table.add("rig.stale_frames",
                                  description="ticks that reused a frame (its answer was late)")

    def bind(self, table: SymbolTable):
        self.values = table.values
        self.q = table.view(self._slots["q"])
        self.accel = table.view(self._slots["accel"])
        self.tau = table.view(self._slots["tau"])
        self._index = np.array([self._slots["q"].start, self._slots["accel"].start,
                                self._i_alarm, self._i_enabled, self._i_seq, self._i_lost,
                                self._i_stale], dtype=np.int64)
        # The two compiled copies bound to the table; the measurement's arrays and the
        # torque when new ones come.
        self._publish = _PUBLISH.bind(values=self.values, index=self._index)
        self._published = (None,) * 4
        self._copy, self._copied = _COPY.bind(dst=self.tau), None

    def publish(self, m):
        """Copy a measurement into the table (every tick)."""
        v = self.values
        if self._complete(m):
            q, accel, alarm, enabled = m.q, m.accel, m.drive_alarm, m.enabled
            s_q, s_accel, s_alarm, s_enabled = self._published
            if q is not s_q or accel is not s_accel or alarm is not s_alarm \
                    or enabled is not s_enabled:
                self._published = _PUBLISH.rebind(("q", "accel", "drive_alarm", "enabled"),
                                                  self._published, (q, accel, alarm, enabled))
            self._publish(v, self._index, q, accel, alarm, enabled, m.seq, m.lost_frames,
                          m.stale_frames)
            return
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
        v[self._i_stale] = getattr(m, "stale_frames", 0)

    def _complete(self, m) -> bool:
        """Whether m has every array, each (2, 2) / (2,) of the compiled copy's kinds, so
        that copy applies; decided once per measurement type and kept."""
        kind = type(m)
        if kind is not self._kind:
            self._kind = kind
            self._fast = (all(isinstance(getattr(m, n, None), np.ndarray)
                              for n in _MEASUREMENT_ARRAYS)
                          and all(hasattr(m, n) for n in ("seq", "lost_frames", "stale_frames"))
                          and m.q.shape == m.accel.shape == m.drive_alarm.shape == (2, 2)
                          and m.enabled.shape == (2,)
                          and _PUBLISH.accepts(q=m.q, accel=m.accel, drive_alarm=m.drive_alarm,
                                               enabled=m.enabled))
        return self._fast

    def publish_tau(self, tau):
        np.copyto(self.tau, tau)

    def publish_checked_tau(self, tau) -> bool:
        """Copy a finite (2, 2) float64 torque in and say True; False, nothing copied, for
        anything else (torque_reason then says why, or that it is fine after all). One
        compiled call instead of torque_reason's check and publish_tau's copy."""
        if tau is not self._copied:
            if type(tau) is not np.ndarray or tau.shape != (2, 2) or not _COPY.accepts(src=tau):
                return False
            self._copied = tau
        return self._copy(self.tau, tau)


def torque_reason(tau) -> str | None:
    """Why a commanded torque cannot be written (shape or finiteness), None if it can."""
    if getattr(tau, "shape", None) != (2, 2):
        return f"torque must be a (2, 2) [arm, joint] array, got {getattr(tau, 'shape', tau)!r}"
    if not (all_finite(tau) if tau.dtype == np.float64 else np.isfinite(tau).all()):
        return "torque is not finite"
    return None


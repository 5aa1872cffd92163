"""The checks run every tick after control and before write (libfranka's pattern: a fault is
a returned reason that the loop turns into zero torque and a safe stop).

Each check compares what the drivers measured and what the controller commands with a limit
from `SafetyLimits`. Torque beyond a joint's limit is clamped and counted (an event, not a
fault); everything else is a fault with a reason from `FAULT_REASONS`.
"""

import math
import os
import time
from dataclasses import dataclass, field

import numpy as np

from hil.collision import LinkGeometry, arm_clearance, obstacle_clearance

FAULT_REASONS = (
    "nan_in_command",  # NaN or Inf anywhere in the torque command
    "joint_velocity",  # |qd| beyond its limit
    "joint_limit",  # q outside its soft limits
    "workspace",  # an end-effector outside the workspace box
    "arm_collision",  # the two arms' links closer than the minimum clearance
    "obstacle_collision",  # a link closer to an obstacle than the minimum clearance
    "sensor_stale",  # bridge frames lost or repeated (sequence gaps)
    "drive_alarm",  # a drive's alarm output is set
    "estop",  # an arm's enable input opened
    "deadline",  # ticks late for longer than allowed
    "parent_lost",  # the process that started the loop is gone
    "can_heartbeat",  # a CiA-402 drive's heartbeat missing for three of its periods
    "sensor_saturated",  # an accelerometer's ADC channel at a rail of its range
    "sensor_invalid",  # a joint angle that is not finite
)
ADC_RAILS = (-32768, 32767)  # the 16-bit ADC's codes at negative / positive full scale


@dataclass(frozen=True)
class SafetyLimits:
    """Limits of every check; arrays are [arm, joint]. Defaults in docs/safety.md."""

    torque_nm: tuple = ((88.2, 9.8), (88.2, 9.8))  # Table D-1 maximum torque
    qd_max: tuple = ((0.9 * 6 * math.pi, 0.9 * 9 * math.pi),) * 2  # 90 % of Table D-1
    q_min: tuple = ((-0.5, -2.8), (-0.5, -2.8))  # rad, CHOSEN soft limits
    q_max: tuple = ((math.pi + 0.5, 2.8), (math.pi + 0.5, 2.8))
    workspace: tuple = (-0.65, 0.65, -0.45, 0.55)  # x_min, x_max, y_min, y_max (m)
    min_arm_clearance_m: float = 0.0  # the links' outlines may not touch
    # Point obstacles are virtual in the thesis's simulations ("only the end-effector and
    # payload had been protected", 5.2.2): link clearance is reported, and a fault only when
    # asked for (a real obstacle on a rig).
    obstacle_fault: bool = False
    min_obstacle_clearance_m: float = 0.0
    max_lost_frames: int = 5  # consecutive ticks without a fresh frame
    # This VM loses the CPU for up to ~25 ms: 100 ms does not trip in tests. A real rig at
    # 1 kHz should use 20 ms (libfranka stops after 20 lost 1 ms cycles).
    max_late_ms: float = 100.0
    max_lost_frames_in_row: int = 20  # frames missing from the bridge's sequence in a row
    link: LinkGeometry = field(default_factory=LinkGeometry)


class SafetyMonitor:
    """Per-tick checks; `check` clamps the command in place and returns a fault or None."""

    def __init__(self, limits: SafetyLimits, bases: np.ndarray, obstacles=None,
                 parent_pid: int | None = None):
        self.limits = limits
        self._tau_max = np.array(limits.torque_nm, dtype=np.float64)
        self._qd_max = np.array(limits.qd_max, dtype=np.float64)
        self._q_min = np.array(limits.q_min, dtype=np.float64)
        self._q_max = np.array(limits.q_max, dtype=np.float64)
        self._g = limits.link.vector()
        self._bases = np.asarray(bases, dtype=np.float64)
        self._obstacles = np.zeros((0, 3)) if obstacles is None else np.asarray(
            obstacles, dtype=np.float64).reshape(-1, 3)
        self._clear = np.zeros(len(self._obstacles))
        self._seg = np.zeros((4, 4))
        self._parent = parent_pid
        self.rig = RigChecks(limits)
        self._late_since = None
        self.clamped = 0  # ticks where the command was clamped
        self.arm_clearance_m = math.inf
        self.obstacle_clearance_m = self._clear

    def check(self, t: float, m, qd: np.ndarray, ee: np.ndarray, tau: np.ndarray,
              missed: bool = False) -> tuple[str, str] | None:
        """(reason, detail) of the first failed check, or None; tau is clamped in place.

        m: drivers Measurement; qd: joint velocities (rad/s); ee: end-effector positions
        (2 x 2, m, common frame); t: time (s); missed: this tick missed its deadline.
        """
        if not np.all(np.isfinite(tau)):
            return "nan_in_command", f"tau = {tau.tolist()}"
        if np.any(np.abs(tau) > self._tau_max):
            self.clamped += 1
            np.clip(tau, -self._tau_max, self._tau_max, out=tau)
        fault = (self._check_inputs(m) or self._check_motion(m.q, qd, ee)
                 or self._check_timing(t, missed))
        return fault

    def _check_inputs(self, m):
        return self.rig.check(m)

    def _check_motion(self, q, qd, ee):
        over = np.abs(qd) > self._qd_max
        if over.any():
            a, j = np.argwhere(over)[0]
            return "joint_velocity", (f"{('left', 'right')[a]} joint {j + 1}: "
                                      f"{qd[a, j]:.2f} rad/s beyond {self._qd_max[a, j]:.2f}")
        out = (q < self._q_min) | (q > self._q_max)
        if out.any():
            a, j = np.argwhere(out)[0]
            return "joint_limit", (f"{('left', 'right')[a]} joint {j + 1}: q = {q[a, j]:.3f} "
                                   f"rad outside [{self._q_min[a, j]}, {self._q_max[a, j]}]")
        x0, x1, y0, y1 = self.limits.workspace
        for a in range(2):
            if not (x0 <= ee[a, 0] <= x1 and y0 <= ee[a, 1] <= y1):
                return "workspace", (f"{('left', 'right')[a]} end-effector at "
                                     f"({ee[a, 0]:.3f}, {ee[a, 1]:.3f}) m")
        self.arm_clearance_m = arm_clearance(self._g, self._bases, q, self._seg)
        if self.arm_clearance_m < self.limits.min_arm_clearance_m:
            return "arm_collision", f"links {self.arm_clearance_m * 1000:.1f} mm apart"
        if len(self._obstacles):
            obstacle_clearance(self._g, self._bases, q, self._obstacles, self._seg, self._clear)
            k = int(np.argmin(self._clear))
            if self.limits.obstacle_fault and \
                    self._clear[k] < self.limits.min_obstacle_clearance_m:
                return "obstacle_collision", (f"obstacle {k}: clearance "
                                              f"{self._clear[k] * 1000:.1f} mm")
        return None

    def _check_timing(self, t, missed):
        if missed:
            if self._late_since is None:
                self._late_since = t
            elif (t - self._late_since) * 1000.0 > self.limits.max_late_ms:
                return "deadline", (f"late for {(t - self._late_since) * 1000:.1f} ms "
                                    f"(limit {self.limits.max_late_ms} ms)")
        else:
            self._late_since = None
        if self._parent is not None and os.getppid() != self._parent:
            return "parent_lost", f"parent process {self._parent} is gone"
        return None


class RigChecks:
    """The checks that need only the rig's measurement and the drivers' public state: e-stop,
    drive alarm (CiA-402: fault or quick stop in the statusword, i.e. an EMCY), stale or lost
    bridge frames, CAN heartbeat, ADC saturation, a non-finite angle. The loop runs them for
    every controller before `step`; SafetyMonitor runs the same code, so the reasons agree.

    io: the rig I/O (drivers.rig_io.RigIO); its `frame.adc` and `cia402.last_heartbeat` are
    read when present.
    """

    def __init__(self, limits: SafetyLimits | None = None, io=None):
        self.limits = limits or SafetyLimits()
        self._io = io
        self._last_seq = None
        self._stale_ticks = 0
        self._last_lost = None
        self._lost_in_row = 0
        # A repeated sequence number means a stale frame only from an I/O that exchanges
        # frames with a board (or when the caller judges the measurement alone: io=None).
        self._check_seq = io is None or hasattr(io, "board")
        rig = getattr(io, "rig", None)
        self._adc = sorted({a.adc_channel for a in getattr(rig, "accels", ())})
        can = getattr(io, "cia402", None)
        self._can = can if hasattr(can, "last_heartbeat") else None

    def check(self, m) -> tuple[str, str] | None:
        """(reason, detail) of the first failed check on measurement m, or None."""
        en = getattr(m, "enabled", None)
        if en is not None and not en.all():
            arm = "left" if not en[0] else "right"
            return "estop", f"{arm} enable input open"
        alarm = getattr(m, "drive_alarm", None)
        if alarm is not None and alarm.any():
            a, j = np.argwhere(alarm)[0]
            return "drive_alarm", f"{('left', 'right')[a]} joint {j + 1} alarm output set"
        fault = self._check_frames(m) or self._check_can() or self._check_adc()
        if fault is not None:
            return fault
        q = getattr(m, "q", None)
        if q is not None and not np.isfinite(q).all():
            return "sensor_invalid", "joint angle is not finite"
        return None

    def _check_frames(self, m):
        seq = getattr(m, "seq", None) if self._check_seq else None
        if seq is not None and seq == self._last_seq:
            self._stale_ticks += 1
        else:
            self._stale_ticks = 0
        self._last_seq = seq
        if self._stale_ticks >= self.limits.max_lost_frames:
            return "sensor_stale", f"no fresh frame for {self._stale_ticks} ticks"
        lost = getattr(m, "lost_frames", None)
        if lost is not None:
            if self._last_lost is not None and lost > self._last_lost:
                self._lost_in_row += lost - self._last_lost
            else:
                self._lost_in_row = 0
            self._last_lost = lost
            if self._lost_in_row >= self.limits.max_lost_frames_in_row:
                return "sensor_stale", (f"{self._lost_in_row} frames from the I/O board lost "
                                        "in a row")
        return None

    def _check_can(self):
        can = self._can
        if can is None:
            return None
        now = time.monotonic()
        beats = can.last_heartbeat  # written by the CAN thread: look up, never iterate
        for node in can.nodes:
            seen = beats.get(node)
            if seen is not None and now - seen > 3 * can.heartbeat_s:
                return "can_heartbeat", (f"node {node}: no heartbeat for "
                                         f"{(now - seen) * 1000:.0f} ms")
        return None

    def _check_adc(self):
        frame = getattr(self._io, "frame", None) if self._adc else None
        if frame is None:
            return None
        for ch in self._adc:
            if int(frame.adc[ch]) in ADC_RAILS:
                return "sensor_saturated", f"ADC channel {ch} at full scale ({frame.adc[ch]})"
        return None


class DeadlineCheck:
    """Lost cycles: a fault once a tick starts more than `max_late_ms` after its deadline,
    i.e. the loop is that many periods behind (libfranka stops after 20 lost 1 ms cycles:
    20 ms). The loop runs missed ticks back to back, so a short stall catches up and passes."""

    def __init__(self, max_late_ms: float | None):
        self.max_ns = None if max_late_ms is None else max_late_ms * 1e6

    def check(self, lateness_ns: int) -> tuple[str, str] | None:
        """lateness_ns: how late this tick started (ns)."""
        if self.max_ns is not None and lateness_ns > self.max_ns:
            return "deadline", (f"tick started {lateness_ns * 1e-6:.1f} ms late (limit "
                                f"{self.max_ns * 1e-6:g} ms)")
        return None


def parent_lost(parent_pid: int | None) -> tuple[str, str] | None:
    """The parent_lost fault when the process that started this one is gone (re-parented)."""
    if parent_pid is not None and os.getppid() != parent_pid:
        return "parent_lost", f"parent process {parent_pid} is gone"
    return None

"""The checks run every tick after control and before write (libfranka's pattern: a fault is
a returned fault that the loop turns into zero torque and a safe stop).

Each check compares what the drivers measured and what the controller commands with a limit
from `SafetyLimits`. Torque beyond a joint's limit is clamped and counted (an event, not a
fault); everything else is a fault: a `hil.outcome.FaultCode` and a sentence, (code, detail).
"""

import math
import os
import time
from dataclasses import dataclass, field

import numpy as np

from compiled.calls import INT, Kernel, array
from drivers.rig import ARMS
from hil.maths.collision import LinkGeometry, arm_clearance, obstacle_clearance
from hil.outcome import FaultCode
from hil.safety import kernels as sk

ADC_RAILS = (-32768, 32767)  # the 16-bit ADC's codes at negative / positive full scale

# The compiled checks through their entry points (compiled.calls): tau is clamped in place,
# everything else only read; the estimates may be views of an estimator's state.
_READ = array("float64", 2, "A", readonly=True)
_LIMIT = array("float64", 2, readonly=True)
_CLAMP = Kernel(sk.clamp_command, tau=array("float64", 2), tau_max=_LIMIT)
_MOTION = Kernel(sk.motion_fault, q=_READ, qd=_READ, ee=_READ, qd_max=_LIMIT, q_min=_LIMIT,
                 q_max=_LIMIT, workspace=array("float64", 1, readonly=True))
_ARMS = Kernel(arm_clearance, g=array("float64", 1, readonly=True), bases=_LIMIT, q=_READ,
               seg=array("float64", 2))
_MEASUREMENT = Kernel(sk.measurement_fault, enabled=array("bool", 1, readonly=True),
                      drive_alarm=array("bool", 2, readonly=True), q=_READ)
_RAIL = Kernel(sk.adc_at_rail, adc=array("int16", 1, readonly=True),
               channels=array("int64", 1, readonly=True), low=INT, high=INT)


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
    # The timing-bound limits below are set per run from its safety profile
    # (hil.safety.profiles, through LoopConfig); the defaults are the `rig` profile's.
    max_lost_frames: int = 5  # consecutive ticks without a fresh frame
    # ... and, when the measurement says how old its frame is (a bridge whose exchange waits
    # only a budget: one repeated frame per tick of a slow answer), that frame this old (s).
    max_stale_s: float = 0.005
    max_lost_frames_in_row: int = 20  # frames missing from the bridge's sequence in a row
    # A CiA-402 drive's heartbeat missing for this many of its producer periods
    # (Cia402Chain.heartbeat_s): the host's consumer time (CiA 301).
    heartbeat_periods: int = 3
    link: LinkGeometry = field(default_factory=LinkGeometry)


class SafetyMonitor:
    """Per-tick checks; `check` clamps the command in place and returns a fault or None."""

    def __init__(self, limits: SafetyLimits, bases: np.ndarray, obstacles=None,
                 rig_checks: bool = True):
        """rig_checks False: the measurement's own checks (RigChecks) are left to the caller,
        as the loop runs them for every controller before `step` (twice a tick is time for
        nothing). Deadlines and the parent process are the loop's checks (DeadlineCheck,
        parent_lost), not the monitor's."""
        self.limits = limits
        self._workspace = np.array(limits.workspace, dtype=np.float64)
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
        self.rig = RigChecks(limits) if rig_checks else None
        self.clamped = 0  # ticks where the command was clamped
        self.arm_clearance_m = math.inf
        self.obstacle_clearance_m = self._clear
        # The command and motion checks bound to the limits the monitor owns; the command,
        # the angles and the estimates when new ones come.
        self._clamp = _CLAMP.bind(tau_max=self._tau_max)
        self._motion_fault = _MOTION.bind(qd_max=self._qd_max, q_min=self._q_min,
                                          q_max=self._q_max, workspace=self._workspace)
        self._arm_clearance = _ARMS.bind(g=self._g, bases=self._bases, seg=self._seg)
        self._inputs = (None,) * 4

    def _bind_inputs(self, tau, q, qd, ee):
        """The compiled checks given these arrays from now on (each new one refused when not
        of its kind)."""
        s_tau, s_q, s_qd, s_ee = self._inputs
        if tau is not s_tau:
            _CLAMP.bind(tau=tau)
        if q is not s_q:
            _ARMS.bind(q=q)
        _MOTION.rebind(("q", "qd", "ee"), (s_q, s_qd, s_ee), (q, qd, ee))
        self._inputs = (tau, q, qd, ee)

    def check(self, t: float, m, qd: np.ndarray, ee: np.ndarray,
              tau: np.ndarray) -> tuple[FaultCode, str] | None:
        """(code, detail) of the first failed check, or None; tau is clamped in place.

        m: drivers Measurement; qd: joint velocities (rad/s); ee: end-effector positions
        (2 x 2, m, common frame); t: time (s).
        """
        q = m.q
        s_tau, s_q, s_qd, s_ee = self._inputs
        if tau is not s_tau or q is not s_q or qd is not s_qd or ee is not s_ee:
            self._bind_inputs(tau, q, qd, ee)
        clamped = self._clamp(tau, self._tau_max)
        if clamped < 0:
            return FaultCode.NAN_IN_COMMAND, f"tau = {tau.tolist()}"
        self.clamped += clamped
        return self._check_inputs(m) or self._check_motion(q, qd, ee)

    def warmup(self, m, qd: np.ndarray, ee: np.ndarray):
        """Each compiled check called once on these arrays (as `check` would call them, but
        none skipped by an earlier fault; nothing kept): their first calls in a tick would
        load them from numba's cache, some milliseconds each."""
        tau = np.zeros((2, 2))
        self._bind_inputs(tau, m.q, qd, ee)
        self._clamp(tau, self._tau_max)
        self._motion_fault(m.q, qd, ee, self._qd_max, self._q_min, self._q_max,
                           self._workspace)
        self._arm_clearance(self._g, self._bases, m.q, self._seg)
        if self.rig is not None:
            self.rig.warmup(m)
        if len(self._obstacles):
            obstacle_clearance(self._g, self._bases, m.q, self._obstacles, self._seg,
                               self._clear.copy())

    def _check_inputs(self, m):
        return None if self.rig is None else self.rig.check(m)

    def _check_motion(self, q, qd, ee):
        code, a, j = self._motion_fault(q, qd, ee, self._qd_max, self._q_min, self._q_max,
                                        self._workspace)
        if code == sk.JOINT_VELOCITY:
            return FaultCode.JOINT_VELOCITY, (f"{ARMS[a]} joint {j + 1}: "
                                      f"{qd[a, j]:.2f} rad/s beyond {self._qd_max[a, j]:.2f}")
        if code == sk.JOINT_LIMIT:
            return FaultCode.JOINT_LIMIT, (f"{ARMS[a]} joint {j + 1}: q = {q[a, j]:.3f} "
                                   f"rad outside [{self._q_min[a, j]}, {self._q_max[a, j]}]")
        if code == sk.WORKSPACE:
            return FaultCode.WORKSPACE, (f"{ARMS[a]} end-effector at "
                                 f"({ee[a, 0]:.3f}, {ee[a, 1]:.3f}) m")
        self.arm_clearance_m = self._arm_clearance(self._g, self._bases, q, self._seg)
        if self.arm_clearance_m < self.limits.min_arm_clearance_m:
            return FaultCode.ARM_COLLISION, f"links {self.arm_clearance_m * 1000:.1f} mm apart"
        if len(self._obstacles):
            obstacle_clearance(self._g, self._bases, q, self._obstacles, self._seg, self._clear)
            k = int(np.argmin(self._clear))
            if self.limits.obstacle_fault and \
                    self._clear[k] < self.limits.min_obstacle_clearance_m:
                return FaultCode.OBSTACLE_COLLISION, (f"obstacle {k}: clearance "
                                              f"{self._clear[k] * 1000:.1f} mm")
        return None


class RigChecks:
    """The checks that need only the rig's measurement and the drivers' public state: e-stop,
    drive alarm (CiA-402: fault or quick stop in the statusword, i.e. an EMCY), stale or lost
    bridge frames, CAN heartbeat, ADC saturation, a non-finite angle. The loop runs them for
    every controller before `step`; SafetyMonitor runs the same code, so the codes agree.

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
        self._adc = np.array(sorted({a.adc_channel for a in getattr(rig, "accels", ())}),
                             dtype=np.int64)
        can = getattr(io, "cia402", None)
        self._can = can if hasattr(can, "last_heartbeat") else None
        # (arm, joint index) -> node id of the joints on CiA-402 drives: a drive alarm there
        # names the drive's latest EMCY code.
        self._can_axes = {} if can is None or rig is None else {
            (ARMS.index(j.arm), j.joint - 1): j.axis for j in rig.joints
            if j.drive == "cia402"}
        self._kind = None  # the measurement type last seen, and whether it is all arrays
        self._arrays = False
        # The compiled checks through their entry points: the measurement's arrays and the
        # frame's ADC codes bound when new ones come, the channels once.
        self._measurement_fault, self._measured = _MEASUREMENT.entry, (None,) * 3
        self._adc_at_rail, self._railed = _RAIL.bind(channels=self._adc), None

    def check(self, m) -> tuple[FaultCode, str] | None:
        """(code, detail) of the first failed check on measurement m, or None.

        A drivers.rig_io.Measurement (every field an array of its shape) is judged by one
        compiled call (hil.safety.kernels), in the order below; another measurement object
        by the same checks on whatever fields it has."""
        if self._all_arrays(m):
            enabled, alarm, q = m.enabled, m.drive_alarm, m.q
            s_enabled, s_alarm, s_q = self._measured
            if enabled is not s_enabled or alarm is not s_alarm or q is not s_q:
                self._bind_measurement(enabled, alarm, q)
            code, a, j = self._measurement_fault(enabled, alarm, q)
            if code == sk.ENABLE_OPEN:
                return FaultCode.ESTOP_INPUT, f"{ARMS[a]} enable input open (e-stop chain)"
            if code == sk.DRIVE_ALARM:
                return FaultCode.DRIVE_ALARM, self._alarm_detail(a, j)
            invalid = code == sk.ANGLE_NOT_FINITE
        else:
            en = getattr(m, "enabled", None)
            if en is not None and not en.all():
                return (FaultCode.ESTOP_INPUT,
                        f"{ARMS[int(np.argmin(en))]} enable input open (e-stop chain)")
            alarm = getattr(m, "drive_alarm", None)
            if alarm is not None and alarm.any():
                a, j = np.argwhere(alarm)[0]
                return FaultCode.DRIVE_ALARM, self._alarm_detail(a, j)
            q = getattr(m, "q", None)
            invalid = q is not None and not np.isfinite(q).all()
        fault = self._check_frames(m) or self._check_can() or self._check_adc()
        if fault is not None:
            return fault
        if invalid:
            return FaultCode.SENSOR_INVALID, "joint angle is not finite"
        return None

    def warmup(self, m):
        """The compiled checks called (and pinned) on measurement m and the I/O's frame, as
        `check` calls them but none skipped by an earlier fault; no state changed."""
        if not self._all_arrays(m):
            return
        adc = None
        if len(self._adc):  # before the first exchange there is no frame: 16-bit codes
            frame = getattr(self._io, "frame", None)
            adc = frame.adc if frame is not None else np.zeros(int(self._adc.max()) + 1,
                                                               dtype=np.int16)
        self._bind_measurement(m.enabled, m.drive_alarm, m.q)
        self._measurement_fault(m.enabled, m.drive_alarm, m.q)
        if adc is not None:
            self._bind_adc(adc)
            self._adc_at_rail(adc, self._adc, *ADC_RAILS)

    def _bind_measurement(self, enabled, alarm, q):
        self._measured = _MEASUREMENT.rebind(("enabled", "drive_alarm", "q"), self._measured,
                                             (enabled, alarm, q))

    def _bind_adc(self, adc):
        _RAIL.bind(adc=adc)
        self._railed = adc

    def _all_arrays(self, m) -> bool:
        """Whether m's enabled, drive_alarm and q are arrays of (2,), (2, 2), (2, 2) of the
        compiled check's kinds; decided once per measurement type."""
        kind = type(m)
        if kind is not self._kind:
            self._kind = kind
            en, alarm, q = (getattr(m, n, None) for n in ("enabled", "drive_alarm", "q"))
            self._arrays = (all(isinstance(x, np.ndarray) for x in (en, alarm, q))
                            and en.shape == (2,) and alarm.shape == q.shape == (2, 2)
                            and _MEASUREMENT.accepts(enabled=en, drive_alarm=alarm, q=q))
        return self._arrays

    def _alarm_detail(self, a, j) -> str:
        detail = f"{ARMS[a]} joint {j + 1} alarm output set"
        node = self._can_axes.get((int(a), int(j)))
        if node is not None:
            fb = self._io.cia402.feedback.get(node)
            if fb is not None and fb.emcy_code:
                detail += f" (EMCY 0x{fb.emcy_code:04X})"
        return detail

    def _check_frames(self, m):
        seq = getattr(m, "seq", None) if self._check_seq else None
        if seq is not None and seq == self._last_seq:
            self._stale_ticks += 1
        else:
            self._stale_ticks = 0
        self._last_seq = seq
        if self._stale_ticks >= self.limits.max_lost_frames:
            age = getattr(m, "frame_age_s", None)
            if age is None:
                return FaultCode.SENSOR_STALE, f"no fresh frame for {self._stale_ticks} ticks"
            if age >= self.limits.max_stale_s:
                return FaultCode.SENSOR_STALE, (f"no fresh frame for {self._stale_ticks} ticks "
                                        f"({age * 1000:.0f} ms)")
        lost = getattr(m, "lost_frames", None)
        if lost is not None:
            if self._last_lost is not None and lost > self._last_lost:
                self._lost_in_row += lost - self._last_lost
            else:
                self._lost_in_row = 0
            self._last_lost = lost
            if self._lost_in_row >= self.limits.max_lost_frames_in_row:
                return FaultCode.SENSOR_STALE, (f"{self._lost_in_row} frames from the I/O "
                                                "board lost in a row")
        return None

    def _check_can(self):
        can = self._can
        if can is None:
            return None
        now = time.monotonic()
        beats = can.last_heartbeat  # written by the CAN thread: look up, never iterate
        for node in can.nodes:
            seen = beats.get(node)
            if seen is not None and now - seen > self.limits.heartbeat_periods * can.heartbeat_s:
                return FaultCode.CAN_HEARTBEAT, (f"node {node}: no heartbeat for "
                                         f"{(now - seen) * 1000:.0f} ms")
        return None

    def _check_adc(self):
        frame = getattr(self._io, "frame", None) if len(self._adc) else None
        if frame is None:
            return None
        adc = frame.adc
        if adc is not self._railed:  # the same array every tick in lockstep
            self._bind_adc(adc)
        ch = self._adc_at_rail(adc, self._adc, *ADC_RAILS)
        if ch >= 0:
            return FaultCode.SENSOR_SATURATED, f"ADC channel {ch} at full scale ({frame.adc[ch]})"
        return None


class DeadlineCheck:
    """Lost cycles: a fault once a tick starts more than `max_late_ms` after its deadline,
    i.e. the loop is that many periods behind (libfranka stops after 20 lost 1 ms cycles:
    20 ms). The loop skips the deadlines a late tick passed (hil.loop.timing.Pacer), so a
    short stall is one late tick and passes."""

    def __init__(self, max_late_ms: float | None):
        self.max_ns = None if max_late_ms is None else max_late_ms * 1e6

    def check(self, lateness_ns: int) -> tuple[FaultCode, str] | None:
        """lateness_ns: how late this tick started (ns)."""
        if self.max_ns is not None and lateness_ns > self.max_ns:
            return FaultCode.DEADLINE, (f"tick started {lateness_ns * 1e-6:.1f} ms late (limit "
                                f"{self.max_ns * 1e-6:g} ms)")
        return None


def parent_lost(parent_pid: int | None) -> tuple[FaultCode, str] | None:
    """The parent_lost fault when the process that started this one is gone (re-parented)."""
    if parent_pid is not None and os.getppid() != parent_pid:
        return FaultCode.PARENT_LOST, f"parent process {parent_pid} is gone"
    return None

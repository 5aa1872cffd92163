"""The rig operator: the controller of the warm rig session (hil.experiment.rig_session), which
jogs a joint and moves the arms to a pose at low gain between runs, as a person at the rig
did with MON30 and the drives' own jog.

Every motion is a reference `rig.ref.*` that a joint PD at low gain follows: a move takes the
reference to the goal `rig.goal.*` at no more than `rig.max_speed`; a jog moves it at
`rig.jog.*` while the jog is renewed (`rig.jog_seq` changed) at least every JOG_RENEW_S, and a
released or lost jog stops where the arm is (reference and goal taken from the measured
angles). The torque is capped at `rig.torque_share` of each joint's torque limit. Every one is
a live parameter (hil.loop.params), so a jog or a move is a parameter group, taken at the next
tick. The command and motion checks of every run (hil.safety.checks.SafetyMonitor: joint range,
speed, workspace, the arms' clearance) run on every tick as the setups' controller runs them,
the loop's own checks as in any run, and the e-stop flag wins over all of it.

Values (docs/service.md "The rig", with the reasons): the speed cap 0.2 rad/s by default and at
most 0.5 rad/s, the torque share 0.25 by default and at most 0.5, a jog renewal 0.2 s; the PD
is the pose holder's (appendix C, 0.25 s settling, the gains of every start move) with an
integral of the same time (hil.experiment.joint_pd.INTEGRAL_S) that runs only while the
reference stands, clamped to the torque cap; it is low beside a run's impedance, and the
stiffest that still pulls joint 1 off its Coulomb friction within tens of milliradians of lag
(a softer one sat still in a jog on the stand-in).
"""

import math

import numpy as np

from drivers.connect import open_rig_io, rig_from_connection
from drivers.rig import ARMS, RigDescription
from hil.control.pd import JointPD, pd_torque_into
from hil.experiment.joint_pd import INTEGRAL_S, PoseHold
from hil.loop.core import LoopParts
from hil.loop.parts import LoopController, Status
from hil.loop.symbols import SymbolTable, arm_joint_names
from hil.maths.kinematics import BASES, fk, rig_kinematics
from hil.maths.velocity import BackwardDifference
from hil.safety.checks import SafetyLimits, SafetyMonitor
from hil.safety.profiles import profile as safety_profile

SPEED_DEFAULT = 0.2  # rad/s: under 0.08 m/s at the end of a 0.38 m arm, easy to follow by eye
SPEED_MAX = 0.5  # rad/s
# Of each joint's torque limit: 22 N m and 2.45 N m, 5 and 2.5 times Table D-1's breakaway
# friction (4.41, 0.98 N m), which a tenth (an elbow capped at its breakaway) never passed.
TORQUE_SHARE_DEFAULT = 0.25
TORQUE_SHARE_MAX = 0.5
JOG_RENEW_S = 0.2  # a jog moves only while renewed at least this often
MOTIONS = ("holding", "moving", "jogging")  # `rig.motion` codes


class RigOperator(LoopController):
    """Jog and move at low gain (module docstring), on the rig `rig` at period `period_s` s.
    It holds the pose it first measures (no start move) and never finishes: the session
    ends it with a stop."""

    def __init__(self, rig: RigDescription, period_s: float):
        self.period_s = period_s
        pd = JointPD.for_model()
        self.k = np.array(pd.k, dtype=np.float64)
        self.b = np.array(pd.b, dtype=np.float64)
        self.ki = self.k * (period_s / INTEGRAL_S)  # N m/rad per tick
        self.integral = np.zeros((2, 2))  # N m
        self.limit = np.array([[rig.joint(a, j).torque_limit_nm for j in (1, 2)]
                               for a in ARMS])
        self._vel = BackwardDifference(period_s)
        self._t = 0.0  # s, the samples' time since the first step
        self._jog_until = -1.0  # s
        self._seq = 0.0
        self._started = False
        self.tau = np.zeros((2, 2))
        self._cap = np.zeros((2, 2))
        self._step = np.zeros((2, 2))
        self._scratch = np.zeros((2, 2))
        self._kin = [a.vector() for a in rig_kinematics()]
        self.safety = SafetyMonitor(SafetyLimits(), np.array(BASES), rig_checks=False)
        self.ee = np.zeros((2, 2))
        self.fault = None
        self.fault_detail = ""

    def register(self, table: SymbolTable):
        j = arm_joint_names
        self._slots = {
            "goal": table.add_array(j("q", "rig.goal."), (2, 2), unit="rad", writable=True,
                                    lo=-2 * math.pi, hi=2 * math.pi,
                                    description="the pose a move goes to"),
            "jog": table.add_array(j("qd", "rig.jog."), (2, 2), unit="rad/s", writable=True,
                                   lo=-SPEED_MAX, hi=SPEED_MAX,
                                   description="jog speed while the jog is renewed"),
            "ref": table.add_array(j("q", "rig.ref."), (2, 2), unit="rad",
                                   description="the reference the low-gain PD follows"),
            "qd": table.add_array(j("qd", "rig."), (2, 2), unit="rad/s",
                                  description="joint velocity, backward difference"),
            "alarm": table.add_array(j("alarm", "rig."), (2, 2),
                                     description="1 while the joint's drive reports an alarm"),
        }
        self._i_seq = table.add("rig.jog_seq", writable=True, lo=0.0, hi=2.0 ** 52,
                                description="changed by each jog renewal")
        self._i_speed = table.add("rig.max_speed", "rad/s", 1e-3, SPEED_MAX, writable=True,
                                  initial=SPEED_DEFAULT, description="a move's speed cap")
        self._i_share = table.add("rig.torque_share", "", 1e-3, TORQUE_SHARE_MAX,
                                  writable=True, initial=TORQUE_SHARE_DEFAULT,
                                  description="the torque cap, share of each joint's limit")
        self._i_motion = table.add("rig.motion", description="0 holding, 1 moving, 2 jogging")

    def bind(self, table: SymbolTable):
        self.goal, self.jog, self.ref, self.qd, self.alarm = (
            table.view(self._slots[n]) for n in ("goal", "jog", "ref", "qd", "alarm"))
        self._values = table.values

    def warmup(self, m):
        pd_torque_into(self.k, self.b, m.q, self._scratch, m.q, np.zeros((2, 2)),
                       np.zeros((2, 2)))
        self.safety.warmup(m, self.qd, self.ee)

    def step(self, tick: int, m):
        v = self._values
        if not self._started:  # hold where the rig stands
            self.ref[...] = m.q
            self.goal[...] = m.q
            self._started = True
        # The time since the last sample, skipped deadlines included: a jog's and a move's
        # speed and the renewal's bound are in seconds, however late the ticks come.
        dt = m.sample_dt_s
        if dt is None or not dt >= 0.0:
            dt = self.period_s
        self._t += dt
        if v[self._i_seq] != self._seq:  # a renewal
            self._seq = v[self._i_seq]
            self._jog_until = self._t + JOG_RENEW_S
        speed = v[self._i_speed]
        if self._t < self._jog_until and self.jog.any():
            np.clip(self.jog, -speed, speed, out=self._step)
            self._step *= dt
            self.ref += self._step
            self.goal[...] = self.ref
            motion = 2
        elif v[self._i_motion] == 2:  # released or not renewed: stop where the arm is
            self.ref[...] = m.q
            self.goal[...] = m.q
            self.integral[...] = 0.0
            motion = 0
        else:
            np.subtract(self.goal, self.ref, out=self._step)
            limit = speed * dt
            np.clip(self._step, -limit, limit, out=self._step)
            self.ref += self._step
            motion = 1 if self._step.any() else 0
        v[self._i_motion] = motion
        np.copyto(self.alarm, m.drive_alarm)
        qd = self._vel.update(m.q, m.sample_dt_s)
        np.copyto(self.qd, qd)
        pd_torque_into(self.k, self.b, m.q, qd, self.ref, self.tau, self._scratch)
        np.multiply(self.limit, v[self._i_share], out=self._cap)
        # The integral takes the last of the error that Coulomb friction leaves a PD (an
        # elbow stuck 0.05 rad short of its goal on the stand-in), clamped to the cap; it
        # integrates only while the reference stands, so the lag of a move or a jog does not
        # wind it up into an overshoot.
        if motion == 0:
            np.subtract(self.ref, m.q, out=self._scratch)
            self._scratch *= self.ki
            self.integral += self._scratch
            np.clip(self.integral, -self._cap, self._cap, out=self.integral)
        self.tau += self.integral
        np.clip(self.tau, -self._cap, self._cap, out=self.tau)
        for a in range(2):
            self.ee[a] = fk(self._kin[a], m.q[a, 0], m.q[a, 1])
        fault = self.safety.check(tick * self.period_s, m, self.qd, self.ee, self.tau)
        if fault is not None:
            self.fault, self.fault_detail = fault
            return self.tau, Status.LIMIT
        return self.tau, Status.OK


def rig_parts(connection: dict, period_s: float = 1e-3, profile: str = "rig",
              homing: dict | None = None, accel_bias: dict | None = None) -> LoopParts:
    """Factory ("rig.free", hil.experiment.child): the rig operator on the links of
    `connection`, the CiA-402 timeouts from the safety profile `profile`; the counters read
    against `homing` and the accelerometer biases `accel_bias` when given (RigIO.keep), else
    cleared and measured where the rig stands."""
    rig = rig_from_connection(connection)
    io = open_rig_io(rig, connection, period_s=period_s,
                     **safety_profile(profile).cia402_options())
    io.keep(homing, accel_bias)
    return LoopParts(io=io, controller=RigOperator(rig, period_s),
                     holder=PoseHold(JointPD.for_model(), period_s), close=io.close)

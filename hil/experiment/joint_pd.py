"""The joint PD of appendix C as a loop controller, and the pose holder the loop uses while
configuring (the move to the start pose) and while held.

`JointPdController` is the demonstration of how a controller plugs into the loop: its gains and
target are writable symbols (live parameters), its velocity estimate a read-only one, and its
validator refuses gains that are not positive (diagonal K, B positive definite). The torque is
hil.control.pd's law, computed in place so a tick allocates nothing. The demo's factories
that put it on a rig are in hil.experiment.demo_parts.
"""

import math

import numpy as np

from hil.control.pd import JointPD, pd_torque_into
from hil.loop.params import Candidate
from hil.loop.parts import LoopController, PoseHolder, Status
from hil.loop.symbols import SymbolTable, arm_joint_names
from hil.maths.model import ArmModel
from hil.maths.velocity import BackwardDifference
from hil.outcome import FaultCode

INTEGRAL_S = 0.25  # s: a settling move's integral time, the PD's settling time
K_MAX = 1e5  # N m/rad
B_MAX = 1e4  # N m s/rad


class PoseHold(PoseHolder):
    """Joint PD on a pose: `hold_at(q)` holds it, `plan_move(q0, q1, n)` goes there along a
    cosine profile over n ticks first. Its gains are fixed at construction; it never
    faults.

    Once a planned move's profile has ended, an integral of the error (time INTEGRAL_S, the
    PD's settling time, clamped to Table D-1's maximum friction torque) takes the last of
    what Coulomb friction leaves a PD short of the pose: a start move on a rig whose arms
    stand where the last run left them, an elbow 0.05 rad short on the stand-in without it.
    A hold has none: it only damps the arms to rest."""

    fault: FaultCode | None = None
    fault_detail = ""

    def __init__(self, pd: JointPD, period_s: float):
        self.k = np.array(pd.k, dtype=np.float64)
        self.b = np.array(pd.b, dtype=np.float64)
        self.period_s = period_s
        self._vel = BackwardDifference(period_s)
        self.target = np.zeros((2, 2))
        self._q0 = np.zeros((2, 2))
        self._dq = np.zeros((2, 2))
        self._n = 0
        self._k0 = 0
        self.tau = np.zeros((2, 2))
        self._scratch = np.zeros((2, 2))
        self._ki = self.k * (period_s / INTEGRAL_S)  # N m/rad per tick
        self._integral = np.zeros((2, 2))  # N m
        self._friction = np.array([ArmModel().f_coulomb] * 2)  # N m, the integral's bound

    def register(self, table: SymbolTable):
        self._slot = table.add_array(arm_joint_names("q", "hold."), (2, 2), unit="rad",
                                     description="pose held by the joint PD")

    def bind(self, table: SymbolTable):
        self.target = table.view(self._slot)

    def hold_at(self, q):
        self.target[...] = q
        self._n = 0
        # The next step's velocity is taken from q: held at the pose of the last tick, a
        # moving arm is damped from the first step (a stop's way to rest).
        self._vel = BackwardDifference(self.period_s)
        self._vel.update(q)

    def plan_move(self, q0, q1, n_ticks: int, first_tick: int = 0):
        self._q0[...] = q0
        self._dq[...] = np.asarray(q1) - np.asarray(q0)
        self.target[...] = q0
        self._n, self._k0 = int(n_ticks), first_tick
        self._vel = BackwardDifference(self.period_s)
        self._integral[...] = 0.0

    def step(self, tick: int, m):
        settling = False
        if self._n:
            s = min(1.0, (tick - self._k0 + 1) / self._n)
            np.multiply(self._dq, 0.5 - 0.5 * math.cos(math.pi * s), out=self.target)
            self.target += self._q0
            settling = s >= 1.0
        qd = self._vel.update(m.q, getattr(m, "sample_dt_s", None))
        tau = pd_torque_into(self.k, self.b, m.q, qd, self.target, self.tau, self._scratch)
        if settling:
            np.subtract(self.target, m.q, out=self._scratch)
            self._scratch *= self._ki
            self._integral += self._scratch
            np.clip(self._integral, -self._friction, self._friction, out=self._integral)
            tau += self._integral
        return tau, Status.OK


class JointPdController(LoopController):
    """PD on every joint towards `pd.{arm}.q_d{j}`; K, B, q_d and `pd.max_error` are live.

    target, start_pose: [arm, joint] rad (None: hold the first measured pose; no start move);
    truth: a callable filling an [arm, joint] array with the true angles (rad) of a simulated
    plant, published as `true.{arm}.q{j}` each tick (None: no such symbols)."""

    def __init__(self, pd: JointPD, period_s: float, target=None, start_pose=None,
                 max_error_rad: float = 1.0, truth=None):
        self._pd = pd
        self.period_s = period_s
        self._target0 = None if target is None else np.asarray(target, dtype=np.float64)
        self.start_pose = start_pose
        self._max_error0 = float(max_error_rad)
        self.truth = truth
        self.q_true = None
        self._vel = BackwardDifference(period_s)
        self.tau = np.zeros((2, 2))
        self._scratch = np.zeros((2, 2))
        self.fault: FaultCode | None = None  # set when step returns a status other than OK
        self.fault_detail = ""

    def register(self, table: SymbolTable):
        pose = self._target0 if self._target0 is not None else 0.0
        self._slots = {
            "K": table.add_array(arm_joint_names("K", "pd."), (2, 2), initial=self._pd.k,
                                 unit="N m/rad", lo=0.0, hi=K_MAX, writable=True,
                                 description="joint PD stiffness"),
            "B": table.add_array(arm_joint_names("B", "pd."), (2, 2), initial=self._pd.b,
                                 unit="N m s/rad", lo=0.0, hi=B_MAX, writable=True,
                                 description="joint PD damping"),
            "q_d": table.add_array(arm_joint_names("q_d", "pd."), (2, 2), initial=pose,
                                   unit="rad", lo=-2 * math.pi, hi=2 * math.pi, writable=True,
                                   description="joint PD target"),
            "qd": table.add_array(arm_joint_names("qd"), (2, 2), unit="rad/s",
                                  description="joint velocity, backward difference"),
        }
        if self.truth is not None:
            self._slots["true"] = table.add_array(arm_joint_names("q", "true."), (2, 2),
                                                  unit="rad",
                                                  description="the plant's own joint angle")
        self._i_max = table.add("pd.max_error", "rad", 0.0, 10.0, writable=True,
                                initial=self._max_error0,
                                description="fault when a joint is further than this from q_d")

    def bind(self, table: SymbolTable):
        self.table = table
        self.k, self.b, self.q_d, self.qd = (table.view(self._slots[n])
                                             for n in ("K", "B", "q_d", "qd"))
        self._values = table.values
        if self.truth is not None:
            self.q_true = table.view(self._slots["true"])

    def validate(self, cand: Candidate) -> str | None:
        """K and B diagonal positive definite: every gain > 0."""
        for n in ("K", "B"):
            g = cand.view(self._slots[n])
            if not (g > 0).all():
                a, j = np.argwhere(~(g > 0))[0]
                name = arm_joint_names(n, "pd.")[2 * a + j]
                return f"{name} = {g[a, j]:g} must be > 0 ({n} positive definite)"
        return None

    def warmup(self, m):
        scratch = np.zeros((2, 2))
        pd_torque_into(self.k, self.b, m.q, scratch, m.q, np.zeros((2, 2)), scratch)

    def step(self, tick: int, m):
        if tick == 0 and self._target0 is None:
            self.q_d[...] = m.q
        qd = self._vel.update(m.q, getattr(m, "sample_dt_s", None))
        np.copyto(self.qd, qd)
        if self.q_true is not None:
            self.truth(self.q_true)
        np.subtract(self.q_d, m.q, out=self._scratch)
        np.abs(self._scratch, out=self._scratch)
        worst = self._scratch.max()
        if worst > self._values[self._i_max]:
            self.fault = FaultCode.JOINT_ERROR
            self.fault_detail = (f"joint error {worst:.4f} rad exceeds pd.max_error "
                                 f"{self._values[self._i_max]:g} rad")
            return self.tau, Status.LIMIT
        return pd_torque_into(self.k, self.b, m.q, qd, self.q_d, self.tau,
                              self._scratch), Status.OK

    def on_resume(self, tick: int, m):
        self._vel = BackwardDifference(self.period_s)

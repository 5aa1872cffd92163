"""An experiment setup as a loop controller: the one tick of every run, headless or served.

`SetupController.step(tick, m)` is read -> estimate -> control -> safety (the loop writes):

* estimate: joint velocity and acceleration from the setup's `[acceleration]` source
  (`hil.estimation.sources.ACCELERATION_SOURCES`; any object with
  `update(q, accel, tau_applied, dt_s)`, `qd`, `qdd`, `lag`; tau_applied is the torque this
  controller returned last tick, zero after a restart; dt_s the measurement's
  `sample_dt_s`, the sample's own time); the estimator bank's sources also publish every
  estimate (`est.*`);
* control: the phase (`hil.experiment.dual_arm.PhaseSchedule`: by duration or on reaching
  the targets),
  its targets, the virtual forces (`hil.experiment.dual_arm.virtual_forces`: the inter-arm impedance
  while the string is grasped, obstacles), the controller and, if enabled, the perturbation
  observer with its predictor (`ControlStack`);
* safety: `hil.safety.checks.SafetyMonitor`; a fault returns `Status.LIMIT` (or SENSOR / FAULT)
  with `fault` (a `hil.outcome.FaultCode`) and `fault_detail`, and the loop writes zero
  torque from that tick.

The experiment has its own clock, `exp.tick`, which advances on running ticks only: while
the run is held the loop runs the joint PD on the pose at the hold and the targets freeze;
on resume the experiment goes on where it stopped (estimator and observer restarted, since
their history belongs to commands that were not applied). On the experiment's last tick
`step` returns `Status.FINISHED` (the loop writes zero torque from it and stops).

Every signal and parameter is a symbol (docs/loop.md "Headless runs" lists them). The gains
are the setup's (`ctrl.M_xx` ... `ctrl.B_yy`, shared by both arms as in the file), live and
checked by `validate`, which re-runs the setup's own validation
(`hil.experiment.setup.setup_from_dict`)
on the setup with the candidate values: M, B, K symmetric positive definite (5.2.1), the
observer share in [0, 1], non-negative coupling and obstacle gains, switches true or false.

Factories for the loop: `lockstep_parts` (the in-process stand-in, with the plant's true
end-effector positions as `true.*` symbols) and `free_parts` (the links `hil sim` prints, or
a rig's).
"""

import math

import numpy as np
from numba import njit

from drivers.rig import ARMS, RigDescription
from hil.control.impedance import (
    COMPENSATION_TERMS,
    ThreePartImpedance,
    TwoPartImpedance,
    worst_case_mass,
)
from hil.control.observer import PerturbationObserver
from hil.control.pd import JointPD, pd_torque_into
from hil.errors import SetupInvalid
from hil.estimation.sources import ACCELERATION_SOURCES, BANK_FEEDS
from hil.experiment.dual_arm import (
    OBSTACLE_COLUMNS,
    PhaseSchedule,
    start_pose,
    start_rig,
    virtual_forces,
    virtual_parameters,
)
from hil.experiment.joint_pd import PoseHold
from hil.experiment.setup import PATH_SAMPLES, Setup, setup_from_dict
from hil.loop.params import Candidate
from hil.loop.parts import LoopController, LoopParts, Status
from hil.loop.symbols import ArraySlot, SymbolTable, arm_joint_names
from hil.maths.kinematics import BASES, fk, jacobian, kinematics_vectors, rig_kinematics
from hil.maths.model import controller_model
from hil.outcome import FaultCode
from hil.safety.checks import SafetyLimits, SafetyMonitor
from hil.safety.profiles import profile as safety_profile

# Ranges of the live gains (the setup's validation decides definiteness).
M_MAX, K_MAX, B_MAX = 1e4, 1e6, 1e5  # kg, N/m, N s/m
PD_K_MAX, PD_B_MAX = 1e5, 1e4  # N m/rad, N m s/rad
ENTRIES = ("xx", "xy", "yx", "yy")
SENSOR_FAULTS = (FaultCode.SENSOR_STALE,)


def ee_names(stem: str = "", prefix: str = "") -> list[str]:
    """`{prefix}left.x{stem}, left.y{stem}, right.x{stem}, right.y{stem}`: an [arm, axis]
    array of end-effector quantities (`left.x`, `left.xd`, `left.x_d`)."""
    return [f"{prefix}{arm}.{axis}{stem}" for arm in ARMS for axis in "xy"]


@njit(cache=True, error_model="numpy")
def end_effector_state(kin, q, qd, x, xd):
    """Both arms' end-effector positions (m) and velocities (m/s) into x, xd (2 x 2)."""
    for a in range(2):
        x[a, 0], x[a, 1] = fk(kin[a], q[a, 0], q[a, 1])
        j11, j12, j21, j22 = jacobian(kin[a], q[a, 0], q[a, 1])
        xd[a, 0] = j11 * qd[a, 0] + j12 * qd[a, 1]
        xd[a, 1] = j21 * qd[a, 0] + j22 * qd[a, 1]


@njit(cache=True, error_model="numpy")
def load_gains(m2, k2, b2, M, Minv, K, B):
    """The shared 2 x 2 gains (the live symbols) into both arms' M, M^-1, K, B (2 x 2 x 2)."""
    det = m2[0, 0] * m2[1, 1] - m2[0, 1] * m2[1, 0]
    for a in range(2):
        for i in range(2):
            for j in range(2):
                M[a, i, j] = m2[i, j]
                K[a, i, j] = k2[i, j]
                B[a, i, j] = b2[i, j]
        Minv[a, 0, 0] = m2[1, 1] / det
        Minv[a, 0, 1] = -m2[0, 1] / det
        Minv[a, 1, 0] = -m2[1, 0] / det
        Minv[a, 1, 1] = m2[0, 0] / det


def phase_targets(setup: Setup, start_x: np.ndarray) -> np.ndarray:
    """Per phase and arm the target position (an arm without one holds its previous)."""
    out = np.zeros((len(setup.phases), 2, 2))
    current = np.array(start_x, dtype=np.float64)
    for i, ph in enumerate(setup.phases):
        for a in range(2):
            if ph.targets[a] is not None:
                current[a] = ph.targets[a]
        out[i] = current
    return out


def make_estimator(setup: Setup, rig: RigDescription | None = None):
    """The setup's joint velocity / acceleration estimator (the pluggable estimate step);
    the bank's sources take the accelerometer radii of `rig`, and hil.maths.model.ArmModel's
    physical parameters for l1 and EKF-D's "controller" model (`[estimation.ekf_d] model`
    picks another)."""
    acc = setup.acceleration
    if acc.source not in BANK_FEEDS:
        return ACCELERATION_SOURCES[acc.source](setup.period_s, acc.filter_hz or None)
    rig = rig or RigDescription()
    radius = np.full((2, 2), np.nan)
    for a in rig.accels:
        radius[ARMS.index(a.arm), "xy".index(a.axis)] = a.radius_m
    if np.any(np.isnan(radius)):
        raise ValueError(f"acceleration.source {acc.source!r}: the estimator bank needs an x "
                         "and a y accelerometer on every arm of the rig")
    return ACCELERATION_SOURCES[acc.source](setup.period_s, None, setup.estimation_settings(),
                                            None, radius)


def _segment_poses(kin, elbow, targets, home_q):
    """Joint poses along every straight phase segment of one arm (for the worst-case M)."""
    poses = [home_q]
    start = kin.fk(home_q)
    for x in targets:
        for s in np.linspace(0.0, 1.0, PATH_SAMPLES):
            poses.append(kin.ik(start + s * (x - start), elbow))
        start = x
    return poses


class ControlStack:
    """The control step of a setup for both arms: virtual forces, controller (+ observer).

    Its parameters (`m2`, `k2`, `b2`, `comp`, `gain`, `coupling`, `obstacles`, `pd_k`, `pd_b`)
    and outputs (`tau`, `x`, `xd`, `qdd_c`, `delta`, `f_v`) are arrays it owns until `bind`
    replaces them with views of the loop's symbol table.
    """

    def __init__(self, setup: Setup, kinematics, targets: np.ndarray, home_q: np.ndarray,
                 lag: float, M=None):
        c = setup.controller
        self.kind = c.kind
        self.models = [controller_model(c.model, c.inertia_factors) for _ in ARMS]
        self.kin = kinematics_vectors(kinematics)
        self.tau = np.zeros((2, 2))
        self.x = np.zeros((2, 2))
        self.xd = np.zeros((2, 2))
        self.qdd_c = np.zeros((2, 2))
        self.delta = np.zeros((2, 2))
        self.f_v = np.zeros((2, 2))
        self._scratch = np.zeros((2, 2))
        self.coupling, self.grasped, self.obstacles = virtual_parameters(setup)
        self.virtual = setup.coupling is not None or bool(setup.obstacles)
        self.observer = None
        self.M = None
        self.gain = np.array([setup.observer.gain])
        if c.kind == "pd":
            # Appendix C gains from each joint's largest diagonal inertia (elbow straight).
            inertia = np.array([np.diag(m.M([0.0, 0.0])) for m in self.models])
            pd = JointPD.design(inertia, c.pd.zeta, c.pd.settling_time_s)
            self.pd_k, self.pd_b = np.array(pd.k, dtype=np.float64), np.array(pd.b, np.float64)
            self.q_targets = np.array([[kinematics[a].ik(targets[p, a], setup.arms[a].elbow)
                                        for a in range(2)] for p in range(len(targets))])
            self.q_target_rows = list(self.q_targets)
            return
        if M is None:
            M = c.M
            if M == "worst-case":
                M = max(worst_case_mass(self.models[a], kinematics[a],
                                        _segment_poses(kinematics[a], setup.arms[a].elbow,
                                                       targets[:, a], home_q[a]))
                        for a in range(2))
        self.M = M
        kind = ThreePartImpedance if c.kind == "three-part" else TwoPartImpedance
        self.controller = ctrl = kind(kinematics, self.models, M, c.K, c.B, c.compensation)
        self.m2, self.k2, self.b2 = (ctrl.M[0].copy(), ctrl.K[0].copy(), ctrl.B[0].copy())
        self.comp = ctrl.comp
        if setup.observer.enabled:
            o = setup.observer
            self.observer = PerturbationObserver(self.models, ctrl.comp, setup.period_s,
                                                 o.gain, o.filter_hz or None,
                                                 setup.predictor.enabled, lag)

    def bind(self, **arrays):
        """Use these arrays (symbol-table views of the same shapes) from now on."""
        for name, a in arrays.items():
            if getattr(self, name).shape != a.shape:
                raise ValueError(f"{name}: shape {a.shape}, expected {getattr(self, name).shape}")
            setattr(self, name, a)
        if "comp" in arrays:
            self.controller.comp = self.comp
            if self.observer is not None:
                self.observer.comp = self.comp

    def update(self, q, qd, qdd, phase: int, x_d, dt_s: float | None = None) -> np.ndarray:
        """Torques (N m) for measured q, the estimator's qd/qdd and this tick's targets; dt_s:
        the time of q's sample after the last one (s; None: one period)."""
        if self.virtual or self.kind == "pd":
            end_effector_state(self.kin, q, qd, self.x, self.xd)
        if self.virtual:
            virtual_forces(self.x, self.xd, self.coupling, self.grasped[phase], self.obstacles,
                           self.f_v)
        if self.kind == "pd":
            return pd_torque_into(self.pd_k, self.pd_b, q, qd, self.q_target_rows[phase],
                                  self.tau, self._scratch)
        ctrl = self.controller
        load_gains(self.m2, self.k2, self.b2, ctrl.M, ctrl.Minv, ctrl.K, ctrl.B)
        np.copyto(self.tau, ctrl.update(q, qd, x_d, None, None, self.f_v))
        np.copyto(self.x, ctrl.x)
        np.copyto(self.xd, ctrl.xd)
        np.copyto(self.qdd_c, ctrl.qdd_c)
        obs = self.observer
        if obs is not None:
            obs.gain = self.gain[0]
            self.tau += obs.update(q, qdd, ctrl.qdd_c, dt_s)
            np.copyto(self.delta, obs.delta_used)
        return self.tau

    def restart_observer(self):
        """Forget the observer's history (filter, lagged commands, predictor)."""
        obs = self.observer
        if obs is not None:
            for a in (obs.filt_state, obs.hist, obs.a_prev, obs.d, obs.delta, obs.delta_used):
                a[...] = 0.0


class PlantTruth:
    """The stand-in plant's true end-effector positions (lockstep only): ground truth."""

    def __init__(self, standin):
        self._plant = standin.plant

    def __call__(self, out: np.ndarray):
        self._plant.ee_positions_into(out)


class SetupController(LoopController):
    """A setup as a loop controller (module docstring). home_q ([arm, joint] rad) is where the
    counters are cleared; `start_pose` is the setup's `[start]` (home_q without one), where
    the loop moves with the joint PD while configuring."""

    def __init__(self, setup: Setup, home_q, duration_s: float | None = None, truth=None,
                 rig: RigDescription | None = None, fault_clock=None):
        self.setup = setup
        self.period_s = period = setup.period_s
        self.start_pose = start_pose(setup, home_q)
        self.kinematics = rig_kinematics()
        start_x = np.array([self.kinematics[a].fk(self.start_pose[a]) for a in range(2)])
        self.targets = phase_targets(setup, start_x)
        self._target_rows = list(self.targets)
        duration = duration_s if duration_s is not None else setup.total_duration_s
        self.n_ticks = max(1, round(duration / period))
        self.schedule = PhaseSchedule(setup, self.targets, period)
        self.rig = rig
        self.est = make_estimator(setup, rig)
        self._tau_last = np.zeros((2, 2))
        self.stack = ControlStack(setup, self.kinematics, self.targets, self.start_pose,
                                  self.est.lag)
        self.safety = self._safety()
        self.truth = truth
        # The run's clock of injected faults (hil.standin: LockstepFaultClock,
        # SimFaultClock), marked on the first step, tick 0's.
        self.fault_clock = fault_clock
        self._unmarked = fault_clock is not None
        self._k = 0
        self.fault: FaultCode | None = None  # set when step returns a status other than OK
        self.fault_detail = ""
        self._live_base = _live_base(setup)

    def _safety(self) -> SafetyMonitor:
        # hil.safety.checks faults on an obstacle only when asked (the thesis's obstacles are
        # virtual); a setup that expects the obstacle-collision fault treats them as real.
        # The loop runs the measurement's own checks (RigChecks) before every step, so the
        # monitor does the command and motion checks only.
        real = self.setup.expect.get("fault") == "obstacle_collision"
        return SafetyMonitor(SafetyLimits(obstacle_fault=real), np.array(BASES),
                             [(*o.position, o.radius_m) for o in self.setup.obstacles] or None,
                             rig_checks=False)

    # -- symbols ----------------------------------------------------------------------------
    def register(self, t: SymbolTable):
        st, s = self.stack, {}
        src = self.setup.acceleration.source
        s["qd"] = t.add_array(arm_joint_names("qd"), (2, 2), unit="rad/s",
                              description=f"joint velocity estimate ({src})")
        s["qdd"] = t.add_array(arm_joint_names("qdd"), (2, 2), unit="rad/s^2",
                               description=f"joint acceleration estimate ({src})")
        s["x"] = t.add_array(ee_names(), (2, 2), unit="m",
                             description="end-effector position from the measured angles")
        s["xd"] = t.add_array(ee_names("d"), (2, 2), unit="m/s",
                              description="end-effector velocity from the estimates")
        s["x_d"] = t.add_array(ee_names("_d"), (2, 2), unit="m", initial=self.targets[0],
                               description="target of the phase (frozen while held)")
        if st.kind == "pd":
            s["pd_k"] = t.add_array(arm_joint_names("K", "pd."), (2, 2), initial=st.pd_k,
                                    unit="N m/rad", lo=0.0, hi=PD_K_MAX, writable=True,
                                    description="joint PD stiffness (appendix C)")
            s["pd_b"] = t.add_array(arm_joint_names("B", "pd."), (2, 2), initial=st.pd_b,
                                    unit="N m s/rad", lo=0.0, hi=PD_B_MAX, writable=True,
                                    description="joint PD damping (appendix C)")
            s["q_d"] = t.add_array(arm_joint_names("q_d", "pd."), (2, 2),
                                   initial=st.q_targets[0], unit="rad",
                                   description="joint target of the phase (inverse kinematics)")
        else:
            s["qdd_c"] = t.add_array(arm_joint_names("qdd_c"), (2, 2), unit="rad/s^2",
                                     description="commanded joint acceleration (eq. 5-25)")
            for name, value, unit, hi, what in (
                    ("m2", st.m2, "kg", M_MAX, "target inertia M"),
                    ("k2", st.k2, "N/m", K_MAX, "stiffness K"),
                    ("b2", st.b2, "N s/m", B_MAX, "damping B")):
                s[name] = _matrix_symbols(t, f"ctrl.{name[0].upper()}", value, unit, hi,
                                          f"impedance {what} (eq. 5-7), both arms")
            start = None
            for term, on in zip(COMPENSATION_TERMS, st.comp, strict=True):
                i = t.add(f"ctrl.comp_{term}", lo=0.0, hi=1.0, writable=True, initial=on,
                          description=f"joint decoupling compensates {term} (1 on, 0 off)")
                start = i if start is None else start
            s["comp"] = ArraySlot(start, (len(COMPENSATION_TERMS),))
            if st.observer is not None:
                s["gain"] = ArraySlot(t.add("observer.gain", lo=0.0, hi=1.0, writable=True,
                                            initial=st.gain[0],
                                            description="share of the observer signal used"),
                                      (1,))
                s["delta"] = t.add_array(arm_joint_names("delta"), (2, 2), unit="rad/s^2",
                                         description="observer signal used, g Delta qdd "
                                                     "(eq. 5-53)")
        if self.setup.coupling is not None:
            c = st.coupling
            first = t.add("coupling.k_p", "N/m", 0.0, K_MAX, True, "virtual impedance "
                          "stiffness between the end-effectors (5.2)", c[0])
            t.add("coupling.b_p", "N s/m", 0.0, B_MAX, True, "virtual impedance damping", c[1])
            t.add("coupling.rest_length", "m", 0.0, 2.0, True, "its rest length", c[2])
            t.add("coupling.on_left", initial=c[3], description="acts on the Left arm")
            t.add("coupling.on_right", initial=c[4], description="acts on the Right arm")
            t.add("coupling.along_line", initial=c[5], description="1: the damper acts along "
                  "the line between the end-effectors only (hil.experiment.dual_arm)")
            s["coupling"] = ArraySlot(first, (6,))
        if self.setup.obstacles:
            first = None
            for k, o in enumerate(st.obstacles):
                for f, v in zip(OBSTACLE_COLUMNS, o, strict=True):
                    live = f in ("influence", "gain")
                    unit = {"x": "m", "y": "m", "influence": "m", "gain": "N/m"}.get(f, "")
                    hi = {"influence": 2.0, "gain": K_MAX}.get(f, math.inf)
                    i = t.add(f"obstacle{k}.{f}", unit, 0.0 if live else -math.inf, hi, live,
                              f"obstacle {k}: {f}", float(v))
                    first = i if first is None else first
            s["obstacles"] = ArraySlot(first, st.obstacles.shape)
        if st.virtual:
            s["f_v"] = t.add_array(ee_names("", "f_v."), (2, 2), unit="N",
                                   description="virtual force on the end-effector")
        names = getattr(self.est, "names", None)
        if names:
            s["est"] = t.add_array(names, (len(names),),
                                   description="estimator bank signal (docs/estimation.md)")
        self._i_phase = t.add("exp.phase", description="phase index of the setup")
        self._i_grasped = t.add("exp.grasped", initial=float(self.stack.grasped[0]),
                                description="1 while the string is grasped (coupling acts)")
        self._i_k = t.add("exp.tick", description="experiment tick (not counting held ticks)")
        self._i_t = t.add("exp.t", "s", description="experiment time, exp.tick x period")
        self._i_fault = t.add("safety.fault", description="0, or the safety check's fault as "
                                                          "hil.outcome.FaultCode.index")
        self._i_clamped = t.add("safety.clamped", description="ticks with the torque clamped")
        self._i_arm_clear = t.add("safety.arm_clearance", "m",
                                  description="clearance between the two arms' links")
        if self.setup.obstacles:
            s["clear"] = t.add_array([f"obstacle{k}.clearance" for k in
                                      range(len(self.setup.obstacles))], unit="m",
                                     description="clearance of the links to the obstacle")
        if self.truth is not None:
            s["true"] = t.add_array(ee_names("", "true."), (2, 2), unit="m",
                                    description="the stand-in plant's end-effector position")
        if self.fault_clock is not None and self.fault_clock.traced:
            s["faults"] = ArraySlot(t.add("sim.faults", description=(
                "injected faults active in this tick's registers, bit i for fault i of "
                "the run: " + ", ".join(self.fault_clock.faults))), (1,))
        self._slots = s

    def bind(self, t: SymbolTable):
        v = {name: t.view(slot) for name, slot in self._slots.items()}
        self.values = t.values
        self.qd, self.qdd, self.x_d = v["qd"], v["qdd"], v["x_d"]
        self.q_d = v.get("q_d")
        self.clear = v.get("clear")
        self.x_true = v.get("true")
        if "faults" in v:
            self.fault_clock.bind(v["faults"])
        self.est_values = v.get("est")
        self.stack.bind(**{k: v[k] for k in ("x", "xd", "qdd_c", "m2", "k2", "b2", "comp",
                                             "gain", "delta", "coupling", "obstacles", "f_v",
                                             "pd_k", "pd_b") if k in v})

    # -- live parameters ----------------------------------------------------------------------
    def validate(self, cand: Candidate) -> str | None:
        """The setup's validation of the candidate parameter set; the reason if it fails."""
        s = self._slots
        if self.stack.kind == "pd":
            for name, stem in (("pd_k", "K"), ("pd_b", "B")):
                g = cand.view(s[name])
                if not (g > 0).all():
                    a, j = np.argwhere(~(g > 0))[0]
                    return (f"{arm_joint_names(stem, 'pd.')[2 * a + j]} = {g[a, j]:g} must be "
                            f"> 0 ({stem} positive definite)")
            return None
        data = dict(self._live_base)
        c = dict(data["controller"])
        for key, slot in (("M", "m2"), ("K", "k2"), ("B", "b2")):
            c[key] = cand.view(s[slot]).tolist()
        c["compensation"] = {term: _flag(v) for term, v in
                             zip(COMPENSATION_TERMS, cand.view(s["comp"]).tolist(), strict=True)}
        data["controller"] = c
        if "gain" in s:
            data["observer"] = dict(data["observer"], gain=float(cand.view(s["gain"])[0]))
        if "coupling" in s:
            k_p, b_p, rest = cand.view(s["coupling"])[:3].tolist()
            data["coupling"] = dict(data["coupling"], k_p=k_p, b_p=b_p, rest_length_m=rest)
        if "obstacles" in s:
            o = cand.view(s["obstacles"])
            data["obstacles"] = [dict(d, influence_m=float(o[k, 2]), gain_n_per_m=float(o[k, 3]))
                                 for k, d in enumerate(data["obstacles"])]
        try:
            setup_from_dict(data)
        except SetupInvalid as exc:
            return f"the setup's validation refuses it: {exc}"
        return None

    # -- the tick -----------------------------------------------------------------------------
    def warmup(self, m):
        """Run every compiled path a few times on throw-away copies (no state kept)."""
        est = make_estimator(self.setup, self.rig)
        stack = ControlStack(self.setup, self.kinematics, self.targets, self.start_pose,
                             est.lag, self.stack.M)
        safety = self._safety()
        tau_last = np.zeros((2, 2))  # the same arrays every call, as a tick's: they pin
        for _ in range(3):
            est.update(m.q, m.accel, tau_last)
            tau = stack.update(m.q, est.qd, est.qdd, 0, self._target_rows[0])
            safety.check(0.0, m, est.qd, stack.x, tau)
        # the throw-away stack's gains are not loaded (its torque is NaN, which check
        # refuses before the motion checks): those are warmed up on their own
        safety.warmup(m, est.qd, stack.x)
        if self.truth is not None:
            self.truth(np.zeros((2, 2)))

    def step(self, tick: int, m):
        k = self._k
        if self._unmarked:  # the run's tick 0: its faults count from here
            self._unmarked = False
            self.fault_clock.mark(m.seq)
        q = m.q
        est = self.est
        dt = getattr(m, "sample_dt_s", None)
        est.update(q, m.accel, self._tau_last, dt)
        ph = self.schedule.step(k, self.stack.x)  # x of the last tick (reached phases)
        x_d = self.x_d
        np.copyto(x_d, self._target_rows[ph])
        if self.q_d is not None:
            np.copyto(self.q_d, self.stack.q_target_rows[ph])
        tau = self.stack.update(q, est.qd, est.qdd, ph, x_d, dt)
        safety = self.safety
        fault = safety.check(k * self.period_s, m, est.qd, self.stack.x, tau)
        np.copyto(self.qd, est.qd)
        np.copyto(self.qdd, est.qdd)
        np.copyto(self._tau_last, tau)
        if self.est_values is not None:
            np.copyto(self.est_values, est.values)
        v = self.values
        v[self._i_phase] = ph
        v[self._i_grasped] = self.stack.grasped[ph]
        v[self._i_k] = k
        v[self._i_t] = k * self.period_s
        v[self._i_clamped] = safety.clamped
        v[self._i_arm_clear] = safety.arm_clearance_m
        if self.clear is not None:
            np.copyto(self.clear, safety.obstacle_clearance_m)
        if self.x_true is not None:
            self.truth(self.x_true)
        if fault is not None:
            return tau, self._fault(*fault)
        self._k = k + 1
        if self._k >= self.n_ticks:
            return tau, Status.FINISHED
        return tau, Status.OK

    def _fault(self, code: FaultCode, detail: str) -> Status:
        self.fault, self.fault_detail = code, detail
        self.values[self._i_fault] = code.index
        if code is FaultCode.NAN_IN_COMMAND:
            return Status.FAULT
        return Status.SENSOR if code in SENSOR_FAULTS else Status.LIMIT

    def on_resume(self, tick: int, m):
        """Go on from the pose the hold kept, with fresh estimator and observer histories."""
        self.est = make_estimator(self.setup, self.rig)
        self._tau_last[...] = 0.0
        self.stack.restart_observer()


def _matrix_symbols(t: SymbolTable, stem: str, value, unit: str, hi: float, what: str):
    """`{stem}_xx, _xy, _yx, _yy` as one (2, 2) slot; diagonal entries >= 0."""
    first = None
    for e, v in zip(ENTRIES, np.asarray(value).ravel().tolist(), strict=True):
        lo = 0.0 if e[0] == e[1] else -hi
        i = t.add(f"{stem}_{e}", unit, lo, hi, True, f"{what}, entry {e}", v)
        first = i if first is None else first
    return ArraySlot(first, (2, 2))


def _flag(v: float):
    """A 0/1 switch symbol as the setup's boolean (anything else stays a number: refused)."""
    return bool(v) if v in (0.0, 1.0) else v


def _live_base(setup: Setup) -> dict:
    """The setup as plain data without targets or expectations: what `validate` re-runs
    with the candidate values (targets are not live, and checking them takes milliseconds)."""
    data = setup.to_dict()
    data["phases"] = [{"name": "live", "duration_s": 1.0}]
    data["expect"] = {}
    return data


# -- factories (hil.experiment.child) -------------------------------------------------------
def setup_parts(setup: Setup, duration_s: float | None = None,
                rig: RigDescription | None = None, faults=()) -> LoopParts:
    """The setup on a new in-process stand-in wired like `rig` (lockstep). With a `[start]`
    the stand-in powers up there and the counters are cleared there
    (hil.experiment.dual_arm.start_rig),
    as the thesis's operator placed the arms. `faults` (`KIND@AT...` texts,
    firmware_sim.faults) are injected on the run's clock: AT counts from tick 0, and the
    trace's `sim.faults` shows them per tick; SetupInvalid (field `--fault`) for a bad one."""
    from hil.standin import (
        LockstepFaultClock,
        open_lockstep,
        parse_faults,
        plant_config,
        standin_config,
    )

    rig = start_rig(rig or RigDescription(), setup)
    p = setup.plant
    payload = None if p.payload is None else (p.payload.stiffness, p.payload.damping,
                                              p.payload.rest_length)
    try:
        planned = parse_faults(faults)
    except ValueError as exc:
        raise SetupInvalid([("--fault", str(exc))]) from None
    cfg = standin_config(rig, plant=plant_config(p.friction, p.extra_mass_kg, payload),
                         antialias_r_ohm=p.antialias_r_ohm, seed=setup.seed, noise=setup.noise,
                         faults=planned, fault_clock="run")
    clock = LockstepFaultClock() if planned else None
    io, standin = open_lockstep(rig, cfg, period_s=setup.period_s, fault_clock=clock)
    ctrl = SetupController(setup, rig.home_pose(), duration_s, truth=PlantTruth(standin),
                           rig=rig, fault_clock=clock)
    return LoopParts(io=io, controller=ctrl, holder=PoseHold(JointPD.for_model(), setup.period_s),
                     close=io.close)


def lockstep_parts(setup: dict, duration_s: float | None = None,
                   rig: dict | None = None, faults=()) -> LoopParts:
    """Factory ("hil.experiment.controller:lockstep_parts"): a setup given as plain data,
    `faults` as setup_parts's."""
    return setup_parts(setup_from_dict(setup), duration_s,
                       RigDescription.from_dict(rig) if rig else None, faults)


def free_parts(setup: dict, connection: dict, duration_s: float | None = None,
               profile: str = "rig", homing: dict | None = None,
               accel_bias: dict | None = None) -> LoopParts:
    """Factory ("hil.experiment.controller:free_parts"): the setup against the stand-in process or
    a rig, over the links in `connection` (the JSON line `hil sim` prints), the CiA-402
    drives' heartbeat and SYNC timeouts from the safety profile `profile`
    (hil.safety.profiles). The counters are cleared where the rig stands (its zero offsets),
    or read against `homing` (a persistent rig homed before: RigIO.keep, with `accel_bias`
    instead of a new calibration); the pose holder moves from there to the setup's start.
    A stand-in process with a control socket (`control`,
    hil.standin.SimFaultClock) is told the run's tick 0: its faults count from there."""
    from drivers.connect import open_rig_io, rig_from_connection
    from hil.standin import SimFaultClock

    s = setup_from_dict(setup)
    rig = rig_from_connection(connection)
    io = open_rig_io(rig, connection, period_s=s.period_s,
                     **safety_profile(profile).cia402_options())
    io.keep(homing, accel_bias)
    control, board = connection.get("control"), io.board
    next_host_seq = (lambda: board.next_seq) if hasattr(board, "next_seq") else None
    try:
        clock = SimFaultClock(control, s.period_s, next_host_seq) if control else None
    except ValueError as exc:
        io.close()
        raise SetupInvalid([("connection.control", str(exc))]) from None
    ctrl = SetupController(s, rig.home_pose(), duration_s, rig=rig, fault_clock=clock)

    def close():
        io.close()
        if clock is not None:
            clock.close()

    return LoopParts(io=io, controller=ctrl, holder=PoseHold(JointPD.for_model(), s.period_s),
                     close=close)

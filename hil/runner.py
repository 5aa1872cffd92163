"""The lockstep runner: one experiment setup against the in-process stand-in, headless.

Every tick is read -> estimate -> control -> safety -> write:

* read: the drivers' Measurement (resolver angles, accelerometers, status);
* estimate: joint velocity and acceleration from the `[acceleration]` source (for now the
  second difference of position, eq. 5-72; the EKFs of 5.5 plug in through
  `hil.acceleration.ACCELERATION_SOURCES`);
* control: the phase's targets, the virtual forces (inter-arm impedance, obstacles), the
  controller and, if enabled, the perturbation observer with its predictor;
* safety: `hil.safety.SafetyMonitor` (a fault ends the run with zero torque);
* write: the torque command for the next period.

The run starts at the rig's home pose, where the counters are cleared and the
accelerometers calibrated at rest. `run_setup` returns the traces and a summary (per arm
and phase: final error, reached, path deviation from the straight segment, tracking error
from the reference impedance response, peak speed) with the `[expect]` results.
"""

import argparse
import json
import math
import sys
from dataclasses import dataclass

import numpy as np
from numba import njit

from drivers.rig import ARMS, RigDescription
from hil.acceleration import ACCELERATION_SOURCES
from hil.control.coordination import inter_arm_force, payload_line_force, repulsive_force
from hil.control.impedance import ThreePartImpedance, TwoPartImpedance, worst_case_mass
from hil.control.observer import PerturbationObserver
from hil.control.pd import JointPD
from hil.kinematics import BASES, fk, jacobian, kinematics_vectors, rig_kinematics
from hil.metrics import evaluate_expectations, phase_metrics
from hil.model import controller_model
from hil.safety import SafetyLimits, SafetyMonitor
from hil.setup import EXPECT_KEYS, PATH_SAMPLES, Setup, SetupError, load_setup
from hil.standin import open_lockstep, plant_config, standin_config

TRACES = ("q", "qd", "qdd", "x", "xd", "x_true", "x_target", "tau", "delta", "f_v")


@njit(cache=True, error_model="numpy")
def virtual_forces(x, xd, coupling, obstacles, f_v):
    """Forces on each end-effector (N, 2 x 2) from the virtual impedance between them
    (coupling: k_p, b_p, rest length, on-left, on-right) and from obstacles (k x 7: x, y,
    influence radius, gain, on-left, on-right, payload line), hil.control.coordination."""
    f_v[:] = 0.0
    if coupling[0] > 0.0 or coupling[1] > 0.0:
        fx, fy = inter_arm_force(x[0, 0], x[0, 1], x[1, 0], x[1, 1], xd[0, 0], xd[0, 1],
                                 xd[1, 0], xd[1, 1], coupling[0], coupling[1], coupling[2])
        if coupling[3] != 0.0:
            f_v[0, 0] += fx
            f_v[0, 1] += fy
        if coupling[4] != 0.0:
            f_v[1, 0] -= fx
            f_v[1, 1] -= fy
    for k in range(obstacles.shape[0]):
        o = obstacles[k]
        for a in range(2):
            if o[4 + a] != 0.0:
                fx, fy = repulsive_force(x[a, 0], x[a, 1], o[0], o[1], o[2], o[3])
                f_v[a, 0] += fx
                f_v[a, 1] += fy
        if o[6] != 0.0:
            flx, fly, frx, fry = payload_line_force(x[0, 0], x[0, 1], x[1, 0], x[1, 1],
                                                    o[0], o[1], o[2], o[3])
            f_v[0, 0] += flx
            f_v[0, 1] += fly
            f_v[1, 0] += frx
            f_v[1, 1] += fry


@njit(cache=True, error_model="numpy")
def end_effector_state(kin, q, qd, x, xd):
    """Both arms' end-effector positions (m) and velocities (m/s) into x, xd (2 x 2)."""
    for a in range(2):
        x[a, 0], x[a, 1] = fk(kin[a], q[a, 0], q[a, 1])
        j11, j12, j21, j22 = jacobian(kin[a], q[a, 0], q[a, 1])
        xd[a, 0] = j11 * qd[a, 0] + j12 * qd[a, 1]
        xd[a, 1] = j21 * qd[a, 0] + j22 * qd[a, 1]


class ControlStack:
    """The control step of the loop: controller (+ observer) for both arms of a setup."""

    def __init__(self, setup: Setup, kinematics, targets: np.ndarray, home_q: np.ndarray,
                 lag: float):
        c = setup.controller
        self.kind = c.kind
        self.models = [controller_model(c.model, c.inertia_factors) for _ in ARMS]
        self.kin = kinematics_vectors(kinematics)
        self.tau = np.zeros((2, 2))
        self.x = np.zeros((2, 2))
        self.xd = np.zeros((2, 2))
        self.delta = np.zeros((2, 2))
        self.f_v = np.zeros((2, 2))
        self.coupling, self.obstacles = _virtual_parameters(setup)
        self.virtual = setup.coupling is not None or bool(setup.obstacles)
        self.observer = None
        self.M = None
        if c.kind == "pd":
            # Appendix C gains from each joint's largest diagonal inertia (elbow straight).
            inertia = np.array([np.diag(m.M([0.0, 0.0])) for m in self.models])
            self.pd = JointPD.design(inertia, c.pd.zeta, c.pd.settling_time_s)
            self.q_targets = np.array([[kinematics[a].ik(targets[p, a], setup.arms[a].elbow)
                                        for a in range(2)] for p in range(len(targets))])
            return
        M = c.M
        if M == "worst-case":
            M = max(worst_case_mass(self.models[a], kinematics[a],
                                    _segment_poses(kinematics[a], setup.arms[a].elbow,
                                                   targets[:, a], home_q[a]))
                    for a in range(2))
        self.M = M
        kind = ThreePartImpedance if c.kind == "three-part" else TwoPartImpedance
        self.controller = kind(kinematics, self.models, M, c.K, c.B, c.compensation)
        if setup.observer.enabled:
            o = setup.observer
            self.observer = PerturbationObserver(self.models, self.controller.comp,
                                                 setup.period_s, o.gain, o.filter_hz or None,
                                                 setup.predictor.enabled, lag)

    def update(self, q, est, phase: int, x_d) -> np.ndarray:
        """Torques (N m) for measured q, the estimator's qd/qdd and this tick's targets."""
        if self.virtual or self.kind == "pd":
            end_effector_state(self.kin, q, est.qd, self.x, self.xd)
        if self.virtual:
            virtual_forces(self.x, self.xd, self.coupling, self.obstacles, self.f_v)
        if self.kind == "pd":
            self.tau[:] = self.pd.torque(q, est.qd, self.q_targets[phase])
            return self.tau
        ctrl = self.controller
        self.tau[:] = ctrl.update(q, est.qd, x_d, None, None, self.f_v)
        self.x[:] = ctrl.x
        self.xd[:] = ctrl.xd
        if self.observer is not None:
            self.tau += self.observer.update(q, est.qdd, ctrl.qdd_c)
            self.delta[:] = self.observer.delta_used
        return self.tau


def _segment_poses(kin, elbow, targets, home_q):
    """Joint poses along every straight phase segment of one arm (for the worst-case M)."""
    poses = [home_q]
    start = kin.fk(home_q)
    for x in targets:
        for s in np.linspace(0.0, 1.0, PATH_SAMPLES):
            poses.append(kin.ik(start + s * (x - start), elbow))
        start = x
    return poses


@dataclass
class RunResult:
    """Traces ([tick, arm, ...] arrays plus t and phase), summary dict, `[expect]` results."""

    setup: Setup
    traces: dict
    summary: dict
    expectations: list

    @property
    def passed(self) -> bool:
        return all(e["passed"] for e in self.expectations)


def run_setup(setup: Setup, *, duration_s: float | None = None,
              rig: RigDescription | None = None) -> RunResult:
    """Run `setup` on a new in-process stand-in and judge it (see the module docstring)."""
    rig = rig or RigDescription()
    period = setup.period_s
    p = setup.plant
    payload = None if p.payload is None else (p.payload.stiffness, p.payload.damping,
                                              p.payload.rest_length)
    cfg = standin_config(rig, plant=plant_config(p.friction, p.extra_mass_kg, payload),
                         seed=setup.seed, noise=setup.noise)
    io, standin = open_lockstep(rig, cfg, period_s=period)
    try:
        io.configure()
        m = io.start()
        io.calibrate_accelerometers()
        io.enable()
        m = io.read()
        return _run(setup, io, standin, m.q.copy(), duration_s, period)
    finally:
        io.disable()
        io.close()


def _run(setup, io, standin, home_q, duration_s, period):
    kinematics = rig_kinematics()
    start_x = np.array([kinematics[a].fk(home_q[a]) for a in range(2)])
    targets = _targets(setup, start_x)
    acc = setup.acceleration
    est = ACCELERATION_SOURCES[acc.source](period, acc.filter_hz or None)
    stack = ControlStack(setup, kinematics, targets, home_q, est.lag)
    safety = SafetyMonitor(SafetyLimits(), np.array(BASES),
                           [(*o.position, o.radius_m) for o in setup.obstacles] or None)
    duration = duration_s if duration_s is not None else setup.total_duration_s
    n = max(1, round(duration / period))
    ends = np.cumsum([round(ph.duration_s / period) for ph in setup.phases])
    phase_of = np.minimum(np.searchsorted(ends, np.arange(n), side="right"),
                          len(setup.phases) - 1)
    tr = {name: np.zeros((n, 2, 2)) for name in TRACES}
    fault = None
    done = n
    for k in range(n):
        m = io.read()  # read
        est.update(m.q)  # estimate
        ph = phase_of[k]  # control
        tau = stack.update(m.q, est, ph, targets[ph])
        reason = safety.check(k * period, m, est.qd, stack.x, tau)  # safety
        tr["q"][k], tr["qd"][k], tr["qdd"][k] = m.q, est.qd, est.qdd
        tr["x"][k], tr["xd"][k], tr["x_target"][k] = stack.x, stack.xd, targets[ph]
        tr["tau"][k], tr["delta"][k], tr["f_v"][k] = tau, stack.delta, stack.f_v
        tr["x_true"][k] = [standin.plant.ee_position(a) for a in range(2)]
        if reason is not None:
            fault = {"reason": reason[0], "detail": reason[1], "t_s": k * period}
            done = k + 1
            break
        io.write(tau)  # write
    traces = {name: v[:done] for name, v in tr.items()}
    traces["t"] = np.arange(done) * period
    traces["phase"] = phase_of[:done]
    summary = _summary(setup, stack, traces, targets, ends, fault,
                       safety.clamped, period)
    return RunResult(setup, traces, summary,
                     evaluate_expectations(setup.expect, summary, EXPECT_KEYS))


def _targets(setup, start_x):
    """Per phase and arm the target position (an arm without one holds its previous)."""
    out = np.zeros((len(setup.phases), 2, 2))
    current = start_x.copy()
    for i, ph in enumerate(setup.phases):
        for a in range(2):
            if ph.targets[a] is not None:
                current[a] = ph.targets[a]
        out[i] = current
    return out


def _virtual_parameters(setup):
    c = setup.coupling
    coupling = np.zeros(5) if c is None else np.array(
        [c.k_p, c.b_p, c.rest_length_m, "left" in c.arms, "right" in c.arms], dtype=np.float64)
    obstacles = np.array([[*o.position, o.influence_m, o.gain_n_per_m, "left" in o.arms,
                           "right" in o.arms, o.payload_line] for o in setup.obstacles],
                         dtype=np.float64).reshape(-1, 7)
    return coupling, obstacles


def _summary(setup, stack, traces, targets, ends, fault, clamped, period):
    t, x, xd = traces["t"], traces["x"], traces["xd"]
    n = len(t)
    phases = []
    begin = 0
    for i, ph in enumerate(setup.phases):
        end = min(int(ends[i]), n)
        if begin >= end:
            break
        arms = {}
        for a, arm in enumerate(ARMS):
            if ph.targets[a] is None:
                continue
            km = bm = None
            if stack.M is not None:
                minv = stack.controller.Minv[a]
                km, bm = minv @ stack.controller.K[a], minv @ stack.controller.B[a]
            arms[arm] = phase_metrics(t[begin:end], x[begin:end, a], xd[begin:end, a],
                                      x[begin, a], targets[i, a], ph.tolerance_m, km, bm,
                                      xd[begin, a])
        phases.append({"name": ph.name, "t_start_s": begin * period, "arms": arms})
        begin = end
    return {
        "setup": setup.name,
        "controller": setup.controller.kind,
        "model": stack.models[0].source,
        "period_s": period,
        "duration_s": n * period,
        "ticks": n,
        "M_kg": None if stack.M is None else np.asarray(stack.M).tolist(),
        "observer": setup.observer.enabled,
        "predictor": setup.predictor.enabled,
        "saturated_ticks": int(clamped),
        "fault": fault,
        "phases": phases,
    }


# -- the command line -------------------------------------------------------------------------
def _format(result: RunResult) -> str:
    s = result.summary
    lines = [f"setup {s['setup']!r}: {s['controller']} controller, model {s['model']}, "
             f"period {s['period_s'] * 1e3:g} ms, {s['duration_s']:.3f} s "
             f"({s['ticks']} ticks)",
             f"observer {'on' if s['observer'] else 'off'}, predictor "
             f"{'on' if s['predictor'] else 'off'}; M = {s['M_kg']}; torque saturated on "
             f"{s['saturated_ticks']} ticks"]
    if s["fault"]:
        lines.append(f"FAULT at {s['fault']['t_s']:.3f} s: {s['fault']['reason']} "
                     f"({s['fault']['detail']})")
    lines.append(f"{'phase':<16}{'arm':<7}{'final mm':>10}{'reached':>9}{'path dev mm':>13}"
                 f"{'track mm':>10}{'peak m/s':>10}")
    for ph in s["phases"]:
        for arm, m in ph["arms"].items():
            track = "-" if m["tracking_error_m"] is None else f"{m['tracking_error_m'] * 1e3:.2f}"
            lines.append(f"{ph['name'][:15]:<16}{arm:<7}{m['final_error_m'] * 1e3:>10.2f}"
                         f"{'yes' if m['reached'] else 'no':>9}"
                         f"{m['path_deviation_m'] * 1e3:>13.2f}{track:>10}"
                         f"{m['peak_speed_mps']:>10.3f}")
    for e in result.expectations:
        lines.append(f"expect {e['key']} = {e['limit']}: got {e['value']} -> "
                     f"{'PASS' if e['passed'] else 'FAIL'}")
    return "\n".join(lines)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def main(argv=None) -> int:
    """`hil run SETUP [--duration S] [--json]`: 0 if every expectation passed, 1 if one
    failed or the run faulted, 2 for a setup that does not validate."""
    parser = argparse.ArgumentParser(prog="hil run", description=__doc__.splitlines()[0])
    parser.add_argument("setup", help="setup file (.toml or .json)")
    parser.add_argument("--duration", type=float, default=None,
                        help="run this many seconds instead of the setup's duration")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    args = parser.parse_args(argv)
    try:
        setup = load_setup(args.setup)
    except (SetupError, OSError) as exc:
        print(f"hil run: {args.setup}: {exc}", file=sys.stderr)
        return 2
    if args.duration is not None and not args.duration > 0:
        print("hil run: --duration must be > 0", file=sys.stderr)
        return 2
    result = run_setup(setup, duration_s=args.duration)
    if args.json:
        print(json.dumps(_jsonable({"summary": result.summary,
                                    "expectations": result.expectations,
                                    "passed": result.passed}), indent=2))
    else:
        print(_format(result))
    ok = result.passed and (result.summary["fault"] is None or "fault" in setup.expect)
    return 0 if ok else 1

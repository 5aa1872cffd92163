"""`hil demo`: the joint PD controller on the in-process stand-in through the real-time loop
(`hil.loop.core.Loop`, with its safety checks), both arms holding their home pose and then
stepping every joint to a new set point (a live parameter change at its tick); prints what
it measured."""

import argparse
import math
from dataclasses import dataclass

import numpy as np

from drivers.rig import ARMS, RigDescription
from hil.control.pd import JointPD
from hil.experiment.demo_parts import PlantAngles, joint_pd_parts, lockstep_standin
from hil.loop.core import Loop, LoopConfig
from hil.loop.params import ParamGroup
from hil.loop.symbols import arm_joint_names
from hil.maths.model import ArmModel

# The loop's configure report names each accelerometer by its (arm, axis) key.
ACCEL_LABELS = {f"{arm}.{x}": f"{arm[0].upper()}{x}" for arm in ("left", "right") for x in "xy"}


@dataclass
class PdRun:
    """Traces of a PD run: t (s), q, q_d, tau ([tick, arm, joint]); the gains used."""

    t: np.ndarray
    q: np.ndarray
    q_d: np.ndarray
    tau: np.ndarray
    pd: JointPD
    accel_bias: dict  # m/s^2 by accelerometer ("Lx" ... "Ry": arm, axis of link 2)
    q_true: np.ndarray  # the stand-in's own joint angles, for checking the drivers
    state: str  # how the loop ended (done, or faulted with `fault`)
    fault: str


def run_joint_pd(step: np.ndarray, *, rig: RigDescription | None = None, friction=True,
                 zeta=0.9, settling_time=0.25, hold_s=0.3, move_s=1.5, period_s=1e-3,
                 seed=0, noise=True, pd: JointPD | None = None) -> PdRun:
    """Hold the home pose for hold_s, then step the set point by `step` ([arm, joint], rad),
    through the loop (unpaced: lockstep).

    Gains are `pd`, or appendix C's from the model's worst-case inertia, zeta, settling_time.
    """
    rig = rig or RigDescription()
    io, standin = lockstep_standin(rig, period_s, seed, noise, friction)
    pd = pd or JointPD.for_model(zeta=zeta, settling_time=settling_time)
    parts = joint_pd_parts(io, rig, pd, period_s, truth=PlantAngles(standin))
    n_hold, n = round(hold_s / period_s), round((hold_s + move_s) / period_s)
    loop = Loop(parts, LoopConfig(period_s=period_s, paced=False, duration_s=n * period_s,
                                  ring_capacity=n + 2, capture_rows=2))
    try:
        report = loop.configure()
        target = rig.home_pose() + np.asarray(step, dtype=np.float64)
        reason = loop.params.submit(ParamGroup(dict(zip(arm_joint_names("q_d", "pd."),
                                                        target.ravel().tolist(),
                                                        strict=True)), at_tick=n_hold), -1)
        if reason is not None:
            raise ValueError(f"step: {reason}")
        result = loop.run()
        rows = loop.ring.data[:loop.ring.head].copy()
        columns = ["seq"] + loop.ring.columns
    finally:
        loop.close(unlink=True)

    def arm_joint(stem, prefix=""):
        idx = [columns.index(name) for name in arm_joint_names(stem, prefix)]
        return rows[:, idx].reshape(-1, 2, 2)

    bias = {ACCEL_LABELS[k]: v for k, v in report.get("accel_bias", {}).items()}
    return PdRun(rows[:, columns.index("t")], arm_joint("q"), arm_joint("q_d", "pd."),
                 arm_joint("tau"), pd, bias, arm_joint("q", "true."), result.state,
                 result.fault_detail)


def settling_time(t, q, q_d, t_step, band) -> float:
    """First time after t_step from which |q - q_d| stays within band (s after the step)."""
    err = np.abs(q - q_d)
    outside = np.nonzero((err > band) & (t >= t_step))[0]
    if outside.size == 0:
        return 0.0
    if outside[-1] == len(t) - 1:
        return math.inf
    return float(t[outside[-1] + 1] - t_step)


# Table D-1's maximum friction torque: a PD stops anywhere its torque cannot overcome it.
FRICTION_NM = ArmModel().f_coulomb


def main(argv=None) -> int:
    """`hil demo`: no options; runs on embedded defaults."""
    argparse.ArgumentParser(prog="hil demo", description=__doc__.splitlines()[0]).parse_args(argv)
    step = np.array([[0.3, -0.4], [-0.3, 0.4]])
    run = run_joint_pd(step)
    print("Joint PD on the in-process stand-in through the real-time loop (thesis rig, "
          "friction on, 1 ms ticks)")
    if run.state != "done":
        print(f"the loop ended {run.state}: {run.fault}")
        return 1
    print(f"design: zeta 0.9, settling time 0.25 s; K = {np.round(run.pd.k[0], 1)} N m/rad, "
          f"B = {np.round(run.pd.b[0], 2)} N m s/rad")
    print("accelerometer biases found at rest (m/s^2): "
          + ", ".join(f"{label} {b:+.3f}" for label, b in sorted(run.accel_bias.items())))
    print(f"{'joint':<10}{'step rad':>10}{'final err rad':>15}{'stiction/K rad':>16}"
          f"{'5% settle s':>13}{'peak tau N m':>14}")
    for a, arm in enumerate(ARMS):
        for j in range(2):
            s = step[a, j]
            ts = settling_time(run.t, run.q[:, a, j], run.q_d[:, a, j], 0.3, 0.05 * abs(s))
            err = run.q[-1, a, j] - run.q_d[-1, a, j]
            band = FRICTION_NM[j] / run.pd.k[a, j]
            print(f"{arm + ' ' + str(j + 1):<10}{s:>10.3f}{err:>15.5f}{band:>16.5f}{ts:>13.3f}"
                  f"{np.abs(run.tau[:, a, j]).max():>14.2f}")
    return 0

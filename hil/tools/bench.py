"""`hil bench [--json] [--quick]`: the performance figures of issue 8, measured in one run.

* compute per tick (both arms) of the joint PD, the two- and three-part impedance, and the
  full stack: the setup controller (hil.experiment.controller) of `full_stack_setup`, with
  all four estimators (`EstimatorBank`, EKF-D feeding the observer), the inter-arm impedance
  (5.2), the three-part impedance, the perturbation observer with its predictor and the
  safety monitor;
* the free loop (`hil.loop.Loop`, paced, full stack) against the stand-in process (`hil sim`)
  at 1 kHz: lateness p50 / p99 / p99.9 / max and overruns, in windows that alternate with
  windows of Debian's `cyclictest` at the same period and priority, so that the machine's
  noise lands on both; the ratio of the two p99s;
* the highest loop rate (1, 2, 4 ... kHz, short windows, a `hil sim` at the same period)
  with under 0.1 % missed ticks (late, overrun, or a deadline skipped after a stall), with
  the stale-frame share beside it (ticks that used the tick before's bridge frame again:
  the link's miss, not the loop's);
* the lockstep simulation speed of the full stack with the plant at its default rate, as a
  multiple of real time, through the loop as `run_setup` runs it and bare (read, step,
  write), with where a lockstep tick's time goes.

Medians and tails only; the loop's lateness is judged against cyclictest's in the same run.
The machine (cores, load average, real-time privileges granted) is part of the report,
because other work on this 2-core VM moves every figure. A benchmark, not a test: it asserts
nothing. `--quick` shortens every window (smoke test, CI). docs/bench.md has the details.
"""

import argparse
import datetime
import gc
import json
import os
import platform
import sys
import time

import numba
import numpy as np
from numba import njit

from drivers.connect import open_rig_io, rig_from_connection
from drivers.rig import RigDescription
from drivers.rig_io import Measurement
from hil.control.impedance import (
    ThreePartImpedance,
    TwoPartImpedance,
    three_part_kernel,
    two_part_kernel,
)
from hil.control.pd import JointPD
from hil.experiment.controller import SetupController, setup_parts
from hil.experiment.joint_pd import PoseHold
from hil.experiment.setup import Setup, setup_from_dict
from hil.loop.core import Loop, LoopConfig
from hil.loop.parts import LoopParts, WrappedController
from hil.loop.ring import FLAG_LATE, FLAG_OVERRUN, RingReader
from hil.loop.symbols import SymbolTable
from hil.loop.timing import Realtime, RealtimeRequest
from hil.maths.kinematics import rig_kinematics
from hil.maths.model import controller_model
from hil.safety.profiles import VM
from hil.standin import SimProcess, open_lockstep
from hil.tools import cyclictest

PERIOD_S = 1e-3
PRIORITY = 50  # SCHED_FIFO priority of the loop and of cyclictest alike
MISSED_LIMIT = 1e-3  # a rate is sustained with fewer missed ticks than this share
RATES_HZ = (1000, 2000, 4000, 8000, 16000)
REFERENCE_CALLS = 20_000  # plant steps timed after each lockstep window (the reference)
# Impedance of the full stack (wn = 8 rad/s, critically damped) and of the inter-arm
# coupling; the targets go STEP_M up from where the arms start and back, PHASE_S each.
M_KG, K_N_PER_M, B_N_S_PER_M = 20.0, 1280.0, 320.0
COUPLING = (50.0, 5.0)  # k_p N/m, b_p N s/m; rest length: the distance at the start
STEP_M, PHASE_S = 0.02, 1.0


def log(msg: str):
    print(f"hil bench: {msg}", file=sys.stderr, flush=True)


def summary(samples) -> dict:
    """p50 / p99 / p99.9 / max and the count of a sample (us)."""
    return cyclictest.summary(np.asarray(samples, dtype=np.float64))


# -- the configurations ------------------------------------------------------------------------
def full_stack_setup(period_s: float = PERIOD_S, rig: RigDescription | None = None) -> Setup:
    """The full stack as an experiment setup: the estimator bank with EKF-D feeding the
    observer, the inter-arm impedance (5.2, rest length the distance at the start), the
    three-part impedance (5.1.3) and the perturbation observer with the Adams-Moulton
    predictor (5.3, 5.4); both arms STEP_M up from the rig's home pose and back."""
    kin = rig_kinematics()
    home = (rig or RigDescription()).home_pose()
    x0 = np.array([kin[a].fk(home[a]) for a in range(2)])
    up = x0 + [0.0, STEP_M]
    return setup_from_dict({
        "name": "hil bench full stack", "period_s": period_s,
        "controller": {"kind": "three-part", "M": M_KG, "K": K_N_PER_M, "B": B_N_S_PER_M},
        "observer": {"enabled": True, "gain": 1.0, "filter_hz": 20.0},
        "predictor": {"enabled": True},
        "acceleration": {"source": "ekf-d"},
        "coupling": {"k_p": COUPLING[0], "b_p": COUPLING[1],
                     "rest_length_m": float(np.linalg.norm(x0[1] - x0[0]))},
        "phases": [{"name": "up", "duration_s": PHASE_S, "left": up[0].tolist(),
                    "right": up[1].tolist()},
                   {"name": "back", "duration_s": PHASE_S, "left": x0[0].tolist(),
                    "right": x0[1].tolist()}]})


def full_stack(rig: RigDescription | None = None, period_s: float = PERIOD_S,
               duration_s: float | None = None) -> SetupController:
    """The full stack as a loop controller: the setup controller of `full_stack_setup`
    running for duration_s (s; None: the setup's phases)."""
    rig = rig or RigDescription()
    return SetupController(full_stack_setup(period_s, rig), rig.home_pose(), duration_s,
                           rig=rig)


def outside_loop(ctrl):
    """ctrl registered and bound to a private symbol table, so that its step can be called
    without a loop (a loop registers it again in its own)."""
    table = SymbolTable()
    ctrl.register(table)
    table.create()
    ctrl.bind(table)
    return ctrl


class TickStamps(WrappedController):
    """A loop controller that stamps perf_counter_ns into `clock` (int64) at each step of
    `inner` before calling it: the loop's own tick times, without its set-up."""

    def __init__(self, inner, n: int):
        super().__init__(inner)
        self.clock = np.zeros(n, dtype=np.int64)
        self.steps = 0

    def step(self, tick: int, m):
        if self.steps < self.clock.shape[0]:
            self.clock[self.steps] = time.perf_counter_ns()
        self.steps += 1
        return self.inner.step(tick, m)


def states(n, seed=0):
    """Random joint states (q, qd, qdd), [tick, arm, joint], around the home pose."""
    rng = np.random.default_rng(seed)
    q = RigDescription().home_pose() + rng.uniform(-0.4, 0.4, (n, 2, 2))
    return q, rng.uniform(-3, 3, (n, 2, 2)), rng.uniform(-50, 50, (n, 2, 2))


def smooth_inputs(n, period_s):
    """Smooth joint motion round the home pose with accelerometer readings and torques,
    [tick, arm, ...]."""
    t = np.arange(n) * period_s
    q = np.zeros((n, 2, 2))
    for a, (b1, b2) in enumerate(RigDescription().home_pose()):
        q[:, a, 0] = b1 + 0.2 * np.sin(2 * np.pi * 0.7 * t)
        q[:, a, 1] = b2 + 0.3 * np.sin(2 * np.pi * 1.1 * t + 0.5)
    accel = np.zeros((n, 2, 2))
    accel[:, :, 0] = 0.5 * np.sin(2 * np.pi * 0.9 * t)[:, None]
    accel[:, :, 1] = 0.8 * np.cos(2 * np.pi * 0.7 * t)[:, None]
    tau = np.zeros((n, 2, 2))
    tau[:, :, 0] = 5.0 * np.sin(2 * np.pi * 0.7 * t)[:, None]
    tau[:, :, 1] = 1.0 * np.sin(2 * np.pi * 1.1 * t)[:, None]
    return q, accel, tau


def _no_feed(k):
    pass


def time_calls(fn, n) -> np.ndarray:
    """Per-call times (us) of fn(k) for k in range(n), after a warm-up, collector off."""
    return time_interleaved({"": fn}, n)[""]


def time_interleaved(fns: dict, n: int, block: int = 500) -> dict:
    """Per-call times (us) of each fn(k), k in range(n), after a warm-up, collector off; a
    value may be a pair (feed, fn): feed(k) runs before fn(k), untimed.

    The functions take turns in blocks of `block` calls: the machine's load and clock changes
    hit them alike, and within a block each runs with its own data in the caches, as a loop
    running that one configuration would."""
    pairs = {name: f if isinstance(f, tuple) else (_no_feed, f) for name, f in fns.items()}
    for k in range(min(n, 1000)):
        for feed, fn in pairs.values():
            feed(k)
            fn(k)
    out = {name: np.empty(n) for name in fns}
    clock = time.perf_counter_ns
    gc.disable()
    try:
        for start in range(0, n, block):
            for name, (feed, fn) in pairs.items():
                times = out[name]
                for k in range(start, min(n, start + block)):
                    feed(k)
                    t0 = clock()
                    fn(k)
                    times[k] = clock() - t0
    finally:
        gc.enable()
    return {name: t / 1e3 for name, t in out.items()}


@njit(cache=True)
def _kernel_loop(kernel, reps, kin, coef, comp, Minv, K, B, q, qd, x_d, z, tau, qdd_c, x, xd):
    n = q.shape[0]
    for r in range(reps):
        kernel(kin, coef, comp, Minv, K, B, q[r % n], qd[r % n], x_d, z, z, z, tau, qdd_c, x, xd)


def kernel_times(pairs, q, qd, x_d, reps=500_000, rounds=7) -> list[float]:
    """Best-of-rounds mean time (us) of one evaluation (both arms) of each (controller,
    kernel) inside a compiled loop: the arithmetic alone. The kernels take turns so that
    load on the machine hits them alike."""
    z = np.zeros((2, 2))
    args = [(c.kin, c.coef, c.comp, c.Minv, c.K, c.B, q, qd, x_d, z, c.tau, c.qdd_c, c.x, c.xd)
            for c, _ in pairs]
    best = [np.inf] * len(pairs)
    for _ in range(rounds):
        for i, (_, kernel) in enumerate(pairs):
            _kernel_loop(kernel, 10, *args[i])
            t0 = time.perf_counter_ns()
            _kernel_loop(kernel, reps, *args[i])
            best[i] = min(best[i], (time.perf_counter_ns() - t0) / reps / 1e3)
    return best


def measure_compute(n: int) -> dict:
    """compute_us per configuration, the full stack's parts, and the two-part / three-part
    ratios (per tick as the loop pays it, and the compiled arithmetic alone)."""
    kin = rig_kinematics()
    models = [controller_model("physical")] * 2
    q, qd, qdd = states(n)
    x_d = np.array([[-0.30, 0.12], [0.30, 0.12]])
    pd = JointPD.for_model()
    two = TwoPartImpedance(kin, models, M_KG, K_N_PER_M, B_N_S_PER_M)
    three = ThreePartImpedance(kin, models, M_KG, K_N_PER_M, B_N_S_PER_M)
    duration = 2 * n * PERIOD_S  # the warm-up's calls and the timed ones
    stack, fresh, part = (outside_loop(full_stack(duration_s=duration)) for _ in range(3))
    sq, sa, st = smooth_inputs(n, PERIOD_S)
    # Each tick's inputs are copied (untimed) into the same arrays, as the loop's are: RigIO
    # converts every frame into its measurement's arrays in place, so the blocks' compiled
    # calls stay bound (compiled.calls). "full_stack.new_arrays" is given new arrays
    # every call (views of the recording), as a caller replaying data might.
    q_in, qd_in, qdd_in, tau_in, tau_safe = (np.zeros((2, 2)) for _ in range(5))
    m_in, m_new = Measurement(), Measurement()
    m_new.enabled[:] = m_in.enabled[:] = True

    def feed(k):
        q_in[...], qd_in[...], qdd_in[...] = q[k], qd[k], qdd[k]

    def feed_smooth(k):
        m_in.q[...], m_in.accel[...], tau_in[...] = sq[k], sa[k], st[k]

    def feed_new(k):
        m_new.q, m_new.accel = sq[k], sa[k]

    x_0 = part.targets[0]
    configs = {
        "pd": (feed, lambda k: pd.torque(q_in, qd_in, q[0])),
        "two_part": (feed, lambda k: two.update(q_in, qd_in, x_d)),
        "three_part": (feed, lambda k: three.update(q_in, qd_in, x_d)),
        "full_stack": (feed_smooth, lambda k: stack.step(k, m_in)),
        "full_stack.new_arrays": (feed_new, lambda k: fresh.step(k, m_new)),
        "full_stack.estimators": (feed_smooth, lambda k: part.est.update(m_in.q, m_in.accel,
                                                                         tau_in)),
        "full_stack.control_stack": (feed_smooth, lambda k: part.stack.update(
            m_in.q, part.est.qd, part.est.qdd, 0, x_0)),
        "full_stack.observer_predictor": (feed_smooth, lambda k: part.stack.observer.update(
            m_in.q, part.est.qdd, part.stack.qdd_c)),
        "full_stack.safety": (feed_smooth, lambda k: part.safety.check(
            0.0, m_in, part.est.qd, part.stack.x, tau_safe)),
        "timer_floor": lambda k: None,
    }
    out = {name: summary(t) for name, t in time_interleaved(configs, n).items()}
    k2, k3 = kernel_times([(two, two_part_kernel), (three, three_part_kernel)], q, qd, x_d,
                          reps=max(10_000, 25 * n))
    return {"compute_us": out,
            "two_part_over_three_part": out["two_part"]["p50"] / out["three_part"]["p50"],
            "two_part_over_three_part_kernels": float(k2 / k3),
            "kernel_ns": {"two_part": float(k2 * 1e3), "three_part": float(k3 * 1e3)}}


# -- the free loop against the stand-in process ---------------------------------------------
def realtime_probe() -> dict:
    """What this process is granted of SCHED_FIFO at PRIORITY (asked for, then undone)."""
    rt = Realtime(RealtimeRequest(priority=PRIORITY))
    try:
        return rt.apply().to_dict()
    finally:
        rt.restore()


def free_loop_window(io, seconds: float, period_s: float, realtime) -> dict:
    """One paced run of the full stack on `io` (the loop configures it first); per-tick
    lateness and compute (us), the late / overrun / skipped counts (the loop's misses) and
    the stale frames (the link's: a tick that used the tick before's bridge frame again),
    from the loop's own trace."""
    ticks = max(1, round(seconds / period_s))
    # Against the bench's own `hil sim` on this machine: the vm profile (hil.safety.profiles).
    config = LoopConfig(**VM.loop_limits(), period_s=period_s, paced=True,
                        duration_s=ticks * period_s,
                        ring_capacity=ticks + 64, capture_rows=2, realtime=realtime)
    # The rig I/O stays open for the next window: no `close` in the parts.
    parts = LoopParts(io, full_stack(io.rig, period_s, ticks * period_s),
                      PoseHold(JointPD.for_model(), period_s))
    loop = Loop(parts, config)
    try:
        result = loop.run()
        with RingReader(loop.names["ring"]) as reader:
            records, columns = reader.read().records, reader.columns
    finally:
        loop.close(unlink=True)
    flags = records[:, columns.index("flags")].astype(np.int64)
    late_or_over = int(np.count_nonzero(flags & (FLAG_LATE | FLAG_OVERRUN)))
    skipped = _skipped(records, columns, result)
    return {"state": result.state, "fault": result.fault, "ticks": len(records),
            "lateness": records[:, columns.index("lateness_us")],
            "compute": records[:, columns.index("compute_us")],
            "late": int(np.count_nonzero(flags & FLAG_LATE)),
            "overruns": int(np.count_nonzero(flags & FLAG_OVERRUN)),
            "skipped": skipped,
            # A skipped deadline is a tick that never ran: missed, like a late or overrun one.
            "missed": late_or_over + skipped,
            "stale_frames": _stale_frames(records, columns),
            "bridge": _bridge_stats(io)}


def _skipped(records, columns, result) -> int:
    """Deadlines the loop skipped after a stall: the cumulative `loop.skipped` of the last
    record (the loop's result when the window has none)."""
    if len(records):
        return int(records[-1, columns.index("loop.skipped")])
    return result.skipped


def _stale_frames(records, columns) -> int:
    """Ticks of this window that used the tick before's frame again: the growth of the
    cumulative `rig.stale_frames` (it counts from the I/O's opening)."""
    if len(records) < 2:
        return 0
    col = records[:, columns.index("rig.stale_frames")]
    return int(col[-1] - col[0])


def _bridge_stats(io) -> dict:
    """The I/O bridge driver's counters (cumulative since it was opened): exchanges whose
    answer missed the budget, and of those the answers taken at the next read."""
    stats = getattr(getattr(io, "board", None), "stats", {})
    return {k: int(stats.get(k, 0)) for k in ("sent", "missed", "late_taken", "late")}


def _bridge_delta(after: dict, before: dict) -> dict:
    return {k: after[k] - before.get(k, 0) for k in after}


def open_sim(period_s: float, realtime):
    """A `hil sim` child at `period_s` and the drivers connected to it. With `realtime` the
    child runs at the loop's SCHED_FIFO priority as well: it stands for the rig's own
    hardware, which does not wait for the host's CPU (it sleeps in select between ticks, so
    this costs the machine nothing)."""
    sim = SimProcess(["--period", f"{period_s:.9g}"])
    try:
        if realtime is not None:
            os.sched_setscheduler(sim.proc.pid, os.SCHED_FIFO, os.sched_param(PRIORITY))
        rig = rig_from_connection(sim.connection)
        # The loop's period: a tick waits for the bridge's answer at most half of it, and
        # takes an answer that missed that at the next tick's read (drivers.bridge).
        return sim, open_rig_io(rig, sim.connection, period_s=period_s)
    except BaseException:
        sim.stop()
        raise


def lateness_windows(windows: int, seconds: float, realtime, with_cyclictest: bool) -> dict:
    """Loop windows and cyclictest windows at 1 kHz, alternating, against one `hil sim`."""
    sim, io = open_sim(PERIOD_S, realtime)
    lateness, compute, rows, floor = [], [], [], []
    late = overruns = skipped = stale = ticks = 0
    bridge_start = _bridge_stats(io)
    try:
        for w in range(windows):
            r = free_loop_window(io, seconds, PERIOD_S, realtime)
            lateness.append(r["lateness"])
            compute.append(r["compute"])
            late += r["late"]
            overruns += r["overruns"]
            skipped += r["skipped"]
            stale += r["stale_frames"]
            ticks += r["ticks"]
            rows.append({"kind": "loop", "window": w, "state": r["state"], "fault": r["fault"],
                         **_p(summary(r["lateness"])), "skipped": r["skipped"],
                         "stale_frames": r["stale_frames"]})
            log(f"loop window {w + 1}/{windows}: {r['ticks']} ticks, lateness p99 "
                f"{rows[-1]['p99']:.1f} us, {r['overruns']} overruns, {r['skipped']} skipped, "
                f"{r['stale_frames']} stale frames, {r['state']}")
            if with_cyclictest:
                samples = cyclictest.run(PERIOD_S, seconds,
                                         PRIORITY if realtime is not None else None)
                floor.append(samples)
                rows.append({"kind": "cyclictest", "window": w, **_p(summary(samples))})
                log(f"cyclictest window {w + 1}/{windows}: p99 {rows[-1]['p99']:.1f} us")
    finally:
        io.close()
        sim.stop()
    out = {"lateness_us": _p(summary(np.concatenate(lateness))),
           "loop_compute_us": _p(summary(np.concatenate(compute))),
           "late_ticks": late, "overruns": overruns, "skipped": skipped,
           "stale_frames": stale, "stale_share": stale / max(1, ticks),
           "bridge": _bridge_delta(_bridge_stats(io), bridge_start), "windows": rows,
           "cyclictest_us": _p(summary(np.concatenate(floor))) if floor else None}
    if floor:
        out["lateness_p99_over_cyclictest_p99"] = (out["lateness_us"]["p99"]
                                                   / max(out["cyclictest_us"]["p99"], 1.0))
        # The machine's own floor for the missed-tick share: cyclictest's wake-ups later than
        # the loop's lateness tolerance (T/10), against the loop's late ticks in these windows.
        samples = np.concatenate(floor)
        out["cyclictest_late_share"] = float(np.count_nonzero(samples > PERIOD_S / 10 * 1e6)
                                             / max(1, len(samples)))
        out["loop_late_share"] = late / max(1, ticks)
    return out


def _p(s: dict) -> dict:
    """A summary with its tails rounded to 0.1 us (the clocks' useful resolution here)."""
    return {k: (round(v, 1) if isinstance(v, float) else v) for k, v in s.items()}


def max_rate(seconds: float, realtime) -> dict:
    """Step the loop rate up (RATES_HZ) until it misses MISSED_LIMIT of its ticks or more.

    A rate that fails is tried once more: one stall of the VM (it loses the CPU for up to
    ~25 ms) can sink a short window, while a rate the loop cannot hold fails both."""
    rows, best = [], None
    for rate in RATES_HZ:
        for attempt in (1, 2):
            row = rate_window(rate, seconds, realtime)
            row["attempt"] = attempt
            rows.append(row)
            log(f"{rate} Hz, window {attempt}: {row['missed']} of {row['deadlines']} ticks "
                f"missed ({row['missed_share']:.2%}: {row['late']} late, {row['overruns']} "
                f"overruns, {row['skipped']} skipped); {row['stale_frames']} stale frames "
                f"({row['stale_share']:.2%}), {row['state']}")
            if row["sustained"]:
                break
        if not row["sustained"]:
            break
        best = rate
    return {"max_rate_hz": best, "rates": rows}


def rate_window(rate: int, seconds: float, realtime) -> dict:
    period = 1.0 / rate
    sim, io = open_sim(period, realtime)
    try:
        before = _bridge_stats(io)
        r = free_loop_window(io, seconds, period, realtime)
    finally:
        io.close()
        sim.stop()
    # The deadlines of the window: the ticks run and those skipped. Missed ticks are the
    # loop's (late, overrun, skipped); stale frames are the link's and reported beside them.
    deadlines = r["ticks"] + r["skipped"]
    share = r["missed"] / max(1, deadlines)
    return {"rate_hz": rate, "ticks": r["ticks"], "late": r["late"], "overruns": r["overruns"],
            "skipped": r["skipped"], "deadlines": deadlines,
            "missed": r["missed"], "missed_share": share, "state": r["state"],
            "fault": r["fault"], "sustained": share < MISSED_LIMIT and r["state"] == "done",
            "stale_frames": r["stale_frames"],
            "stale_share": r["stale_frames"] / max(1, r["ticks"]),
            "bridge": _bridge_delta(r["bridge"], before),
            "lateness_p99_us": round(float(np.percentile(r["lateness"], 99)), 1),
            "compute_p99_us": round(float(np.percentile(r["compute"], 99)), 1)}


# -- lockstep ------------------------------------------------------------------------------------
def _looped_ticks(rig, ticks: int, ring_capacity: int):
    """The full stack through hil.loop.Loop unpaced on a lockstep stand-in (the setup's
    lockstep parts, hil.experiment.controller.setup_parts): each tick's wall time (us, from
    clock stamps at every step) and the loop's result."""
    parts = setup_parts(full_stack_setup(PERIOD_S, rig), ticks * PERIOD_S, rig)
    parts.controller = looped = TickStamps(parts.controller, ticks)
    loop = Loop(parts, LoopConfig(period_s=PERIOD_S, paced=False, duration_s=ticks * PERIOD_S,
                                  ring_capacity=ring_capacity, capture_rows=2))
    try:
        result = loop.run()
    finally:
        loop.close(unlink=True)
    return np.diff(looped.clock[:looped.steps]) * 1e-3, result


def lockstep(ticks: int, windows: int = 5) -> dict:
    """Simulation speed of the full stack in lockstep (plant at its default rate) through the
    loop, unpaced as `run_setup` runs it, in `windows` runs of `ticks` ticks each, and bare
    (read, compute, write); where a tick's time goes (us).

    A window's speed is from its mean tick, as a run's length is. The runs alternate with a
    reference, the stand-in's compiled plant step alone (`DualArmPlant.advance`, the same
    work on every call; its mean), so that the VM's slower spells show in both:
    `sim_speed_x` is the median window, `sim_speed_worst_x` the slowest, `sim_speed_pooled_x`
    all windows' ticks together (one long run), and each window says how much slower the
    reference ran then than in its best window (`reference_slowdown`)."""
    rig = RigDescription()
    reference_io, reference_standin = open_lockstep(rig, period_s=PERIOD_S)
    plant = reference_standin.plant
    rows, pooled = [], []
    for _ in range(windows):
        # The loop's own ring (LoopConfig.ring_capacity, 8192 records, reused: a recorder
        # drains it).
        loop_ticks, result = _looped_ticks(rig, ticks, LoopConfig.ring_capacity)
        reference = time_calls(lambda k: plant.advance(plant.tau, PERIOD_S), REFERENCE_CALLS)
        pooled.append(loop_ticks)
        rows.append({"speed_x": float(PERIOD_S * 1e6 / loop_ticks.mean()),
                     "tick_median_us": round(float(np.median(loop_ticks)), 2),
                     "tick_mean_us": round(float(loop_ticks.mean()), 2),
                     "reference_us": round(float(reference.mean()), 3),
                     "state": result.state})
    reference_io.close()
    best_reference = min(row["reference_us"] for row in rows)
    for row in rows:
        row["reference_slowdown"] = round(row["reference_us"] / best_reference, 2)
    loop_ticks = np.concatenate(pooled)
    # A ring the size of the run, as `hil run` takes in lockstep so that its recorder may lag
    # (more memory written per tick).
    full_ring_ticks, _ = _looped_ticks(rig, ticks, ticks + 64)
    io, standin = open_lockstep(rig, period_s=PERIOD_S)
    io.configure()
    io.start()
    io.calibrate_accelerometers()
    io.enable()
    stack = outside_loop(full_stack(rig, PERIOD_S, ticks * PERIOD_S))
    stack.warmup(io.read())
    stamps, t_ctrl, t_write = (np.zeros(ticks + 1, dtype=np.int64), np.empty(ticks),
                               np.empty(ticks))
    clock = time.perf_counter_ns
    gc.disable()
    try:
        for k in range(ticks):
            stamps[k] = t0 = clock()
            m = io.read()
            tau, _ = stack.step(k, m)
            t1 = clock()
            io.write(tau)
            t_ctrl[k], t_write[k] = t1 - t0, clock() - t1
        stamps[ticks] = clock()
    finally:
        gc.enable()
    bare_ticks = np.diff(stamps) * 1e-3
    n = min(ticks, 5000)
    board = time_calls(lambda k: standin.exchange(standin.dac), n)
    io.close()
    b = {"plant_advance": best_reference, "standin_exchange": np.median(board),
         "rig_io_write": np.median(t_write) * 1e-3, "full_stack": np.median(t_ctrl) * 1e-3,
         "bare_tick": np.median(bare_ticks), "loop_tick": np.median(loop_ticks),
         "bare_tick_mean": bare_ticks.mean(), "loop_tick_mean": loop_ticks.mean(),
         "loop_tick_full_ring": np.median(full_ring_ticks),
         "loop_tick_full_ring_mean": full_ring_ticks.mean()}
    b["loop_overhead"] = b["loop_tick"] - b["bare_tick"]
    speeds = [row["speed_x"] for row in rows]
    return {"sim_speed_x": float(np.median(speeds)),
            "sim_speed_worst_x": float(min(speeds)),
            "sim_speed_pooled_x": float(PERIOD_S * 1e6 / b["loop_tick_mean"]),
            # From the median tick: the speed without the ticks the VM's noise stretched.
            "sim_speed_median_x": float(PERIOD_S * 1e6 / b["loop_tick"]),
            "sim_speed_bare_x": float(PERIOD_S * 1e6 / b["bare_tick_mean"]),
            "sim_speed_full_ring_x": float(PERIOD_S * 1e6 / b["loop_tick_full_ring_mean"]),
            "sim_ticks": ticks, "sim_windows": rows,
            "sim_loop_state": next((r["state"] for r in rows if r["state"] != "done"), "done"),
            "sim_breakdown_us": {k: round(float(v), 2) for k, v in b.items()}}


# -- the report ---------------------------------------------------------------------------------
def machine() -> dict:
    return {"nproc": os.cpu_count(), "load_avg": [round(v, 2) for v in os.getloadavg()],
            "python": platform.python_version(), "numpy": np.__version__,
            "numba": numba.__version__, "kernel": platform.release()}


def targets(r: dict) -> dict:
    """The issue's targets, each with the figure it is judged on and whether it is met."""
    full = r["compute_us"]["full_stack"]["p99"]
    out = {"full_stack_p99_us": {"limit": 25.0, "value": full, "met": full <= 25.0},
           "sim_speed_x": {"limit": 50.0, "value": r["sim_speed_x"],
                           "met": r["sim_speed_x"] >= 50.0}}
    ratio = r.get("lateness_p99_over_cyclictest_p99")
    out["lateness_p99_over_cyclictest_p99"] = {"limit": 1.2, "value": ratio,
                                               "met": None if ratio is None else ratio <= 1.2}
    # The loop must sustain at least the control rate (1 kHz) with < MISSED_LIMIT missed.
    best = r.get("max_rate_hz")
    out["max_rate_hz"] = {"limit": RATES_HZ[0], "value": best,
                          "met": best is not None and best >= RATES_HZ[0]}
    return out


def table(r: dict) -> str:
    m = r["machine"]
    lines = [f"hil bench {r['date']}{' (quick)' if r['quick'] else ''}: {m['nproc']} cores, "
             f"load {m['load_avg']} at start, {r['machine_end']['load_avg']} at end; "
             f"python {m['python']}, numpy {m['numpy']}, numba {m['numba']}",
             f"real-time: granted {', '.join(r['realtime']['granted']) or 'nothing'}"
             + (f"; refused {'; '.join(r['realtime']['refused'])}" if r["realtime"]["refused"]
                else "")
             + (f" (loop, cyclictest and hil sim at SCHED_FIFO {r['priority']})"
                if r["priority"] else " (loop, cyclictest and hil sim at normal priority)"),
             "",
             f"compute per tick, both arms (us){'':14}{'p50':>8}{'p99':>8}{'max':>9}"]
    for name, s in r["compute_us"].items():
        lines.append(f"  {name:<42}{s['p50']:>8.2f}{s['p99']:>8.2f}{s['max']:>9.1f}")
    lines.append(f"  two-part / three-part: {r['two_part_over_three_part']:.2f} per tick, "
                 f"{r['two_part_over_three_part_kernels']:.2f} compiled arithmetic alone")
    lines += ["", f"free loop at 1 kHz against hil sim, full stack ({r['loop_seconds']:g} s "
              f"in windows alternating with cyclictest)"]
    for name, key in (("loop lateness", "lateness_us"), ("cyclictest", "cyclictest_us"),
                      ("loop compute", "loop_compute_us")):
        s = r.get(key)
        if s is None:
            lines.append(f"  {name:<16}not measured: cyclictest not found (apt-get install "
                         f"rt-tests; tests/run.sh installs it)")
            continue
        lines.append(f"  {name:<16}p50 {s['p50']:7.1f}  p99 {s['p99']:7.1f}  p99.9 "
                     f"{s['p99_9']:8.1f}  max {s['max']:8.1f} us  ({s['n']} samples)")
    if r.get("cyclictest_late_share") is not None:
        lines.append(f"  beyond T/10: {r['loop_late_share']:.2%} of the loop's ticks, "
                     f"{r['cyclictest_late_share']:.2%} of cyclictest's wake-ups")
    lines.append(f"  late ticks {r['late_ticks']}, overruns {r['overruns']}, deadlines "
                 f"skipped {r.get('skipped', 0)} (the loop's misses); stale frames "
                 f"{r.get('stale_frames', 0)} ({r.get('stale_share', 0.0):.2%} of ticks: the "
                 f"bridge's answer missed its budget and the next read)")
    lines += ["", f"highest rate with < {MISSED_LIMIT:.1%} missed ticks (late, overrun or "
              f"skipped; stale frames are the link's, beside them): "
              f"{r['max_rate_hz'] or 'none'} Hz"]
    for row in r["rates"]:
        lines.append(f"  {row['rate_hz']:>6} Hz ({row['attempt']}): {row['ticks']:>6} ticks, "
                     f"{row['late']} late, {row['overruns']} overruns, "
                     f"{row.get('skipped', 0)} skipped ({row['missed_share']:.2%}); "
                     f"{row.get('stale_frames', 0)} stale ({row.get('stale_share', 0.0):.2%}); "
                     f"lateness p99 {row['lateness_p99_us']} us, "
                     f"compute p99 {row['compute_p99_us']} us"
                     + ("" if row["state"] == "done" else f"; {row['state']}: "
                        f"{row.get('fault', '')}"))
    b = r["sim_breakdown_us"]
    lines += ["", f"lockstep, full stack, plant at 10 kHz, through the loop: "
              f"{r['sim_speed_x']:.1f} x real time (median of {len(r['sim_windows'])} windows of "
              f"{r['sim_ticks']} ticks; slowest {r['sim_speed_worst_x']:.1f} x, all together "
              f"{r['sim_speed_pooled_x']:.1f} x, from the median tick "
              f"{r['sim_speed_median_x']:.1f} x); with a ring the size of the run "
              f"{r['sim_speed_full_ring_x']:.1f} x; bare {r['sim_speed_bare_x']:.1f} x"]
    for row in r["sim_windows"]:
        lines.append(f"  window: {row['speed_x']:5.1f} x (tick median {row['tick_median_us']} "
                     f"us, mean {row['tick_mean_us']} us); reference "
                     f"{row['reference_us']} us, {row['reference_slowdown']:.2f} x its best")
    lines += ["  per tick (us; medians unless _mean): "
              + ", ".join(f"{k} {v:.1f}" for k, v in b.items()),
              "", "targets:"]
    for name, t in r["targets"].items():
        met = {True: "met", False: "NOT met", None: "not measured"}[t["met"]]
        value = "-" if t["value"] is None else f"{t['value']:.2f}"
        lines.append(f"  {name:<36}{value:>8} (limit {t['limit']:g}): {met}")
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hil bench", description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true",
                   help="print exactly one JSON line on stdout (logs go to stderr)")
    p.add_argument("--quick", action="store_true",
                   help="short windows everywhere (a smoke test; the figures are rough)")
    return p


def run(quick: bool = False) -> dict:
    """Every measurement of `hil bench`, in one run; the report as a dict."""
    r = {"date": datetime.datetime.now().astimezone().isoformat(timespec="seconds"),
         "quick": quick, "machine": machine(), "realtime": realtime_probe(),
         "cyclictest": cyclictest.available()}
    rt = RealtimeRequest(priority=PRIORITY) if r["realtime"]["granted"] else None
    # The loop, cyclictest and the stand-in process all at SCHED_FIFO PRIORITY, or none.
    r["priority"] = PRIORITY if rt is not None else None
    windows, seconds = (2, 1.0) if quick else (6, 10.0)
    log("compute per tick")
    r.update(measure_compute(2000 if quick else 50_000))
    log("lockstep speed")
    r.update(lockstep(2000, 2) if quick else lockstep(20_000, 5))
    if not r["cyclictest"]:
        log("cyclictest not found: apt-get install rt-tests (tests/run.sh installs it); "
            "the loop's lateness is reported without its floor")
    log(f"free loop: {windows} windows of {seconds:g} s, alternating with cyclictest")
    r["loop_seconds"] = windows * seconds
    r.update(lateness_windows(windows, seconds, rt, r["cyclictest"]))
    log("highest rate")
    r.update(max_rate(0.5 if quick else 5.0, rt))
    r["machine_end"] = machine()
    r["targets"] = targets(r)
    return r


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    r = run(args.quick)
    if args.json:
        print(json.dumps(r, allow_nan=False), flush=True)
    else:
        print(table(r), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The real-time loop, generic over the controller.

Each tick: wait for the deadline -> apply the parameter changes due -> read -> `step` (or the
pose holder's while held) -> write -> publish the symbols and the ring record -> evaluate the
trigger -> poll commands, never blocking. Its parts are a `hil.loop.parts.LoopParts`: the rig
I/O (`RigInterface`), the controller (`LoopController`: `step(tick, measurement) -> (tau
[arm, joint] N m, status)`, its optional calls, and `fault` (a `hil.outcome.FaultCode`) with
`fault_detail` when step returns a status other than OK) and the pose holder (`PoseHolder`).

A status other than OK ends the run safely: zero torque is written from that tick, the run is
faulted with the code, the detail and the tick (FINISHED instead ends it `done`), and
everything published so far stays in the ring. An exception in step, read or write is turned
into a fault the same way; nothing escapes the loop. A stop command ends the run `stopped`,
with the command's `by` (default "user") as `stopped_by`: while running or held, the run goes
to `stopping`, where the pose holder holds the pose where the stop came until the arms are at
rest or the profile's bound has passed (hil.loop.stopping), then zero torque and servo off;
while armed, zero torque and servo off at once.

The e-stop flag (hil.loop.estop, a segment of its own, not a command) is read every tick and
while configuring and armed: once raised the run faults `estop_request` from that tick.

A `watch_recorder` command with the recorder's `pid` makes the loop check, about every
RECORDER_CHECK_S, that the recorder lives (hil.safety.processes.ProcessWatch: one system call,
not in every tick); once it is dead the run faults with `recorder_lost`: nothing recorded is
lost beats finishing the motion.
"""

import gc
import json
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from drivers.rig import ARMS
from hil.loop import shm
from hil.loop.commands import LoopCommands
from hil.loop.estop import W_RAISED, EStopFlag
from hil.loop.flight_record import write_flight_record
from hil.loop.params import ParamSchedule, group_from_message
from hil.loop.parts import LoopParts, Status
from hil.loop.rig_signals import RigSignals, torque_reason
from hil.loop.ring import FLAG_HELD, FLAG_LATE, FLAG_OVERRUN, FLAG_SKIPPED, TraceRing
from hil.loop.states import IllegalTransition, RunState, RunStateMachine
from hil.loop.stopping import StopToRest
from hil.loop.symbols import SymbolTable
from hil.loop.timing import Pacer, Realtime, RealtimeReport, RealtimeRequest, RunGuard, freeze_heap
from hil.loop.trigger import Trigger, TriggerConfig
from hil.outcome import FaultCode
from hil.safety.checks import DeadlineCheck, RigChecks, SafetyLimits, parent_lost
from hil.safety.processes import ProcessWatch

RECORDER_CHECK_S = 0.1  # how often the loop looks whether the recorder lives (s)


@dataclass
class LoopConfig:
    """How the loop runs; times in s."""

    period_s: float = 1e-3
    paced: bool = True  # False: as fast as possible (lockstep only)
    duration_s: float | None = None  # None: until stopped or the controller finishes
    ring_capacity: int = 8192  # records (8 s at 1 kHz)
    capture_rows: int = 20000
    # The timing-bound limits: a run sets them from its safety profile
    # (`LoopConfig(**profile.loop_limits(), ...)`, hil.safety.profiles); the defaults are the
    # `rig` profile's, so a loop built without a profile is judged as a real rig's.
    late_tolerance_s: float | None = None  # a tick later than this is flagged (None: T/10)
    max_late_in_row: int | None = None  # fault after this many late ticks in a row
    # Late for longer than this (ms) faults with FaultCode.DEADLINE (libfranka's 20 lost
    # 1 kHz cycles). None: off.
    max_late_ms: float | None = 20.0
    max_lost_frames: int = 5  # stale sensor data: ticks in a row without a fresh frame ...
    max_stale_s: float = 0.005  # ... and that frame this old (s), when its age is known
    max_lost_frames_in_row: int | None = 20  # frames missing from the bridge's sequence
    heartbeat_periods: int = 3  # a CiA-402 drive's heartbeat missing this many periods
    # A stop while running or held: the pose holder brings the arms to rest for at most
    # stop_to_rest_s; at rest is every joint below rest_speed_rad_s (rad/s) for rest_dwell_s.
    stop_to_rest_s: float = 1.0
    rest_speed_rad_s: float = 0.02
    rest_dwell_s: float = 0.1
    parent_pid: int | None = None  # interrupted (parent_lost) once this process is gone
    flight_record_path: str | None = None  # where a fault writes the last seconds of the ring
    flight_record_s: float = 5.0
    realtime: RealtimeRequest | None = None
    wait_for_start_s: float | None = None  # stay armed until a start command (<= this long)
    calibrate_ticks: int = 200
    configure_report_path: str | None = None  # where the configure step's report goes, armed
    start_move_s: float = 1.0
    start_settle_s: float = 0.5
    start_tolerance_rad: float = 0.02
    spin_s: float = 200e-6

    def rig_limits(self) -> SafetyLimits:
        """The limits of the loop's RigChecks (the frame and heartbeat checks)."""
        return SafetyLimits(max_lost_frames=self.max_lost_frames, max_stale_s=self.max_stale_s,
                            max_lost_frames_in_row=self.max_lost_frames_in_row or 1 << 62,
                            heartbeat_periods=self.heartbeat_periods)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["realtime"] = None if self.realtime is None else asdict(self.realtime)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "LoopConfig":
        d = dict(d)
        if d.get("realtime") is not None:
            d["realtime"] = RealtimeRequest(**d["realtime"])
        return cls(**d)


@dataclass
class LoopResult:
    """How the run ended: `state` a hil.outcome.RunState label, `fault` a FaultCode value
    (None unless faulted or interrupted) with `fault_detail` and `fault_tick`, `stopped_by`
    (None unless stopped)."""

    state: str
    ticks: int
    fault: str | None = None
    fault_detail: str = ""
    fault_tick: int | None = None
    stopped_by: str | None = None
    late_ticks: int = 0
    overruns: int = 0
    skipped: int = 0  # deadlines skipped after late ticks (hil.loop.timing.Pacer)
    max_compute_us: float = 0.0
    mean_compute_us: float = 0.0
    param_log: list = field(default_factory=list)
    transitions: list = field(default_factory=list)
    realtime: dict = field(default_factory=dict)
    configure: dict = field(default_factory=dict)
    safe_stop: str = ""  # after a fault or a stop's way to rest: what the safe stop did
    stop: dict = field(default_factory=dict)  # a stop's way to rest (hil.loop.stopping)
    flight_record: dict = field(default_factory=dict)  # hil.loop.flight_record's summary
    # The wall clock (Unix time, s) at tick 0's deadline: tick k started at t0 + (k + the
    # deadlines skipped before it) T + its lateness. None when no tick ran.
    t0_unix_s: float | None = None

    def to_dict(self) -> dict:
        return asdict(self)


def segment_names(prefix: str) -> dict[str, str]:
    """The shared-memory names of one loop's segments."""
    return {k: f"{prefix}_{k}" for k in ("sym", "ring", "cap", "cmd", "estop")}


class Loop:
    """One run of a controller on a rig. Its segments are named `{prefix}_sym`, `_ring`, `_cap`,
    `_cmd` and `_estop` (a fresh prefix when none is given); `close(unlink=True)` removes
    them."""

    def __init__(self, parts: LoopParts, config: LoopConfig | None = None,
                 prefix: str | None = None, meta: dict | None = None):
        self.io, self.controller, self.holder = parts.io, parts.controller, parts.holder
        self._parts = parts
        self.config = cfg = config or LoopConfig()
        self.prefix = prefix = prefix or shm.new_prefix()
        self.names = names = segment_names(prefix)
        self.table = table = SymbolTable()
        self._register_loop_symbols(table)
        self.signals = RigSignals()
        self.checks = RigChecks(cfg.rig_limits(), io=self.io)
        self.signals.register(table)
        for part in (self.controller, self.holder):
            part.register(table)
        table.create(names["sym"])
        self.signals.bind(table)
        for part in (self.controller, self.holder):
            part.bind(table)
        self.state = RunStateMachine(on_change=self._publish_state)
        self._publish_state(self.state.state)
        meta = dict(meta or {}, period_s=cfg.period_s, paced=cfg.paced)
        self.ring = TraceRing.create(names["ring"], table, cfg.ring_capacity, cfg.period_s, meta)
        self.trigger = Trigger(table, cfg.capture_rows, names["cap"])
        self.commands = LoopCommands(names["cmd"])
        self.estop = EStopFlag.create(names["estop"])
        self._to_rest = StopToRest(cfg.period_s, cfg.stop_to_rest_s, cfg.rest_speed_rad_s,
                                   cfg.rest_dwell_s)
        self.params = ParamSchedule(table, self.controller.validate)
        self.pacer = Pacer(cfg.period_s, cfg.paced, cfg.spin_s)
        self.duration_ticks = (None if cfg.duration_s is None
                               else max(1, round(cfg.duration_s / cfg.period_s)))
        self._zero = np.zeros((2, 2))
        self._rt: Realtime | None = None
        self._hold_k: int | None = None  # the holder's tick while armed (None: zero torque)
        self._stop = False
        self._stopped_by = "user"
        self._start = False
        self._m = None
        self.realtime_report = RealtimeReport()
        self.configure_report: dict = {}
        self.result: LoopResult | None = None
        self.flight_record: dict | None = None
        self.t0_unix_s: float | None = None
        self.safe_stop: str | None = None
        self._recorder: ProcessWatch | None = None

    # -- symbols of the loop itself ---------------------------------------------------------
    def _register_loop_symbols(self, t: SymbolTable):
        self._i_tick = t.add("loop.tick", description="tick number of the run")
        self._i_t = t.add("loop.t", "s", description="nominal time of the tick, k T")
        self._i_state = t.add("loop.state", description="run state code (hil.loop.states)")
        self._i_compute = t.add("loop.compute_us", "us", description="compute time, last tick")
        self._i_late = t.add("loop.lateness_us", "us", description="start lateness, this tick")
        self._i_nlate = t.add("loop.late_ticks", description="ticks flagged late so far")
        self._i_nover = t.add("loop.overruns", description="ticks whose compute exceeded T")
        self._i_skipped = t.add("loop.skipped", description="deadlines skipped after late "
                                                            "ticks so far")
        self._i_held = t.add("loop.held", description="1 while the pose holder drives the "
                                                      "run: held, or stopping")
        self._i_speed = t.add("loop.stop_speed", "rad/s", description="while stopping: the "
                              "fastest joint's speed over the last 10 ms (0 otherwise)")
        self._i_fault = t.add("loop.fault", description="0, or the run's fault as "
                                                        "hil.outcome.FaultCode.index")

    def _publish_state(self, state: RunState):
        if self.table.values is not None:
            self.table.values[self._i_state] = int(state)

    def client(self):
        """A command client on this loop's channel (in-process use)."""
        return self.commands.client()

    # -- configuring: idle -> configuring -> armed ------------------------------------------
    def configure(self) -> dict:
        """Drive set-up and read-back, counters cleared at the zero offsets, accelerometer
        bias calibration, the run's preparation, enable, the move to the controller's start
        pose; then armed.

        Everything slow before a run (the real-time request with mlockall, the compiled
        paths' first calls, touching the ring's pages, collecting and freezing the heap:
        0.3-0.5 s here) happens first, before the first exchange with the rig: from then on
        the rig gets a command every period until the run ends, or the CiA-402 drives' SYNC
        timeout and the bridge's watchdog would stop them before tick 0. The compiled paths
        are exercised on the measurement the rig I/O holds before its first exchange (its
        values do not matter: nothing of the warm-up is kept)."""
        self.state.move(RunState.CONFIGURING, reason="configure")
        report = self.configure_report
        io = self.io
        self._apply_realtime()
        try:
            self._check_estop()
            self._warmup(io.read())
            report["drives"] = {str(k): v for k, v in io.configure().items()}
            self._m = io.start()
            report["homing"] = io.homing()
            bias = io.calibrate_accelerometers(self.config.calibrate_ticks)
            report["accel_bias"] = {f"{ARMS[a]}.{'xy'[x]}": float(v)
                                    for (a, x), v in bias.items()}
            io.enable()
            pose = self.controller.start_pose
            if pose is not None:
                report["start_move"] = self._move_to(np.asarray(pose, dtype=np.float64))
            self._check_estop()
        except EStopRequested as exc:
            self._safe_zero()
            self.state.fault(FaultCode.ESTOP_REQUEST, str(exc))
            self._end_preparation()
            return report
        except Exception as exc:  # any failure of the set-up faults the run
            self._safe_zero()
            self.state.fault(FaultCode.CONFIGURING, f"{type(exc).__name__}: {exc}")
            self._end_preparation()
            return report
        self.state.move(RunState.ARMED, reason="configured")
        if self.config.configure_report_path:  # for the parent while the loop goes on
            with open(self.config.configure_report_path, "w") as f:
                json.dump(report, f)
        return report

    def _check_estop(self):
        """EStopRequested once the e-stop flag is raised (outside the ticks)."""
        if self.estop.raised:
            raise EStopRequested(self.estop.detail())

    def _apply_realtime(self):
        if self.config.realtime is not None and self._rt is None:
            self._rt = Realtime(self.config.realtime)
            self.realtime_report = self._rt.apply()

    def _end_preparation(self):
        """Undo configure's real-time request and heap freeze (the run is over or never ran)."""
        if self._rt is not None:
            self._rt.restore()
            self._rt = None
        gc.unfreeze()

    def _keep_alive(self):
        """One period's command while armed: the pose holder's on the pose the start move
        reached, else zero torque; a rig that cannot take it faults the run."""
        if self.estop.raised:  # the caller makes the safe stop
            self.state.fault(FaultCode.ESTOP_REQUEST, "armed: " + self.estop.detail())
            return
        try:
            m = self.io.read()
            tau = self._zero
            if self._hold_k is not None:
                tau, status = self.holder.step(self._hold_k, m)
                self._hold_k += 1
                if status != Status.OK or torque_reason(tau):
                    tau = self._zero
            self.io.write(tau)
        except Exception as exc:
            self._safe_zero()
            self.state.fault(FaultCode.WRITE_FAILED, f"armed: the rig refused the hold "
                             f"command: {type(exc).__name__}: {exc}")

    def _move_to(self, pose: np.ndarray) -> dict:
        cfg = self.config
        m = self.io.read()
        n_move = max(1, round(cfg.start_move_s / cfg.period_s))
        n_total = n_move + round(cfg.start_settle_s / cfg.period_s)
        self.holder.plan_move(m.q, pose, n_move)
        self.pacer.start()
        for k in range(n_total):
            self.pacer.wait(k)
            self._check_estop()
            m = self.io.read()
            tau, status = self.holder.step(k, m)
            if status != Status.OK or torque_reason(tau):
                raise RuntimeError(f"pose holder stopped at tick {k}: "
                                   f"{_part_fault(self.holder, status)[1]}")
            self.io.write(tau)
        self._hold_k = n_total  # while armed the holder keeps the pose it reached
        err = float(np.max(np.abs(self.io.read().q - pose)))
        if err > cfg.start_tolerance_rad:
            raise RuntimeError(f"start pose not reached: error {err:.4f} rad > "
                               f"{cfg.start_tolerance_rad} rad after {n_total} ticks")
        return {"ticks": n_total, "error_rad": err}

    # -- the run ------------------------------------------------------------------------------
    def run(self) -> LoopResult:
        """Configure if idle, wait for start if asked, run the ticks, stop or fault safely."""
        if self.state.state is RunState.IDLE:
            self.configure()
        if self.state.state is RunState.ARMED and self.config.wait_for_start_s is not None:
            self._wait_for_start()
        if self.state.state is not RunState.ARMED:
            self._end_preparation()
            return self._finish(0, [0, 0, 0.0, 0.0, 0])
        try:
            with RunGuard():
                self.state.move(RunState.RUNNING, 0, "start")
                tick, stats = self._ticks()
        finally:
            self._end_preparation()
        return self._finish(tick, stats)

    def _wait_for_start(self):
        """Armed until a start command, the rig fed every period (`_keep_alive`), as a rig
        waiting for its operator needs: the bridge's watchdog and the CiA-402 drives' SYNC
        timeout would otherwise stop the drives before the run. Sleep only: no spinning
        while nothing is timed."""
        end = time.monotonic() + self.config.wait_for_start_s
        pacer = Pacer(self.config.period_s, paced=True, spin_s=0.0)
        pacer.start()
        k = 0
        while self.state.state is RunState.ARMED and not self._start:
            pacer.wait(k)
            k += 1
            self._keep_alive()
            lost = parent_lost(self.config.parent_pid)  # an orphan must not hold the rig
            if lost is not None:
                self.state.fault(*lost)
            elif self.commands.pending():
                self._poll(-1)
            elif time.monotonic() > end:
                self.state.fault(FaultCode.NOT_STARTED, f"no start command within "
                                 f"{self.config.wait_for_start_s} s")
        if self.state.fault_code is not None:  # armed drives are enabled: stop them now
            self.safe_stop = self._safe_zero() or "zero torque, drives disabled"

    def _warmup(self, m):
        """The tick's compiled paths called once each on measurement m (no state kept), the
        ring's pages touched, the heap collected and frozen (RunGuard's collection at the
        start is then quick: it walks only what was made since)."""
        for part in (self.controller, self.holder):
            part.warmup(m)
        refused = self.ring.prefault()
        if refused:
            self.realtime_report.refused.append(f"trace ring: {refused}")
        self.checks.warmup(m)
        self.ring.warmup(self.table.values)
        for _ in range(3):
            self.signals.publish(m)
            torque_reason(self._zero)
            self.signals.publish_checked_tau(self._zero)
        self.signals.publish_tau(self._zero)
        freeze_heap()

    def _ticks(self):
        cfg = self.config
        io, ctrl, holder = self.io, self.controller, self.holder
        sig, ring, trig, cmds, params = self.signals, self.ring, self.trigger, self.commands, \
            self.params
        values = self.table.values
        pacer = self.pacer
        period_ns = pacer.period_ns
        period_s = cfg.period_s
        tol_ns = round((cfg.late_tolerance_s if cfg.late_tolerance_s is not None
                        else period_s / 10) * 1e9)
        max_late = cfg.max_late_in_row
        checks, deadline, ppid = self.checks, DeadlineCheck(cfg.max_late_ms), cfg.parent_pid
        every = max(1, round(RECORDER_CHECK_S / period_s))  # ticks between recorder checks
        # The per-tick path looks names up locally (attribute and global lookups are a
        # measurable share of a tick that costs a few microseconds in all).
        OK, FINISHED = Status.OK, Status.FINISHED
        sm, HELD, STOPPING = self.state, RunState.HELD, RunState.STOPPING
        estop, i_raised = self.estop.words, W_RAISED
        to_rest = self._to_rest
        i_speed = self._i_speed
        wait, paced = pacer.wait, pacer.paced
        i_fault = self._i_fault
        duration = self.duration_ticks
        i_tick, i_t, i_comp, i_late = self._i_tick, self._i_t, self._i_compute, self._i_late
        i_nlate, i_nover, i_held = self._i_nlate, self._i_nover, self._i_held
        i_skipped = self._i_skipped
        clock = time.perf_counter_ns
        zero = self._zero
        n_late = n_over = late_row = skipped = 0
        max_c = sum_c = 0
        tick = 0
        code, detail, stopped = None, "", False
        status = Status.OK
        pacer.start(delay_s=2 * cfg.spin_s)
        self.t0_unix_s = time.time() + (pacer.t0_ns - clock()) * 1e-9
        while True:
            lateness = wait(tick) if paced else 0
            t_start = clock()
            if params.busy:
                params.apply_due(tick)
                if params.events:
                    self._send_events()
            state = sm.state
            stopping = state is STOPPING
            held = stopping or state is HELD  # the pose holder drives this tick
            published = False
            try:
                m = io.read()
                self._m = m
                sig.publish(m)
                fault = ((FaultCode.ESTOP_REQUEST, self.estop.detail()) if estop[i_raised]
                         else checks.check(m) or parent_lost(ppid) or deadline.check(lateness))
                if stopping:
                    values[i_speed] = to_rest.step(m.q)
                if fault is None and not tick % every and self._recorder is not None \
                        and self._recorder.ended():
                    fault = (FaultCode.RECORDER_LOST, f"the trace recorder (pid "
                             f"{self._recorder.pid}) died: nothing more would be recorded")
                if fault is not None:
                    status = Status.SENSOR
                    code, detail = fault
                else:
                    part = holder if held else ctrl
                    tau, status = part.step(tick, m)
                    if status != OK:
                        if status != FINISHED:
                            code, detail = _part_fault(part, status)
                    elif sig.publish_checked_tau(tau):  # finite and published: write it
                        published = True
                    else:
                        detail = torque_reason(tau)
                        if detail is not None:
                            status, code = Status.FAULT, FaultCode.NAN_IN_COMMAND
            except Exception as exc:  # a failure in a tick becomes a fault, never escapes
                status, code = Status.FAULT, FaultCode.TICK_EXCEPTION
                detail = f"{type(exc).__name__} in tick: {exc}"
            if status != OK:
                tau = zero
                if status != FINISHED:
                    values[i_fault] = code.index
            try:
                io.write(tau)
            except Exception as exc:
                if status == OK or status == FINISHED:
                    status, code = Status.FAULT, FaultCode.WRITE_FAILED
                    detail = f"{type(exc).__name__}: {exc}"
                    values[i_fault] = code.index
            if not published:  # zero after a fault, or a torque torque_reason let through
                sig.publish_tau(tau)
            values[i_tick] = tick
            values[i_t] = tick * period_s
            values[i_late] = lateness * 1e-3
            values[i_held] = held
            compute = clock() - t_start
            flags = 0
            if lateness > tol_ns:
                flags = FLAG_LATE
                n_late += 1
                late_row += 1
            else:
                late_row = 0
            if compute > period_ns:
                flags |= FLAG_OVERRUN
                n_over += 1
            if held:
                flags |= FLAG_HELD
            if pacer.skipped != skipped:
                skipped = pacer.skipped
                flags |= FLAG_SKIPPED
                values[i_skipped] = skipped
            values[i_nlate] = n_late
            values[i_nover] = n_over
            ring.publish(tick, tick * period_s, compute * 1e-3, lateness * 1e-3, flags, values)
            values[i_comp] = compute * 1e-3
            if compute > max_c:
                max_c = compute
            sum_c += compute
            trig.evaluate(tick, values)
            if cmds.pending():
                self._poll(tick)
            if status != OK:
                break
            if max_late and late_row >= max_late:
                status, code = Status.FAULT, FaultCode.DEADLINE
                detail = f"{late_row} ticks late in a row"
                break
            if stopping and to_rest.ended is not None:  # at rest, or the bound has passed
                stopped = True
                break
            tick += 1
            # Ran to its end, even if a stop came with the last tick; a stop already on its
            # way to rest goes on to rest.
            if duration is not None and tick >= duration and not stopping:
                tick -= 1
                break
        self._end = (status, code, detail, stopped)
        return tick, [n_late, n_over, max_c * 1e-3, sum_c * 1e-3 / (tick + 1), skipped]

    # -- commands (between ticks, only when one is waiting) ----------------------------------
    def _poll(self, tick: int):
        while (msg := self.commands.take()) is not None:
            try:
                reply = self._command(msg, tick)
            except IllegalTransition as exc:
                reply = {"ok": False, "reason": str(exc)}
            except Exception as exc:  # a bad command is refused, the loop goes on
                reply = {"ok": False, "reason": f"{type(exc).__name__}: {exc}"}
            reply.update(id=msg.get("id"), op=msg.get("op"), tick=tick,
                         state=self.state.state.label)
            self.commands.reply(reply)
        self._send_events()

    def _command(self, msg: dict, tick: int) -> dict:
        op = msg.get("op")
        sm = self.state
        if op == "params":
            group = group_from_message(msg)
            if sm.state not in (RunState.ARMED, RunState.RUNNING, RunState.HELD):
                return {"ok": False, "reason": f"parameters cannot change while "
                                               f"{sm.state.label}"}
            reason = self.params.submit(group, tick)
            return {"ok": reason is None, "reason": reason or "", "at_tick": group.at_tick}
        if op == "hold":
            sm.move(RunState.HELD, tick, "hold command")
            self.holder.hold_at(self._m.q)
            self.controller.on_hold(tick, self._m)
            return {"ok": True}
        if op == "resume":
            sm.move(RunState.RUNNING, tick, "resume command")
            self.controller.on_resume(tick, self._m)
            return {"ok": True}
        if op == "start":
            if sm.state is not RunState.ARMED:
                raise IllegalTransition(sm.state, RunState.RUNNING)
            self._start = True
            return {"ok": True}
        if op == "stop":
            by = msg.get("by", "user")
            if not isinstance(by, str) or not by:
                return {"ok": False, "reason": f"by must be a non-empty string (who stops: "
                                               f"user, a signal's name, service), got {by!r}"}
            if not sm.can(RunState.STOPPING):
                raise IllegalTransition(sm.state, RunState.STOPPING)
            self._stop, self._stopped_by = True, by
            if sm.state is not RunState.ARMED:  # moving: to rest with the pose holder first
                # The pose this tick published, not the measurement the write has already
                # refreshed: from it the holder's first step and the rest watch take the
                # arms' speed.
                q = self.signals.q.copy()
                self.holder.hold_at(q)
                self._to_rest.begin(tick, q)
            sm.move(RunState.STOPPING, tick, "stop command")
            return {"ok": True}
        if op == "watch_recorder":  # from now on the recorder's death faults the run
            pid = msg.get("pid")
            if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
                return {"ok": False, "reason": f"pid must be a positive integer, got {pid!r}"}
            if self._recorder is not None:
                self._recorder.close()
            self._recorder = ProcessWatch(pid)
            return {"ok": True}
        if op == "trigger_arm":
            reason = self.trigger.arm(TriggerConfig.from_dict(msg.get("config", {})))
            return {"ok": reason is None, "reason": reason or ""}
        if op == "trigger_force":
            self.trigger.force()
            return {"ok": True}
        if op == "trigger_disarm":
            self.trigger.disarm()
            return {"ok": True}
        return {"ok": False, "reason": f"unknown command {op!r}"}

    def _send_events(self):
        events, self.params.events = self.params.events, []
        for e in events:
            self.commands.reply(e)

    # -- the end ---------------------------------------------------------------------------
    def _finish(self, tick: int, stats) -> LoopResult:
        sm = self.state
        # No ticks ran (stopped while armed): the end is the stop's.
        status, code, detail, stopped = getattr(self, "_end", (Status.OK, None, "", self._stop))
        if sm.state in (RunState.RUNNING, RunState.HELD, RunState.ARMED, RunState.STOPPING):
            if status not in (Status.OK, Status.FINISHED):
                sm.fault(code, detail, tick)
                self.safe_stop = self._safe_zero() or "zero torque, drives disabled"
            else:
                if sm.state is not RunState.STOPPING:
                    sm.move(RunState.STOPPING, tick, "finished" if status == Status.FINISHED
                            else "duration reached")
                elif stopped and self._to_rest.ended is not None:
                    self.safe_stop = self._to_rest.sentence()
                err = self._safe_zero()
                if err:
                    if self.safe_stop:  # the way to rest's sentence: the failure replaces it
                        self.safe_stop = err
                    sm.fault(FaultCode.SAFE_STOP, err, tick)
                else:
                    sm.end(tick, self._stopped_by if stopped else None)
        self.ring.close_writer()
        if sm.fault_code is not None and self.config.flight_record_path:
            self._write_flight_record()
        n_late, n_over, max_c, mean_c, skipped = stats
        fault = None if sm.fault_code is None else sm.fault_code.value
        self.result = LoopResult(
            state=sm.state.label, ticks=self.ring.head, fault=fault,
            fault_detail=sm.fault_detail, fault_tick=sm.fault_tick, stopped_by=sm.stopped_by,
            late_ticks=n_late, overruns=n_over, skipped=skipped,
            max_compute_us=float(max_c), mean_compute_us=float(mean_c),
            param_log=[asdict(c) for c in self.params.log],
            transitions=[{"tick": t.tick, "from": t.source.label, "to": t.target.label,
                          "reason": t.reason} for t in sm.history],
            realtime=self.realtime_report.to_dict(), configure=self.configure_report,
            safe_stop=self.safe_stop or "", flight_record=self.flight_record or {},
            t0_unix_s=self.t0_unix_s,
            stop=self._to_rest.report() if self._to_rest.ticks else {})
        self.commands.reply({"event": "ended", "state": sm.state.label, "ticks": self.ring.head,
                             "fault": fault, "fault_detail": sm.fault_detail,
                             "fault_tick": sm.fault_tick, "stopped_by": sm.stopped_by})
        return self.result

    def _safe_zero(self) -> str | None:
        """Zero torque and servo off on every drive (the rig I/O's `disable`, which tries
        every drive on its own); the reason if that failed, after zero torque once more."""
        io = self.io
        try:
            io.disable()
        except Exception as exc:  # report it; the board's watchdog still drops torque
            failed = [f"{type(exc).__name__}: {exc}"]
            try:
                io.write(self._zero)
            except Exception as again:  # the bridge and CAN watchdogs remain
                failed.append(f"zero torque: {type(again).__name__}: {again}")
            return "safe stop incomplete: " + "; ".join(failed)
        return None

    def _write_flight_record(self):
        sm = self.state
        try:
            self.flight_record = write_flight_record(
                self.names["ring"], self.config.flight_record_path, self.config.flight_record_s,
                sm.fault_code.value, sm.fault_detail, sm.fault_tick)
        except OSError as exc:  # the run is already stopped: report, do not raise
            self.flight_record = {"error": f"{type(exc).__name__}: {exc}"}

    def close(self, unlink: bool = False):
        """Release the rig and this process's mappings; `unlink` removes the segments too."""
        if self._recorder is not None:
            self._recorder.close()
        if self._parts.close is not None:
            self._parts.close()
        for part in (self.ring, self.trigger, self.commands, self.estop):
            if unlink:
                part.unlink()
            part.close()
        if unlink:
            self.table.unlink()
        self.table.close()


class EStopRequested(Exception):
    """The e-stop flag was found raised outside the ticks (configuring, armed)."""


def _part_fault(part, status) -> tuple[FaultCode, str]:
    """(code, detail) of a controller or pose holder whose step returned `status` (not OK):
    its own `fault` and `fault_detail`, else FaultCode.CONTROLLER and the status's name."""
    code = FaultCode.CONTROLLER if part.fault is None else FaultCode(part.fault)
    return code, part.fault_detail or Status(status).name.lower()

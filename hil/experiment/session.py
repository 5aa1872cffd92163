"""The run session: one run of a setup, owned from start to record. `hil run`, the tests, the
service and the sweeps hold it; none of them starts a loop or a recorder on its own.

    with RunSession(setup, RunDirectory("runs/x"), paced=True) as session:
        session.start()                      # loop + recorder up, armed, started
        session.send("params", values={"ctrl.K_xx": 1500.0}, at_tick=500)
        session.send("hold"); session.send("resume")
        session.send("stop", by="user")
        session.wait(30)
        record = session.finish()            # the JSON line of `hil run --json`

The session starts the loop process (`hil.experiment.child.LoopProcess`, factory
`setup.lockstep` or `setup.free`), the recorder (`hil.loop.recorder.RecorderProcess`, started
while the loop configures, attached before tick 0) and, for `sim_args`, a `hil sim` child that
lives as long as the run (stopped only after the loop ended). Before anything is configured the
session claims what the run drives (hil.experiment.claim: the connection's serial devices, CAN
bus and stand-in process; nothing for lockstep) and holds the claim until the loop has ended:
a second run on the same rig is refused with hil.errors.Busy. `start` also removes the
segments of earlier runs whose owners are all dead (hil.loop.shm.remove_stale). Once armed,
the loop is told the recorder's pid: a dead recorder faults the run with `recorder_lost`.
One reply reader (a thread) takes every reply and event of the loop;
the parameter groups it sees (the replies to `params` and the loop's `params_applied` /
`params_refused` events) are the run's parameter-change log, `param_log`. `finish()` judges the
run from its trace file (hil.experiment.summary) and writes `summary.json`.

The run's safety profile (hil.safety.profiles: `rig`, `lockstep`, `vm`) sets every limit that
is bound to time: the loop's (LoopConfig), the CiA-402 drives' heartbeat and SYNC timeouts (the
`setup.free` factory), the `hil sim` child's bridge watchdog. It is the caller's `profile`,
else the setup's, else the default for the rig kind (`choose_profile`: a real connection runs
under `rig` unless the caller allows a looser one in words); the run record says which
(`profile`).

Injected faults (`faults`: `KIND@AT[+DUR][:TARGET][=V]` texts, firmware_sim.faults) count
from the run's tick 0: in lockstep the loop's stand-in gets them (exact to the tick; the
trace's `sim.faults` shows them), with `sim_args` the `hil sim` child (`--fault-clock run`:
the loop marks tick 0 on its control socket, the stand-in reports each fault's beginning in
its events file, `sim-events.jsonl` of the run directory). The run record's `faults` lists
each with the tick it began (hil.experiment.summary.injected_faults); a run against a
connection lists those of a `hil sim` that counts on the run's clock and writes events.

`run_setup(setup)` is the batch path: the same loop in this process on a new lockstep stand-in,
unpaced, no child processes, the trace read back from the ring, under the `lockstep` profile.
"""

import json
import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from drivers.connect import check_period, rig_from_connection
from drivers.errors import RigDescriptionError
from drivers.rig import RigDescription
from hil.errors import IllegalStateMove, SetupInvalid
from hil.experiment.child import LoopProcess
from hil.experiment.claim import Claim, claim_connection
from hil.experiment.controller import setup_parts
from hil.experiment.dual_arm import start_rig
from hil.experiment.rundir import RunDirectory
from hil.experiment.setup import Setup
from hil.experiment.summary import fault_of, injected_faults, run_line, standin_counts, summarize
from hil.loop import shm
from hil.loop.commands import CommandClient
from hil.loop.core import Loop, LoopConfig
from hil.loop.estop import raise_estop
from hil.loop.recorder import RecorderProcess, Trace, load_trace
from hil.loop.ring import FIXED_COLUMNS, RingReader
from hil.outcome import FaultCode, RunState
from hil.safety.profiles import LOCKSTEP, choose_profile
from hil.standin import SimProcess, fault_reports, parse_faults

MAX_LOCKSTEP_RING = 1 << 17  # records: an unpaced lockstep run up to 131 s at 1 ms fits whole
REPLY_POLL_S = 0.002  # how often the reply reader looks (the loop answers between ticks)

_logger = logging.getLogger("hil.session")


@dataclass
class RunResult:
    """Traces ([tick, arm, ...] arrays plus t and phase), summary dict, `[expect]` results,
    the loop's result (state, ticks, parameter log, transitions) and the safety profile's
    name."""

    setup: Setup
    traces: dict
    summary: dict
    expectations: list
    loop: dict = field(default_factory=dict)
    profile: str = LOCKSTEP.name

    @property
    def passed(self) -> bool:
        return all(e["passed"] for e in self.expectations)


def run_meta(setup: Setup, mode: str, duration_s: float | None, profile: str,
             faults=()) -> dict:
    """The trace's `meta`: the setup, the mode, the duration asked for (s), the safety
    profile's name, and the injected faults (on the run's clock) when there are any."""
    meta = {"setup_name": setup.name, "setup": setup.to_dict(), "mode": mode,
            "duration_s": duration_s if duration_s is not None else setup.total_duration_s,
            "profile": profile}
    if faults:
        meta.update(faults=list(faults), fault_clock="run")
    return meta


def checked_faults(faults) -> tuple[str, ...]:
    """The fault texts, each parsed once to refuse a bad one (SetupInvalid, field `--fault`,
    with the reason) before anything starts."""
    texts = tuple(str(f) for f in faults)
    try:
        parse_faults(texts)
    except ValueError as exc:
        raise SetupInvalid([("--fault", str(exc))]) from None
    return texts


def run_setup(setup: Setup, *, duration_s: float | None = None,
              rig: RigDescription | None = None, faults=()) -> RunResult:
    """Run `setup` on a new in-process stand-in, unpaced, under the `lockstep` profile, and
    judge it (no child processes, no files); `faults` injected from tick 0 (the loop
    result's `faults` lists them with the tick each began)."""
    faults = checked_faults(faults)
    parts = setup_parts(setup, duration_s, rig, faults)
    config = LoopConfig(**LOCKSTEP.loop_limits(), period_s=setup.period_s, paced=False,
                        ring_capacity=parts.controller.n_ticks + 2, capture_rows=2)
    loop = Loop(parts, config, meta=run_meta(setup, "lockstep", duration_s, LOCKSTEP.name,
                                             faults))
    try:
        result = loop.run()
        with RingReader(loop.names["ring"]) as reader:
            trace = Trace(reader.columns, reader.read().records, reader.symbols, reader.meta)
    finally:
        loop.close(unlink=True)
    loop_result = result.to_dict()
    if faults:
        loop_result["faults"] = injected_faults(trace, faults, period_s=setup.period_s)
    fault = fault_of(result.fault, result.fault_detail, trace)
    summary, traces, expectations = summarize(setup, trace, fault)
    return RunResult(setup, traces, summary, expectations, loop_result)


def sim_args_for(setup: Setup) -> tuple:
    """`hil sim` arguments giving the stand-in process the setup's seed, noise, friction and
    anti-aliasing resistor."""
    args = ["--seed", str(setup.seed), "--period", "0.001",
            "--antialias-r-ohm", f"{setup.plant.antialias_r_ohm:.9g}"]
    if not setup.noise:
        args.append("--no-noise")
    if not setup.plant.friction:
        args.append("--no-friction")
    return tuple(args)


def _empty_trace() -> Trace:
    return Trace(list(FIXED_COLUMNS), np.zeros((0, len(FIXED_COLUMNS))), [], {})


def _wait_recorder(rec: RecorderProcess, timeout_s: float):
    """Until the recorder has attached to the ring and written the trace file's header."""
    end = time.monotonic() + timeout_s
    while True:
        try:
            with open(rec.path, "rb") as f:
                if b"\n" in f.read(1 << 20):
                    return
        except FileNotFoundError:
            pass
        if not rec.process.is_alive():
            raise RuntimeError(f"the recorder exited (code {rec.process.exitcode}) before "
                               "writing the trace header")
        if time.monotonic() > end:
            raise TimeoutError(f"the recorder wrote no trace header within {timeout_s} s")
        time.sleep(0.01)


class RunSession:
    """One run of `setup` into the run directory `out`.

    connection None and sim_args None: lockstep (the stand-in inside the loop process;
    `paced` paces it to real time). `connection`: free, paced, against those links (`hil
    sim`'s JSON line or a rig's). `sim_args`: a `hil sim` child with these arguments is started
    for the run (powered up at the setup's `[start]`) and the run is free against it.
    `duration_s` (s) replaces the setup's duration; `log` takes the session's progress lines.
    `profile`: the safety profile's name, which overrides the setup's `profile` (module
    docstring); `allow_loose_profile` lets one looser than `rig` run on a connection.
    `faults`: faults to inject, counted from the run's tick 0 (module docstring).
    SetupInvalid (field `--profile` or `profile`) for a profile refused, (field `period_s`)
    for a period shorter than the connection's rig sustains (its `min_period_s`), (field
    `--fault`) for a bad fault or faults asked of a connection (the run cannot inject them).
    `homing` and `accel_bias` (a connection's run): the counters read against a kept homing
    and the kept biases (hil.experiment.controller.free_parts), so the run starts from where
    the arm is.
    """

    def __init__(self, setup: Setup, out, *, duration_s: float | None = None,
                 connection: dict | None = None, paced: bool = False,
                 sim_args: tuple | None = None, log: Callable[[str], None] | None = None,
                 profile: str | None = None, allow_loose_profile: bool = False,
                 faults=(), homing: dict | None = None, accel_bias: dict | None = None):
        self.faults = checked_faults(faults)
        if self.faults and connection is not None:
            raise SetupInvalid([("--fault", "a run against a connection cannot inject faults: "
                                            "give them to its `hil sim --fault` (counted from "
                                            "this run's tick 0), or use --rig sim or lockstep")])
        kind = ("connection" if connection is not None else "sim" if sim_args is not None
                else "lockstep")
        self.profile, self.profile_why = choose_profile(kind, profile, setup.profile,
                                                        allow_loose_profile)
        if connection is not None:  # the setup meets its rig: a period the rig cannot hold
            try:
                check_period(rig_from_connection(connection), setup.period_s)
            except RigDescriptionError as exc:
                raise SetupInvalid([(exc.field, exc.reason)]) from None
        self.setup = setup
        self.out = out if isinstance(out, RunDirectory) else RunDirectory(out)
        self.duration_s = duration_s
        self.connection = connection
        self.sim_args = None if sim_args is None else tuple(sim_args)
        self.kept = {"homing": homing, "accel_bias": accel_bias} if connection else {}
        self.mode = "free" if connection is not None or sim_args is not None else "lockstep"
        self.paced = paced or self.mode == "free"
        self._log = log or _logger.info
        seconds = duration_s if duration_s is not None else setup.total_duration_s
        self.planned_ticks = max(1, round(seconds / setup.period_s))
        # How long finish() waits for the end before it stops the loop (s): unpaced lockstep
        # runs hundreds of times faster than real time.
        self.bound_s = 2 * seconds + 120 if self.paced else 2e-3 * self.planned_ticks + 120
        self.loop: LoopProcess | None = None
        self.recorder: RecorderProcess | None = None
        self.sim: SimProcess | None = None
        self.claim: Claim | None = None  # what the run drives, held until the loop has ended
        self.replies: list[dict] = []  # every reply and event of the loop, in order
        self.loop_result: dict | None = None  # loop.json, once the loop has ended
        self.record: dict | None = None  # finish()'s run record
        self.run_result: RunResult | None = None  # the same run as arrays (finish())
        self._groups: dict[int, dict] = {}  # command id -> its entry of the param log
        self._answers: dict[int, dict] = {}  # command id -> the loop's reply
        self._cond = threading.Condition()
        self._halt = threading.Event()
        self._reader: threading.Thread | None = None
        self._started = self._closed = self._released = False
        self._t0 = self._ended_at = None
        self._wall_s = 0.0
        self._exitcode: int | None = None
        self._recorder_end: dict | None = None
        self._end_state: str | None = None
        self._stop_request: str | None = None  # request_stop's `by`, sent by wait()

    # -- while it runs ------------------------------------------------------------------------
    @property
    def state(self) -> RunState:
        """The run's state: the loop's `loop.state` while it runs, the loop result's after."""
        if self._end_state is not None:
            return RunState[self._end_state.upper()]
        symbols = None if self.loop is None else self.loop.symbols
        return RunState.IDLE if symbols is None else RunState(int(symbols.get("loop.state")))

    @property
    def tick(self) -> int | None:
        """The loop's tick (`loop.tick`) while its symbols are attached."""
        symbols = None if self.loop is None or self._released else self.loop.symbols
        return None if symbols is None else int(symbols.get("loop.tick"))

    @property
    def client(self) -> CommandClient:
        """The loop's command client. Its replies belong to the session's reader: send through
        `send`, read `replies` and `param_log`."""
        if self.loop is None or self._released:
            raise IllegalStateMove(self.state.label, "command", ())
        return self.loop.client()

    @property
    def ring_name(self) -> str | None:
        """The trace ring's shared-memory name, for live readers (hil.loop.ring.RingReader),
        while the session holds the run's segments."""
        return None if self.loop is None or self._released else self.loop.names["ring"]

    @property
    def param_log(self) -> list[dict]:
        """Every parameter group of the run in the order sent: `id`, `values`, `at_tick`,
        `ramp_ticks`, `accepted` and `reason` (the loop's reply), `applied_tick` and `changes`
        ({tick, group, name, old, new, ramp_ticks} each) once applied, `refused` (the reason)
        when its tick refused it."""
        with self._cond:
            return [{**g, "values": dict(g["values"]), "changes": list(g["changes"])}
                    for g in self._groups.values()]

    @property
    def param_changes(self) -> list[dict]:
        """Every applied change, in the order applied (the loop result's `param_log`)."""
        with self._cond:
            changes = [c for g in self._groups.values() for c in g["changes"]]
        return sorted(changes, key=lambda c: c["tick"])

    def send(self, op: str, *, timeout: float = 5.0, **fields) -> dict:
        """Send one command (hil.loop.core `_command`: params, hold, resume, start, stop with
        `by`, trigger_arm, trigger_force, trigger_disarm) and return the loop's reply
        (`ok`, `reason`, `tick`, `state`); IllegalStateMove once the run has ended (also
        when it ended before it answered), TimeoutError without a reply within `timeout` s."""
        state = self.state
        if self._reader is None or self._halt.is_set() or state.ended:
            raise IllegalStateMove(state.label, op, ())
        with self._cond:
            cmd_id = self.loop.client().send(op, **fields)
            if op == "params":
                self._groups[cmd_id] = {
                    "id": cmd_id, "values": dict(fields.get("values") or {}),
                    "at_tick": fields.get("at_tick"), "ramp_ticks": fields.get("ramp_ticks", 0),
                    "accepted": None, "reason": "", "applied_tick": None, "changes": [],
                    "refused": None}
            if not self._cond.wait_for(lambda: cmd_id in self._answers, timeout):
                state = self.state
                if state.ended:  # it ended before it took the command: nothing to answer
                    raise IllegalStateMove(state.label, op, ())
                raise TimeoutError(f"no reply to {op} within {timeout} s (state "
                                   f"{state.label})")
            return self._answers[cmd_id]

    def stop(self, by: str = "user", timeout: float = 5.0) -> dict | None:
        """Ask the loop to stop (`stopped_by` = `by`); its reply, None when it could not be
        asked (not started, ended, or no reply)."""
        try:
            return self.send("stop", timeout=timeout, by=by)
        except (IllegalStateMove, TimeoutError) as exc:
            self._log(f"stop ({by}) not taken: {exc}")
            return None

    def estop(self) -> bool:
        """Raise the loop's e-stop flag (hil.loop.estop, not a command): the run faults
        `estop_request` from the loop's next tick, zero torque, drives disabled, also while
        configuring or armed. Always accepted; False only when there is no loop to stop (not
        started yet, or its segments are gone)."""
        if self.loop is None:
            return False
        try:
            raise_estop(self.loop.names["estop"])
        except FileNotFoundError:
            return False
        return True

    def request_stop(self, by: str):
        """Ask for a stop from a signal handler: it only records `by`; the waiting thread
        (`wait`, `finish`) sends the stop, so a handler never takes the session's lock."""
        self._stop_request = by

    def wait(self, timeout: float | None = None) -> bool:
        """Until the loop process has ended (at most `timeout` s); True when it has. A stop
        asked for with `request_stop` meanwhile is sent from here."""
        if self.loop is None or self.loop.process is None:
            return True
        end = None if timeout is None else time.monotonic() + timeout
        proc = self.loop.process
        while proc.is_alive():
            if self._stop_request is not None and self._reader is not None:
                by, self._stop_request = self._stop_request, None
                self.stop(by=by)  # before the log line: a hung-up terminal fails writes
                self._log(f"stopping the loop ({by})")
            left = None if end is None else end - time.monotonic()
            if left is not None and left <= 0:
                break
            proc.join(0.05 if left is None else min(0.05, left))
        return not proc.is_alive()

    # -- start ------------------------------------------------------------------------------
    def start(self) -> bool:
        """Prepare the run directory; start the `hil sim` child (with `sim_args`), the loop
        and, while the loop configures, the recorder; once armed with the recorder attached,
        send start. True when the loop took the start; False when the run ended or was
        refused before (finish() says how). hil.errors.Busy, before anything starts, when
        another run holds the connection (hil.experiment.claim)."""
        if self.loop is not None:
            raise IllegalStateMove(self.state.label, "start", ())
        setup, out = self.setup, self.out
        # One controller per rig: claimed before anything is configured (Busy names the
        # holder), held by this process until the loop has ended (_teardown); a `hil sim`
        # child is claimed once it is up (its pid and ptys are its connection's).
        if self.sim_args is None:
            self.claim = claim_connection(self.connection)
        self._log(f"safety profile {self.profile.name} ({self.profile_why})")
        for prefix, names in shm.remove_stale().items():  # what killed runs left behind
            self._log(f"removed the stale shared memory of {prefix} (every owner dead): "
                      f"{', '.join(names)}")
        out.create()
        out.setup.write_text(json.dumps(setup.to_dict(), indent=1))
        if self.sim_args is not None:
            connection = self._start_sim()
            self.claim = claim_connection(connection)
        else:
            connection = self.connection
        kwargs = {"setup": setup.to_dict(), "duration_s": self.duration_s}
        if self.faults and connection is None:
            kwargs["faults"] = list(self.faults)
        if connection is not None:
            out.connection.write_text(json.dumps(connection, indent=1))
            factory, ring = "setup.free", LoopConfig.ring_capacity
            kwargs.update(connection=connection, profile=self.profile.name, **self.kept)
        else:
            factory = "setup.lockstep"
            ring = LoopConfig.ring_capacity if self.paced else max(
                LoopConfig.ring_capacity, min(self.planned_ticks + 64, MAX_LOCKSTEP_RING))
        config = LoopConfig(**self.profile.loop_limits(), period_s=setup.period_s,
                            paced=self.paced, ring_capacity=ring, wait_for_start_s=120.0,
                            flight_record_path=str(out.flight_record))
        self.loop = loop = LoopProcess(
            factory, kwargs, config, result_path=str(out.loop_result),
            meta=dict(run_meta(setup, self.mode, self.duration_s, self.profile.name,
                               self.faults), paced=self.paced))
        loop.start()
        try:
            # The recorder starts while the loop configures (its start-up would otherwise
            # take the CPU from the first ticks) and has attached before tick 0.
            state = loop.wait_state((RunState.CONFIGURING, RunState.ARMED), timeout=180)
            self._reader = threading.Thread(target=self._read_replies, name="hil-replies",
                                            args=(loop.client(),), daemon=True)
            self._reader.start()
            self.recorder = RecorderProcess(loop.names["ring"], str(out.trace))
            self._log(f"{setup.name!r}: {self.mode}{', paced' if self.paced else ''}, loop pid "
                      f"{loop.pid}, segments {loop.prefix}_*, recorder pid "
                      f"{self.recorder.process.pid}, trace {out.trace}")
            state = loop.wait_state((RunState.ARMED,), timeout=180)
            _wait_recorder(self.recorder, 60)
            if state == RunState.ARMED:  # the recorder's death faults the run (recorder_lost)
                self.send("watch_recorder", pid=self.recorder.process.pid, timeout=30)
        except (RuntimeError, TimeoutError, IllegalStateMove) as exc:
            self._log(str(exc))
            return False
        if state != RunState.ARMED:
            return False
        if self._stop_request is not None:  # a signal while it started: it never runs
            by, self._stop_request = self._stop_request, None
            self.stop(by=by)
            return False
        self._t0 = time.monotonic()
        reply = self.send("start", timeout=30)
        if not reply["ok"]:
            self._log(f"start refused: {reply['reason']}")
            return False
        self._started = True
        return True

    def _start_sim(self) -> dict:
        args = self.sim_args
        watchdog = self.profile.bridge_watchdog_s
        if watchdog is not None and "--watchdog" not in args:  # the profile's bridge watchdog
            args = (*args, "--watchdog", f"{watchdog:g}")
        if self.faults:  # on the run's clock; their beginnings come back in the events
            args = (*args, *(a for f in self.faults for a in ("--fault", f)),
                    "--fault-clock", "run")
        if "--events" not in args:  # its watchdog's trips and the faults' beginnings
            args = (*args, "--events", str(self.out.sim_events))
        if self.setup.start is not None:  # the stand-in powers up at the setup's start
            self.out.sim_rig.write_text(json.dumps(
                start_rig(RigDescription(), self.setup).to_dict()))
            args = (*args, "--rig", str(self.out.sim_rig))
        p = self.setup.plant
        if p.payload is not None or any(p.extra_mass_kg):
            self._log("hil sim models neither a payload nor extra masses: this free run's "
                      "plant has neither (lockstep runs have them)")
        self.sim = SimProcess(args)
        self._log(f"started hil sim {' '.join(args)} (pid {self.sim.proc.pid})")
        return self.sim.connection

    # -- the reply reader ---------------------------------------------------------------------
    def _read_replies(self, client: CommandClient):
        while True:
            halted = self._halt.wait(REPLY_POLL_S)
            got = client.replies()  # after the halt: one last look
            if got:
                with self._cond:
                    for msg in got:
                        self._take(msg)
                    self._cond.notify_all()
            if halted:
                return

    def _take(self, msg: dict):
        self.replies.append(msg)
        event = msg.get("event")
        if event == "ended":
            self._ended_at = time.monotonic()
        elif event in ("params_applied", "params_refused"):
            group = self._group(msg.get("id"))
            if event == "params_applied":
                group["applied_tick"], group["changes"] = msg["tick"], list(msg["changes"])
            else:
                group["refused"] = msg.get("reason", "")
        elif "ok" in msg:
            if msg.get("op") == "params":
                group = self._group(msg.get("id"))
                group["accepted"], group["reason"] = bool(msg["ok"]), msg.get("reason", "")
                if msg["ok"]:
                    group["at_tick"] = msg.get("at_tick")
            self._answers[msg.get("id")] = msg

    def _group(self, cmd_id) -> dict:
        """The log entry of group `cmd_id` (one sent by another client gets one here)."""
        return self._groups.setdefault(cmd_id, {
            "id": cmd_id, "values": {}, "at_tick": None, "ramp_ticks": 0, "accepted": None,
            "reason": "", "applied_tick": None, "changes": [], "refused": None})

    # -- the end ----------------------------------------------------------------------------
    def finish(self, timeout_s: float | None = None, recorder_timeout_s: float = 120.0
               ) -> dict:
        """Wait for the end (at most `timeout_s`, default `bound_s`; past it stop the loop,
        then kill it), let the recorder drain, release every process and segment; judge the
        run from its trace, write summary.json and return the run record."""
        if self.record is not None:
            return self.record
        if self.loop is None:
            raise IllegalStateMove(self.state.label, "finish", ("start",))
        self._teardown(timeout_s, recorder_timeout_s)
        setup, out, period = self.setup, self.out, self.setup.period_s
        result = self.loop_result
        if result is not None:
            state, stopped_by = result["state"], result.get("stopped_by")
            # a refused spec (hil.experiment.child) has a reason and no fault code
            code, detail = result.get("fault"), result.get("fault_detail") or result.get(
                "reason", "")
        else:
            exitcode, state, stopped_by = self._exitcode, RunState.FAULTED.label, None
            code = FaultCode.LOOP_DIED.value
            detail = ("loop process killed by signal " + str(-exitcode)
                      if exitcode is not None and exitcode < 0
                      else f"loop process exited with code {exitcode} without a result")
        trace = load_trace(str(out.trace)) if out.trace.exists() else _empty_trace()
        fault = fault_of(code, detail, trace)
        summary, traces, expectations = summarize(setup, trace, fault)
        wall = self._wall_s
        rec = self._recorder_end
        faults = self._injected(trace)  # the record has `faults` only when some were asked
        line = run_line(setup, summary, traces, expectations, trace, state, stopped_by,
                        mode=self.mode, profile=self.profile.name,
                        paced=self.paced, wall_s=wall,
                        realtime_factor=summary["ticks"] * period / wall if wall > 0 else None,
                        late_ticks_loop=None if result is None else result.get("late_ticks"),
                        recorder=rec and {k: rec[k] for k in ("records", "lost", "end")},
                        param_changes=(self.param_changes if result is None
                                       else result.get("param_log", [])),
                        trace_file=str(out.trace) if out.trace.exists() else None,
                        flight_record=(str(out.flight_record) if out.flight_record.exists()
                                       else None),
                        standin=standin_counts(out.sim_events) if self.sim is not None else None,
                        out_dir=str(out.path), **({"faults": faults} if faults else {}))
        line["param_log"] = self.param_log
        out.summary.write_text(json.dumps(line, indent=1))
        self.run_result = RunResult(setup, traces, summary, expectations, result or {},
                                    self.profile.name)
        self.record = line
        return line

    def _injected(self, trace) -> list[dict]:
        """The run's injected faults with the tick each began (module docstring)."""
        period = self.setup.period_s
        if self.mode == "lockstep":
            return injected_faults(trace, self.faults, period_s=period)
        connection = (self.sim.connection if self.sim is not None else self.connection) or {}
        planned = connection.get("faults") or []
        clock = (connection.get("control") or {}).get("fault_clock")
        events = connection.get("events")
        if not planned or clock != "run":
            return []
        _, reports = fault_reports(events) if events and os.path.exists(events) else (None, [])
        return injected_faults(trace, planned, reports, period_s=period)

    def close(self):
        """Stop a run that still goes (`stopped_by` session), release everything; no record."""
        if not self._closed:
            if self.loop is not None and self.loop.process is not None \
                    and self.loop.process.is_alive() and not self.state.ended:
                self.stop(by="session")
            self._teardown(10.0, 30.0)

    def _teardown(self, timeout_s: float | None, recorder_timeout_s: float):
        if self._closed:
            return
        self._closed = True
        loop, rec = self.loop, self.recorder
        try:
            if loop is not None and loop.process is not None:
                bound = timeout_s if timeout_s is not None else (
                    self.bound_s if self._started else 30.0)
                if not self.wait(bound):
                    self._log(f"the loop is still running after {bound:.0f} s: stopping it")
                    self.stop(by="timeout")
                    loop.process.join(10)
                loop.kill()
                self._exitcode = loop.process.exitcode
                if self._t0 is not None:
                    self._wall_s = (self._ended_at or time.monotonic()) - self._t0
            if rec is not None:
                try:
                    self._recorder_end = rec.wait(recorder_timeout_s)
                except TimeoutError as exc:
                    self._log(str(exc))
        finally:
            if rec is not None:
                rec.kill()
            self._halt.set()
            if self._reader is not None:
                self._reader.join(5)
            if self.out.loop_result.exists():
                self.loop_result = json.loads(self.out.loop_result.read_text())
            self._end_state = (self.loop_result["state"] if self.loop_result is not None
                               else "faulted" if loop is not None else None)
            self._released = True
            if loop is not None:
                loop.cleanup()
            if self.sim is not None:
                self.sim.stop()
            if self.claim is not None:
                self.claim.release()

    def __enter__(self) -> "RunSession":
        return self

    def __exit__(self, *exc):
        self.close()

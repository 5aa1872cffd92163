"""The run manager: at most one active run session on the service's rig, its commands, and its
record in the store once it has ended (docs/service.md "Runs").

A start is answered at once: the session starts in a worker thread (the loop process spawns,
configures and arms in seconds), which then waits for the end, calls `finish()` and writes the
run record, the metrics and the parameter-change log into the store. The rig is one of:
`lockstep` (each run's stand-in inside its loop process, paced by default), `sim` (one `hil
sim` process the service owns for its lifetime, every run free against its connection) or a
real rig's connection; each has its default safety profile (hil.safety.profiles.DEFAULTS), and
a run may ask for one no looser unless `hil serve --profile` allowed that one.
"""

import contextlib
import logging
import threading
from dataclasses import dataclass
from pathlib import Path

from hil.errors import Busy, FieldError, IllegalStateMove, SetupInvalid
from hil.experiment.claim import claim_connection
from hil.experiment.rundir import RunDirectory
from hil.experiment.session import RunSession
from hil.experiment.setup import setup_from_dict
from hil.experiment.software import software_version
from hil.loop.states import TRANSITIONS
from hil.outcome import RunState
from hil.safety.profiles import DEFAULTS, PROFILE_NAMES, PROFILES
from hil.service.estop import EStopLatch, stop_session
from hil.service.rig import RigOperations
from hil.service.store import METRIC_KEYS, Store, utc_now
from hil.standin import SimProcess

_logger = logging.getLogger("hil.service")
ROOT = Path(__file__).resolve().parent.parent.parent
# The moves a caller can ask for: command -> the state it leads to.
MOVES = {"hold": RunState.HELD, "resume": RunState.RUNNING, "stop": RunState.STOPPING}
MAX_DURATION_S = 24 * 3600.0  # the longest run a request may start, by default
LIVE_SYMBOLS = {"late_ticks": "loop.late_ticks", "overruns": "loop.overruns",
                "compute_us": "loop.compute_us", "lateness_us": "loop.lateness_us"}


def _version_columns() -> dict:
    """The run's software (hil.experiment.software) as the store's columns."""
    v = software_version()
    return {"package_version": v["package"], "git_commit": v["commit"], "git_dirty": v["dirty"]}


class Rig:
    """The service's one rig: kind `lockstep`, `sim` or `connection` (a real rig's links)."""

    def __init__(self, kind: str, connection: dict | None = None, name: str | None = None,
                 sim_args: tuple = ("--period", "0.001")):
        if kind not in DEFAULTS:
            raise ValueError(f"rig kind must be one of {', '.join(DEFAULTS)}, got {kind!r}")
        self.kind, self.connection, self.sim_args = kind, connection, tuple(sim_args)
        self.name = name or kind
        self.sim: SimProcess | None = None

    @property
    def default_profile(self) -> str:
        return DEFAULTS[self.kind]

    def open(self):
        """Start the `hil sim` process of a `sim` rig (its bridge watchdog the vm
        profile's)."""
        if self.kind == "sim" and self.sim is None:
            watchdog = PROFILES[self.default_profile].bridge_watchdog_s
            self.sim = SimProcess((*self.sim_args, "--watchdog", f"{watchdog:g}"))
            self.connection = self.sim.connection
            _logger.info("started hil sim (pid %s) for the service's lifetime",
                         self.sim.proc.pid)

    def close(self):
        if self.sim is not None:
            self.sim.stop()
            self.sim = None


@dataclass
class RunRequest:
    """A start: the setup (name, version or the latest), seconds instead of the setup's
    duration, paced (lockstep only; free runs are paced), the safety profile's name."""

    setup: str
    version: int | None = None
    duration_s: float | None = None
    paced: bool = True
    profile: str | None = None


class ActiveRun:
    """The run that goes: its id, session and worker thread; `live()` reads its state from
    the loop's symbols until the worker begins to release them."""

    def __init__(self, run_id: int, session: RunSession):
        self.id, self.session = run_id, session
        self.lock = threading.Lock()
        self.finishing = False
        self.thread: threading.Thread | None = None

    @property
    def ended(self) -> bool:
        return self.thread is not None and not self.thread.is_alive()

    def live(self) -> dict:
        """state, tick, late ticks, overruns, compute and lateness of the last tick (us)."""
        with self.lock:
            if self.finishing:
                return {"state": self.session.state.label}
            s = self.session
            out = {"state": s.state.label, "tick": s.tick}
            symbols = None if s.loop is None else s.loop.symbols
            if symbols is not None:
                out.update({k: symbols.get(v) for k, v in LIVE_SYMBOLS.items()})
            return out


class RunManager:
    """The runs of the service's rig, in the store; at most one active."""

    def __init__(self, store: Store, rig: Rig, runs_dir, *, loosest_profile: str | None = None,
                 on_end=None, estop_dir=None, max_duration_s: float = MAX_DURATION_S):
        self.store, self.rig = store, rig
        self.max_duration_s = max_duration_s  # `hil serve --max-duration`
        self.runs_dir = Path(runs_dir)
        self.loosest = PROFILES[loosest_profile or rig.default_profile]
        self.on_end = on_end  # called (no arguments) after each run's record is stored
        self._lock = threading.Lock()
        self.active: ActiveRun | None = None
        self.estop_latch = EStopLatch(self.runs_dir.parent if estop_dir is None else estop_dir)
        self.rig_ops = RigOperations(rig, self.runs_dir.parent / "rig", self.estop_latch)

    # -- start ------------------------------------------------------------------------------
    def check_profile(self, name: str | None, field: str):
        if name is None:
            return
        if name not in PROFILES:
            raise SetupInvalid([FieldError(field, f"must be one of {', '.join(PROFILE_NAMES)}, "
                                                  f"got {name!r}")])
        looser = PROFILES[name].looser_than(self.loosest)
        if looser:
            raise SetupInvalid([FieldError(field, (
                f"{name!r} is looser than {self.loosest.name!r}, the loosest this service "
                f"allows on its {self.rig.kind} rig ({', '.join(looser)}); `hil serve "
                f"--profile {name}` allows it"))])

    def start(self, request: RunRequest, who: dict) -> dict:
        """Start a run of the setup version asked for: the run's row (state idle). Busy while
        another run goes or someone else holds the rig; SetupInvalid for a setup or a
        profile refused; NotFound for a setup that does not exist."""
        stored = self.store.setup(request.setup, request.version)
        setup = setup_from_dict(stored["setup"])
        self.check_profile(request.profile, "profile")
        self.check_profile(setup.profile, "setup.profile")
        seconds = request.duration_s or setup.total_duration_s
        if seconds > self.max_duration_s:
            raise SetupInvalid([FieldError("duration_s", (
                f"{seconds:g} s is longer than the {self.max_duration_s:g} s this service "
                f"runs (hil serve --max-duration)"))])
        with self._lock:
            latched = self.estop_latch.latched
            if latched is not None:
                raise Busy("the e-stop is latched: nothing moves until POST /api/estop/reset "
                           "(with a token)", holder={"estop": latched})
            current = self.active
            if current is not None and not current.ended:
                state = current.live()["state"]
                raise Busy(f"run {current.id} goes ({state}): one run at a time on the rig",
                           holder={**self.store.run(current.id, record=False),
                                   "run": current.id, "state": state})
            # The warm rig session gives the rig over (the run reads the counters against
            # the kept homing: IllegalStateMove `unhomed` without one), then someone else's
            # run on the same rig is refused now.
            kept = self.rig_ops.hand_over()
            try:
                if self.rig.kind != "lockstep":
                    claim_connection(self.rig.connection).release()
            except Busy:
                self.rig_ops.run_ended()
                raise
            profile = request.profile or setup.profile or self.rig.default_profile
            free = self.rig.kind != "lockstep"
            run_id = self.store.add_run(
                state=RunState.IDLE.label, setup_name=stored["name"],
                setup_version=stored["version"], duration_s=request.duration_s,
                paced=bool(request.paced or free), mode="free" if free else "lockstep",
                rig=self.rig.name, profile=profile, seed=setup.seed, run_dir="",
                started_by=who.get("name"), client=who.get("client"), **_version_columns())
            out = RunDirectory(self.runs_dir / f"{run_id:06d}-{stored['name']}")
            self.store.update_run(run_id, run_dir=str(out.path))
            try:
                session = RunSession(setup, out, duration_s=request.duration_s,
                                     connection=self.rig.connection, paced=request.paced,
                                     profile=profile, allow_loose_profile=True,
                                     log=lambda m, i=run_id: _logger.info("run %s: %s", i, m),
                                     **kept)
            except SetupInvalid as exc:
                self.store.delete_run(run_id)
                self.rig_ops.run_ended()
                raise exc from None
            self.rig_ops.run_holds = run_id
            active = ActiveRun(run_id, session)
            active.thread = threading.Thread(target=self._go, args=(active,),
                                             name=f"hil-run-{run_id}", daemon=True)
            self.active = active
            active.thread.start()
        return self.store.run(run_id, record=False)

    def _go(self, active: ActiveRun):
        session, run_id = active.session, active.id
        try:
            try:
                started = session.start()
            except Busy as exc:
                self._refused(run_id, FieldError("rig", f"refused: {exc}"))
                return
            if started:
                self.store.update_run(run_id, state=RunState.RUNNING.label,
                                      started_utc=utc_now())
            session.wait()
            with active.lock:
                active.finishing = True
            record = session.finish()
            if record["state"] == RunState.INVALID.label:
                errors = (session.loop_result or {}).get("errors") or [
                    {"field": "rig", "reason": record.get("fault_detail") or "refused"}]
                record = {**record, "errors": errors}
            self.store.update_run(
                run_id, state=record["state"], ended_utc=utc_now(), record=record,
                metrics={k: record[k] for k in METRIC_KEYS if k in record},
                fault=record.get("fault"), fault_detail=record.get("fault_detail"))
        except Exception as exc:  # the service stays up; the run is recorded as it ended
            _logger.exception("run %s", run_id)
            with contextlib.suppress(Exception):
                self.store.update_run(run_id, state=RunState.FAULTED.label, ended_utc=utc_now(),
                                      fault_detail=f"the service's run thread failed: "
                                                   f"{type(exc).__name__}: {exc}")
        finally:
            with active.lock:
                active.finishing = True
            session.close()
            self.rig_ops.run_ended()
            if self.on_end is not None:
                with contextlib.suppress(Exception):
                    self.on_end()

    def _refused(self, run_id: int, error: FieldError):
        record = {"state": RunState.INVALID.label, "errors": [error.to_dict()],
                  "field": error.field, "reason": error.reason}
        self.store.update_run(run_id, state=RunState.INVALID.label, ended_utc=utc_now(),
                              record=record, fault_detail=error.reason)

    # -- the e-stop (hil.service.estop) ----------------------------------------------------
    def estop(self, who: dict) -> dict:
        """Latch the e-stop and raise the active run's loop flag; always accepted."""
        with self._lock:
            latch = self.estop_latch.latch(who)
            active = self.active
        reached = None
        if self.rig_ops.estop():
            _logger.warning("e-stop by %s (%s): the rig session's flag raised", who.get("name"),
                            who.get("client"))
        if active is not None and not active.ended:
            reached = stop_session(active.session, lambda: active.ended)
            _logger.warning("e-stop by %s (%s): run %s %s", who.get("name"), who.get("client"),
                            active.id, "flag raised" if reached else "flag raised once its "
                            "loop has one")
        return {"accepted": True, "latch": latch, "run": None if reached is None else active.id}

    def estop_reset(self, who: dict) -> dict:
        """Clear the latch (the route needs a token); what it was."""
        was = self.estop_latch.reset()
        _logger.warning("e-stop reset by %s (%s)", who.get("name"), who.get("client"))
        return {"latched": False, "was": was}

    # -- while it goes ----------------------------------------------------------------------
    def _live(self, run_id: int) -> ActiveRun | None:
        active = self.active
        return active if active is not None and active.id == run_id and not active.ended \
            else None

    def get(self, run_id: int) -> dict:
        """The run's row; while it goes with its live state and tick, after the end with its
        run record (`record`, `hil run --json`'s line, parameter-change log included)."""
        row = self.store.run(run_id)
        active = self._live(run_id)
        if active is not None and not RunState[row["state"].upper()].ended:
            live = active.live()
            if RunState[live["state"].upper()].ended:  # the record follows in a moment
                live["state"] = RunState.STOPPING.label
            row.update(live, param_log=active.session.param_log)
        return row

    def _refuse_move(self, run_id: int, op: str, state: str):
        current = RunState[state.upper()]
        allowed = sorted((o for o, target in MOVES.items()
                          if target in TRANSITIONS[current] and not current.ended),
                         key=list(MOVES).index)
        raise IllegalStateMove(state, op, allowed)

    def move(self, run_id: int, op: str, who: dict) -> dict:
        """hold, resume or stop: the loop's reply; IllegalStateMove (with the state and the
        moves allowed from it) when the run is not in a state that allows it."""
        active = self._live(run_id)
        if active is None:
            self._refuse_move(run_id, op, self.store.run(run_id, record=False)["state"])
        state = active.live()["state"]
        if MOVES[op] not in TRANSITIONS[RunState[state.upper()]]:
            self._refuse_move(run_id, op, state)
        fields = {"by": who.get("name") or "service"} if op == "stop" else {}
        try:
            reply = active.session.send(op, **fields)
        except IllegalStateMove:
            self._refuse_move(run_id, op, active.live()["state"])
        if not reply.get("ok"):
            self._refuse_move(run_id, op, reply.get("state") or active.live()["state"])
        self._changed(run_id, who)
        return reply

    def params(self, run_id: int, values: dict, at_tick: int | None, ramp_ticks: int,
               who: dict) -> dict:
        """Send one parameter group: the loop's reply (`ok`, `at_tick`); SetupInvalid with
        the loop's reason (field `values`) when the loop refuses it."""
        active = self._live(run_id)
        state = (active.live() if active else self.store.run(run_id, record=False))["state"]
        if active is None or RunState[state.upper()] not in (
                RunState.ARMED, RunState.RUNNING, RunState.HELD):
            raise IllegalStateMove(state, "params", ("armed", "running", "held"))
        try:
            reply = active.session.send("params", values=values, at_tick=at_tick,
                                        ramp_ticks=ramp_ticks)
        except IllegalStateMove as exc:
            raise IllegalStateMove(exc.current, "params", ()) from None
        if not reply.get("ok"):
            raise SetupInvalid([FieldError("values", reply.get("reason") or "refused")])
        self._changed(run_id, who)
        return reply

    def _changed(self, run_id: int, who: dict):
        self.store.update_run(run_id, changed_by=who.get("name"), changed_client=who.get("client"))

    # -- the history ------------------------------------------------------------------------
    def notes(self, run_id: int, text: str, who: dict) -> dict:
        self.store.update_run(run_id, notes=text, changed_by=who.get("name"),
                              changed_client=who.get("client"))
        return self.store.run(run_id, record=False)

    def pin(self, run_id: int, pinned: bool, who: dict) -> dict:
        self.store.update_run(run_id, pinned=int(pinned), changed_by=who.get("name"),
                              changed_client=who.get("client"))
        return self.store.run(run_id, record=False)

    def delete(self, run_id: int):
        """Remove an ended run: its row and its run directory (the run's own files)."""
        if self._live(run_id) is not None:
            state = self._live(run_id).live()["state"]
            raise IllegalStateMove(state, "delete", ("stop",))
        row = self.store.run(run_id, record=False)
        self.store.delete_run(run_id)
        out = RunDirectory(row["run_dir"]) if row["run_dir"] else None
        if out is not None and out.path.is_dir():
            with contextlib.suppress(Exception):
                out.remove_own_files()
            with contextlib.suppress(OSError):
                out.path.rmdir()

    def close(self, timeout_s: float = 60.0):
        """Stop the rig session and the active run (stopped by `service`) and wait for its
        record."""
        self.rig_ops.close()
        active = self.active
        if active is not None and not active.ended:
            # taken by the run's thread: sent once the loop can take it (one still
            # configuring is stopped as soon as it is armed, before it runs)
            active.session.request_stop("service")
            active.thread.join(timeout_s)


def prune(store: Store, budget_bytes: int, active: int | None) -> list[int]:
    """Keep the run directories within `budget_bytes`: the oldest unpinned ended runs lose
    their trace files first (the run stays, marked trace_pruned), never the active run; the
    ids pruned."""
    used = sum(_size(Path(d)) for d in store.run_dirs() if d)
    pruned = []
    for row in store.prunable_runs(active):
        if used <= budget_bytes:
            break
        out = RunDirectory(row["run_dir"])
        for path in (out.trace, out.end_record, out.flight_record):
            if path.is_file():
                used -= path.stat().st_size
                path.unlink()
        store.update_run(row["id"], trace_pruned=1)
        pruned.append(row["id"])
        _logger.info("disk budget: pruned the trace of run %s", row["id"])
    return pruned


def _size(path: Path) -> int:
    if not path.is_dir():
        return 0
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())

"""`hil run SETUP [--rig lockstep|sim|CONNECTION] [--profile rig|lockstep|vm
[--allow-loose-profile]] [--duration S] [--out DIR] [--json] [--paced]`: one run of a setup
through the run session (hil.experiment.session.RunSession): the loop in its own process, a
recorder process writing the `.htr` trace into the run directory DIR (hil.experiment.rundir),
the summary from the trace file; lockstep by default, free against a `hil sim` process or a
rig with `--rig`; the timing-bound limits from a safety profile (hil.safety.profiles).
docs/loop.md "Headless runs".

This module is the command line only: arguments, the checks of the user's input before
anything starts, printing, signals, the exit code and where the children's stdout goes.
`run_setup` (the in-process batch path) lives in the session module.

Exit codes: 0 done and passed (or faulted with the fault `[expect] fault` names), 1 done with
failed expectations, 2 invalid input or refused, 3 stopped by a request that is not a signal,
4 faulted (also interrupted, a loop that died, an error of this program), 128 + n when signal
n stopped it (130 SIGINT, 143 SIGTERM, 129 SIGHUP, 131 SIGQUIT). With `--json`, exactly one
line on stdout whatever happens.
"""

import argparse
import contextlib
import json
import math
import os
import shutil
import signal
import sys
import time
from pathlib import Path

from drivers.connect import check_links, rig_from_connection
from drivers.errors import RigDescriptionError
from hil.errors import Busy, FieldError, SetupInvalid
from hil.experiment.arguments import FieldArgumentParser, UsageRefused
from hil.experiment.child import build_parts
from hil.experiment.rundir import MARKER, RunDirectory, is_run_directory
from hil.experiment.session import RunSession, checked_faults, sim_args_for
from hil.experiment.setup import Setup, load_setup
from hil.loop.core import Loop, LoopConfig
from hil.outcome import RunState
from hil.safety.profiles import PROFILE_NAMES

# The signals that stop a run safely (the exit code is then 128 + the signal's number).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)
VALUE_BYTES = 8  # a trace record holds one float64 per column


class _Signalled(Exception):
    """A stop signal before the run started: nothing to stop, only to end."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _end_on_signal(signum, _frame):
    raise _Signalled(signum)


@contextlib.contextmanager
def _children_print_to_stderr():
    """Processes started in here get stderr as their stdout (fd level), so the JSON line is
    all that `hil run --json` ever writes to stdout."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def _log(msg: str):
    with contextlib.suppress(OSError):  # a hung-up terminal: the run goes on, unlogged
        print(f"hil run: {msg}", file=sys.stderr, flush=True)


# -- what a person sees while it runs -----------------------------------------------------------
PROGRESS_S = 0.2  # how often the waiting loop looks at the run's tick (s)
PLAIN_EVERY_S = 10.0  # without a terminal: a progress line this often (s of wall time)
BAR_WIDTH = 30
STAGES = {  # RunState -> the stage line of a run that reaches it
    RunState.CONFIGURING: "configuring: drive set-up, counters, accelerometer calibration, the "
                          "move to the start",
    RunState.ARMED: "armed: holding the start pose",
    RunState.HELD: "held: the pose holder holds the arms",
    RunState.STOPPING: "stopping: bringing the arms to rest, then zero torque and servo off",
}


class Feedback:
    """The run's stages on stderr, one line each (compiling kernels, configuring, running with
    the run's time and its total, the end), and while it runs a progress bar updated in place
    when stderr is a terminal, a plain line every PLAIN_EVERY_S otherwise; nothing at all
    when not `enabled` (`--json`). Every write ignores a failing stream (a hung-up terminal:
    EIO, EPIPE): the run and its safe stop never depend on printing."""

    def __init__(self, enabled: bool, stream=None):
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled
        try:
            self.tty = enabled and self.stream.isatty()
        except (OSError, ValueError):
            self.tty = False
        self.session: RunSession | None = None
        self._state = None
        self._bar = False  # a bar is on the terminal's last line
        self._t0 = self._last_plain = None

    def _write(self, text: str):
        with contextlib.suppress(OSError, ValueError):  # hung up or closed: run on, unseen
            self.stream.write(text)
            self.stream.flush()

    def stage(self, text: str):
        if self.enabled:
            self._write(("\r\x1b[K" if self._bar else "") + f"hil run: {text}\n")
            self._bar = False

    def log(self, msg: str):
        """The session's log callback: the line, then the stage the session has reached."""
        if self._bar:
            self._write("\r\x1b[K")
            self._bar = False
        _log(msg)
        self.look()

    def look(self):
        """A stage line when the run's state changed since the last look."""
        if self.session is None:
            return
        state = self.session.state
        if state == self._state:
            return
        self._state = state
        if state in STAGES:
            self.stage(STAGES[state])
        elif state == RunState.RUNNING and self._t0 is None:
            self._t0 = self._last_plain = time.monotonic()
            total = self.session.planned_ticks * self.session.setup.period_s
            self.stage(f"running: {total:.3g} s of experiment "
                       f"({self.session.planned_ticks} ticks)")

    def progress(self):
        """Called from the waiting loop: the stage if it changed, then the run's time."""
        self.look()
        session = self.session
        tick = session.tick
        if not self.enabled or tick is None or self._state not in (RunState.RUNNING,
                                                                   RunState.HELD):
            return
        period = session.setup.period_s
        total, now = session.planned_ticks * period, time.monotonic()
        done = min(1.0, tick / session.planned_ticks)
        text = (f"{'held' if self._state == RunState.HELD else 'running'} {tick * period:.1f} "
                f"of {total:.1f} s ({done:4.0%}), wall {now - self._t0:.1f} s")
        if self.tty:
            full = round(done * BAR_WIDTH)
            self._write(f"\r\x1b[Khil run: [{'#' * full}{'.' * (BAR_WIDTH - full)}] {text}")
            self._bar = True
        elif now - self._last_plain >= PLAIN_EVERY_S:
            self._last_plain = now
            self.stage(text)

    def ended(self, line: dict):
        """The last stage: how it ended and where its files are."""
        where = f"trace {line.get('trace_file')}"
        if line.get("flight_record"):
            where += f", flight record {line['flight_record']}"
        wall = line.get("wall_s")
        took = f" after {wall:.1f} s" if isinstance(wall, int | float) else ""
        self.stage(f"{line['state']}{took}: {line['experiment_ticks']} ticks; {where}")


def _wait_running(session: RunSession, feedback: Feedback) -> float:
    """The waiting loop of a started run: the progress every PROGRESS_S until the loop has
    ended, at most the session's bound; the seconds of that bound left for finish()."""
    end = time.monotonic() + session.bound_s
    while not session.wait(min(PROGRESS_S, max(0.0, end - time.monotonic()))):
        feedback.progress()
        if time.monotonic() >= end:
            break
    return max(0.0, end - time.monotonic())


# -- the command line ----------------------------------------------------------------------------
def _format(line: dict) -> str:
    s = line["summary"]
    lines = [f"setup {s['setup']!r}: {s['controller']} controller, model {s['model']}, "
             f"period {s['period_s'] * 1e3:g} ms, {s['duration_s']:.3f} s "
             f"({s['ticks']} ticks)",
             f"observer {'on' if s['observer'] else 'off'}, predictor "
             f"{'on' if s['predictor'] else 'off'}; M = {_num(s['M_kg'])} kg; torque saturated on "
             f"{s['saturated_ticks']} ticks",
             f"{line['state']}: {line['mode']}{' paced' if line['paced'] else ''}, profile "
             f"{line['profile']}, "
             f"{line['ticks']} loop ticks, {line['late_ticks']} late, {line['overruns']} "
             f"overruns, {line['skipped_deadlines']} deadlines skipped; compute p50/p99/max "
             f"{_us(line['compute_us'])} us; trace {line['trace_file']}"]
    lines += _files_and_link(line)
    if s["fault"]:
        lines.append(f"FAULT at {s['fault']['t_s']:.3f} s: {s['fault']['code']} "
                     f"({s['fault']['detail']})")
    if line["stopped_by"]:
        lines.append(f"stopped by {line['stopped_by']}: the expectations are not judged")
    lines.append(f"{'phase':<16}{'arm':<7}{'final mm':>10}{'reached':>9}{'path dev mm':>13}"
                 f"{'track mm':>10}{'peak m/s':>10}")
    for ph in s["phases"]:
        for arm, m in ph["arms"].items():
            track = "-" if m["tracking_error_m"] is None else f"{m['tracking_error_m'] * 1e3:.2f}"
            lines.append(f"{ph['name'][:15]:<16}{arm:<7}{m['final_error_m'] * 1e3:>10.2f}"
                         f"{'yes' if m['reached'] else 'no':>9}"
                         f"{m['path_deviation_m'] * 1e3:>13.2f}{track:>10}"
                         f"{m['peak_speed_mps']:>10.3f}")
    for e in line["expect"]["checks"]:
        verdict = "not judged" if e["passed"] is None else "PASS" if e["passed"] else "FAIL"
        lines.append(f"expect {e['key']} = {_num(e['limit'])}: got {_num(e['value'])} -> "
                     f"{verdict}")
    return "\n".join(lines)


def _files_and_link(line: dict) -> list[str]:
    """The text summary's lines on the flight record (when one was written) and on the I/O
    board's link (when the run had one)."""
    out = []
    if line.get("flight_record"):
        out.append(f"flight record {line['flight_record']} (the last seconds before the fault)")
    bridge = line.get("bridge") or {}
    if line.get("mode") == "free" and bridge.get("lost_frames") is not None:
        link = (f"I/O board link: {bridge['lost_frames']} frames lost, "
                f"{bridge['stale_frames']} ticks on a stale frame")
        trips = (line.get("standin") or {}).get("watchdog_trips")
        if trips is not None:
            link += f"; the stand-in's watchdog tripped {trips} times during the run"
        out.append(link)
    return out


def _num(v) -> str:
    """A value of the summary as a person reads it: floats to 4 significant digits (a metric
    in m or kg means nothing past that), lists element by element, the rest as it is."""
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_num(x) for x in v) + "]"
    return str(v)


def _us(p: dict) -> str:
    return "/".join("-" if p[k] is None else f"{p[k]:.0f}" for k in ("p50", "p99", "max"))


def parse_rig(text: str | None) -> tuple[str, dict | None]:
    """`--rig`: ("lockstep", None), ("sim", None) or ("free", connection) from a JSON object
    (the line `hil sim` prints) given inline or in a file."""
    if text is None or text == "lockstep":
        return "lockstep", None
    if text == "sim":
        return "sim", None
    try:
        raw = text if text.lstrip().startswith("{") else Path(text).read_text()
        connection = json.loads(raw)
    except OSError as exc:
        raise ValueError(f"--rig {text!r}: not lockstep, sim, a JSON connection or a file "
                         f"holding one ({exc.strerror})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"--rig: the connection is not JSON ({exc})") from None
    if not isinstance(connection, dict) or "bridge" not in connection:
        raise ValueError("--rig: a connection is a JSON object with at least a 'bridge' link "
                         "(what `hil sim` prints)")
    try:  # what needs no port opened; a link that will not open is refused by the loop child
        check_links(rig_from_connection(connection), connection)
    except RigDescriptionError as exc:
        raise ValueError(f"--rig: {exc}") from None
    return "free", connection


def check_out(path: Path, overwrite: bool) -> FieldError | None:
    """`--out`: a folder that is new or empty, or with `overwrite` a run directory (whose own
    files the run replaces); the refusal otherwise."""
    if path.exists() and not path.is_dir():
        return FieldError("--out", f"{path} is a file, not a folder")
    if path.is_dir() and any(path.iterdir()):
        if not is_run_directory(path):
            return FieldError("--out", f"{path} is not empty and not a run directory (no "
                                       f"{MARKER} marker): choose a new or empty folder")
        if not overwrite:
            return FieldError("--out", f"{path} holds a run already: --overwrite replaces "
                                       "that run's files (and nothing else), or choose a new "
                                       "folder")
    where = _existing(path)
    if not where.is_dir() or not os.access(where, os.W_OK | os.X_OK):
        return FieldError("--out", f"cannot create {path}: {where} is not a folder this user "
                                   "may write to")
    return None


def _existing(path: Path) -> Path:
    """`path` or its nearest ancestor that exists (a dangling symlink counts: nothing can be
    made through it)."""
    path = path.absolute()
    while not os.path.lexists(path):
        path = path.parent
    return path


def trace_size(setup: Setup, duration_s: float | None) -> tuple[int, int, int]:
    """The trace's expected size (bytes), its ticks and its columns: a record of float64 per
    tick, with the columns of the setup's lockstep loop (a free run has a few fewer: no
    `true.*`), held ticks not counted."""
    parts = build_parts("setup.lockstep", {"setup": setup.to_dict(), "duration_s": duration_s})
    loop = Loop(parts, LoopConfig(period_s=setup.period_s, ring_capacity=2, capture_rows=1))
    try:
        columns = len(loop.ring.columns)
    finally:
        loop.close(unlink=True)
    seconds = duration_s if duration_s is not None else setup.total_duration_s
    ticks = max(1, round(seconds / setup.period_s))
    return ticks * columns * VALUE_BYTES, ticks, columns


def check_disk(setup: Setup, duration_s: float | None, out: Path) -> FieldError | None:
    """The refusal (field `--duration`) of a run whose trace would not fit the free space of
    the folder `out` is made in."""
    need, ticks, columns = trace_size(setup, duration_s)
    where = _existing(out)
    free = shutil.disk_usage(where).free
    if need <= free:
        return None
    return FieldError("--duration", f"the trace would need {need} bytes ({ticks} ticks x "
                                    f"{columns} columns x {VALUE_BYTES} bytes), more than the "
                                    f"{free} bytes free on {where}")


def exit_code(line: dict) -> int:
    """The exit code of a run record (the module's docstring)."""
    state = line["state"]
    if state == RunState.INVALID.label:
        return 2
    if state == RunState.STOPPED.label:
        by = signal.Signals.__members__.get(line.get("stopped_by") or "")
        return 128 + by.value if by in STOP_SIGNALS else 3
    if line["passed"]:
        return 0
    return 1 if state == RunState.DONE.label else 4


def _cli_field(e: FieldError) -> FieldError:
    """A loop child's refusal in the command line's words: the connection is `--rig`."""
    if e.field.startswith("connection."):
        return FieldError("--rig", f"{e.field.removeprefix('connection.')}: {e.reason}")
    return e


def parser() -> argparse.ArgumentParser:
    p = FieldArgumentParser(prog="hil run", description=__doc__.splitlines()[0],
                epilog="exit codes: 0 done and passed, 1 done and failed expectations, 2 "
                       "invalid input or refused, 3 stopped by a request (not a signal), 4 "
                       "faulted, 128 + n stopped by signal n (130 SIGINT, 143 SIGTERM, 129 "
                       "SIGHUP, 131 SIGQUIT)")
    p.add_argument("setup", help="setup file (.toml or .json)")
    p.add_argument("--rig", default="lockstep",
                   help="lockstep (default: the stand-in inside the loop process), sim (start "
                        "a `hil sim` for this run), or the connection JSON `hil sim` prints "
                        "(inline or a file): a free run against it")
    p.add_argument("--duration", type=float, default=None,
                   help="run this many seconds instead of the setup's duration")
    p.add_argument("--out", type=Path, default=None,
                   help="directory for the trace and the summary (default runs/<setup>-<time>); "
                        "a new or empty folder, or with --overwrite an earlier run's")
    p.add_argument("--overwrite", action="store_true",
                   help="let --out be a run directory already: its run's own files are "
                        "removed first (nothing else in it)")
    p.add_argument("--paced", action="store_true", help="lockstep paced to real time")
    p.add_argument("--profile", choices=PROFILE_NAMES, default=None,
                   help="safety profile of the timing-bound limits (docs/safety.md); overrides "
                        "the setup's `profile`; default: lockstep in-process, vm for --rig "
                        "sim, rig on a connection")
    p.add_argument("--allow-loose-profile", action="store_true",
                   help="let a profile looser than rig (vm, lockstep) run on a connection")
    p.add_argument("--fault", action="append", default=[], metavar="KIND@AT[+DUR][:TARGET][=V]",
                   help="inject a fault (repeatable; `hil sim --list-faults` lists the kinds), "
                        "AT and DUR in s counted from the run's tick 0 (t = tick x period): "
                        "exactly in lockstep, within a tick with --rig sim; the run record's "
                        "`faults` gives the tick each began")
    p.add_argument("--json", action="store_true",
                   help="print exactly one JSON line on stdout (logs go to stderr)")
    return p


def main(argv=None) -> int:
    """`hil run`: the exit code of the module's docstring; with `--json` one line on stdout
    whatever happens (a refused command line, a signal before the start, an error of this
    program included)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    json_out = "--json" in argv
    previous = {s: signal.signal(s, _end_on_signal) for s in STOP_SIGNALS}
    try:
        return _run(parser().parse_args(argv))
    except UsageRefused as exc:
        return _refuse(json_out, None, exc.error)
    except _Signalled as exc:
        _log(f"{exc} before the run started: nothing ran")
        _emit(json_out, {"state": "stopped", "status": "stopped", "stopped_by": str(exc),
                         "fault": None, "passed": False})
        return 128 + exc.signum
    except Exception as exc:  # nothing refused it beforehand (a bug, the system): one line still
        _log(f"error: {type(exc).__name__}: {exc}")
        _emit(json_out, {"state": "faulted", "status": "faulted", "fault": None,
                         "error": type(exc).__name__, "detail": str(exc), "passed": False})
        return 4
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def _emit(json_out: bool, line: dict):
    if json_out:
        print(json.dumps(line, allow_nan=False), flush=True)


def _refuse(json_out: bool, setup_file, *errors: FieldError, **extra) -> int:
    """Exit 2 with every error; the JSON line lists them, repeats the first and adds `extra`
    (the holder of a claimed rig)."""
    for e in errors:
        print(f"hil run: {e.field}: {e.reason}", file=sys.stderr)
    _emit(json_out, {"state": "invalid", "status": "invalid",
                     "errors": [e.to_dict() for e in errors],
                     "field": errors[0].field, "reason": errors[0].reason,
                     "setup_file": setup_file, **extra})
    return 2


def _run(args) -> int:
    def refuse(*errors: FieldError, **extra) -> int:
        return _refuse(args.json, str(args.setup), *errors, **extra)

    try:
        setup = load_setup(args.setup)
    except SetupInvalid as exc:
        return refuse(*exc.errors)
    except UnicodeDecodeError as exc:
        return refuse(FieldError(str(args.setup), f"not UTF-8 text (byte "
                                                  f"{exc.object[exc.start]:#04x} at offset "
                                                  f"{exc.start})"))
    except RecursionError:
        return refuse(FieldError(str(args.setup), "nested too deeply to be a setup"))
    except OSError as exc:
        return refuse(FieldError(str(args.setup), exc.strerror or str(exc)))
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        return refuse(FieldError("--duration", f"must be a finite number of seconds > 0, got "
                                               f"{args.duration}"))
    try:
        mode, connection = parse_rig(args.rig)
    except ValueError as exc:
        return refuse(FieldError("--rig", str(exc).removeprefix("--rig: ")))
    try:
        faults = checked_faults(args.fault)
    except SetupInvalid as exc:
        return refuse(*exc.errors)
    run_dir = (RunDirectory(args.out) if args.out is not None
               else RunDirectory.fresh("runs", setup.name))
    feedback = Feedback(not args.json)
    problem = check_out(run_dir.path, args.overwrite)
    if problem is None:
        # The disk check builds the loop's parts here: their kernels compile on the first run
        # in a tree (numba caches them for the next runs and the loop process).
        feedback.stage("compiling the loop's kernels (about a minute on a tree's first run, "
                       "cached after)")
        problem = check_disk(setup, args.duration, run_dir.path)
    if problem is not None:
        return refuse(problem)
    try:
        session = RunSession(setup, run_dir, duration_s=args.duration, connection=connection,
                             paced=args.paced, log=feedback.log,
                             sim_args=sim_args_for(setup) if mode == "sim" else None,
                             profile=args.profile,
                             allow_loose_profile=args.allow_loose_profile, faults=faults)
    except SetupInvalid as exc:
        return refuse(*exc.errors)
    if args.overwrite and is_run_directory(run_dir.path):
        removed = run_dir.remove_own_files()
        _log(f"--overwrite: removed {len(removed)} files of the earlier run in {run_dir.path}")

    def stop_on(signum, _frame):  # the loop stops safely; the run is then not judged
        session.request_stop(signal.Signals(signum).name)

    # The children ignore the terminal's signals (hil.safety.processes): these are the run's;
    # main() puts its own handlers back at the end.
    for s in STOP_SIGNALS:
        signal.signal(s, stop_on)
    feedback.session = session
    try:
        with session:
            with _children_print_to_stderr():
                feedback.stage("starting the loop process")
                started = session.start()
            feedback.look()
            left = _wait_running(session, feedback) if started else None
            line = session.finish(left)
    except Busy as exc:  # another run holds the rig: nothing was started
        return refuse(FieldError("--rig", f"refused: {exc}"), holder=exc.holder)
    if line["state"] == RunState.INVALID.label:  # the loop child refused (a link, a spec)
        errors = [_cli_field(FieldError(**e)) for e in (session.loop_result or {}).get(
            "errors", [])]
        return refuse(*errors or [FieldError("--rig", line["fault_detail"] or "refused")])
    feedback.ended(line)
    if args.json:
        print(json.dumps(line, allow_nan=False), flush=True)
    else:
        print(_format(line))
    return exit_code(line)

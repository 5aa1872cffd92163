"""Pacing and the process's real-time set-up.

Deadlines are absolute: tick k is due at t0 + k T, so a late tick does not push the later ones
back. When a tick starts so late that the next deadline has passed as well (the VM took the
CPU, or a tick overran), the deadlines missed are skipped, as cyclictest does: the tick runs at
once, the grid moves on by whole periods to the first deadline still ahead, and `skipped`
counts the periods dropped. Running them back to back instead would compute ticks against a
free-running plant that did not wait for them (its state barely moves between them), and
would make one stall look like many late ticks. Tick numbers stay contiguous: after skips, a
tick's wall time is (tick + skipped) T from t0. The wait sleeps until `spin_s` before the
deadline and spins for the rest, because `time.sleep` overshoots by tens to hundreds of
microseconds. In lockstep the loop may run as fast as possible (`paced=False`): no waiting,
lateness 0.

`RunGuard` collects garbage, freezes the survivors (`gc.freeze`) and turns the collector off
for the run, so no collection pause lands in a tick. `request_realtime` asks for CPU affinity,
SCHED_FIFO and mlockall, each on its own, and reports what was granted and what was refused
with the reason (a container or an unprivileged user is refused some or all of them).
"""

import ctypes
import ctypes.util
import gc
import os
import time
from dataclasses import dataclass, field

MCL_CURRENT, MCL_FUTURE = 1, 2


class Pacer:
    """Absolute deadlines t0 + k T; `wait(k)` returns how late tick k started (ns); deadlines
    passed while a tick was late are skipped and counted in `skipped`."""

    def __init__(self, period_s: float, paced: bool = True, spin_s: float = 200e-6):
        if period_s <= 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.period_ns = round(period_s * 1e9)
        self.paced = paced
        self.spin_ns = round(spin_s * 1e9)
        self.t0_ns = 0
        self.skipped = 0

    def start(self, delay_s: float = 0.0):
        """Tick 0 is due `delay_s` from now."""
        self.t0_ns = time.perf_counter_ns() + round(delay_s * 1e9)
        self.skipped = 0

    def deadline_ns(self, tick: int) -> int:
        return self.t0_ns + tick * self.period_ns

    def wait(self, tick: int) -> int:
        """Sleep, then spin, until tick's deadline; lateness in ns (0 when not paced)."""
        if not self.paced:
            return 0
        deadline = self.t0_ns + tick * self.period_ns
        now = time.perf_counter_ns()
        ahead = deadline - self.spin_ns - now
        if ahead > 0:
            time.sleep(ahead * 1e-9)
        now = time.perf_counter_ns()
        while now < deadline:
            now = time.perf_counter_ns()
        late = now - deadline
        if late >= self.period_ns:
            # Tick k+1's deadline (and maybe more) has passed too: move the grid on so that
            # the next deadline is the first one still ahead of now.
            missed = late // self.period_ns
            self.t0_ns += missed * self.period_ns
            self.skipped += missed
        return late


def freeze_heap():
    """Collect, then move every surviving object to the permanent generation, which later
    collections skip: RunGuard's collection at the start of the run then walks only what was
    made since (tens of objects, not the whole heap: tens of ms saved between the last set-up
    command and tick 0)."""
    gc.collect()
    gc.freeze()


class RunGuard:
    """`with RunGuard():` the collector is off and the heap frozen; restored on exit."""

    def __enter__(self):
        self._was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        return self

    def __exit__(self, *exc):
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()
        return False


@dataclass(frozen=True)
class RealtimeRequest:
    """What to ask for: pin to `cpu`, SCHED_FIFO at `priority` (1..99), lock memory."""

    cpu: int | None = None
    priority: int | None = None
    lock_memory: bool = False


@dataclass
class RealtimeReport:
    granted: list[str] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)

    def summary(self) -> str:
        parts = [f"granted: {', '.join(self.granted) or 'nothing'}"]
        if self.refused:
            parts.append(f"refused: {'; '.join(self.refused)}")
        return "; ".join(parts)

    def to_dict(self) -> dict:
        return {"granted": list(self.granted), "refused": list(self.refused)}


class Realtime:
    """Apply a RealtimeRequest to this process (`apply`) and undo it (`restore`)."""

    def __init__(self, request: RealtimeRequest):
        self.request = request
        self.report = RealtimeReport()
        self._affinity = None
        self._sched = None
        self._locked = False

    def apply(self) -> RealtimeReport:
        req, rep = self.request, self.report
        if req.cpu is not None:
            try:
                self._affinity = os.sched_getaffinity(0)
                os.sched_setaffinity(0, {req.cpu})
                rep.granted.append(f"affinity cpu {req.cpu}")
            except (OSError, ValueError) as exc:
                self._affinity = None
                rep.refused.append(f"affinity cpu {req.cpu}: {_why(exc)}")
        if req.priority is not None:
            try:
                self._sched = (os.sched_getscheduler(0), os.sched_getparam(0))
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(req.priority))
                rep.granted.append(f"SCHED_FIFO priority {req.priority}")
            except (OSError, ValueError) as exc:
                self._sched = None
                rep.refused.append(f"SCHED_FIFO priority {req.priority}: {_why(exc)}")
        if req.lock_memory:
            libc = _libc()
            if libc is None:
                rep.refused.append("mlockall: no C library found")
            elif libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
                self._locked = True
                rep.granted.append("mlockall (current and future)")
            else:
                err = ctypes.get_errno()
                rep.refused.append(f"mlockall: {os.strerror(err)} (errno {err}; needs "
                                   "CAP_IPC_LOCK or a large enough RLIMIT_MEMLOCK)")
        return rep

    def restore(self):
        if self._locked:
            _libc().munlockall()
            self._locked = False
        if self._sched is not None:
            try:
                os.sched_setscheduler(0, self._sched[0], self._sched[1])
            except OSError:
                pass
            self._sched = None
        if self._affinity is not None:
            try:
                os.sched_setaffinity(0, self._affinity)
            except OSError:
                pass
            self._affinity = None


def _libc():
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name, use_errno=True)
    except OSError:
        return None


def _why(exc: Exception) -> str:
    if isinstance(exc, PermissionError):
        return f"{exc.strerror} (needs CAP_SYS_NICE or an rtprio limit)"
    if isinstance(exc, OSError):
        return f"{exc.strerror} (errno {exc.errno})"
    return str(exc)

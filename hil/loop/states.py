"""The run's state machine: idle -> configuring -> armed -> running <-> held -> stopping -> done,
faulted from any state, and reset from done or faulted back to idle.

An illegal move raises `IllegalTransition` naming the current state; every move is kept with
the tick it happened at and its reason.
"""

from dataclasses import dataclass
from enum import IntEnum


class RunState(IntEnum):
    """Codes as published in the `loop.state` symbol."""

    IDLE = 0
    CONFIGURING = 1
    ARMED = 2
    RUNNING = 3
    HELD = 4
    STOPPING = 5
    DONE = 6
    FAULTED = 7

    @property
    def label(self) -> str:
        return self.name.lower()


S = RunState
TRANSITIONS: dict[RunState, frozenset[RunState]] = {
    S.IDLE: frozenset({S.CONFIGURING}),
    S.CONFIGURING: frozenset({S.ARMED}),
    S.ARMED: frozenset({S.RUNNING, S.STOPPING}),
    S.RUNNING: frozenset({S.HELD, S.STOPPING}),
    S.HELD: frozenset({S.RUNNING, S.STOPPING}),
    S.STOPPING: frozenset({S.DONE}),
    S.DONE: frozenset({S.IDLE}),
    S.FAULTED: frozenset({S.IDLE}),
}
for _state in RunState:
    if _state is not S.FAULTED:
        TRANSITIONS[_state] = TRANSITIONS[_state] | {S.FAULTED}


class IllegalTransition(RuntimeError):
    """A move the state machine does not allow from its current state."""

    def __init__(self, current: RunState, wanted: RunState):
        allowed = ", ".join(s.label for s in sorted(TRANSITIONS[current])) or "nothing"
        super().__init__(f"cannot go to {wanted.label} from {current.label} "
                         f"(allowed from {current.label}: {allowed})")
        self.current = current
        self.wanted = wanted


@dataclass(frozen=True)
class Transition:
    tick: int
    source: RunState
    target: RunState
    reason: str = ""


class RunStateMachine:
    """Holds the run state; `on_change(state)` is called after every move (e.g. to publish it)."""

    def __init__(self, on_change=None):
        self.state = RunState.IDLE
        self.history: list[Transition] = []
        self.fault_reason = ""
        self.fault_tick: int | None = None
        self._on_change = on_change

    def can(self, target: RunState) -> bool:
        return target in TRANSITIONS[self.state]

    def move(self, target: RunState, tick: int = -1, reason: str = "") -> RunState:
        """Go to `target` or raise IllegalTransition naming the current state."""
        target = RunState(target)
        if target not in TRANSITIONS[self.state]:
            raise IllegalTransition(self.state, target)
        self.history.append(Transition(tick, self.state, target, reason))
        self.state = target
        if target is RunState.FAULTED:
            self.fault_reason, self.fault_tick = reason, tick
        if self._on_change is not None:
            self._on_change(target)
        return target

    def fault(self, reason: str, tick: int = -1) -> RunState:
        """Faulted, from any state but faulted (where the first reason is kept)."""
        if self.state is RunState.FAULTED:
            return self.state
        return self.move(RunState.FAULTED, tick, reason)

    def reset(self, tick: int = -1) -> RunState:
        """Back to idle from done or faulted."""
        if self.state not in (RunState.DONE, RunState.FAULTED):
            raise IllegalTransition(self.state, RunState.IDLE)
        self.fault_reason, self.fault_tick = "", None
        return self.move(RunState.IDLE, tick, "reset")

"""The loop's contracts with its parts (as python-can's `BusABC` and ros2_control's
`SystemInterface`): what a factory hands the loop and what the loop calls on each part.

* `RigInterface` (drivers.interface, re-exported here): the rig I/O. `read` and `write` every
  tick; `configure`, `start`, `calibrate_accelerometers`, `enable` while configuring;
  `disable` for the safe stop.
* `LoopController`: `step` every running tick; every other call has a no-op default.
* `PoseHolder`: the controller the loop runs while configuring (the move to the start pose),
  armed and held.
* `LoopParts`: the three, checked, and what releases them at the end.
"""

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from drivers.interface import Measurement, RigInterface
from hil.loop.params import Candidate
from hil.loop.symbols import SymbolTable
from hil.outcome import FaultCode

__all__ = ["LoopController", "LoopParts", "Measurement", "PoseHolder", "RigInterface", "Status"]


class Status(IntEnum):
    """What `step` returns beside the torque."""

    OK = 0
    FINISHED = 1  # the experiment is complete: stop normally (zero torque from this tick)
    FAULT = 2  # stop safely; the controller's `fault` and `fault_detail` say why
    LIMIT = 3  # a safety limit was exceeded
    SENSOR = 4  # a measurement is implausible


class LoopController(ABC):
    """A controller the loop runs: `step` each tick; the rest is optional.

    `start_pose` ([arm, joint] rad, None: stay where the rig is) is reached with the pose
    holder while configuring. When `step` returns a status other than OK, `fault` (a
    hil.outcome.FaultCode) and `fault_detail` (a sentence) say why."""

    start_pose: np.ndarray | None = None
    fault: FaultCode | None = None
    fault_detail: str = ""

    @abstractmethod
    def step(self, tick: int, m: Measurement) -> tuple[np.ndarray, Status]:
        """The torque (N m, [arm, joint]) to write for tick `tick`'s measurement, and the
        status. Per-tick code reads and writes the table views taken in `bind`."""

    def register(self, table: SymbolTable):  # noqa: B027 - no symbols of its own
        """Add its symbols (`table.add`, `table.add_array`) before the table is created;
        writable symbols are its live parameters."""

    def bind(self, table: SymbolTable):  # noqa: B027 - no symbols of its own
        """Take `table.view(slot)` arrays of its symbols once the table exists."""

    def validate(self, candidate: Candidate) -> str | None:
        """Why the candidate parameter set (every change applied) is refused, or None."""
        return None

    def warmup(self, m: Measurement):  # noqa: B027 - nothing compiled to exercise
        """Exercise its compiled paths before tick 0, keeping no state."""

    def on_hold(self, tick: int, m: Measurement):  # noqa: B027 - nothing to freeze
        """The run is held from `tick` (the pose holder runs; `step` is not called)."""

    def on_resume(self, tick: int, m: Measurement):  # noqa: B027 - nothing to re-base
        """The run goes on from `tick`, from the pose the hold kept."""


class PoseHolder(LoopController):
    """Holds a pose (while armed and held) and moves to one (while configuring)."""

    @abstractmethod
    def hold_at(self, q: np.ndarray):
        """Hold the pose q ([arm, joint] rad, a measured one) from the next step on, damping
        the motion from there."""

    @abstractmethod
    def plan_move(self, q0: np.ndarray, q1: np.ndarray, n_ticks: int, first_tick: int = 0):
        """Move from q0 to q1 ([arm, joint] rad) over the n_ticks steps from first_tick."""

class WrappedController(LoopController):
    """A controller (or a pose holder) around `inner`: every call of the contract, the start
    pose and the fault are inner's, other attributes too; a subclass overrides what it
    watches (a benchmark's clock stamps, a test's script)."""

    def __init__(self, inner: LoopController):
        self.inner = inner

    def __getattr__(self, name):
        return getattr(self.inner, name)

    @property
    def start_pose(self):
        return self.inner.start_pose

    # The fault is inner's: a wrapper that faults the run sets it there.
    fault = property(lambda self: self.inner.fault,
                     lambda self, v: setattr(self.inner, "fault", v))
    fault_detail = property(lambda self: self.inner.fault_detail,
                            lambda self, v: setattr(self.inner, "fault_detail", v))

    def step(self, tick, m):
        return self.inner.step(tick, m)

    def register(self, table):
        self.inner.register(table)

    def bind(self, table):
        self.inner.bind(table)

    def validate(self, candidate):
        return self.inner.validate(candidate)

    def warmup(self, m):
        self.inner.warmup(m)

    def on_hold(self, tick, m):
        self.inner.on_hold(tick, m)

    def on_resume(self, tick, m):
        self.inner.on_resume(tick, m)


@dataclass
class LoopParts:
    """What a factory hands the loop: the rig I/O, the controller, the pose holder (required:
    the loop has no default one) and what releases the rig once the run is over."""

    io: RigInterface
    controller: LoopController
    holder: PoseHolder
    close: Callable[[], object] | None = None

    def __post_init__(self):
        for name, kind in (("io", RigInterface), ("controller", LoopController),
                           ("holder", PoseHolder)):
            part = getattr(self, name)
            if not isinstance(part, kind):
                raise TypeError(f"LoopParts.{name} must be a {kind.__module__}."
                                f"{kind.__qualname__}, got {type(part).__name__}")
        if self.close is not None and not callable(self.close):
            raise TypeError(f"LoopParts.close must be callable or None, got "
                            f"{type(self.close).__name__}")

"""Fault injection: what can go wrong on the rig, selectable per run of the stand-in.

A fault is written `KIND@AT[+DURATION][:TARGET][=VALUE]` (times in s of plant time from the
plan's origin; no duration: until the end of the run), for example

    chain-garbage@0.5+0.2        random bytes instead of the drive chain's answers
    bridge-corrupt@1.0+0.01:up   frames to the host corrupted for 10 ms
    drive-alarm@2.0:left2        the Left elbow's drive raises an alarm
    drive-emcy@1.0:right2=0x4310 the Right elbow's CiA-402 drive sends a warning EMCY
    encoder-glitch@1.5:right1=800  the Right shoulder's counter slips by 800 counts

Each part of the stand-in asks `FaultPlan.active(kind, t, target)` at its own plant time t.
The plan's clock is what AT counts from (FAULT_CLOCKS): the stand-in's power-up (`standin`,
plant time from 0) or the run's tick 0 (`run`: no fault is active until the run marks its
tick 0; in process with `start(origin_s)`, the plant time of the registers that tick read,
in a stand-in process with `follow(run_time, origin_s)`, the run's time counted in its
frames, firmware_sim.server).
"""

from collections.abc import Callable
from dataclasses import dataclass, field

# kind -> (what it does, what the target names, default value)
FAULT_KINDS = {
    "chain-garbage": ("random bytes on the drive chain's line instead of its answers", "", 0),
    "chain-silence": ("the drive chain answers nothing, not even the echo", "", 0),
    "bridge-corrupt": ("I/O bridge frames corrupted (one byte flipped)", "up | down", 0),
    "bridge-drop": ("I/O bridge frames lost", "up | down", 0),
    "drive-alarm": ("a drive raises its alarm once, at AT", "joint: left1 .. right2", 0),
    # 0x4310 excess temperature drive (CiA 402); an NSK joint has no EMCY and ignores it.
    "drive-emcy": ("a CiA-402 drive sends an EMCY with code VALUE once, at AT, and runs on "
                   "(a warning: 0x603F latches it, the state stays)", "joint", 0x4310),
    "heartbeat-loss": ("a CAN drive stops its heartbeat and stops hearing the host's",
                       "joint", 0),
    "encoder-glitch": ("a joint's position count jumps by VALUE counts", "joint", 1000),
    "adc-saturation": ("an ADC channel reads full scale (VALUE < 0: negative full scale)",
                       "ADC channel 0..7", 1),
    "estop": ("an arm's enable input opens: its drives lose power", "left | right", 0),
}
FAULT_CLOCKS = ("run", "standin")  # what AT counts from: the run's tick 0, the power-up
# Plant time is a float sum of periods: a fault due at the end of a tick is counted in it even
# when the sum falls a rounding error short (1 ns is far below any period).
SLACK_S = 1e-9
JOINT_NAMES = {"left1": (0, 0), "left2": (0, 1), "right1": (1, 0), "right2": (1, 1)}
ARM_NAMES = {"left": 0, "right": 1}


@dataclass(frozen=True)
class Fault:
    """One injected fault: kind, start (s), duration (s, None: to the end), target, value."""

    kind: str
    at_s: float
    duration_s: float | None = None
    target: str = ""
    value: float = 0.0

    def __post_init__(self):
        if self.kind not in FAULT_KINDS:
            raise ValueError(f"fault kind {self.kind!r} unknown; known: {sorted(FAULT_KINDS)}")
        if self.at_s < 0 or (self.duration_s is not None and self.duration_s < 0):
            raise ValueError(f"fault {self.kind}: times must be >= 0")
        needs = FAULT_KINDS[self.kind][1]
        if needs and self.target not in _targets(self.kind):
            raise ValueError(f"fault {self.kind}: target {self.target!r} is not one of "
                             f"{sorted(_targets(self.kind))}")

    def active(self, t: float) -> bool:
        """True at time t (s) from the plan's origin."""
        return self.at_s - SLACK_S <= t and (self.duration_s is None
                                             or t < self.at_s + self.duration_s - SLACK_S)

    def to_text(self) -> str:
        text = f"{self.kind}@{self.at_s:g}"
        if self.duration_s is not None:
            text += f"+{self.duration_s:g}"
        if self.target:
            text += f":{self.target}"
        if self.value != FAULT_KINDS[self.kind][2]:
            text += f"={self.value:g}"
        return text


def _targets(kind: str) -> set[str]:
    if kind.startswith("bridge-"):
        return {"up", "down"}
    if kind in ("drive-alarm", "drive-emcy", "heartbeat-loss", "encoder-glitch"):
        return set(JOINT_NAMES)
    if kind == "adc-saturation":
        return {str(c) for c in range(8)}
    if kind == "estop":
        return set(ARM_NAMES)
    return {""}


def parse_fault(text: str) -> Fault:
    """A Fault from `KIND@AT[+DURATION][:TARGET][=VALUE]`; ValueError names what is wrong."""
    spec = text.strip()
    if "@" not in spec:
        raise ValueError(f"fault {text!r}: expected KIND@AT[+DURATION][:TARGET][=VALUE]")
    kind, rest = spec.split("@", 1)
    value = None
    if "=" in rest:
        rest, value = rest.split("=", 1)
    target = ""
    if ":" in rest:
        rest, target = rest.split(":", 1)
    duration = None
    if "+" in rest:
        rest, duration = rest.split("+", 1)
    try:
        default = FAULT_KINDS[kind][2] if kind in FAULT_KINDS else 0
        return Fault(kind, float(rest), None if duration is None else float(duration),
                     target, default if value is None else _number(value))
    except ValueError as exc:
        raise ValueError(f"fault {text!r}: {exc}") from None


def _number(text: str) -> float:
    """A fault's VALUE: a float, or an integer in any Python base (an EMCY code 0x4310)."""
    try:
        return float(text)
    except ValueError:
        return float(int(text, 0))


@dataclass
class FaultPlan:
    """The faults of one run, on one clock: plant time from `origin_s` (None until the run's
    tick 0 is marked with `start`: nothing is active before), or the run's own time as a
    function (`follow`: a stand-in process counting the run's frames)."""

    faults: tuple[Fault, ...] = ()
    origin_s: float | None = 0.0
    _fired: set = field(default_factory=set)
    _run_time: Callable[[], float] | None = None

    @classmethod
    def on_clock(cls, faults: tuple[Fault, ...], clock: str) -> "FaultPlan":
        """The plan counting from `clock` (FAULT_CLOCKS); ValueError for another name."""
        if clock not in FAULT_CLOCKS:
            raise ValueError(f"fault clock {clock!r} unknown; known: {', '.join(FAULT_CLOCKS)}")
        return cls(tuple(faults), 0.0 if clock == "standin" else None)

    def start(self, origin_s: float):
        """Count AT from plant time origin_s (s) from now on (a run's tick 0); one-shot
        faults fire again on the new clock."""
        self.origin_s, self._run_time = float(origin_s), None
        self._fired.clear()

    def follow(self, run_time: Callable[[], float], origin_s: float):
        """Count AT on `run_time()` (s of the run's time since its tick 0) from now on,
        whatever plant time the stand-in's parts ask at; origin_s: the plant time of tick 0
        (kept for the reports)."""
        self.origin_s, self._run_time = float(origin_s), run_time
        self._fired.clear()

    def _rel(self, t: float) -> float:
        return self._run_time() if self._run_time is not None else t - self.origin_s

    def active(self, kind: str, t: float, target: str | None = None) -> list[Fault]:
        """Faults of `kind` (for `target`, if given) active at plant time t."""
        if not self.faults or self.origin_s is None:  # the usual case, asked per tick
            return []
        rel = self._rel(t)
        return [f for f in self.faults if f.kind == kind and f.active(rel)
                and (target is None or f.target == target)]

    def fire_once(self, kind: str, t: float, target: str) -> list[Fault]:
        """Faults of `kind` for `target` whose start has come at plant time t and that have
        not fired yet (one-shot)."""
        if not self.faults or self.origin_s is None:
            return []
        rel = self._rel(t)
        due = [f for f in self.faults if f.kind == kind and f.target == target
               and f.at_s - SLACK_S <= rel and f not in self._fired]
        self._fired.update(due)
        return due

    def active_mask(self, t: float) -> int:
        """The faults active at plant time t as bits: bit i for `faults[i]` (a one-shot fault
        counts as active from its AT on, for its duration if it has one)."""
        if self.origin_s is None:
            return 0
        rel = self._rel(t)
        return sum(1 << i for i, f in enumerate(self.faults) if f.active(rel))

    def run_time(self, t: float) -> float | None:
        """The time (s) on the plan's clock at plant time t; None before the run's tick 0."""
        return None if self.origin_s is None else self._rel(t)

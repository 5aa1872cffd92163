"""Live parameters: a group of writes applied atomically at one tick, optionally ramped.

A group is accepted only if every name is a writable symbol, every value finite and inside
its symbol's range, the requested tick has not passed, and the controller's validator accepts
the whole candidate parameter set (today's values with every pending group and this one
applied). A refusal names the reason and changes nothing. At its tick the group is checked
again against the values as they are then (an earlier group may have changed them) and then
written before that tick's `step`, so the controller and the trace see all of it from that tick
on. A ramp over R ticks moves each value linearly from where it was to the target, reaching it
on tick `at_tick + R - 1`; only the endpoints are validated, so the validator's admissible set
should be convex (boxes and the positive-definite cone are). A later group on a parameter that
is still ramping takes it over from its present value. Every applied change is logged with its
tick.
"""

from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from hil.loop.symbols import ArraySlot, SymbolTable


class Candidate:
    """The parameter set a change would produce: look values up by name or as array views."""

    def __init__(self, table: SymbolTable, values: np.ndarray):
        self._table = table
        self.values = values

    def __getitem__(self, name: str) -> float:
        return float(self.values[self._table.index(name)])

    def view(self, slot: ArraySlot) -> np.ndarray:
        return self.values[slot.start:slot.start + slot.size].reshape(slot.shape)


Validator = Callable[[Candidate], "str | None"]


@dataclass
class ParamGroup:
    """Values by symbol name, applied at `at_tick` (None: the next tick), ramped over
    `ramp_ticks` (0 or 1: a step)."""

    values: dict[str, float]
    at_tick: int | None = None
    ramp_ticks: int = 0
    id: int = 0


@dataclass(frozen=True)
class ParamChange:
    """One logged change: the tick it took effect, the value before and the target."""

    tick: int
    group: int
    name: str
    old: float
    new: float
    ramp_ticks: int = 0


@dataclass
class _Ramp:
    idx: np.ndarray
    start: np.ndarray
    delta: np.ndarray
    tick0: int
    n: int
    buf: np.ndarray = field(init=False)

    def __post_init__(self):
        self.buf = np.empty_like(self.start)


class ParamSchedule:
    """The loop's side: `submit` between ticks, `apply_due` at the start of every tick."""

    def __init__(self, table: SymbolTable, validator: Validator | None = None):
        self.table = table
        self.validator = validator
        self.log: list[ParamChange] = []
        self.events: list[dict] = []  # applied / refused-at-tick results for the service
        self._pending: list[tuple[int, ParamGroup, np.ndarray, np.ndarray]] = []
        self._ramps: list[_Ramp] = []
        self.busy = False  # the per-tick fast path: nothing pending, nothing ramping

    # -- between ticks --------------------------------------------------------------------
    def submit(self, group: ParamGroup, now_tick: int) -> str | None:
        """Queue `group` for its tick; returns the reason when refused (nothing changes)."""
        at = now_tick + 1 if group.at_tick is None else group.at_tick
        if int(at) != at:
            return f"tick {at!r} is not an integer"
        at = int(at)
        if at <= now_tick:
            return f"tick {at} has passed: the loop is at tick {now_tick}"
        if int(group.ramp_ticks) != group.ramp_ticks or group.ramp_ticks < 0:
            return f"ramp_ticks must be an integer >= 0, got {group.ramp_ticks!r}"
        if not group.values:
            return "the group has no values"
        idx, target = [], []
        for name, value in group.values.items():
            if name not in self.table:
                return f"no symbol {name!r}"
            reason = self.table.symbol(name).refuse(value)
            if reason:
                return reason
            idx.append(self.table.index(name))
            target.append(float(value))
        idx_a, target_a = np.array(idx, dtype=np.intp), np.array(target)
        cand = self._planned()
        for _, _, i, v in sorted(self._pending, key=lambda p: p[0]):
            cand[i] = v
        cand[idx_a] = target_a
        reason = self._validate(cand)
        if reason:
            return reason
        self._pending.append((at, group, idx_a, target_a))
        self._pending.sort(key=lambda p: p[0])
        group.at_tick = at
        self.busy = True
        return None

    def pending(self) -> list[ParamGroup]:
        return [p[1] for p in self._pending]

    # -- every tick -------------------------------------------------------------------------
    def apply_due(self, tick: int):
        """Write the groups due at `tick` and advance the ramps (cheap when `busy` is False)."""
        values = self.table.values
        while self._pending and self._pending[0][0] <= tick:
            _, group, idx, target = self._pending.pop(0)
            self._apply(tick, group, idx, target)
        if self._ramps:
            done = False
            for r in self._ramps:
                k = tick - r.tick0 + 1
                if k >= r.n:
                    values[r.idx] = r.start + r.delta
                    done = True
                else:
                    np.multiply(r.delta, k / r.n, out=r.buf)
                    r.buf += r.start
                    values[r.idx] = r.buf
            if done:
                self._ramps = [r for r in self._ramps if tick - r.tick0 + 1 < r.n]
        self.busy = bool(self._pending or self._ramps)

    def _apply(self, tick, group, idx, target):
        cand = self._planned()
        cand[idx] = target
        reason = self._validate(cand)
        if reason:
            self.events.append({"event": "params_refused", "id": group.id, "tick": tick,
                                "reason": f"at tick {tick}: {reason}"})
            return
        values = self.table.values
        old = values[idx].copy()
        self._drop_from_ramps(idx)
        n = int(group.ramp_ticks)
        if n <= 1:
            values[idx] = target
        else:
            self._ramps.append(_Ramp(idx, old, target - old, tick, n))
            values[idx] = old + (target - old) / n
        changes = [ParamChange(tick, group.id, self.table.name_of(i), float(o), float(t), n)
                   for i, o, t in zip(idx.tolist(), old.tolist(), target.tolist(), strict=True)]
        self.log.extend(changes)
        self.events.append({"event": "params_applied", "id": group.id, "tick": tick,
                            "changes": [asdict(c) for c in changes]})

    # -- inside -------------------------------------------------------------------------------
    def _planned(self) -> np.ndarray:
        """Today's values with every running ramp at its target."""
        cand = self.table.values.copy()
        for r in self._ramps:
            cand[r.idx] = r.start + r.delta
        return cand

    def _validate(self, cand: np.ndarray) -> str | None:
        bad = ~np.isfinite(cand)
        if bad.any():
            return f"{self.table.names[int(np.argmax(bad))]} would not be finite"
        if self.validator is None:
            return None
        try:
            return self.validator(Candidate(self.table, cand))
        except Exception as exc:  # the validator's own failure refuses the change
            return f"validator failed: {type(exc).__name__}: {exc}"

    def _drop_from_ramps(self, idx: np.ndarray):
        kept = []
        for r in self._ramps:
            keep = ~np.isin(r.idx, idx)
            if keep.all():
                kept.append(r)
            elif keep.any():
                kept.append(_Ramp(r.idx[keep], r.start[keep], r.delta[keep], r.tick0, r.n))
        self._ramps = kept


def group_from_message(msg: dict) -> ParamGroup:
    """A group from a command message {"values": {...}, "at_tick", "ramp_ticks", "id"}."""
    values = msg.get("values")
    if not isinstance(values, dict):
        raise ValueError("values must be an object of name: value")
    at = msg.get("at_tick")
    ramp = msg.get("ramp_ticks", 0)
    return ParamGroup(values={str(k): v for k, v in values.items()},
                      at_tick=None if at is None else at, ramp_ticks=ramp or 0,
                      id=int(msg.get("id", 0)))


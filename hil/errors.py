"""The project's error tree: one root, a kind per way a request can be refused, so that the
CLI and the service map errors to exit codes and HTTP statuses in one place each.
(`drivers.errors` stays the drivers' own tree.)

    HilError
    ├── SetupInvalid        a setup or a request refused: a list of {field, reason}
    ├── IllegalStateMove    a command not allowed in the current state
    ├── NotFound            a setup, run, file or symbol that does not exist
    ├── Busy                the rig is claimed by someone else (who, since when)
    └── TraceFormatError    a trace file that is not one, or is damaged
"""

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class FieldError:
    """One refused field: `field` in the setup's path syntax (`controller.K`,
    `phases[0].left`, `obstacles[1].gain_n_per_m`, `--duration`), `reason` a sentence."""

    field: str
    reason: str

    def to_dict(self) -> dict:
        return asdict(self)


class HilError(Exception):
    """The root of every error the project raises for a caller to handle."""

    def to_dict(self) -> dict:
        return {"error": type(self).__name__, "detail": str(self)}


class SetupInvalid(HilError, ValueError):
    """Refused input: every error as {field, reason}; `field` and `reason` are the first."""

    def __init__(self, errors):
        self.errors = [e if isinstance(e, FieldError) else FieldError(*e) for e in errors]
        if not self.errors:
            raise ValueError("SetupInvalid needs at least one error")
        super().__init__("; ".join(f"{e.field}: {e.reason}" for e in self.errors))

    @property
    def field(self) -> str:
        return self.errors[0].field

    @property
    def reason(self) -> str:
        return self.errors[0].reason

    def to_dict(self) -> dict:
        return {"error": type(self).__name__, "errors": [e.to_dict() for e in self.errors],
                "field": self.field, "reason": self.reason}


class IllegalStateMove(HilError):
    """A move from `current` that is not among `allowed` (state labels)."""

    def __init__(self, current: str, wanted: str, allowed):
        self.current, self.wanted, self.allowed = current, wanted, tuple(allowed)
        super().__init__(f"cannot go to {wanted} from {current} (allowed from {current}: "
                         f"{', '.join(self.allowed) or 'nothing'})")

    def to_dict(self) -> dict:
        return {"error": type(self).__name__, "detail": str(self), "state": self.current,
                "wanted": self.wanted, "allowed": list(self.allowed)}


class NotFound(HilError, LookupError):
    """Something named that does not exist."""


class Busy(HilError):
    """The rig (or another exclusive resource) is held: `holder` says by whom."""

    def __init__(self, message: str, holder: dict | None = None):
        self.holder = dict(holder or {})
        super().__init__(message)

    def to_dict(self) -> dict:
        return {"error": type(self).__name__, "detail": str(self), "holder": self.holder}


class RigFailed(HilError):
    """The rig did not do what was asked (a rig operation's session did not come up, or
    faulted): `reason` is the loop's."""

    def __init__(self, operation: str, reason: str):
        self.operation, self.reason = operation, reason
        super().__init__(f"rig {operation} failed: {reason}")

    def to_dict(self) -> dict:
        return {"error": type(self).__name__, "detail": str(self),
                "operation": self.operation, "reason": self.reason}


class TraceFormatError(HilError, ValueError):
    """A file that is not a trace of this format, or a damaged one."""

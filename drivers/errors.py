"""One exception tree for everything the drivers raise (python-can's pattern)."""


class DriverError(Exception):
    """Base of every error raised by the drivers."""


class RigDescriptionError(DriverError, ValueError):
    """A rig description is invalid; the message starts with the offending field."""

    def __init__(self, field: str, reason: str):
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


class TransportError(DriverError):
    """The link to the hardware failed (port closed, frame could not be sent)."""


class DriveTimeoutError(DriverError, TimeoutError):
    """A drive or the I/O board did not answer in time; names the axis or link."""


class DriveAlarmError(DriverError):
    """A drive reports an alarm where the operation needs none."""

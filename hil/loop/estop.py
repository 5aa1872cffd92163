"""The loop's e-stop flag: a shared-memory segment of its own (`{prefix}_estop`), apart from
the command queue, which the loop reads every tick, and while it configures and waits armed.

Any process that can open the segment raises it (`raise_estop(name)`; the run session's
`estop()`, the service): from the next tick the loop faults `estop_request`, writes zero
torque and disables the drives. Raising is one store into the segment, never a message that
waits in a queue behind others, and it cannot be refused. The flag is never lowered by the
loop: it lives as long as the run's segments. Keeping an e-stop across runs (latching until
a reset) is the caller's job.

Segment: int64 words [magic, raised (0 / 1), pid of the process that raised it].
"""

import os

from hil.loop import shm

MAGIC = 0x48494C4553544F50  # "HILESTOP"
W_MAGIC, W_RAISED, W_PID = range(3)
WORDS = 3


class EStopFlag:
    """One loop's e-stop flag; `words` is the int64 view the loop reads (`words[W_RAISED]`)."""

    def __init__(self, seg, name: str):
        self._seg = seg
        self.name = name
        self.words = seg.buf.cast("q")

    @classmethod
    def create(cls, name: str) -> "EStopFlag":
        flag = cls(shm.create(name, WORDS * 8), name)
        flag.words[W_MAGIC] = MAGIC
        return flag

    @classmethod
    def attach(cls, name: str) -> "EStopFlag":
        """FileNotFoundError when no loop has this segment; ValueError when it is not one."""
        flag = cls(shm.attach(name), name)
        if len(flag.words) < WORDS or flag.words[W_MAGIC] != MAGIC:
            flag.close()
            raise ValueError(f"{name} is not an e-stop flag")
        return flag

    @property
    def raised(self) -> bool:
        return bool(self.words[W_RAISED])

    @property
    def raised_by(self) -> int:
        """The pid of the process that raised it (0: not raised)."""
        return int(self.words[W_PID])

    def detail(self) -> str:
        """The fault detail of a raised flag."""
        return f"e-stop requested (by process {self.raised_by})"

    def raise_(self):
        """Raise it: the loop faults `estop_request` from its next tick."""
        self.words[W_PID] = os.getpid()
        self.words[W_RAISED] = 1

    def close(self):
        if self.words is not None:
            self.words.release()
            self.words = None
        shm.close(self._seg)
        self._seg = None

    def unlink(self):
        shm.unlink(self.name)


def raise_estop(name: str):
    """Raise the e-stop flag of the loop whose e-stop segment is `name` (its segment_names'
    `estop`); FileNotFoundError when that loop's segments are gone (no run to stop)."""
    flag = EStopFlag.attach(name)
    try:
        flag.raise_()
    finally:
        flag.close()

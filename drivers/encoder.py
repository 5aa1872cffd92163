"""Resolver positions from the 24-bit x4 counters: unwrap across the wrap, scale to rad.

A channel's constants and state are one float64 row (`ENC_*` columns), so that RigIO can keep
every joint's row in one table and convert them all in one compiled call per tick
(drivers.rig_io); `EncoderChannel` is one channel on its own row. Counts are whole numbers,
exact in float64 up to 2^53 (about 10^10 turns).
"""

import math

import numpy as np
from numba import njit

COUNTER_BITS = 24
_MODULO = 1 << COUNTER_BITS
_HALF = 1 << (COUNTER_BITS - 1)

# Row of one channel: rad per count (signed by the direction), the angle at which the
# counters were cleared, the last reading (NaN: none yet), unwrapped counts since clear.
ENC_RAD_PER_COUNT, ENC_ZERO_OFFSET, ENC_LAST, ENC_COUNTS = range(4)
ENC_FIELDS = 4


@njit(cache=True, error_model="numpy", inline="always")
def count_delta(previous: int, current: int) -> int:
    """Signed change between two readings of a wrapping 24-bit counter.

    Valid while the counter moves less than half its range between readings (at 614400
    counts/rev that is 13.6 rev per tick, far beyond any joint speed).
    """
    return ((current - previous + _HALF) % _MODULO) - _HALF


@njit(cache=True, error_model="numpy", inline="always")
def encoder_update(row, raw):
    """Feed a counter reading to a channel's row; returns the joint angle (rad). The first
    reading after power-up clears the channel."""
    if math.isnan(row[ENC_LAST]):
        row[ENC_LAST] = raw
        row[ENC_COUNTS] = 0.0
    row[ENC_COUNTS] += count_delta(int(row[ENC_LAST]), raw)
    row[ENC_LAST] = raw
    return row[ENC_ZERO_OFFSET] + row[ENC_COUNTS] * row[ENC_RAD_PER_COUNT]


class EncoderChannel:
    """One joint's position: unwrapped counts since the counters were cleared, in rad.

    row: where its state lives (a float64 view of ENC_FIELDS entries, e.g. a row of RigIO's
    table); a new one by default.
    """

    def __init__(self, counts_per_rev: int, direction: int = 1, zero_offset: float = 0.0,
                 row: np.ndarray | None = None):
        self.row = np.zeros(ENC_FIELDS) if row is None else row
        self.row[ENC_RAD_PER_COUNT] = direction * 2.0 * math.pi / counts_per_rev
        self.row[ENC_ZERO_OFFSET] = zero_offset
        self.row[ENC_LAST] = math.nan
        self.row[ENC_COUNTS] = 0.0

    @property
    def rad_per_count(self) -> float:
        return float(self.row[ENC_RAD_PER_COUNT])

    @property
    def zero_offset(self) -> float:
        return float(self.row[ENC_ZERO_OFFSET])

    @property
    def counts(self) -> int:
        """Unwrapped counts since clear."""
        return int(self.row[ENC_COUNTS])

    def clear(self, raw: int):
        """Take the present reading as the joint's zero offset (MON30's 'clear encoder')."""
        self.row[ENC_LAST] = raw
        self.row[ENC_COUNTS] = 0.0

    def update(self, raw: int) -> float:
        """Feed a new counter reading; returns the joint angle (rad)."""
        return encoder_update(self.row, int(raw))

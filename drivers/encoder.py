"""Resolver positions from the 24-bit x4 counters: unwrap across the wrap, scale to rad."""

import math

COUNTER_BITS = 24
_MODULO = 1 << COUNTER_BITS
_HALF = 1 << (COUNTER_BITS - 1)


def count_delta(previous: int, current: int) -> int:
    """Signed change between two readings of a wrapping 24-bit counter.

    Valid while the counter moves less than half its range between readings (at 614400
    counts/rev that is 13.6 rev per tick, far beyond any joint speed).
    """
    return ((current - previous + _HALF) % _MODULO) - _HALF


class EncoderChannel:
    """One joint's position: unwrapped counts since the counters were cleared, in rad."""

    def __init__(self, counts_per_rev: int, direction: int = 1, zero_offset: float = 0.0):
        self.rad_per_count = direction * 2.0 * math.pi / counts_per_rev
        self.zero_offset = zero_offset
        self._last = None
        self.counts = 0  # unwrapped counts since clear

    def clear(self, raw: int):
        """Take the present reading as the joint's zero offset (MON30's 'clear encoder')."""
        self._last = raw
        self.counts = 0

    def update(self, raw: int) -> float:
        """Feed a new counter reading; returns the joint angle (rad)."""
        if self._last is None:
            self.clear(raw)
        self.counts += count_delta(self._last, raw)
        self._last = raw
        return self.zero_offset + self.counts * self.rad_per_count

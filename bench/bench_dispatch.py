"""Benchmark of a call into a compiled kernel from Python (no timing assertion anywhere).

    python bench/bench_dispatch.py [--calls N]

Prints the cost of one call (ns, best of seven rounds) of trivial numba kernels taking 1, 5
and 10 float64 arrays, and 5 floats: through numba's dispatcher, which types every argument
on every call, and through the entry point drivers.compiled.Pinned hands out (pinned once for
the same arrays); then a block's call both ways (the pinned one: identity checks, then the
entry point) and the cost of `Pinned.for_args` given new arrays (the miss that a caller
passing new arrays every call pays). An empty Python function call is the floor beside them.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from numba import njit

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.compiled import Pinned  # noqa: E402


# The arguments are unboxed whether or not the kernel reads them.
@njit
def one(a):
    return 0.0


@njit
def five(a, b, c, d, e):
    return 0.0


@njit
def ten(a, b, c, d, e, f, g, h, i, j):
    return 0.0


def nothing(a):
    return a


def best_ns(fn, args, calls: int) -> float:
    best = float("inf")
    for _ in range(7):
        t0 = time.perf_counter_ns()
        for _ in range(calls):
            fn(*args)
        best = min(best, (time.perf_counter_ns() - t0) / calls)
    return best


def pinned(kernel, args):
    pin = Pinned(kernel)
    pin.for_args(args, *args)
    entry, _ = pin.for_args(args, *args)
    return entry


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--calls", type=int, default=200_000)
    n = p.parse_args(argv).calls
    arrays = tuple(np.zeros(4) for _ in range(10))
    floats = (1.0, 2.0, 3.0, 4.0, 5.0)
    cases = [("1 array", one, arrays[:1]), ("5 arrays", five, arrays[:5]),
             ("10 arrays", ten, arrays), ("5 floats", five, floats)]
    print(f"empty Python call: {best_ns(nothing, arrays[:1], n):.0f} ns")
    print(f"{'kernel':<12}{'dispatcher':>12}{'entry point':>13}  (ns per call)")
    for name, kernel, args in cases:
        kernel(*args)
        print(f"{name:<12}{best_ns(kernel, args, n):>12.0f}"
              f"{best_ns(pinned(kernel, args), args, n):>13.0f}")

    entry = pinned(five, arrays[:5])
    a, b, c, d, e = arrays[:5]
    seen = (a, b, c)

    def block_pinned():  # a block's pattern: its three outside arrays recognised, then call
        s_a, s_b, s_c = seen
        if a is not s_a or b is not s_b or c is not s_c:
            raise AssertionError
        return entry(a, b, c, d, e)

    def block_dispatched():  # the same block before: the dispatcher
        return five(a, b, c, d, e)

    print(f"a block's call of a 5-array kernel: {best_ns(block_dispatched, (), n):.0f} ns "
          f"through the dispatcher, {best_ns(block_pinned, (), n):.0f} ns pinned (3 arrays "
          f"recognised by identity)")
    pin = Pinned(five)
    other = np.zeros(4)

    def miss():  # a caller that alternates arrays: for_args gives the dispatcher each time
        pin.for_args((a, b), a, b, c, d, e)
        pin.for_args((a, other), a, other, c, d, e)

    print(f"Pinned.for_args given new arrays (the miss): {best_ns(miss, (), n // 2) / 2:.0f} ns")
    return 0


if __name__ == "__main__":
    sys.exit(main())

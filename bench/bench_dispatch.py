"""Benchmark of a call into a compiled kernel from Python (no timing assertion anywhere).

    python bench/bench_dispatch.py [--calls N]

Prints the cost of one call (ns, best of seven rounds) of trivial numba kernels taking 1, 5
and 10 float64 arrays, and 5 floats: through numba's dispatcher, which types every argument
on every call, and through the entry point of a compiled.calls.Kernel (compiled once for the
declared kinds); then a block's call both ways (the bound one: identity checks of its
outside arrays, then the entry point) and the cost of `Kernel.bind` given a new array (the
kind check that a caller passing new arrays every call pays, per array). An empty Python
function call is the floor beside them.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from numba import njit

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from compiled.calls import FLOAT, Kernel, array  # noqa: E402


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


def bound(kernel, args):
    """The kernel's entry point for the kinds of args (float64 1-D arrays or floats)."""
    names = kernel.py_func.__code__.co_varnames[:len(args)]
    kinds = [array("float64", 1) if isinstance(a, np.ndarray) else FLOAT for a in args]
    k = Kernel(kernel, **dict(zip(names, kinds, strict=True)))
    return k, k.bind(**dict(zip(names, args, strict=True)))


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
              f"{best_ns(bound(kernel, args)[1], args, n):>13.0f}")

    kernel, entry = bound(five, arrays[:5])
    a, b, c, d, e = arrays[:5]
    seen = (a, b, c)

    def block_bound():  # a block's pattern: its three outside arrays recognised, then call
        s_a, s_b, s_c = seen
        if a is not s_a or b is not s_b or c is not s_c:
            raise AssertionError
        return entry(a, b, c, d, e)

    def block_dispatched():  # the same block before: the dispatcher
        return five(a, b, c, d, e)

    print(f"a block's call of a 5-array kernel: {best_ns(block_dispatched, (), n):.0f} ns "
          f"through the dispatcher, {best_ns(block_bound, (), n):.0f} ns bound (3 arrays "
          f"recognised by identity)")
    print(f"Kernel.bind of one new array (its kind checked): "
          f"{best_ns(lambda: kernel.bind(b=b), (), n):.0f} ns")
    return 0


if __name__ == "__main__":
    sys.exit(main())

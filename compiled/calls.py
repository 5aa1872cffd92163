"""Compiled kernels called without numba's per-call dispatch, for declared kinds of argument.

A call from Python into a numba function goes through its dispatcher, which types every
argument and picks a compilation on every call, on top of unboxing them (the cost:
docs/bench.md, "The second round of lockstep speed work"). A tick makes a dozen such calls.
A `Kernel` declares the kind of each of its kernel's arguments (dtype, number of
dimensions, layout, writable; a scalar's type), is compiled once for them and called
through that compilation's entry point (what `Dispatcher.compile` returns), which only
unboxes (docs/bench.md, "Compiled calls").

The entry point trusts its arguments: numba checks an array's item size, not its dtype,
number of dimensions or layout, so an array of another kind would be misread. Every
argument is therefore checked against its declared kind when it is bound (`bind`):
a block binds the arrays it owns once, at its construction or its `bind`, and an array
from outside when it first comes (`rebind`: recognised by identity from then on, the block
keeping a reference to it so that no other array can take its place); an argument of
another kind is refused with a TypeError naming it, its kind and the declared one. numpy
cannot change an array's kind in place except by assigning `.shape` / `.dtype`, `resize()`
or `flags.writeable`; an array so changed must not be passed again to a block that has
bound it.

`array(...)` gives an array kind: layout "C" (C-contiguous), "F" or "A" (any strides);
`readonly=True` for an argument the kernel only reads, which then takes read-only arrays
too (a frame decoded from bytes). The entry point is the same machine code the dispatcher
would run for those kinds: a kind with layout "A" is compiled for any strides, and given
C-contiguous arrays as well.
"""

import inspect

import numpy as np
from numba import boolean, float64, int64, typeof, types

FLOAT, INT, BOOL = float64, int64, boolean

__all__ = ["BOOL", "FLOAT", "INT", "Kernel", "array"]


def array(dtype: str, ndim: int, layout: str = "C", readonly: bool = False) -> types.Array:
    """The kind of an array argument: numpy dtype name, number of dimensions, layout."""
    return types.Array(typeof(np.zeros(1, dtype=dtype)).dtype, ndim, layout,
                       readonly=readonly)


def _kind(value) -> str:
    """What numba would type value as, for a message."""
    try:
        return str(typeof(value))
    except ValueError:
        return type(value).__name__


def _test(kind):
    """value -> whether the entry point compiled for `kind` reads value as it is."""
    if isinstance(kind, types.Array):
        dtype, ndim, layout = np.dtype(kind.dtype.name), kind.ndim, kind.layout
        mutable, aligned = kind.mutable, kind.aligned

        def test(value):
            if type(value) is not np.ndarray or value.ndim != ndim or value.dtype != dtype:
                return False
            f = value.flags
            return ((layout == "A" or (f.c_contiguous if layout == "C" else f.f_contiguous))
                    and (f.writeable or not mutable) and (f.aligned or not aligned))
        return test
    if isinstance(kind, types.Boolean):
        return lambda value: isinstance(value, bool | np.bool_)
    if isinstance(kind, types.Integer):
        return lambda value: isinstance(value, int | np.integer)
    if isinstance(kind, types.Float):
        return lambda value: isinstance(value, int | float | np.integer | np.floating)
    return lambda value: typeof(value) == kind


class Kernel:
    """A numba kernel with the declared kind of each argument, by parameter name."""

    __slots__ = ("dispatcher", "kinds", "_tests", "_entry")

    def __init__(self, dispatcher, **kinds):
        params = list(inspect.signature(dispatcher.py_func).parameters)
        if list(kinds) != params:
            raise TypeError(f"{dispatcher.__name__}: kinds for {list(kinds)}, its arguments "
                            f"are {params}")
        self.dispatcher = dispatcher
        self.kinds = kinds
        self._tests = {name: _test(kind) for name, kind in kinds.items()}
        self._entry = None

    @property
    def entry(self):
        """The entry point for the declared kinds (compiled, or loaded from numba's cache,
        on first use)."""
        if self._entry is None:
            self._entry = self.dispatcher.compile(tuple(self.kinds.values()))
        return self._entry

    def accepts(self, **args) -> bool:
        """Whether each of args (by parameter name) is of its declared kind."""
        return all(self._tests[name](value) for name, value in args.items())

    def rebind(self, names: tuple, seen: tuple, args: tuple) -> tuple:
        """args (of the parameters `names`, in order) once each that is not the very object
        of `seen` at its place has been checked as by `bind`: what a block passes, new
        outside arrays among them, and keeps as `seen` for the next call."""
        tests = self._tests
        for name, old, value in zip(names, seen, args, strict=True):
            if value is not old and not tests[name](value):
                self.bind(**{name: value})
        return args

    def bind(self, **args):
        """The entry point, each of args (by parameter name: the block's own arrays once, an
        outside one when it first comes) refused with a TypeError when not of its declared
        kind."""
        tests = self._tests
        for name, value in args.items():
            if not tests[name](value):
                raise TypeError(f"{self.dispatcher.__name__}: argument {name} is "
                                f"{_kind(value)}, expected {self.kinds[name]}")
        return self._entry or self.entry

"""numba's disk cache, keyed per kernel by its own module and the modules it reaches.

numba keeps a cached function's machine code with a stamp of the function's own source file
(a content hash) and the hash of its bytecode: a kernel is compiled again when its own
module changes. A kernel's machine code also holds the helpers it calls or inlines from
other modules, and the global constants it reads from them, frozen at compilation; editing
one of those (drivers/encoder.py's `encoder_update`, inlined into drivers/rig_io.py's
kernels) leaves numba's stamp as it was, and the old code would be loaded.

The locators here are numba's own (the same cache directories and file names: a cache
directory given by NUMBA_CACHE_DIR, else the module's `__pycache__`, else the user-wide
one) with another source stamp: the hash of the kernel's own file, of the file of every
compiled function it reaches (through the global names its code loads, a module's
attributes included, recursively) and of the values of the global constants those read. A
kernel is thus compiled again when anything compiled into it changes, and only then: an
edit of drivers/encoder.py recompiles the kernels that reach `encoder_update`, not the
others. A global name that is not bound yet when the kernel is decorated (a helper defined
further down its module) stands for every compiled function its module has imported.

numba takes locator classes from its setting NUMBA_CACHE_LOCATOR_CLASSES (the package's
`__init__` puts these first there), not from a private hook; the stamp is what numba's
locator interface (`get_source_stamp`) asks of a locator. The stamp is taken when a kernel
is decorated, as numba's is.
"""

import builtins
import dis
import functools
import hashlib
import inspect
import os
import types

import numpy as np
from numba.core.caching import (
    InTreeCacheLocator,
    UserProvidedCacheLocator,
    UserWideCacheLocator,
)
from numba.core.dispatcher import Dispatcher
from numba.core.extending import _Intrinsic

_CONSTANT_TYPES = (bool, int, float, complex, str, bytes, np.generic, np.ndarray, tuple)


@functools.cache
def _file_hash(path: str, mtime_ns: int, size: int) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def file_hash(path: str) -> str:
    """sha256 of a file's contents (read again when its mtime or size changes)."""
    st = os.stat(path)
    return _file_hash(path, st.st_mtime_ns, st.st_size)


def _global_loads(code) -> tuple[set, set]:
    """(global names code loads, attribute names it loads), its nested code included."""
    names, attrs = set(), set()
    for ins in dis.get_instructions(code):
        if ins.opname in ("LOAD_GLOBAL", "LOAD_NAME"):
            names.add(ins.argval)
        elif ins.opname in ("LOAD_ATTR", "LOAD_METHOD"):
            attrs.add(ins.argval)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            n, a = _global_loads(const)
            names |= n
            attrs |= a
    return names, attrs


def _compiled_function(value):
    """The Python function behind a numba function or intrinsic, else None."""
    if isinstance(value, Dispatcher):
        return value.py_func
    if isinstance(value, _Intrinsic):
        return value._defn
    return None


def _constant(value) -> bytes | None:
    """What numba freezes of a global constant, as bytes; None for anything else."""
    if isinstance(value, np.ndarray):
        return repr((value.dtype.str, value.shape)).encode() + value.tobytes()
    if isinstance(value, _CONSTANT_TYPES):
        return repr(value).encode()
    return None


def reached(py_func) -> tuple[set, dict]:
    """(source files, global constants by 'file:name') of py_func and of every compiled
    function it reaches."""
    files, constants = set(), {}
    seen, todo = set(), [py_func]
    while todo:
        f = todo.pop()
        if id(f) in seen:
            continue
        seen.add(id(f))
        try:
            path = inspect.getfile(f)
        except TypeError:  # a builtin: nothing of ours
            continue
        files.add(path)
        g = getattr(f, "__globals__", {})
        names, attrs = _global_loads(f.__code__)
        unbound = False
        for name in names:
            if name not in g:
                unbound = unbound or not hasattr(builtins, name)
                continue
            value = g[name]
            if isinstance(value, types.ModuleType):
                found = [getattr(value, a) for a in attrs if hasattr(value, a)]
                todo.extend(fn for fn in map(_compiled_function, found) if fn is not None)
                constants.update((f"{path}:{name}.{a}", c) for a, c in (
                    (a, _constant(getattr(value, a))) for a in attrs if hasattr(value, a))
                    if c is not None)
                continue
            fn = _compiled_function(value)
            if fn is not None:
                todo.append(fn)
                continue
            c = _constant(value)
            if c is not None:
                constants[f"{path}:{name}"] = c
        if unbound:  # defined later in its module: whatever that module imported
            todo.extend(fn for fn in map(_compiled_function, list(g.values()))
                        if fn is not None)
    return files, constants


def source_stamp(py_func) -> str:
    """The hash of everything compiled into py_func's machine code that is not its bytecode
    (module docstring)."""
    files, constants = reached(py_func)
    h = hashlib.sha256()
    for path in sorted(files):
        h.update(f"{path}\0{file_hash(path)}\0".encode())
    for key in sorted(constants):
        h.update(key.encode() + b"\0" + constants[key] + b"\0")
    return h.hexdigest()


class _ReachedStamp:
    """A locator whose source stamp covers what the kernel reaches (module docstring)."""

    def __init__(self, py_func, py_file):
        super().__init__(py_func, py_file)
        self._py_func = py_func

    def get_source_stamp(self):
        return source_stamp(self._py_func)


class UserDirLocator(_ReachedStamp, UserProvidedCacheLocator):
    """numba's locator for NUMBA_CACHE_DIR, stamped by what the kernel reaches."""


class InTreeLocator(_ReachedStamp, InTreeCacheLocator):
    """numba's locator for the module's `__pycache__`, stamped by what the kernel reaches."""


class UserWideLocator(_ReachedStamp, UserWideCacheLocator):
    """numba's user-wide locator, stamped by what the kernel reaches."""

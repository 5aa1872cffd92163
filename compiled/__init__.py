"""Compiled calls: the lowest layer, importing nothing of the project.

* `compiled.calls`: a numba kernel compiled once for the kinds of arguments it declares
  (`Kernel`), called through its entry point without numba's per-call dispatch, every
  argument checked against its declared kind when it is bound.
* `compiled.cache`: numba's disk cache keyed per kernel by its own module and every module
  it inlines or calls.

Importing this package (hil, drivers and firmware_sim import it first, in their
`__init__`) puts the cache locators of `compiled.cache` in NUMBA_CACHE_LOCATOR_CLASSES,
numba's setting for them, before any kernel of the project is decorated; numba itself is
not imported here (hil.client's lab scripts import hil without needing it). The setting is
an environment variable, so the processes a run starts (the loop child, `hil sim`, sweep
workers) inherit it; each of them must be able to import this package, as they do.
"""

import os
import sys

LOCATORS = ("compiled.cache.UserDirLocator", "compiled.cache.InTreeLocator",
            "compiled.cache.UserWideLocator", "IPythonCacheLocator", "ZipCacheLocator")


def _use_locators():
    given = [c for c in os.environ.get("NUMBA_CACHE_LOCATOR_CLASSES", "").split(",") if c]
    if given[:len(LOCATORS)] != list(LOCATORS):
        os.environ["NUMBA_CACHE_LOCATOR_CLASSES"] = ",".join(
            [*LOCATORS, *(c for c in given if c not in LOCATORS)])
        if "numba" in sys.modules:  # numba read its settings when imported: again
            from numba.core import config

            config.reload_config()


_use_locators()

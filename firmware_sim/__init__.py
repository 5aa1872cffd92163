"""The software stand-in of the rig."""

import compiled  # noqa: F401 - first: numba's cache keyed by what each kernel reaches

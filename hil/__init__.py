"""The HIL controller service for the dual-arm planar direct-drive rig."""

import compiled  # noqa: F401 - first: numba's cache keyed by what each kernel reaches

__version__ = "0.1.0"

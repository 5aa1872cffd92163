"""The HIL controller service for the dual-arm planar direct-drive rig."""

__version__ = "0.1.0"

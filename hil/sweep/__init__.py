"""Batch sweeps of lockstep runs on Dask distributed: `hil sweep SPEC` (docs/sweep.md)."""

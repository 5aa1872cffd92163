"""The real-time loop process and its shared memory: symbol table, trace ring, triggers,
live parameters, run states, the trace recorder (docs/loop.md)."""

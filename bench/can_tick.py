"""Benchmark of one tick of four CiA-402 drives through python-can-remote (no assertion).

    python bench/can_tick.py [--ticks N] [--period S]

Starts `hil sim --drives cia402`, connects the rig's drivers to it (drivers.connect), enables
the four drives at zero torque and times, tick after tick at `--period` (s, 2 ms by
default), first `RigIO.write` (the four RPDOs, SYNC, the wait for the four TPDOs, then the I/O
bridge's exchange over its pty), then `Cia402Chain.sync` alone (the CAN part). Prints one
JSON line: median, p99 and maximum in microseconds of each, and the share of ticks longer
than 1 ms and than 2 ms. The rig's control period for CAN drives
(`drivers.rig.CAN_REMOTE_PERIOD_S`) is stated from this figure (docs/wire.md).
"""

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.connect import open_rig_io, rig_from_connection  # noqa: E402
from hil.standin import SimProcess  # noqa: E402


def paced(fn, ticks: int, period_s: float) -> np.ndarray:
    """fn() once per period (absolute deadlines); each call's duration, s."""
    out = np.empty(ticks)
    due = time.monotonic()
    for k in range(ticks):
        due += period_s
        t0 = time.perf_counter()
        fn()
        out[k] = time.perf_counter() - t0
        left = due - time.monotonic()
        if left > 0:
            time.sleep(left)
        else:
            due = time.monotonic()  # a long tick: no burst to catch up
    return out


def figures(samples: np.ndarray) -> dict:
    us = samples * 1e6
    return {"p50_us": float(np.percentile(us, 50)), "p99_us": float(np.percentile(us, 99)),
            "max_us": float(us.max()), "over_1ms": float(np.mean(samples > 1e-3)),
            "over_2ms": float(np.mean(samples > 2e-3))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--ticks", type=int, default=5000, help="ticks per measurement (5000)")
    p.add_argument("--period", type=float, default=2e-3, help="tick period, s (0.002)")
    args = p.parse_args(argv)
    with SimProcess(["--drives", "cia402"]) as sim:
        io = open_rig_io(rig_from_connection(sim.connection), sim.connection,
                         period_s=args.period)
        try:
            io.configure()
            io.start()
            io.enable()
            zero = np.zeros((2, 2))
            paced(lambda: io.write(zero), 200, args.period)  # warm-up
            write = paced(lambda: io.write(zero), args.ticks, args.period)
            sync = paced(io.cia402.sync, args.ticks, args.period)
            io.disable()
        finally:
            io.close()
    print(json.dumps({"ticks": args.ticks, "period_s": args.period,
                      "rig_io_write": figures(write), "cia402_sync": figures(sync),
                      "missed_tpdo_waits": io.cia402.stats["missed"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

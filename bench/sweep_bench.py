"""Benchmark of the sweep engine (no timing assertion anywhere).

    python bench/sweep_bench.py [--points N] [--duration S] [--workers 1,2]

For each worker count: a LocalCluster of that many worker processes (hil.sweep.engine, as
`hil sweep` makes it), one warm-up point per worker (each worker loads the compiled kernels
once), then N points of a `--duration` s lockstep run of the fig. 5-47 (a) setup (one seed
each, so no two are the same point). Prints the points per second, the wall time per point
as the sweep sees it (the timed wall times the workers over the points), the run's own wall
time in the worker (`time_run_s`, run_setup alone), and the engine's overhead per point (the
first minus the second) as a share of the run; with two counts, the speed-up.
"""

import argparse
import statistics
import sys
import time
import tomllib
from contextlib import ExitStack
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from hil.experiment.software import software_version  # noqa: E402
from hil.sweep.engine import check_workers, open_client, run_tasks  # noqa: E402
from hil.sweep.point import make_task  # noqa: E402
from hil.sweep.spec import SweepSpec  # noqa: E402
from hil.sweep.version import point_key  # noqa: E402

BASE = ROOT / "examples" / "thesis" / "fig5-47-a-full-gain-no-predictor.toml"


def spec(seeds, duration_s: float) -> SweepSpec:
    return SweepSpec("bench", tomllib.loads(BASE.read_text()), [], ([], []), list(seeds),
                     ["path_deviation_m"], [], None, duration_s)


def tasks(seeds, duration_s, version) -> list[dict]:
    s = spec(seeds, duration_s)
    return [make_task(s, p, point_key(p.setup, duration_s, version), version)
            for p in s.points()]


def measure(workers: int, n: int, duration_s: float) -> dict:
    version = software_version()
    warm = tasks(range(10_000, 10_000 + workers), duration_s, version)
    timed = tasks(range(n), duration_s, version)
    with ExitStack() as stack:
        client = open_client(stack, workers, None, None)
        check_workers(client, version)
        run_tasks(client, warm, lambda row: None)
        rows = []
        t0 = time.perf_counter()
        run_tasks(client, timed, rows.append)
        wall = time.perf_counter() - t0
    assert all(r["state"] == "done" for r in rows), [r["fault_detail"] for r in rows]
    run_s = statistics.mean(r["time_run_s"] for r in rows)
    per_point = wall * workers / n
    return {"workers": workers, "points": n, "wall_s": wall, "points_per_s": n / wall,
            "per_point_s": per_point, "run_s": run_s, "overhead_s": per_point - run_s,
            "overhead_share": (per_point - run_s) / run_s}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--points", type=int, default=8, help="timed points per worker count")
    p.add_argument("--duration", type=float, default=3.0, help="simulated seconds per point")
    p.add_argument("--workers", default="1,2", help="worker counts, comma separated")
    args = p.parse_args()
    results = [measure(int(w), args.points, args.duration) for w in args.workers.split(",")]
    print(f"{args.points} points of a {args.duration:g} s lockstep run (fig. 5-47 a) per count")
    print(f"{'workers':>7} {'points/s':>9} {'wall/point':>11} {'run':>8} {'overhead':>9} "
          f"{'share':>7}")
    for r in results:
        print(f"{r['workers']:>7} {r['points_per_s']:>9.3f} {r['per_point_s']:>10.3f}s "
              f"{r['run_s']:>7.3f}s {r['overhead_s'] * 1e3:>7.1f}ms "
              f"{r['overhead_share'] * 100:>6.1f}%")
    if len(results) >= 2:
        print(f"speed-up {results[-1]['workers']} vs {results[0]['workers']} workers: "
              f"{results[-1]['points_per_s'] / results[0]['points_per_s']:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())

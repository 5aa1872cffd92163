"""`hil sweep SPEC [--workers N] [--scheduler ADDRESS] [--out DIR]`: run every point of a sweep
spec (hil.sweep.spec) as a lockstep run on Dask distributed (hil.sweep.engine) into DIR
(hil.sweep.results); `hil sweep plot DIR --metric M --x AXIS [--y AXIS]` draws it
(hil.sweep.plot). docs/sweep.md.

Exit codes: 0 every point has its row (a point that faulted included), 2 the spec, a point or
a worker refused (nothing runs), 130 interrupted (the rows written stay; the next call runs
only the missing points)."""

import argparse
import json
import sys
import time
from contextlib import ExitStack
from pathlib import Path

from distributed.security import Security

from hil.errors import SetupInvalid
from hil.experiment.software import software_version
from hil.sweep.engine import WorkersRefused, check_workers, dashboard_of, open_client, run_tasks
from hil.sweep.point import make_task
from hil.sweep.progress import Progress
from hil.sweep.results import Results
from hil.sweep.spec import load_spec
from hil.sweep.version import point_key, version_text

ROW_COLUMNS = ("state", "fault", "fault_detail")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hil sweep", description=__doc__.splitlines()[0],
                                epilog="hil sweep plot DIR --help: the plots")
    p.add_argument("spec", help="the sweep spec (TOML)")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes of the local cluster (default: one per core)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing Dask scheduler (tls://host:8786, or tcp://127.0.0.1:PORT "
                        "through an SSH tunnel) instead of the local cluster")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="the output directory (default: sweeps/<the spec's name>)")
    p.add_argument("--tls-ca-file", default=None, help="TLS: the cluster's CA certificate")
    p.add_argument("--tls-cert", default=None, help="TLS: this client's certificate")
    p.add_argument("--tls-key", default=None, help="TLS: this client's private key")
    p.add_argument("--json", action="store_true",
                   help="end with one JSON line on stdout: points, run, skipped, failed, out")
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "plot":
        from hil.sweep.plot import main as plot_main  # matplotlib only for the plots
        return plot_main(argv[1:])
    args = _parser().parse_args(argv)
    if args.workers is not None and args.workers < 1:
        return _refuse(args.spec, [("--workers", f"must be at least 1, got {args.workers}")])
    if args.workers is not None and args.scheduler is not None:
        return _refuse(args.spec, [("--workers", "the cluster at --scheduler has its own "
                                                 "workers")])
    try:
        spec = load_spec(args.spec)
        points = spec.points()
    except SetupInvalid as exc:
        return _refuse(args.spec, [(e.field, e.reason) for e in exc.errors])
    security = _security(args)
    version = software_version()
    keys = [point_key(p.setup, spec.duration_s, version) for p in points]
    out = Path(args.out) if args.out else Path("sweeps") / spec.name
    results = Results(out)
    results.write_spec({"spec": str(Path(args.spec).resolve()), "name": spec.name,
                        "axes": spec.axes, "grid_axes": [a for a, _ in spec.grid],
                        "sampled_axes": list(spec.sampled[0]), "seeds": spec.seeds,
                        "metrics": spec.metrics,
                        "claim": spec.claim, "duration_s": spec.duration_s,
                        "version": version, "points": len(points)})
    columns = [*ROW_COLUMNS, *spec.metrics,
               *(("claim_value", "claim_passed") if spec.claim else ()),
               "time_run_s", "time_task_s", "time_done_unix"]
    todo, seen = [], set()
    for p, key in zip(points, keys, strict=True):
        if key in results.done or key in seen:
            continue
        seen.add(key)
        todo.append(make_task(spec, p, key, version))
    skipped = len(points) - len(todo)
    print(f"hil sweep: {spec.name}: {len(points)} points ({len(spec.axes)} axes, "
          f"{len(spec.seeds)} seeds), {skipped} done before, {len(todo)} to run; "
          f"{version_text(version)}", file=sys.stderr)
    progress = Progress(len(points), skipped)
    ran = failed = 0
    code = 0
    t0 = time.monotonic()

    def on_row(row: dict):
        nonlocal ran, failed
        results.add(row)
        ran += 1
        failed += row["state"] != "done"
        progress.add(row["state"] != "done")

    try:
        if todo:
            with ExitStack() as stack:
                client = open_client(stack, args.workers, args.scheduler, security)
                n = check_workers(client, version)
                link = dashboard_of(client)
                print(f"hil sweep: {n} workers" + (f", dashboard {link}" if link else "")
                      + ("; the points wait for one to join" if n == 0 else ""),
                      file=sys.stderr)
                progress.start()
                run_tasks(client, todo, on_row)
    except WorkersRefused as exc:
        print(f"hil sweep: {exc}", file=sys.stderr)
        code = 2
    except KeyboardInterrupt:
        print(f"\nhil sweep: interrupted; {ran} points written this call, the next call runs "
              "the rest", file=sys.stderr)
        code = 130
    except OSError as exc:  # the scheduler cannot be reached, a port cannot be had
        where = f"--scheduler {args.scheduler}" if args.scheduler else "the local cluster"
        print(f"hil sweep: {where}: {exc}", file=sys.stderr)
        code = 2
    finally:
        results.close()
        n_rows = results.write_tables(points, keys, columns)
    progress.show(final=True)
    wall = time.monotonic() - t0
    where = f"in {out}/results.parquet (.csv)" if n_rows else f"written ({out})"
    print(f"hil sweep: {n_rows}/{len(points)} points {where}: {ran} run now in {wall:.1f} s, "
          f"{skipped} done before, {failed} failed", file=sys.stderr)
    if args.json:
        print(json.dumps({"points": len(points), "run": ran, "skipped": skipped,
                          "failed": failed, "rows": n_rows, "wall_s": wall, "out": str(out),
                          "code": code}))
    return code


def _security(args) -> Security | None:
    if not (args.tls_ca_file or args.tls_cert or args.tls_key):
        return None
    return Security(tls_ca_file=args.tls_ca_file, tls_client_cert=args.tls_cert,
                    tls_client_key=args.tls_key, require_encryption=True)


def _refuse(spec: str, errors) -> int:
    print(f"hil sweep: {spec}: refused, nothing runs:", file=sys.stderr)
    for field, reason in errors:
        print(f"  {field}: {reason}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())

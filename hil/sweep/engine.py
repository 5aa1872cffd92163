"""The sweep's engine is Dask distributed: a LocalCluster of worker processes on this machine
(one per core, one thread each, BLAS and numba threads 1) unless `scheduler` names an existing
cluster's scheduler. Every worker must run the sweep's software (hil.sweep.version): the
workers there at the start are asked (Client.run) and the sweep is refused if one differs;
a worker joining later refuses the point itself (hil.sweep.point.VersionMismatch), which ends
the sweep with the same refusal. Points go out as tasks (Client.submit, keyed by the point's
key) and come back in the order they finish (distributed.as_completed); each row is written
when it comes (hil.sweep.results), so an interrupted sweep keeps every finished point. The
points of a worker that dies are rerun by Dask on the others; a point whose workers died
too often (Dask's KilledWorker) is recorded as that point's fault."""

import logging
import os
from collections.abc import Callable
from contextlib import ExitStack

from distributed import Client, KilledWorker, LocalCluster, as_completed
from distributed.security import Security

from hil.errors import HilError
from hil.experiment.software import software_version
from hil.sweep.point import VersionMismatch, lost_row, run_point
from hil.sweep.version import version_text

# One thread per worker and none more below it: a point is one single-threaded lockstep run.
WORKER_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
              "NUMBA_NUM_THREADS": "1"}


class WorkersRefused(HilError):
    """Workers whose project version or commit differs from the sweep's."""


def default_workers() -> int:
    """One worker per core this process may use."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else \
        (os.cpu_count() or 1)


def open_client(stack: ExitStack, workers: int | None, scheduler: str | None,
                security: Security | None) -> Client:
    """A client of a new LocalCluster (`workers` processes on 127.0.0.1: its plain TCP
    transport is unauthenticated, so it listens on no other interface) or of the scheduler
    at `scheduler`."""
    if scheduler is not None:
        return stack.enter_context(Client(scheduler, security=security, timeout="30s"))
    # The scheduler's HTTP server runs in any case (health, metrics; the dashboard with
    # bokeh): on a free port, so that two sweeps on one machine do not meet.
    cluster = stack.enter_context(LocalCluster(
        n_workers=workers or default_workers(), threads_per_worker=1, processes=True,
        host="127.0.0.1", dashboard_address=":0", env=dict(WORKER_ENV),
        silence_logs=logging.ERROR))
    return stack.enter_context(Client(cluster))


def dashboard_of(client: Client) -> str | None:
    """The Dask dashboard's address: None when the scheduler serves no HTTP or has no bokeh
    (which draws the dashboard; without it the HTTP server has only health and metrics)."""
    if "dashboard" not in client.scheduler_info(n_workers=0).get("services", {}):
        return None
    scheduler = client.get_versions(packages=["bokeh"])["scheduler"]["packages"]
    if scheduler.get("bokeh") is None:
        return None
    return client.dashboard_link


def check_workers(client: Client, version: dict) -> int:
    """The number of workers, all on `version`; WorkersRefused naming the others."""
    theirs = client.run(software_version)
    wrong = {w: v for w, v in theirs.items() if v != version}
    if wrong:
        raise WorkersRefused(
            f"workers on other software than this sweep ({version_text(version)}): "
            + "; ".join(f"{w} runs {version_text(v)}" for w, v in sorted(wrong.items()))
            + ". Start them from the same commit, with no local changes")
    return len(theirs)


def run_tasks(client: Client, tasks: list[dict], on_row: Callable[[dict], None]):
    """Run `tasks` (hil.sweep.point.run_point's) and give each row to `on_row` as it comes.
    WorkersRefused if a worker on other software took one."""
    futures = {client.submit(run_point, t, key=f"hil-point-{t['key']}", pure=False): t
               for t in tasks}
    try:
        for future in as_completed(futures):
            task = futures[future]
            try:
                row = future.result()
            except KilledWorker as exc:
                row = lost_row(task, f"the workers running it died too often ({exc})")
            except VersionMismatch as exc:
                raise WorkersRefused(f"a worker joined on other software: {exc}") from None
            future.release()
            on_row(row)
    finally:
        client.cancel(list(futures))

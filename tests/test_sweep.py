"""`hil sweep` as a user runs it, on real Dask clusters: the same small sweep on a local cluster
of two workers and on a `dask scheduler` with two `dask worker` processes on 127.0.0.1 gives the
same table (lockstep is deterministic for a seed) apart from the timing columns; a worker killed
mid-sweep leaves no point undone; an interrupted sweep keeps its rows and the next call runs
only the missing points; a bad axis path or value is refused before anything runs."""

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time

import pyarrow.parquet as pq
import pytest
from distributed import Client
from test_run_cli import ROOT, env

from hil.sweep.point import TIMING_COLUMNS
from hil.sweep.spec import load_spec

pytestmark = pytest.mark.timeout(600)

BASE = ROOT / "examples" / "thesis" / "fig5-47-a-full-gain-no-predictor.toml"


def spec_text(gains, filters=None, duration_s=0.3, stiffness=None) -> str:
    """A spec over the observer's share and its cut-off (or the stiffness K) of a short run of
    the fig. 5-47 setup."""
    second = ("observer.filter_hz", filters) if stiffness is None else \
        ("controller.K", stiffness)
    return f"""
base = "{BASE}"
duration_s = {duration_s}
metrics = ["path_deviation_m", "final_error_m", "saturated_ticks", "left.peak_speed_mps"]

[[axes]]
path = "observer.gain"
values = {json.dumps(gains)}

[[axes]]
path = "{second[0]}"
values = {json.dumps(second[1])}

[claim]
path_deviation_max_m = 0.01
"""


def write_spec(tmp_path, name, text):
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return path


def sweep_cmd(spec, out, *args):
    return [sys.executable, "-m", "hil", "sweep", str(spec), "--out", str(out), "--json",
            *map(str, args)]


def hil_sweep(spec, out, *args, timeout=400) -> tuple[int, dict | None, str]:
    done = subprocess.run(sweep_cmd(spec, out, *args), capture_output=True, text=True,
                          env=env(), cwd=ROOT, timeout=timeout)
    line = done.stdout.strip().splitlines()[-1] if done.stdout.strip() else None
    return done.returncode, None if line is None else json.loads(line), done.stderr


def table(out) -> list[dict]:
    """The results' rows sorted by point key, without the timing columns."""
    rows = pq.read_table(out / "results.parquet").to_pylist()
    return sorted(({k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows),
                  key=lambda r: r["key"])


def journal_keys(out) -> list[str]:
    path = out / "points.jsonl"
    if not path.exists():
        return []
    return [json.loads(line)["key"] for line in path.read_text().splitlines() if line]


def start(args, root=ROOT) -> subprocess.Popen:
    """`python -m dask ARGS` importing `hil` from `root` (`-m` puts the working directory
    first on the path)."""
    environ = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.Popen([sys.executable, "-m", "dask", *args], env=environ,
                            cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            process_group=0)


def stop(proc: subprocess.Popen):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(30)


def wait_workers(address: str, n: int, timeout: float = 240) -> list[str]:
    with Client(address, timeout="30s") as client:
        client.wait_for_workers(n, timeout=timeout)
        return sorted(client.scheduler_info(n_workers=-1)["workers"])


def start_worker(scheduler_file, root=ROOT) -> subprocess.Popen:
    return start(["worker", "--scheduler-file", str(scheduler_file), "--nthreads", "1",
                  "--nworkers", "1", "--host", "127.0.0.1", "--no-dashboard"], root)


def start_scheduler(scheduler_file) -> tuple[subprocess.Popen, str]:
    """A `dask scheduler` on 127.0.0.1 (a free port) and its address."""
    proc = start(["scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                  "--scheduler-file", str(scheduler_file)])
    end = time.monotonic() + 120
    while not scheduler_file.exists() or not scheduler_file.read_text().strip():
        if proc.poll() is not None or time.monotonic() > end:
            stop(proc)
            raise AssertionError("dask scheduler wrote no scheduler file")
        time.sleep(0.1)
    return proc, json.loads(scheduler_file.read_text())["address"]


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    """A `dask scheduler` and two `dask worker` processes on 127.0.0.1 (free ports): the
    scheduler's address and its scheduler file; every process of it killed at the end."""
    scheduler_file = tmp_path_factory.mktemp("cluster") / "scheduler.json"
    scheduler, address = start_scheduler(scheduler_file)
    procs = [scheduler]
    try:
        procs += [start_worker(scheduler_file) for _ in range(2)]
        wait_workers(address, 2)
        yield address, scheduler_file
    finally:
        for p in procs:
            stop(p)


def test_latin_hypercube_puts_one_sample_in_each_stratum_of_every_axis(tmp_path):
    def samples(seed):
        spec = load_spec(write_spec(tmp_path, f"lhs{seed}", f"""
base = "{BASE}"
[sample]
method = "lhs"
n = 5
seed = {seed}
[[axes]]
path = "observer.filter_hz"
between = [5.0, 80.0]
scale = "log"
[[axes]]
path = "observer.gain"
between = [0.5, 1.0]
"""))
        return [(p.values["observer.filter_hz"], p.values["observer.gain"])
                for p in spec.points()]

    got = samples(3)
    assert len(got) == 5
    # Stratum k of n: [k/n, (k+1)/n) of the axis's range, in log for a log axis.
    hz = sorted(int(5 * (math.log(f) - math.log(5.0)) / (math.log(80.0) - math.log(5.0)))
                for f, _ in got)
    gain = sorted(int(5 * (g - 0.5) / 0.5) for _, g in got)
    assert hz == gain == [0, 1, 2, 3, 4]
    assert samples(3) == got and samples(4) != got


def test_matrix_entries_set_their_mirror_and_index_paths_one_entry(tmp_path):
    spec = load_spec(write_spec(tmp_path, "matrix", f"""
base = "{BASE}"
[[axes]]
path = "controller.K_xy"
values = [10.0]
[[axes]]
path = "controller.B_yy"
values = [20.0]
[[axes]]
path = "phases[0].left[1]"
values = [0.2]
"""))
    (point,) = spec.points()
    c = point.setup["controller"]
    assert c["K"] == [[64.0, 10.0], [10.0, 64.0]]  # the base's isotropic 64 N/m
    assert c["B"] == [[16.0, 0.0], [0.0, 20.0]]
    assert point.setup["phases"][0]["left"] == [-0.12, 0.2]


def test_bad_axis_path_and_value_refused_before_anything_runs(tmp_path):
    out = tmp_path / "out"
    # A misspelt key, and a share of 1.5: refused by the setup models' first stage, each
    # named by its path, with the point it is in.
    first = write_spec(tmp_path, "first", spec_text([0.5, 1.5], [20.0]).replace(
        'path = "observer.filter_hz"', 'path = "observer.filter_hzz"'))
    code, _, err = hil_sweep(first, out)
    assert code == 2, err
    assert "observer.filter_hzz: unknown key (known here: enabled, filter_hz, gain)" in err
    assert "observer.gain: must be in [0, 1], got 1.5 (point 1: observer.gain = 1.5" in err
    assert "workers" not in err and not out.exists()
    # The second stage: a 600 Hz cut-off (Nyquist 500 Hz at 1 ms), and M's off-diagonal entry
    # of 2 kg, set with its mirror on the base's isotropic 1 kg: [[1, 2], [2, 1]] is not
    # positive definite.
    second = write_spec(tmp_path, "second", spec_text([1.0], [20.0, 600.0]).replace(
        'path = "observer.gain"\nvalues = [1.0]', 'path = "controller.M_xy"\nvalues = [2.0]'))
    code, _, err = hil_sweep(second, out)
    assert code == 2, err
    assert ("observer.filter_hz: cut-off 600.0 Hz must be below the Nyquist frequency 500 Hz "
            "of the period (point 1: controller.M_xy = 2, observer.filter_hz = 600") in err, err
    assert "controller.M: must be positive definite, got eigenvalues [-1.0, 3.0]" in err, err
    assert "workers" not in err and not out.exists()


def test_a_worker_on_other_software_is_refused_before_anything_runs(tmp_path):
    # The worker imports `hil` from a copy outside any git checkout: no commit, so another
    # version than this tree's.
    shutil.copytree(ROOT / "hil", tmp_path / "copy" / "hil",
                    ignore=shutil.ignore_patterns("__pycache__"))
    scheduler_file = tmp_path / "scheduler.json"
    scheduler, address = start_scheduler(scheduler_file)
    worker = None
    try:
        worker = start_worker(scheduler_file, tmp_path / "copy")
        wait_workers(address, 1)
        spec = write_spec(tmp_path, "other", spec_text([1.0], [20.0]))
        code, result, err = hil_sweep(spec, tmp_path / "out", "--scheduler", address)
    finally:
        for p in (worker, scheduler):
            if p is not None:
                stop(p)
    assert code == 2, err
    assert "workers on other software than this sweep" in err, err
    assert "runs 0.1.0 @ no git" in err, err
    assert result["run"] == 0 and not journal_keys(tmp_path / "out"), result


def test_local_cluster_and_dask_scheduler_give_the_same_table(tmp_path, cluster):
    # K = 200 kN/m drives the left arm into a joint fault: those points are rows too.
    spec = write_spec(tmp_path, "same", spec_text([0.5, 1.0], stiffness=[64.0, 200000.0]))
    code, local, err = hil_sweep(spec, tmp_path / "local", "--workers", 2)
    assert code == 0, err
    assert local["run"] == 4 and local["rows"] == 4, local
    code, remote, err = hil_sweep(spec, tmp_path / "remote", "--scheduler", cluster[0])
    assert code == 0, err
    assert remote["run"] == 4, remote
    a, b = table(tmp_path / "local"), table(tmp_path / "remote")
    assert a == b
    assert {(r["observer.gain"], r["controller.K"]) for r in a} == {
        (0.5, 64.0), (0.5, 200000.0), (1.0, 64.0), (1.0, 200000.0)}
    for r in a:
        stiff = r["controller.K"] > 64.0
        assert r["state"] == ("faulted" if stiff else "done"), r
        assert (r["fault"] in ("joint_limit", "joint_velocity")) == stiff, r
        assert r["fault_detail"].startswith("left joint") if stiff else r["fault_detail"] is None
    assert len({r["path_deviation_m"] for r in a}) == 4  # the axes reach the runs
    assert all(r["claim_passed"] == (r["path_deviation_m"] <= 0.01) for r in a)
    assert local["failed"] == remote["failed"] == 2
    timing = pq.read_table(tmp_path / "local" / "results.parquet").to_pylist()
    assert all(r["time_run_s"] > 0 and r["time_task_s"] >= r["time_run_s"] for r in timing)


def test_interrupted_sweep_resumes_with_the_missing_points(tmp_path, cluster):
    spec = write_spec(tmp_path, "resume", spec_text([0.25, 0.5, 0.75, 1.0], [10.0, 40.0],
                                                    duration_s=0.4))
    out = tmp_path / "out"
    proc = subprocess.Popen(sweep_cmd(spec, out, "--scheduler", cluster[0]),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env(), cwd=ROOT, process_group=0)
    try:
        end = time.monotonic() + 300
        while len(journal_keys(out)) < 2:
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < end, "no two points written"
            time.sleep(0.02)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    first = journal_keys(out)
    assert len(first) == len(set(first)) and 2 <= len(first) < 8, first
    code, second, err = hil_sweep(spec, out, "--scheduler", cluster[0])
    assert code == 0, err
    assert second["skipped"] == len(first) and second["run"] == 8 - len(first), second
    keys = journal_keys(out)
    assert len(keys) == len(set(keys)) == 8
    assert len(table(out)) == 8


def test_a_worker_killed_mid_sweep_leaves_every_point_done(tmp_path, cluster):
    address, scheduler_file = cluster
    before = wait_workers(address, 2)
    doomed = start_worker(scheduler_file)
    try:
        wait_workers(address, 3)
        spec = write_spec(tmp_path, "kill", spec_text([0.5, 1.0], [10.0, 20.0, 40.0],
                                                      duration_s=0.5))
        out = tmp_path / "out"
        proc = subprocess.Popen(sweep_cmd(spec, out, "--scheduler", address),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env=env(), cwd=ROOT)
        end = time.monotonic() + 300
        while not journal_keys(out):
            assert proc.poll() is None, proc.communicate()[1]
            assert time.monotonic() < end
            time.sleep(0.02)
        assert doomed.poll() is None
        stop(doomed)  # the nanny and its worker: gone mid-task
        stdout, err = proc.communicate(timeout=300)
    finally:
        stop(doomed)
    assert proc.returncode == 0, err
    result = json.loads(stdout.strip().splitlines()[-1])
    assert result["rows"] == 6 and result["failed"] == 0, result
    rows = table(out)
    assert [r["state"] for r in rows] == ["done"] * 6
    assert len(journal_keys(out)) == 6
    assert wait_workers(address, 2) == before

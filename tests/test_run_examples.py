"""Every setup under examples/ (and its subfolders, e.g. examples/thesis/) runs through
`python -m hil run --json` as a real subprocess and meets its `[expect]` table.

Each example runs its full duration (its claims, e.g. reached, need it); the subprocesses run
two at a time (this box has two cores) and only for the examples selected in this session.
A file whose acceleration source is not registered yet (the EKFs and the accelerometer method,
being integrated into `hil.acceleration.ACCELERATION_SOURCES`) is an expected failure, not
strict (as in tests/test_thesis_examples.py): it runs for real once the source exists.
"""

import json
import os
import subprocess
import sys
import tomllib
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from hil.acceleration import ACCELERATION_SOURCES
from hil.loop.recorder import load_trace, missing_ticks

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = sorted((ROOT / "examples").rglob("*.toml"))
KEYS = ("status", "fault", "ticks", "period_s", "overruns", "compute_us", "lateness_us", "arms",
        "expect", "trace_file")
TIMEOUT_S = 600


def example(path: Path):
    """The parameter for one file, an expected failure while its estimator is missing."""
    source = tomllib.loads(path.read_text()).get("acceleration", {}).get(
        "source", "second-difference")
    marks = [] if source in ACCELERATION_SOURCES else [pytest.mark.xfail(
        reason=f"estimator not integrated yet: acceleration source {source!r}", strict=False)]
    return pytest.param(path, marks=marks, id=str(path.relative_to(ROOT / "examples")))


def hil_run(path: Path, out: Path, *args) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}
    return subprocess.run([sys.executable, "-m", "hil", "run", str(path), "--json", "--out",
                           str(out), *args], capture_output=True, text=True, env=env,
                          cwd=ROOT, timeout=TIMEOUT_S)


@pytest.fixture(scope="module")
def runs(request, tmp_path_factory):
    """name -> future of the CompletedProcess, for the examples selected in this session."""
    wanted = {item.callspec.params["path"] for item in request.session.items
              if item.module is request.module and hasattr(item, "callspec")
              and "path" in item.callspec.params}
    out = tmp_path_factory.mktemp("examples")
    pool = ThreadPoolExecutor(max_workers=2)
    futures = {p: pool.submit(hil_run, p, out / p.relative_to(ROOT / "examples").with_suffix(""))
               for p in EXAMPLES if p in wanted}
    yield futures
    pool.shutdown(wait=True, cancel_futures=True)


def test_examples_exist():
    assert len(EXAMPLES) >= 8
    assert all(p.suffix == ".toml" for p in EXAMPLES)


@pytest.mark.parametrize("path", [example(p) for p in EXAMPLES])
def test_example_runs_headless_and_meets_its_expectations(path, runs):
    proc = runs[path].result(timeout=TIMEOUT_S)
    lines = proc.stdout.splitlines()
    assert len(lines) == 1 and proc.stdout.endswith("\n"), (proc.stdout[-2000:],
                                                            proc.stderr[-3000:])
    line = json.loads(lines[0])
    missing = [k for k in KEYS if k not in line]
    assert not missing, missing
    for arm in ("left", "right"):
        assert {"final_error_m", "max_path_deviation_m", "reached"} <= set(line["arms"][arm])
    for k in ("compute_us", "lateness_us"):
        assert set(line[k]) == {"p50", "p99", "max"}
    failed = [c for c in line["expect"]["checks"] if not c["passed"]]
    assert line["expect"]["checks"], "every example states what it must meet"
    assert not failed, failed
    if line["status"] != "done":  # only with the fault the example expects
        expected = [c["limit"] for c in line["expect"]["checks"] if c["key"] == "fault"]
        assert expected == [line["fault"]], (line["fault"], line["fault_detail"])
    assert proc.returncode == 0, proc.stderr[-3000:]
    tr = load_trace(line["trace_file"])
    assert len(tr) == line["ticks"] > 0 and missing_ticks(tr).size == 0
    np.testing.assert_array_equal(tr.ticks[:1], [0])
    assert tr.meta["setup_name"] == line["setup"]

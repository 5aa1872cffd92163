"""What `hil run` tells a person while it runs: a line per stage on stderr, a progress bar in a
terminal (a real pty), nothing of it with --json, a hung-up terminal that never breaks the run;
the flight record's path in a faulted run's record; a phase's "reached" as its expectations
judge it."""

import json
import os
import pty
import re
import select
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from test_run_cli import ROOT, SETUP, _stderr_until, env, hil_run, one_line, write
from test_run_free import SETUP as FREE_SETUP
from test_run_signals import finish, kill_group, start_run, wait_ticks

from hil.loop.trace_file import load_trace

pytestmark = pytest.mark.timeout(300)

STAGES = ["compiling the loop's kernels", "starting the loop process", "configuring:",
          "running: 1.2 s of experiment (1200 ticks)", "done after"]


def test_a_line_per_stage_and_reached_as_the_expectations_judge_it(tmp_path):
    """The 1.2 s move ends about 7 mm from its targets: outside the phase's 5 mm tolerance,
    inside the 50 mm the setup expects. The expectation passes, so the phase is reached."""
    data = dict(SETUP, expect={"final_error_max_m": 0.05})
    out = tmp_path / "run"
    proc = hil_run(write(tmp_path, data), "--out", out)
    assert proc.returncode == 0, proc.stderr[-3000:]
    at = [proc.stderr.find(f"hil run: {s}") for s in STAGES]
    assert -1 not in at and at == sorted(at), proc.stderr
    assert "\r" not in proc.stderr  # not a terminal: plain lines only
    assert f"trace {out / 'trace.htr'}" in proc.stderr.splitlines()[-1]
    record = json.loads((out / "summary.json").read_text())
    assert record["flight_record"] is None and not (out / "trace.flight.htr").exists()
    assert record["expect"]["passed"]
    # What the host saw of the board's link (the stand-in in lockstep loses no frame).
    assert record["bridge"] == {"lost_frames": 0, "stale_frames": 0}
    tr = load_trace(str(out / "trace.htr"), ["left.x", "left.y", "right.x", "right.y"])
    for arm, target in (("left", SETUP["phases"][0]["left"]),
                        ("right", SETUP["phases"][0]["right"])):
        final = np.hypot(tr[f"{arm}.x"][-1] - target[0], tr[f"{arm}.y"][-1] - target[1])
        assert 0.005 < final < 0.05, final  # the case where the two used to disagree
        m = record["summary"]["phases"][0]["arms"][arm]
        assert m["reached"] and record["arms"][arm]["reached"]
        assert m["reach_tolerance_m"] == 0.05
    assert re.search(r"^out\s+left\s+\S+\s+yes", proc.stdout, re.M), proc.stdout


def test_nothing_of_it_with_json(tmp_path):
    proc = hil_run(write(tmp_path, SETUP), "--json", "--duration", "0.3", "--out",
                   tmp_path / "run")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert one_line(proc)["state"] == "done"
    for s in STAGES[:4]:
        assert s.split(":")[0] not in proc.stderr, proc.stderr
    assert "\r" not in proc.stderr and "[#" not in proc.stderr


def _run_on_a_pty(tmp_path, *args):
    """`hil run --paced` with its stderr on a new pty (not its controlling terminal: a
    closed master makes writes fail, it sends no SIGHUP); (process, master fd)."""
    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "hil", "run", str(write(tmp_path, SETUP)),
                             "--paced", "--out", str(tmp_path / "run"), *map(str, args)],
                            stdout=subprocess.PIPE, stderr=slave, env=env(), cwd=ROOT)
    os.close(slave)
    return proc, master


def _read_until(master: int, needle: str, timeout: float) -> str:
    end, text = time.monotonic() + timeout, ""
    while needle not in text:
        left = end - time.monotonic()
        assert left > 0, f"no {needle!r} on the terminal: {text!r}"
        if select.select([master], [], [], left)[0]:
            try:
                chunk = os.read(master, 65536)
            except OSError:  # EIO: every writer closed the slave
                chunk = b""
            if not chunk:
                break
            text += chunk.decode(errors="replace")
    return text


def test_a_progress_bar_in_a_terminal(tmp_path):
    proc, master = _run_on_a_pty(tmp_path, "--duration", "1.5")
    try:
        text = _read_until(master, "hil run: done after", 240)
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        os.close(master)
    assert proc.returncode == 0, text[-3000:]
    # Updated in place: each bar returns to the line's start and clears it.
    bars = re.findall(r"\r\x1b\[Khil run: \[([#.]+)\] running (\d+\.\d) of 1\.5 s", text)
    assert len(bars) >= 3, text
    times = [float(t) for _, t in bars]
    assert times == sorted(times) and times[-1] > times[0]
    assert all(len(b) == len(bars[0][0]) for b, _ in bars)
    assert bars[-1][0].count("#") > bars[0][0].count("#")


def test_a_hung_up_terminal_never_breaks_the_run(tmp_path):
    """The terminal goes away mid-run: every later write fails (EIO), the run ends done."""
    proc, master = _run_on_a_pty(tmp_path, "--duration", "2")
    try:
        _read_until(master, "[#", 240)
        os.close(master)
        stdout, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stdout
    record = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert record["state"] == "done" and record["experiment_ticks"] == 2000


def test_a_faulted_runs_record_names_its_flight_record(tmp_path):
    proc, pids, prefix, _ = start_run(tmp_path)
    try:
        wait_ticks(proc, prefix, 500)
        os.kill(pids["recorder"], signal.SIGKILL)  # the run faults with recorder_lost
        line, _, _ = finish(proc, 60)
    finally:
        kill_group(proc)
    flight = tmp_path / "run" / "trace.flight.htr"
    assert line["state"] == "faulted" and line["flight_record"] == str(flight)
    tr = load_trace(str(flight))
    assert tr.meta["flight"]["fault"] == line["fault"] == "recorder_lost"
    assert json.loads((tmp_path / "run" / "summary.json").read_text()) == line


def test_the_stand_ins_watchdog_trips_are_in_a_sim_runs_record(tmp_path):
    """A run with `--rig sim` whose loop stops for 0.3 s (SIGSTOP) once it feeds the rig, six
    times the vm profile's 50 ms bridge watchdog: the stand-in's watchdog trips while the run
    goes on and the host's frames bring it back (the stall may fault the run: the record says
    so either way); the record counts that trip apart from the one after the end."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil", "run", str(write(tmp_path, FREE_SETUP)), "--json",
         "--rig", "sim", "--out", str(tmp_path / "run")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env(), cwd=ROOT, process_group=0)
    try:
        words = next(line for line in _stderr_until(proc, "trace ", 240).splitlines()
                     if "loop pid" in line).split()
        loop = int(words[words.index("loop") + 2].rstrip(","))
        # once it ticks (the host's frames feed the bridge and its watchdog is armed)
        wait_ticks(proc, words[words.index("segments") + 1].rstrip(",").removesuffix("_*"), 50)
        os.kill(loop, signal.SIGSTOP)
        time.sleep(0.3)
        os.kill(loop, signal.SIGCONT)
        line, _, _ = finish(proc, 120)
    finally:
        kill_group(proc)
    assert line["mode"] == "free"
    standin = line["standin"]
    assert standin["watchdog_trips"] >= 1, standin
    assert standin["watchdog_trips_after_end"] in (0, 1), standin
    assert line["bridge"]["lost_frames"] is not None

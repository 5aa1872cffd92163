"""One controller per rig, as a user meets it: a `hil run` on a connection claims it; a second
`hil run` on the same connection is refused at once (exit 2, one JSON line naming the first's
pid) while the first goes on driving the stand-in; after SIGKILL of the first, its loop stops
(parent_lost), the stand-in's bridge watchdog sees the host go quiet, and the connection can
be claimed again."""

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from firmware_sim.server import read_events
from hil.errors import Busy
from hil.experiment.claim import claim_connection
from hil.experiment.session import RunSession, sim_args_for
from hil.experiment.setup import setup_from_dict
from hil.loop import shm
from hil.standin import SimProcess

pytestmark = pytest.mark.timeout(400)

ROOT = Path(__file__).resolve().parent.parent
SETUP = {  # a small slow move (tests/test_run_free.py), then holding the pose
    "name": "claim check",
    "period_s": 0.001,
    "controller": {"kind": "three-part", "M": 20.0, "K": 1280.0, "B": 320.0},
    "phases": [{"name": "nudge", "duration_s": 1.5, "left": [-0.15, 0.23],
                "right": [0.15, 0.23], "tolerance_m": 0.01}],
}
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(
    [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}


def hil_run(setup, conn, out, stderr) -> subprocess.Popen:
    # Long enough to outlast a slow start of the second run on a loaded machine: the first
    # is killed, never waited for.
    return subprocess.Popen(
        [sys.executable, "-m", "hil", "run", str(setup), "--rig", str(conn), "--profile", "vm",
         "--allow-loose-profile", "--duration", "300", "--json", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=stderr, text=True, env=ENV, cwd=ROOT)


def wait_until(what, timeout_s: float, why: str):
    end = time.monotonic() + timeout_s
    while not (got := what()):
        assert time.monotonic() < end, why
        time.sleep(0.1)
    return got


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie is dead for the rig; it waits only for its (dead) parent's reaping.
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0] != "Z"


def tripped(events: list[dict]) -> bool:
    """The bridge's watchdog is tripped now: its last trip has not been cleared by a frame."""
    kinds = [e["event"] for e in events if e["event"] in ("watchdog_trip", "watchdog_clear")]
    return bool(kinds) and kinds[-1] == "watchdog_trip"


ATTEMPTS = 3  # a first run that faults on its own (a starved VM) proves nothing either way


def test_a_second_run_on_a_claimed_connection_is_refused_until_the_first_is_killed(tmp_path):
    setup = tmp_path / "claim.json"
    setup.write_text(json.dumps(SETUP))
    events = tmp_path / "events.jsonl"
    ended_early = []
    with SimProcess(["--no-noise", "--events", str(events)]) as sim:
        conn = tmp_path / "connection.json"
        conn.write_text(json.dumps(sim.connection))
        for attempt in range(ATTEMPTS):
            ended = refused_while_the_first_runs(tmp_path / str(attempt), setup, conn, events,
                                                 sim.connection)
            if ended is None:
                break
            ended_early.append(ended)
        else:
            pytest.fail(f"the first run ended on its own before the second was answered, "
                        f"{ATTEMPTS} times: {ended_early}")
    # With the stand-in gone too, nothing of the first holds the connection.
    with claim_connection(sim.connection):
        pass
    with pytest.raises(Busy):  # and a claim still refuses a second one (the test can fail)
        with claim_connection(sim.connection):
            claim_connection(sim.connection)


def refused_while_the_first_runs(folder: Path, setup: Path, conn: Path, events: Path,
                                 connection: dict) -> str | None:
    """One attempt: None when it proved the claim, else how the first run ended on its own
    before the second's answer (its exit code and JSON line)."""
    folder.mkdir()
    log1, log2 = folder / "first.log", folder / "second.log"
    with open(log1, "w") as err1:
        first = hil_run(setup, conn, folder / "first", err1)
    loop_pid = prefix = recorder_pid = None
    try:
        # Running: the loop's ticks reach the trace (its size grows).
        trace = folder / "first" / "trace.htr"
        size = lambda: trace.stat().st_size if trace.exists() else 0  # noqa: E731
        wait_until(lambda: size() > 0 or first.poll() is not None, 300,
                   f"first run never wrote its trace: {log1.read_text()[-3000:]}")
        s0 = size()
        wait_until(lambda: size() > s0 + 10_000 or first.poll() is not None, 60,
                   "first run's trace did not grow")
        text = log1.read_text()
        m = re.search(r"loop pid (\d+), segments (\S+)_\*, recorder pid (\d+)", text)
        assert m, text[-3000:]
        loop_pid, prefix, recorder_pid = int(m[1]), m[2], int(m[3])

        with open(log2, "w") as err2:
            t0 = time.monotonic()
            second = hil_run(setup, conn, folder / "second", err2)
            try:
                out2, _ = second.communicate(timeout=120)
            except subprocess.TimeoutExpired:  # it ran: the claim was free, or it is a bug
                second.kill()
                second.communicate()
                if first.poll() is not None:  # the first had ended on its own (its fault)
                    return f"exit {first.returncode}: {first.stdout.read()[:1500]}"
                raise
            refused_in = time.monotonic() - t0
        if first.poll() is not None:
            return f"exit {first.returncode}: {first.stdout.read()[:1500]}"
        assert second.returncode == 2, (out2, log2.read_text())
        lines = out2.splitlines()
        assert len(lines) == 1, out2
        line = json.loads(lines[0])
        assert line["state"] == line["status"] == "invalid"
        assert line["field"] == "--rig" and line["errors"][0]["field"] == "--rig"
        assert f"claimed by pid {first.pid} " in line["reason"], line
        assert "hil run" in line["reason"] and line["holder"]["pid"] == first.pid
        assert line["holder"]["since"] in line["reason"]
        assert "Traceback" not in log2.read_text()
        # Refused before anything started: no run directory, no second loop.
        assert not (folder / "second").exists()
        assert "loop pid" not in log2.read_text()
        # The first went on: alive and still ticking.
        assert alive(loop_pid), log1.read_text()[-3000:]
        s1 = size()
        wait_until(lambda: size() > s1 + 10_000 or first.poll() is not None, 30,
                   f"first run stopped ticking: {log1.read_text()[-3000:]}")
        if first.poll() is not None:
            return f"exit {first.returncode}: {first.stdout.read()[:1500]}"
        print(f"second run refused in {refused_in:.1f} s")

        first.send_signal(signal.SIGKILL)
        first.wait(10)
        # A lock held by a dead pid is free: the claim is taken at once.
        with claim_connection(connection) as again:
            assert again.held
        # The loop child does not go on driving: parent_lost stops it, and the stand-in sees
        # its host go quiet (its watchdog zeroes the DACs).
        wait_until(lambda: not alive(loop_pid), 30, "the loop outlived its parent")
        wait_until(lambda: tripped(read_events(events)), 30,
                   "the stand-in's bridge is not tripped after the loop stopped")
        return None
    finally:
        if first.poll() is None:
            first.kill()
        first.wait(10)
        first.stdout.close()
        for pid in (loop_pid, recorder_pid):  # what the killed parent could not end
            if pid is not None and alive(pid):
                os.kill(pid, signal.SIGKILL)
        if prefix is not None:
            shm.unlink_prefix(prefix + "_")


ARMED_PARENT = """
import json, sys, time
from hil.experiment.child import LoopProcess
from hil.experiment.setup import load_setup
from hil.loop.core import LoopConfig
from hil.loop.states import RunState
from hil.safety.profiles import VM

setup_file, conn_file, result = sys.argv[1:]
loop = LoopProcess("setup.free", {"setup": load_setup(setup_file).to_dict(),
                                  "connection": json.load(open(conn_file)), "profile": "vm"},
                   LoopConfig(**VM.loop_limits(), paced=True, wait_for_start_s=120.0),
                   result_path=result)
loop.start()
state = loop.wait_state((RunState.ARMED,), timeout=240)
print(state.label, loop.pid, loop.prefix, flush=True)
time.sleep(600)  # armed, never started: killed here
"""


def test_a_loop_armed_when_its_parent_is_killed_stops_the_drives(tmp_path):
    """Armed is enabled drives fed by the pose holder: an orphaned armed loop must not hold
    the rig until its start timeout."""
    setup = tmp_path / "claim.json"
    setup.write_text(json.dumps(SETUP))
    events = tmp_path / "events.jsonl"
    result = tmp_path / "loop.json"
    with SimProcess(["--no-noise", "--events", str(events)]) as sim:
        conn = tmp_path / "connection.json"
        conn.write_text(json.dumps(sim.connection))
        parent = subprocess.Popen([sys.executable, "-c", ARMED_PARENT, str(setup), str(conn),
                                   str(result)], stdout=subprocess.PIPE, text=True, env=ENV,
                                  cwd=ROOT)
        loop_pid = prefix = None
        try:
            state, loop_pid, prefix = parent.stdout.readline().split()
            loop_pid = int(loop_pid)
            assert state == "armed"
            time.sleep(0.5)  # armed for a while: the stand-in's bridge is fed
            assert not tripped(read_events(events))
            parent.send_signal(signal.SIGKILL)
            parent.wait(10)
            wait_until(lambda: not alive(loop_pid), 30, "the armed loop outlived its parent")
            got = json.loads(result.read_text())
            assert got["state"] == "interrupted" and got["fault"] == "parent_lost", got
            assert got["safe_stop"] == "zero torque, drives disabled", got
            wait_until(lambda: tripped(read_events(events)), 30,
                       "the stand-in's bridge is not tripped after the loop stopped")
        finally:
            if parent.poll() is None:
                parent.kill()
            parent.wait(10)
            parent.stdout.close()
            if loop_pid is not None and alive(loop_pid):
                os.kill(loop_pid, signal.SIGKILL)
            if prefix is not None:
                shm.unlink_prefix(prefix + "_")


def test_a_session_with_its_own_hil_sim_claims_that_stand_in_for_the_run(tmp_path):
    """`--rig sim`: the stand-in the session started is claimed (its pid, its ptys) while the
    run goes, by the session's process, and free once the run has ended."""
    setup = setup_from_dict(SETUP)
    with RunSession(setup, tmp_path / "run", sim_args=sim_args_for(setup), duration_s=2.0,
                    log=print) as session:
        assert session.start()
        conn = session.sim.connection
        assert f"standin:{conn['pid']}" in session.claim.keys
        with pytest.raises(Busy) as refused:
            claim_connection(conn)
        assert refused.value.holder["pid"] == os.getpid()
        with pytest.raises(Busy):  # the stand-in by its pid alone
            claim_connection({"pid": conn["pid"]})
        record = session.finish()
    assert record["state"] == "done", record["fault_detail"]
    with claim_connection(conn):
        pass

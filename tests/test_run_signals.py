"""How a `hil run` ends when a terminal or a kill ends it, with real processes: Ctrl-C to the
whole process group is a safe stop (the children ignore it, the parent stops the run), Ctrl-Z
does not suspend the loop, SIGKILL of the parent leaves no process and `hil clean` then
removes its segments (never a ring a live process still holds), and SIGKILL of the recorder
stops the run with `recorder_lost`."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from test_run_cli import ROOT, SETUP, _stderr_until, env, write

from hil.loop import shm
from hil.loop.recorder import load_trace
from hil.loop.symbols import SymbolTable
from hil.safety.processes import process_alive

pytestmark = pytest.mark.timeout(400)

TAU = ["left.tau1", "left.tau2", "right.tau1", "right.tau2"]


def start_run(tmp_path, *args, setup=SETUP):
    """`hil run --json --paced` of a 60 s run of `setup` as a terminal starts a job: in a
    process group of its own whose parent (this process) is outside it, so the group is not
    orphaned and a stop signal stops it; its stderr up to the line naming the pids."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "hil", "run", str(write(tmp_path, setup)), "--json", "--paced",
         "--duration", "60", "--out", str(tmp_path / "run"), *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env(), cwd=ROOT,
        process_group=0)
    text = _stderr_until(proc, "trace ", 240)
    words = next(line for line in text.splitlines() if "loop pid" in line).split()
    pids = {"loop": int(words[words.index("loop") + 2].rstrip(",")),
            "recorder": int(words[words.index("recorder") + 2].rstrip(","))}
    if "started hil sim" in text:
        sim = text.split("started hil sim", 1)[1].split("(pid ", 1)[1]
        pids["sim"] = int(sim.split(")", 1)[0])
    prefix = words[words.index("segments") + 1].rstrip(",").removesuffix("_*")
    return proc, pids, prefix, text


def wait_ticks(proc, prefix: str, n: int, timeout: float = 240) -> int:
    """Until the loop of `proc` has run `n` ticks; the tick."""
    end = time.monotonic() + timeout
    while True:
        assert proc.poll() is None, proc.stderr.read().decode()[-3000:]
        assert time.monotonic() < end, f"fewer than {n} ticks after {timeout} s"
        tick = loop_tick(prefix)
        if tick >= n:
            return tick
        time.sleep(0.05)


def loop_tick(prefix: str) -> int:
    """`loop.tick` from the run's symbol table, not held between calls."""
    table = SymbolTable.attach(f"{prefix}_sym")
    try:
        return int(table.get("loop.tick"))
    finally:
        table.close()


def finish(proc, timeout: float) -> tuple[dict, str, float]:
    """The JSON line, stderr and how long the run took to exit (s)."""
    t0 = time.monotonic()
    stdout, stderr = proc.communicate(timeout=timeout)
    return json.loads(stdout), stderr.decode(), time.monotonic() - t0


def kill_group(proc):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()


def gone(pids, timeout: float) -> list[int]:
    """The pids still alive after `timeout` s (a zombie counts as gone)."""
    end = time.monotonic() + timeout
    while (alive := [p for p in pids if process_alive(p)]) and time.monotonic() < end:
        time.sleep(0.05)
    return alive


def safe_stop_checked(tmp_path, line: dict, by: str):
    assert line["state"] == line["status"] == "stopped" and line["stopped_by"] == by
    loop = json.loads((tmp_path / "run" / "loop.json").read_text())
    assert loop["state"] == "stopped" and loop["stopped_by"] == by
    # Through stopping, whose zero torque and servo off succeeded (a failed one faults the run
    # with safe_stop), to stopped: the loop's own end, not a death.
    assert [t["to"] for t in loop["transitions"][-2:]] == ["stopping", "stopped"]
    tr = load_trace(str(tmp_path / "run" / "trace.htr"))
    assert tr.end["end"] == "closed" and tr.partial_bytes == 0  # drained and closed
    assert len(tr) == line["ticks"] and tr.ticks[-1] == len(tr) - 1
    assert np.any(tr.read(TAU) != 0)  # it drove the arms until the stop


# Ctrl-C, Ctrl-\ and the terminal closing: each signals the whole foreground group.
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGQUIT, signal.SIGHUP])
def test_a_terminal_signal_to_the_process_group_is_a_safe_stop(tmp_path, sig):
    proc, pids, prefix, _ = start_run(tmp_path)
    try:
        wait_ticks(proc, prefix, 500)
        os.killpg(proc.pid, sig)
        line, stderr, took = finish(proc, 60)
    finally:
        kill_group(proc)
    assert proc.returncode >= 0  # exited, not killed by the signal
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr[-3000:]
    assert took < 10, f"{took:.1f} s from {sig.name} to the exit"
    safe_stop_checked(tmp_path, line, sig.name)
    assert line["ticks"] < 30000
    assert not gone(pids.values(), 5)
    assert not shm.segments(prefix + "_")


def test_ctrl_z_to_the_process_group_does_not_suspend_the_loop(tmp_path):
    proc, pids, prefix, _ = start_run(tmp_path)
    try:
        wait_ticks(proc, prefix, 200)
        os.killpg(proc.pid, signal.SIGTSTP)  # Ctrl-Z: the parent may stop, the loop must not
        time.sleep(0.3)
        before = loop_tick(prefix)
        time.sleep(0.7)
        after = loop_tick(prefix)
        with open(f"/proc/{pids['loop']}/stat") as f:
            loop_state = f.read().rsplit(")", 1)[1].split()[0]
        os.killpg(proc.pid, signal.SIGCONT)
        os.killpg(proc.pid, signal.SIGINT)
        line, stderr, _ = finish(proc, 60)
    finally:
        kill_group(proc)
    assert loop_state != "T", "the loop was suspended"
    assert after - before >= 300, f"the loop ran {after - before} ticks in 0.7 s"
    safe_stop_checked(tmp_path, line, "SIGINT")


def test_sigkill_of_the_parent_leaves_no_process_and_hil_clean_its_segments(tmp_path):
    proc, pids, prefix, _ = start_run(tmp_path, "--rig", "sim")
    assert set(pids) == {"loop", "recorder", "sim"}
    try:
        wait_ticks(proc, prefix, 300)
        os.kill(proc.pid, signal.SIGKILL)  # the parent only: its children must follow
        proc.communicate(timeout=30)
        assert not gone(pids.values(), 15), {k: process_alive(p) for k, p in pids.items()}
    finally:
        for pid in pids.values():  # the test failed: leave nothing behind
            if process_alive(pid):
                os.kill(pid, signal.SIGKILL)
    # The loop made its parent_lost stop through the stand-in and the recorder closed the trace.
    loop = json.loads((tmp_path / "run" / "loop.json").read_text())
    assert loop["state"] == "interrupted" and loop["fault"] == "parent_lost"
    tr = load_trace(str(tmp_path / "run" / "trace.htr"))
    assert tr.end["end"] == "closed" and np.all(tr.read(TAU)[-1] == 0)
    assert shm.segments(prefix + "_"), "the segments should still be there for hil clean"
    clean = subprocess.run([sys.executable, "-m", "hil", "clean"], capture_output=True,
                           text=True, env=env(), cwd=ROOT, timeout=60)
    assert clean.returncode == 0, clean.stderr
    assert f"removed {prefix}: " in clean.stdout
    assert not shm.segments(prefix + "_")
    assert not os.path.exists(os.path.join(shm.OWNERS_DIR, prefix))


HOLD = """
import sys, time
from hil.loop import shm
seg = shm.attach(sys.argv[1])
print("attached", flush=True)
time.sleep(600)
"""


def test_hil_clean_keeps_a_ring_a_live_process_holds_and_the_next_run_removes_it(tmp_path):
    prefix = shm.new_prefix("hiltest")
    name = f"{prefix}_ring"
    writer = subprocess.run(  # the writer creates the segment and dies without unlinking it
        [sys.executable, "-c", f"from hil.loop import shm; shm.create({name!r}, 4096)"],
        env=env(), cwd=ROOT, timeout=60)
    assert writer.returncode == 0 and shm.segments(prefix + "_") == [name]
    holder = subprocess.Popen([sys.executable, "-c", HOLD, name], stdout=subprocess.PIPE,
                              env=env(), cwd=ROOT, text=True)
    try:
        assert holder.stdout.readline() == "attached\n"
        assert shm.live_owners(prefix) == [holder.pid]

        def clean() -> dict:
            out = subprocess.run([sys.executable, "-m", "hil", "clean", "--stem", prefix,
                                  "--json"], capture_output=True, text=True, env=env(),
                                 cwd=ROOT, timeout=60)
            assert out.returncode == 0, out.stderr
            return json.loads(out.stdout)

        kept = clean()
        assert kept["removed"] == {} and kept["kept"] == {prefix: [holder.pid]}
        assert shm.segments(prefix + "_") == [name]
        holder.kill()
        holder.wait()
        run = subprocess.run(  # the next run removes what nobody holds any more
            [sys.executable, "-m", "hil", "run", str(write(tmp_path, SETUP)), "--duration",
             "0.05", "--out", str(tmp_path / "next")], capture_output=True, text=True, env=env(),
            cwd=ROOT, timeout=300)
        assert run.returncode == 0, run.stderr[-3000:]
        assert f"removed the stale shared memory of {prefix} (every owner dead): {name}" \
            in run.stderr
        assert not shm.segments(prefix + "_") and clean()["removed"] == {}
    finally:
        holder.kill()
        holder.wait()
        shm.unlink_prefix(prefix + "_")


def test_sigkill_of_the_recorder_stops_the_run_with_recorder_lost(tmp_path):
    proc, pids, prefix, _ = start_run(tmp_path)
    try:
        at = wait_ticks(proc, prefix, 500)
        os.kill(pids["recorder"], signal.SIGKILL)
        line, stderr, took = finish(proc, 60)
    finally:
        kill_group(proc)
    assert "Traceback" not in stderr, stderr[-3000:]
    assert took < 10, f"{took:.1f} s from the recorder's death to the exit"
    assert line["state"] == "faulted" and line["fault"] == "recorder_lost", line["fault_detail"]
    assert str(pids["recorder"]) in line["fault_detail"]
    loop = json.loads((tmp_path / "run" / "loop.json").read_text())
    assert loop["fault"] == "recorder_lost" and loop["safe_stop"]
    # Detected within a second of the kill (1 ms ticks, paced).
    assert 0 <= loop["fault_tick"] - at < 1000, (at, loop["fault_tick"])
    assert not gone(pids.values(), 5)
    assert not shm.segments(prefix + "_")


def test_hil_sim_in_a_terminal_still_stops_on_ctrl_c():
    """Without --parent-pid `hil sim` is the terminal's own job: Ctrl-C stops it."""
    proc = subprocess.Popen([sys.executable, "-m", "hil", "sim", "--no-noise"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env(), cwd=ROOT,
                            process_group=0)
    try:
        info = json.loads(proc.stdout.readline())
        os.killpg(proc.pid, signal.SIGINT)
        assert proc.wait(20) == 0
        assert not os.path.exists(info["bridge"]["port"])
    finally:
        kill_group(proc)

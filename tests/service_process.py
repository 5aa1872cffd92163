"""A real `hil serve` process on a free loopback port, for the service tests: started with
subprocess, ready when /api/health answers, killed at the end with every child it left (the
test fails if one outlives the grace)."""

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parent.parent
START_S = 120.0  # the first start in a tree imports and compiles the loop's kernels


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def children(pid: int) -> set[int]:
    """Every descendant of `pid` now (from /proc)."""
    parents = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            with contextlib.suppress(OSError):
                stat = (entry / "stat").read_text()
                parents[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    found, todo = set(), [pid]
    while todo:
        p = todo.pop()
        kids = {c for c, pp in parents.items() if pp == p} - found
        found |= kids
        todo.extend(kids)
    return found


def alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def wait_gone(pids, timeout_s: float) -> set[int]:
    """The pids still alive after `timeout_s` s."""
    end = time.monotonic() + timeout_s
    left = {p for p in pids if alive(p)}
    while left and time.monotonic() < end:
        time.sleep(0.1)
        left = {p for p in left if alive(p)}
    return left


class Service:
    """`hil serve --port PORT --data-dir DATA ARGS` with its token and an httpx client."""

    def __init__(self, data_dir: Path, *args: str, env: dict | None = None):
        self.data_dir, self.port = Path(data_dir), free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = open(self.data_dir.parent / f"serve-{self.port}.out", "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "hil", "serve", "--port", str(self.port), "--data-dir",
             str(self.data_dir), *args], cwd=ROOT, stdout=self.log, stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})})
        self.http = httpx.Client(base_url=self.url, timeout=30)
        end = time.monotonic() + START_S
        while True:
            assert self.proc.poll() is None, f"hil serve exited: {self.output()}"
            with contextlib.suppress(httpx.TransportError):
                if self.http.get("/api/health").status_code == 200:
                    break
            assert time.monotonic() < end, f"no /api/health in {START_S} s: {self.output()}"
            time.sleep(0.2)
        token_file = self.data_dir / "token"
        self.token = (env or {}).get("HIL_TOKEN") or token_file.read_text().strip()
        self.auth = {"authorization": f"Bearer {self.token}"}

    def output(self) -> str:
        self.log.flush()
        return (self.data_dir.parent / f"serve-{self.port}.out").read_text(errors="replace")

    def kill(self, sig=signal.SIGTERM, grace_s: float = 60.0) -> set[int]:
        """Send `sig`; wait for the service and then for every child it had (they end on
        their own once it is gone); the children still alive after the grace (killed)."""
        kids = children(self.proc.pid)
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            self.proc.wait(grace_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        left = wait_gone(kids, grace_s)
        for p in left:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p, signal.SIGKILL)
        self.http.close()
        self.log.close()
        return left

    def wait_run(self, run_id: int, states, timeout_s: float = 120.0) -> dict:
        end = time.monotonic() + timeout_s
        while True:
            run = self.http.get(f"/api/runs/{run_id}", headers=self.auth).json()
            if run["state"] in states:
                return run
            assert time.monotonic() < end, f"run {run_id} still {run['state']}"
            time.sleep(0.05)

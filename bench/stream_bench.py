"""Live streams under load (a benchmark, not a test; docs/stream.md "Speed").

One paced lockstep run at 1 kHz, served by a real uvicorn process (tests/stream_app.py on
hil.service.stream.listening_socket), streamed as 64 channels:

1. `--duration` s: three clients that keep up and a fourth that reads slowly (at most
   `--slow-rate` samples per second, on a small receive buffer). Reported: the samples each
   lost (goal 0 for the three, and the slow one's count checked against the trace), the p95
   latency from the tick's publication to the client, and `GET /runs/{id}`'s p99 meanwhile.
2. `--pairs` pairs of `--window` s windows, with the four clients, then without: the loop's
   lateness p99 in each (from the trace file), the ratio with / without per pair (median and
   range), and cyclictest's p99 beside it in the same windows when it is installed.

The tick's wall time: tick k of a paced run starts at t0 + (k + skipped) T + lateness
(hil.loop.timing) and is published `compute_us` later, on CLOCK_MONOTONIC, the clock of
`time.monotonic` here. t0 is estimated by a reader of the ring in this process that sees each
record within a fraction of a millisecond (the minimum of seen time minus that offset).

    python3 bench/stream_bench.py --duration 60 --pairs 5 --window 6
"""

import argparse
import asyncio
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from tempfile import TemporaryDirectory

import httpx
import numpy as np
from websockets.asyncio.client import connect

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from hil.loop.ring import RingReader  # noqa: E402
from hil.loop.trace_file import load_trace  # noqa: E402
from hil.service.frames import listening_socket  # noqa: E402
from hil.stream_format import decode  # noqa: E402
from hil.tools import cyclictest  # noqa: E402

SETUP = ROOT / "examples" / "joint-pd.toml"
TIMING = ["lateness_us", "compute_us", "loop.skipped"]  # to place each tick in wall time


def start_server(data_dir: str) -> tuple[subprocess.Popen, str]:
    sock = listening_socket("127.0.0.1", 0)
    port = sock.getsockname()[1]
    env = dict(os.environ, STREAM_APP_DIR=data_dir, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "--factory", "tests.stream_app:make_app", "--fd",
         str(sock.fileno()), "--ws-per-message-deflate", "false", "--log-level", "warning"],
        cwd=ROOT, env=env, pass_fds=[sock.fileno()])
    sock.close()
    base = f"http://127.0.0.1:{port}"
    for _ in range(600):
        try:
            httpx.get(base + "/runs/none", timeout=2)
            return proc, base
        except httpx.TransportError:
            time.sleep(0.1)
    raise RuntimeError("the stream app did not come up")


def estimate_t0(ring_name: str, period_s: float, seconds: float) -> float:
    """min over records of (seen - (k + skipped) T - lateness - compute): t0 on CLOCK_MONOTONIC."""
    best = np.inf
    with RingReader(ring_name, start="newest") as r:
        ik, il, ic, isk = (r.column(c) for c in ("tick", "lateness_us", "compute_us",
                                                 "loop.skipped"))
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rec = r.read().records
            seen = time.monotonic()
            if len(rec):
                due = (rec[:, ik] + rec[:, isk]) * period_s + (rec[:, il] + rec[:, ic]) * 1e-6
                best = min(best, float(np.min(seen - due)))
            time.sleep(2e-4)
    return best


class Client:
    def __init__(self, name: str, slow_rate: float = 0.0):
        self.name, self.slow_rate = name, slow_rate
        self.ticks: list[np.ndarray] = []
        self.latency: list[np.ndarray] = []
        self.end: dict | None = None
        self.lost = 0  # as the last frame reported it
        self.stop = asyncio.Event()

    async def run(self, base, run_id, channels, t0, period_s):
        tkt = httpx.post(f"{base}/runs/{run_id}/stream-ticket").json()["ticket"]
        url = (base.replace("http", "ws") + f"/api/runs/{run_id}/stream?ticket={tkt}"
               f"&channels={','.join(channels)}")
        sock = None
        if self.slow_rate:
            host, port = base.rsplit("/", 1)[1].split(":")
            sock = socket.create_connection((host, int(port)))
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 32 << 10)
        i_late, i_comp, i_skip = (1 + channels.index(c) for c in TIMING)
        async with connect(url, sock=sock, compression=None, max_size=None, close_timeout=1,
                           max_queue=4 if self.slow_rate else 64) as ws:
            while not self.stop.is_set():
                try:
                    message = await asyncio.wait_for(ws.recv(), 0.5)
                except TimeoutError:
                    continue
                now = time.monotonic()
                item = decode(message)
                if isinstance(item, dict):
                    if item["type"] == "end":
                        self.end = item
                        return
                    continue
                s = item.samples
                due = t0 + (s[:, 0] + s[:, i_skip]) * period_s \
                    + (s[:, i_late] + s[:, i_comp]) * 1e-6
                self.ticks.append(s[:, 0].astype(np.int64))
                self.latency.append(now - due)
                self.lost = item.lost
                if self.slow_rate:  # reads at most slow_rate samples per second
                    await asyncio.sleep(len(s) / self.slow_rate)

    def summary(self) -> dict:
        ticks = np.concatenate(self.ticks) if self.ticks else np.zeros(0, np.int64)
        lat = np.concatenate(self.latency) if self.latency else np.zeros(0)
        return {"samples": int(len(ticks)), "lost_reported": int(self.lost),
                "ticks": ticks,
                "latency_ms_p50": float(np.percentile(lat, 50) * 1e3) if len(lat) else None,
                "latency_ms_p95": float(np.percentile(lat, 95) * 1e3) if len(lat) else None,
                "latency_ms_max": float(lat.max() * 1e3) if len(lat) else None}


async def watch(base, run_id, channels, t0, period_s, seconds, slow_rate):
    """The four clients for `seconds` once connected; their summaries, GET /runs/{id}'s
    times (s) and the ticks [first, stop) while all four were connected."""
    clients = [Client(f"keeps-up-{i}") for i in range(3)] + [Client("slow", slow_rate)]
    tasks = [asyncio.create_task(c.run(base, run_id, channels, t0, period_s)) for c in clients]
    gets = []
    async with httpx.AsyncClient() as http:
        while not all(c.ticks for c in clients):
            await asyncio.sleep(0.02)
        first = (await http.get(f"{base}/runs/{run_id}")).json()["tick"]
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            t = time.perf_counter()
            info = (await http.get(f"{base}/runs/{run_id}")).json()
            gets.append(time.perf_counter() - t)
            await asyncio.sleep(0.05)
    for c in clients:
        c.stop.set()
    await asyncio.gather(*tasks)
    return clients, gets, (first, info["tick"])


def tick_now(base, run_id) -> int:
    info = httpx.get(f"{base}/runs/{run_id}").json()
    if info["tick"] is None:
        rec = info["record"] or {}
        raise RuntimeError(f"the run ended early: {rec.get('state')} {rec.get('fault')} "
                           f"{rec.get('fault_detail')}")
    return info["tick"]


def _cyclictest(out: dict, period_s: float, seconds: float):
    out["s"] = cyclictest.run(period_s, seconds)


def lost_against_trace(ticks: np.ndarray, all_ticks: np.ndarray) -> int:
    """Ticks between a client's first and last sample that it did not get."""
    if not len(ticks):
        return 0
    span = all_ticks[(all_ticks >= ticks[0]) & (all_ticks <= ticks[-1])]
    return int(len(span) - len(np.unique(ticks)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=10.0, help="streaming phase, s")
    ap.add_argument("--pairs", type=int, default=3, help="window pairs with/without clients")
    ap.add_argument("--window", type=float, default=4.0, help="one window, s")
    ap.add_argument("--slow-rate", type=float, default=200.0,
                    help="the slow client reads at most this many samples per second")
    ap.add_argument("--json", action="store_true", help="print the figures as one JSON line")
    args = ap.parse_args(argv)
    # long enough for any slowdown: the bench stops the run when it is done with it
    total = 3 * (args.duration + 2 * args.pairs * args.window) + 60
    with TemporaryDirectory() as data:
        proc, base = start_server(data)
        try:
            run_id = httpx.post(f"{base}/runs", json={"setup": str(SETUP),
                                                      "duration_s": total}).json()["id"]
            while (info := httpx.get(f"{base}/runs/{run_id}").json())["state"] != "running":
                time.sleep(0.1)
            with RingReader(info["ring"]) as r:
                symbols = [c for c in r.columns[5:] if c not in TIMING]
                period_s = r.period_s
            channels = TIMING + symbols[:64 - len(TIMING)]
            t0 = estimate_t0(info["ring"], period_s, 1.5)
            clients, gets, _ = asyncio.run(watch(base, run_id, channels, t0, period_s,
                                                 args.duration, args.slow_rate))
            windows = []
            for _ in range(args.pairs):
                for with_clients in (True, False):
                    ct = {}
                    thread = None
                    if cyclictest.available():
                        thread = threading.Thread(target=_cyclictest, daemon=True,
                                                  args=(ct, period_s, args.window))
                        thread.start()
                    if with_clients:
                        _, _, (a, b) = asyncio.run(watch(base, run_id, channels, t0, period_s,
                                                         args.window, args.slow_rate))
                    else:
                        a = tick_now(base, run_id)
                        time.sleep(args.window)
                        b = tick_now(base, run_id)
                    if thread is not None:
                        thread.join(args.window + 10)
                    windows.append({"with": with_clients, "ticks": (a, b),
                                    "cyclictest_p99_us": float(np.percentile(ct["s"], 99))
                                    if ct.get("s") is not None and len(ct["s"]) else None})
            httpx.post(f"{base}/runs/{run_id}/stop")
            while (info := httpx.get(f"{base}/runs/{run_id}").json())["record"] is None:
                time.sleep(0.2)
            trace = load_trace(info["trace"])
            all_ticks = trace.ticks
            late = trace["lateness_us"]
        finally:
            proc.terminate()
            proc.wait(30)
    report = {"channels": len(channels), "period_s": period_s, "clients": {}}
    for c in clients:
        s = c.summary()
        s["lost_against_trace"] = lost_against_trace(s.pop("ticks"), all_ticks)
        report["clients"][c.name] = s
    report["get_run_ms_p99"] = float(np.percentile(gets, 99) * 1e3)
    ratios = []
    for w in windows:
        a, b = w["ticks"]
        w["lateness_us_p99"] = float(np.percentile(late[(all_ticks >= a) & (all_ticks < b)], 99))
    for i in range(0, len(windows), 2):
        ratios.append(windows[i]["lateness_us_p99"] / max(windows[i + 1]["lateness_us_p99"],
                                                          1e-9))
    report["windows"] = windows
    report["lateness_p99_ratio"] = {"median": float(np.median(ratios)),
                                    "min": float(min(ratios)), "max": float(max(ratios))}
    if args.json:
        print(json.dumps(report))
    else:
        print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()

"""The real service under load (a benchmark, not a test; docs/service.md "Speed").

A real `hil serve` process (lockstep rig, paced runs at 1 kHz of examples/joint-pd.toml),
with, while a run goes: three WebSocket clients streaming 64 channels live, one trace
export after another (`trace.csv` of the running run) and `GET /api/runs/{id}` every 50 ms.

1. `--duration` s of that: the samples each client lost (goal 0), the p95 latency from the
   tick's publication to the client, `GET /api/runs/{id}`'s p50 / p99, the exports done.
2. `--estops` runs under the same load, each ended by `POST /api/estop` (no token): the time
   from the POST to the tick that wrote zero torque (the first tick with `loop.fault`), then
   the reset.

The tick's wall time: tick k of a paced run starts at t0 + (k + skipped) T + lateness
(hil.loop.timing) and is published `compute_us` later, on CLOCK_MONOTONIC. t0 is estimated
by a reader of the run's ring in this process (its segments are named in the service log),
which sees each record within a fraction of a millisecond.

    python3 bench/service_bench.py --duration 60 --estops 5
"""

import argparse
import asyncio
import json
import re
import sys
import threading
import time
from pathlib import Path
from tempfile import TemporaryDirectory

import httpx
import numpy as np
from websockets.asyncio.client import connect

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "bench")]

from service_process import Service  # noqa: E402
from stream_bench import TIMING, estimate_t0  # noqa: E402

from hil.loop.trace_file import load_trace  # noqa: E402
from hil.stream_format import decode  # noqa: E402

SETUP = ROOT / "examples" / "joint-pd.toml"
PERIOD_S = 1e-3
CLIENTS = 3


def start_run(svc: Service, seconds: float) -> tuple[int, str, float]:
    """A paced run: its id, its trace file and its t0 (CLOCK_MONOTONIC)."""
    got = svc.http.post("/api/runs", headers=svc.auth,
                        json={"setup": "jpd", "duration_s": seconds})
    got.raise_for_status()
    rid = got.json()["id"]
    run = svc.wait_run(rid, ("running",))
    log = (svc.data_dir / "service.log").read_text()
    prefix = re.findall(rf"run {rid}: .*segments (hil_\w+?)_\*", log)[-1]
    return rid, run["run_dir"] + "/trace.htr", estimate_t0(f"{prefix}_ring", PERIOD_S, 0.5)


async def stream(url: str, channels: list, t0: float, stop: asyncio.Event, out: dict):
    """One client reading every frame: its ticks, latencies (s) and the lost count."""
    i_late, i_comp, i_skip = (1 + channels.index(c) for c in TIMING)
    ticks, latency = [], []
    async with connect(url, compression=None, max_size=None, close_timeout=1) as ws:
        while not stop.is_set():
            try:
                message = await asyncio.wait_for(ws.recv(), 0.5)
            except TimeoutError:
                continue
            except Exception as exc:  # the run ended: the stream closes
                out["closed"] = repr(exc)
                break
            now = time.monotonic()
            item = decode(message)
            if isinstance(item, dict):
                if item["type"] == "end":
                    out["end"] = item
                    break
                continue
            s = item.samples
            due = t0 + (s[:, 0] + s[:, i_skip]) * PERIOD_S \
                + (s[:, i_late] + s[:, i_comp]) * 1e-6
            ticks.append(s[:, 0])
            latency.append(now - due)
            out["lost"] = item.lost
    out["ticks"] = np.concatenate(ticks) if ticks else np.zeros(0)
    out["latency"] = np.concatenate(latency) if latency else np.zeros(0)


def exports(svc: Service, rid: int, stop: threading.Event, done: list):
    """trace.csv of the running run, one download after another."""
    with httpx.Client(base_url=svc.url, timeout=60) as http:
        while not stop.is_set():
            got = http.get(f"/api/runs/{rid}/trace.csv", params={"channels": "left.*"})
            done.append((got.status_code, len(got.content) if got.status_code == 200
                          else got.text[:300]))


async def load(svc: Service, rid: int, channels: list, t0: float, seconds: float,
               estop_at: float | None = None) -> dict:
    """The clients, the exports and the GETs for `seconds` (or until the e-stop, raised
    `estop_at` s in, has ended the run)."""
    url = (svc.url.replace("http", "ws") + f"/api/runs/{rid}/stream?"
           f"channels={','.join(channels)}")  # live: a replay's samples are old by design
    stop, outs = asyncio.Event(), [{} for _ in range(CLIENTS)]
    tasks = [asyncio.create_task(stream(url, channels, t0, stop, o)) for o in outs]
    halt, done = threading.Event(), []
    exporter = threading.Thread(target=exports, args=(svc, rid, halt, done), daemon=True)
    exporter.start()
    gets, posted = [], None
    async with httpx.AsyncClient(base_url=svc.url, timeout=30) as http:
        start = time.monotonic()
        while time.monotonic() - start < seconds:
            if estop_at is not None and posted is None and time.monotonic() - start > estop_at:
                posted = time.monotonic()
                (await http.post("/api/estop")).raise_for_status()
            t = time.perf_counter()
            state = (await http.get(f"/api/runs/{rid}")).json()["state"]
            gets.append(time.perf_counter() - t)
            if posted is not None and state in ("faulted", "stopped", "done"):
                break
            await asyncio.sleep(0.05)
    stop.set()
    await asyncio.gather(*tasks)
    halt.set()
    exporter.join(60)
    return {"clients": outs, "gets": np.array(gets), "exports": done, "posted": posted}


def estop_latency_ms(trace_path: str, t0: float, posted: float) -> float:
    """From the POST to the start of the tick that wrote zero torque (the first faulted
    tick), in ms."""
    trace = load_trace(trace_path)
    k = int(np.argmax(trace["loop.fault"] != 0))
    zero = t0 + (trace["tick"][k] + trace["loop.skipped"][k]) * PERIOD_S \
        + trace["lateness_us"][k] * 1e-6
    return (zero - posted) * 1e3


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="the streaming phase, s")
    ap.add_argument("--estops", type=int, default=3, help="runs ended by the e-stop")
    ap.add_argument("--json", action="store_true", help="the figures as one JSON line")
    args = ap.parse_args(argv)
    with TemporaryDirectory() as tmp:
        svc = Service(Path(tmp) / "data")
        try:
            svc.http.post("/api/setups", params={"name": "jpd"}, content=SETUP.read_bytes(),
                          headers={**svc.auth, "content-type": "application/toml"}
                          ).raise_for_status()
            symbols = svc.http.get("/api/setups/jpd/symbols").json()["symbols"]
            names = list(TIMING)  # the frame's first column is the tick
            channels = names + [s["name"] for s in symbols if s["name"] not in names][
                :64 - len(names)]
            rid, _, t0 = start_run(svc, args.duration + 30)
            got = asyncio.run(load(svc, rid, channels, t0, args.duration))
            svc.http.post(f"/api/runs/{rid}/stop", headers=svc.auth)
            svc.wait_run(rid, ("stopped", "done"))
            latencies = []
            for _ in range(args.estops):
                rid, trace, t0 = start_run(svc, 60)
                hit = asyncio.run(load(svc, rid, channels, t0, 30, estop_at=3.0))
                svc.wait_run(rid, ("faulted",))
                latencies.append(estop_latency_ms(trace, t0, hit["posted"]))
                svc.http.post("/api/estop/reset", headers=svc.auth).raise_for_status()
        finally:
            svc.kill()
    lat = np.concatenate([c["latency"] for c in got["clients"]])
    gets = got["gets"] * 1e3
    out = {"channels": len(channels), "seconds": args.duration, "clients": CLIENTS,
           "lost": [int(c.get("lost", 0)) for c in got["clients"]],
           "samples": [int(len(c["ticks"])) for c in got["clients"]],
           "latency_ms_p95": float(np.percentile(lat, 95) * 1e3),
           "latency_ms_max": float(lat.max() * 1e3),
           "get_run_ms_p50": float(np.percentile(gets, 50)),
           "get_run_ms_p99": float(np.percentile(gets, 99)), "gets": int(len(gets)),
           "exports": len(got["exports"]),
           "exports_ok": sum(1 for code, _ in got["exports"] if code == 200),
           "export_refusals": sorted({body for code, body in got["exports"] if code != 200}),
           "estop_ms": [round(float(v), 2) for v in latencies],
           "estop_ms_median": float(np.median(latencies)) if latencies else None,
           "estop_ms_max": float(max(latencies)) if latencies else None}
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k:>18}: {v}")


if __name__ == "__main__":
    main()

"""The console in headless Chromium under a 64-channel, 1 kHz stream (a benchmark, not a test;
web/README.md "Speed").

A real `hil serve` (lockstep, one paced run of examples/joint-pd.toml at 1 kHz) and Debian's
/usr/bin/chromium driven by Playwright. The page attaches to the run, plots 64 channels at
every tick (decimation 1), and `--pairs` pairs of `--window` s windows follow: one with the page
attached, one with the page gone (about:blank). Reported: the page's frames per second in each
of its windows (counted by requestAnimationFrame in the page), its JavaScript heap at the start
and the end (Chrome's Performance metrics), the samples it counted lost, and the loop's
lateness p99 per window from the trace file with cyclictest's beside it in the same window.

    python3 bench/console_bench.py --pairs 5 --window 12
"""

import argparse
import json
import sys
import threading
import time
from pathlib import Path
from tempfile import TemporaryDirectory

import numpy as np
from playwright.sync_api import sync_playwright

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from console_browser import wait_js  # noqa: E402
from service_process import Service  # noqa: E402

from hil.loop.trace_file import load_trace  # noqa: E402
from hil.tools import cyclictest  # noqa: E402

SETUP = ROOT / "examples" / "joint-pd.toml"
CHROMIUM = "/usr/bin/chromium"
CHANNELS = 64
COUNT_FRAMES = """() => { window.__frames = 0;
  const f = () => { window.__frames += 1; requestAnimationFrame(f); };
  requestAnimationFrame(f); }"""


def heap_mb(cdp) -> float:
    metrics = {m["name"]: m["value"] for m in cdp.send("Performance.getMetrics")["metrics"]}
    return metrics["JSHeapUsedSize"] / 1e6


def attach_page(browser, svc, names: list):
    """The console on the running run, plotting `names` at every tick."""
    page = browser.new_page(viewport={"width": 1280, "height": 720})
    page.goto(svc.url + "/")
    page.fill("#token", svc.token)
    wait_js(page, "window.hilConsole && window.hilConsole.run "
                  "&& window.hilConsole.stream.state === 'live'", 60)
    page.fill("#decimation", "1")
    page.dispatch_event("#decimation", "change")
    page.evaluate("(names) => { const t = window.hilConsole.ticked; t.clear(); "
                  "names.forEach((n) => t.add(n)); }", names)
    page.click("#add-plot")
    wait_js(page, "window.hilConsole.stream.state === 'live' && "
                  "window.hilConsole.stream.samples > 1000", 60)
    page.evaluate(COUNT_FRAMES)
    cdp = page.context.new_cdp_session(page)
    cdp.send("Performance.enable")
    return page, cdp


def window(svc, rid: int, seconds: float, page=None) -> dict:
    """One window: the ticks it spans, cyclictest's p99 beside it, and with a page its frames
    per second."""
    beside = {}
    ct = threading.Thread(target=lambda: beside.update(s=cyclictest.run(1e-3, seconds)))
    tick0 = svc.http.get(f"/api/runs/{rid}").json()["tick"]
    frames0 = page.evaluate("window.__frames") if page else 0
    t0 = time.monotonic()
    ct.start()
    ct.join()
    out = {"with_page": page is not None,
           "ticks": [tick0, svc.http.get(f"/api/runs/{rid}").json()["tick"]],
           "cyclictest_p99_us": float(np.percentile(beside["s"], 99)) if len(
               beside.get("s", ())) else None}
    if page is not None:
        out["fps"] = (page.evaluate("window.__frames") - frames0) / (time.monotonic() - t0)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pairs", type=int, default=3, help="window pairs with / without page")
    ap.add_argument("--window", type=float, default=10.0, help="one window, s")
    ap.add_argument("--json", action="store_true", help="the figures as one JSON line")
    args = ap.parse_args(argv)
    with TemporaryDirectory() as tmp, sync_playwright() as pw:
        svc = Service(Path(tmp) / "data")
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True)
        try:
            svc.http.post("/api/setups", params={"name": "jpd"}, content=SETUP.read_bytes(),
                          headers={**svc.auth, "content-type": "application/toml"}
                          ).raise_for_status()
            symbols = [s["name"] for s in svc.http.get("/api/setups/jpd/symbols").json()[
                "symbols"]][:CHANNELS]
            seconds = 2 * args.pairs * args.window + 120
            rid = svc.http.post("/api/runs", headers=svc.auth,
                                json={"setup": "jpd", "duration_s": seconds}).json()["id"]
            run = svc.wait_run(rid, ("running",))
            page, cdp = attach_page(browser, svc, symbols)
            heap = [heap_mb(cdp)]
            windows = []
            for _ in range(args.pairs):
                windows.append(window(svc, rid, args.window, page))
                heap.append(heap_mb(cdp))
                lost = page.evaluate("window.hilConsole.stream.lost")
                page.close()
                windows.append(window(svc, rid, args.window))
                page, cdp = attach_page(browser, svc, symbols)
            page.close()
            svc.http.post(f"/api/runs/{rid}/stop", headers=svc.auth)
            svc.wait_run(rid, ("stopped", "done"))
            trace = load_trace(run["run_dir"] + "/trace.htr")  # read while it exists
            ticks, lateness = np.asarray(trace["tick"]), np.asarray(trace["lateness_us"])
        finally:
            browser.close()
            svc.kill()
    for w in windows:
        a, b = w["ticks"]
        sel = (ticks >= a) & (ticks < b)
        w["lateness_us_p99"] = float(np.percentile(lateness[sel], 99))
    pairs = [(w["lateness_us_p99"], v["lateness_us_p99"]) for w, v in
             zip(windows[::2], windows[1::2], strict=True)]
    ratios = [a / b if b > 0 else None for a, b in pairs]
    out = {"channels": len(symbols), "decimation": 1, "windows": windows,
           "fps": [round(w["fps"], 1) for w in windows if w["with_page"]],
           "heap_mb": [round(h, 1) for h in heap], "lost_last_page": lost,
           "lateness_p99_ratio": {
               "median": float(np.median([r for r in ratios if r is not None])),
               "min": min(r for r in ratios if r is not None),
               "max": max(r for r in ratios if r is not None)}}
    print(json.dumps(out) if args.json else json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

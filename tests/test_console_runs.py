"""The console's runs (web/overlay.js) in headless Chromium against a real `hil serve --rig
lockstep`: the XY view's points are the trace's (its CSV export at the same ticks); finished
runs overlaid show one curve per run and arm with the trace's values and a legend naming each
run, and a seventh run is refused. Fixtures and helpers: tests/console_browser.py."""

import csv
import io
from pathlib import Path

import console_browser as cb
import numpy as np
from console_browser import VIEWPORT, open_console, start_from_page, wait_js

from hil.loop.trace_file import load_trace

browser, page, service = cb.browser, cb.page, cb.service  # the shared fixtures
SIGNAL = "left.q1"


def trace_csv(service, run_id: int, channels: str) -> dict:
    """The run's CSV export as columns by name (the header's `name [unit]` without the unit)."""
    got = service.http.get(f"/api/runs/{run_id}/trace.csv", params={"channels": channels})
    assert got.status_code == 200, got.text
    rows = list(csv.reader(io.StringIO(got.text)))
    names = [h.split(" [")[0] for h in rows[0]]
    return {n: np.array([float(r[i]) for r in rows[1:]]) for i, n in enumerate(names)}


def finished_run(service, duration_s: float) -> dict:
    got = service.http.post("/api/runs", headers=service.auth,
                            json={"setup": "line", "duration_s": duration_s, "paced": False})
    assert got.status_code == 201, got.text
    return service.wait_run(got.json()["id"], ("done",))


def test_the_xy_view_draws_the_traces_points(page, service):
    open_console(page, service)
    run_id = start_from_page(page, service, 1.0)
    wait_js(page, "window.hilConsole.stream.end", timeout_s=60)
    service.wait_run(run_id, ("done",))
    assert page.evaluate("window.hilConsole.stream.lost") == 0
    paths = page.evaluate("window.hilConsole.xy.paths")
    decimation = int(page.input_value("#decimation"))
    trace = trace_csv(service, run_id, "left.x,left.y,right.x,right.y")
    at = trace["tick"] % decimation == 0  # the ticks the page asked the stream for
    for arm in ("left", "right"):
        for axis in ("x", "y"):
            np.testing.assert_array_equal(paths[arm][axis], trace[f"{arm}.{axis}"][at])


def test_an_overlay_of_two_runs_and_a_seventh_refused(page, service, tmp_path):
    a, b = finished_run(service, 2.5), finished_run(service, 3.2)
    open_console(page, service)
    page.click("#refresh-runs")
    for run in (a, b):
        wait_js(page, f"document.getElementById('overlay-pick-{run['id']}')")
        page.check(f"#overlay-pick-{run['id']}")
    page.select_option("#overlay-signal", SIGNAL)
    page.click("#overlay-show")
    wait_js(page, "window.hilConsole.overlay.data.curves.length === 4")
    data = page.evaluate("""() => { const d = window.hilConsole.overlay.data;
        return {curves: d.curves.map(({letter, run, arm, x, y}) => ({letter, run, arm, x, y})),
                runs: d.runs.map(({letter, id, ticks, t, columns}) =>
                                 ({letter, id, ticks, t, signal: columns[d.signal]})),
                signal: d.signal}; }""")
    assert data["signal"] == SIGNAL
    assert [(c["letter"], c["run"], c["arm"]) for c in data["curves"]] == [
        ("a", a["id"], "left"), ("a", a["id"], "right"),
        ("b", b["id"], "left"), ("b", b["id"], "right")]
    curves = {(c["run"], c["arm"]): c for c in data["curves"]}
    for run, drawn in zip((a, b), data["runs"], strict=True):
        trace = load_trace(str(Path(run["run_dir"]) / "trace.htr"))
        ticks = np.array(drawn["ticks"], dtype=np.int64)
        # a decimated download: fewer points than the trace, from its first tick, evenly
        assert 10 < len(ticks) <= 2000 < len(trace)
        assert ticks[0] == trace.ticks[0] and len(set(np.diff(ticks))) == 1
        rows = np.searchsorted(trace.ticks, ticks)
        np.testing.assert_array_equal(trace.ticks[rows], ticks)
        np.testing.assert_allclose(drawn["t"], trace["t"][rows], rtol=0, atol=1e-12)
        np.testing.assert_array_equal(drawn["signal"], trace[SIGNAL][rows])
        for arm in ("left", "right"):
            np.testing.assert_array_equal(curves[(run["id"], arm)]["x"], trace[f"{arm}.x"][rows])
            np.testing.assert_array_equal(curves[(run["id"], arm)]["y"], trace[f"{arm}.y"][rows])
    # the signal's plot has one series a run, the legend names each run by letter, id, setup
    labels = page.evaluate("window.hilConsole.overlay.uplot.series.map((s) => s.label)")
    assert labels[1:] == [f"a: {SIGNAL}", f"b: {SIGNAL}"]
    assert page.locator("#overlay-legend li").all_text_contents() == [
        f"a: run {a['id']} (line, done)", f"b: run {b['id']} (line, done)"]
    for width, height in ((1280, 720), (1920, 1080)):
        page.set_viewport_size({"width": width, "height": height})
        page.locator("#overlay-xy").scroll_into_view_if_needed()
        page.screenshot(path=str(tmp_path / f"overlay-{width}x{height}.png"))
    page.set_viewport_size(VIEWPORT)
    # six on one figure at most: the seventh box ticked is refused with a message
    more = [finished_run(service, 0.3) for _ in range(5)]
    page.click("#refresh-runs")
    wait_js(page, f"document.getElementById('overlay-pick-{more[-1]['id']}')")
    for run in more[:4]:
        page.check(f"#overlay-pick-{run['id']}")
    page.click(f"#overlay-pick-{more[4]['id']}")
    wait_js(page, "document.getElementById('message').textContent.includes('at most 6 runs')")
    assert not page.is_checked(f"#overlay-pick-{more[4]['id']}")
    assert page.evaluate("window.hilConsole.overlay.chosen.size") == 6

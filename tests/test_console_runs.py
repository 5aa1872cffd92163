"""The console's runs (web/overlay.js) in headless Chromium against a real `hil serve --rig
lockstep`: the XY view's points are the trace's (its CSV export at the same ticks); finished
runs overlaid show one curve per run and arm with the trace's values and a legend naming each
run, and a seventh run is refused. Fixtures and helpers: tests/console_browser.py."""

from pathlib import Path

import console_browser as cb
import numpy as np
from console_browser import allow_refusals, open_console, screenshots, start_from_page, wait_js

from hil.loop.trace_file import load_trace

browser, page, service = cb.browser, cb.page, cb.service  # the shared fixtures
SIGNAL = "left.q1"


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
    trace = cb.trace_csv(service, run_id, "left.x,left.y,right.x,right.y")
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
    screenshots(page, tmp_path, "overlay", "#overlay-xy")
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


def group_of(page, values: dict):
    for name, value in values.items():
        page.select_option("#group-param", name)
        page.fill("#group-value", str(value))
        page.click("#group-add")


def message(page) -> str:
    return page.locator("#message").text_content()


def test_gains_changed_as_a_group_change_at_one_tick(page, service, tmp_path):
    allow_refusals(page, 422, "/params")
    open_console(page, service)
    run_id = start_from_page(page, service, 6.0)
    wait_js(page, "window.hilConsole.run.state === 'running' && window.hilConsole.run.tick > 50",
            timeout_s=90)
    # one off-diagonal entry alone would make K unsymmetric: the loop refuses the group, and
    # the page shows the loop's own reason
    group_of(page, {"ctrl.K_xy": 100})
    page.click("#group-apply")
    wait_js(page, "document.getElementById('message').textContent.startsWith('group refused')")
    refused = service.http.post(f"/api/runs/{run_id}/params", headers=service.auth,
                                json={"values": {"ctrl.K_xy": 100}})
    assert refused.status_code == 422
    assert refused.json()["errors"][0]["reason"] in message(page)
    page.click("text=Remove ctrl.K_xy")
    # two gains at a tick given, then two dampings ramped from the next tick
    at = page.evaluate("window.hilConsole.run.tick") + 2000  # the page's steps take a while
    group_of(page, {"ctrl.K_xx": 900, "ctrl.K_yy": 800})
    page.fill("#group-tick", str(at))
    page.click("#group-apply")
    wait_js(page, f"document.getElementById('message').textContent"
                  f".startsWith('group applied at tick {at}')")
    for name in ("ctrl.K_xx", "ctrl.K_yy"):
        page.click(f"text=Remove {name}")
    group_of(page, {"ctrl.B_xx": 400, "ctrl.B_yy": 420})
    page.fill("#group-tick", "")
    page.fill("#group-ramp", "100")
    page.click("#group-apply")
    wait_js(page, "document.getElementById('message').textContent"
                  ".startsWith('group applied at tick')")
    ramp_at = page.evaluate("window.hilConsole.group.last.at_tick")
    screenshots(page, tmp_path, "group", "#group-apply")
    run = service.wait_run(run_id, ("done",))
    trace = load_trace(str(Path(run["run_dir"]) / "trace.htr"))
    setup = service.http.get("/api/setups/line").json()["setup"]["controller"]

    def first_tick(name, value):
        return int(trace.ticks[np.flatnonzero(trace[name] == value)[0]])

    assert first_tick("ctrl.K_xx", 900) == first_tick("ctrl.K_yy", 800) == at
    row = int(np.searchsorted(trace.ticks, at))
    assert trace["ctrl.K_xx"][row - 1] == trace["ctrl.K_yy"][row - 1] == setup["K"]
    # the ramp: both move from the tick it applied at and reach their targets together
    end = first_tick("ctrl.B_xx", 400)
    assert end == first_tick("ctrl.B_yy", 420) == ramp_at + 99
    start = int(np.searchsorted(trace.ticks, ramp_at))
    for name in ("ctrl.B_xx", "ctrl.B_yy"):
        moving = trace[name][start - 1:start + 100]
        assert moving[0] == setup["B"] and np.all(np.diff(moving) > 0)


def test_a_single_capture_armed_during_a_run(page, service, tmp_path):
    # the service answers 404 until the loop has completed a capture (docs/service.md); the
    # page asks until it has one
    allow_refusals(page, 404, "/captures/latest")
    open_console(page, service)
    page.select_option("#cap-symbol", "left.x")
    page.select_option("#cap-kind", "rising")
    page.fill("#cap-level", "-0.2")  # the left arm's way back passes it (the setup's phases)
    page.fill("#cap-points", "400")
    page.fill("#cap-pre", "0.25")
    page.fill("#cap-decimation", "2")
    page.fill("#cap-channels", "left.x, left.y")
    run_id = start_from_page(page, service, 3.0)
    wait_js(page, "window.hilConsole.run.state === 'running'", timeout_s=90)
    page.click("#cap-arm")
    wait_js(page, "document.getElementById('cap-state').textContent.startsWith('armed')")
    capture = wait_js(page, "window.hilConsole.captures.latest", timeout_s=60)
    drawn = page.evaluate("window.hilConsole.captures.plot.data")
    run = service.wait_run(run_id, ("done",))
    trace = load_trace(str(Path(run["run_dir"]) / "trace.htr"))
    ticks = np.array(capture["ticks"], dtype=np.int64)
    k = capture["trigger_tick"]
    assert len(ticks) == 400 and capture["decimation"] == 2 and not capture["forced"]
    assert ticks[capture["trigger_index"]] == k and capture["trigger_index"] == 100
    assert set(np.diff(ticks)) == {2}
    # the trigger tick is where the trace's left.x first rises through the level
    row = int(np.searchsorted(trace.ticks, k))
    assert trace["left.x"][row - 1] < -0.2 <= trace["left.x"][row]
    rows = np.searchsorted(trace.ticks, ticks)
    for name in ("left.x", "left.y"):
        np.testing.assert_array_equal(capture["samples"][name], trace[name][rows])
    # its own plot: time from the trigger tick, the captured values
    np.testing.assert_allclose(drawn[0], trace["t"][rows] - trace["t"][row], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(drawn[1], capture["samples"]["left.x"])
    assert page.locator("#cap-state").text_content().startswith(f"captured: trigger at tick {k}")
    screenshots(page, tmp_path, "capture", "#capture-plot")

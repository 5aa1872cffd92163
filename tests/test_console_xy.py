"""The console's XY view (web/xy.js) in headless Chromium against a real `hil serve --rig
lockstep`: the straight segment of each phase begun starts where the trace's end-effector was
at the phase's first tick and ends at the setup's target; the payload's string joins both
arms' newest drawn points, and a setup without payload draws none. Fixtures and helpers:
tests/console_browser.py."""

import tomllib

import console_browser as cb
import numpy as np
from console_browser import ROOT, TOML, open_console, start_from_page, wait_js

browser, page, service = cb.browser, cb.page, cb.service  # the shared fixtures
XY = ("left.x", "left.y", "right.x", "right.y")
STRING = ROOT / "examples" / "dual-arm-string.toml"


def run_to_its_end(tab, service, duration_s: float) -> int:
    """A run started from the page, streamed at every tick, until the stream's end."""
    tab.fill("#decimation", "1")
    run_id = start_from_page(tab, service, duration_s)
    wait_js(tab, "window.hilConsole.stream.end", timeout_s=60)
    service.wait_run(run_id, ("done",))
    assert tab.evaluate("window.hilConsole.stream.lost") == 0
    return run_id


def test_each_phase_begun_has_its_straight_segment(page, service):
    setup = tomllib.loads(cb.SETUP.read_text())
    open_console(page, service)
    # both phases begun (1.2 s each), the second not ended
    run_id = run_to_its_end(page, service, 2.0)
    trace = cb.trace_csv(service, run_id, ",".join((*XY, "exp.phase")))
    phase = trace["exp.phase"]
    first = np.flatnonzero(np.concatenate(([True], phase[1:] != phase[:-1])))
    assert phase[first].tolist() == [0, 1] and trace["tick"][first[1]] > 0
    segments = page.evaluate("window.hilConsole.xy.segments")
    assert sorted((s["phase"], s["arm"]) for s in segments) == [
        (0, "left"), (0, "right"), (1, "left"), (1, "right")]
    for s in segments:
        row = first[s["phase"]]
        assert s["tick"] == trace["tick"][row]
        assert s["start"] == [trace[f"{s['arm']}.x"][row], trace[f"{s['arm']}.y"][row]]
        assert s["end"] == setup["phases"][s["phase"]][s["arm"]]
    # the three-part straight line has no payload: no string drawn, though both paths are
    assert page.evaluate("window.hilConsole.xy.paths.left.x.length") > 0
    assert page.evaluate("window.hilConsole.xy.payloadLine") is None


def test_the_payloads_string_joins_the_newest_points(page, service):
    got = service.http.post("/api/setups", params={"name": "string"},
                            content=STRING.read_bytes(), headers={**service.auth, **TOML})
    assert got.status_code in (200, 201), got.text
    # a setup with other kernels (observer, coupling) compiles them here, not in the page
    assert service.http.get("/api/setups/string/symbols", timeout=300).status_code == 200
    open_console(page, service)
    page.select_option("#setup", "string")
    wait_js(page, "window.hilConsole.setup && window.hilConsole.setup.name "
                  "=== 'dual-arm string transport'")
    assert page.evaluate("window.hilConsole.xy.payloadLine") is None  # no sample yet
    # ended while both arms still move (later the left one rests at its target), so the
    # newest point differs from the one before it
    run_to_its_end(page, service, 0.4)
    drawn = page.evaluate("""() => { const xy = window.hilConsole.xy;
        return {line: xy.payloadLine, paths: xy.paths, segments: xy.segments}; }""")
    paths = drawn["paths"]
    for arm in ("left", "right"):
        assert paths[arm]["x"][-1] != paths[arm]["x"][-2], arm
    assert drawn["line"] == [[paths[a][axis][-1] for axis in ("x", "y")]
                             for a in ("left", "right")]
    assert drawn["line"][0] != drawn["line"][1]
    assert [(s["phase"], s["arm"]) for s in drawn["segments"]] == [(0, "left"), (0, "right")]

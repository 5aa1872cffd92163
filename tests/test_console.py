"""The web console (web/) in Debian's headless Chromium, driven by Playwright, against a real
`hil serve --rig lockstep` process (paced) on a loopback port: the page loads clean, a run
started from the page streams into the plot (read from the plot's own data and compared with
the run's trace file), stop and the e-stop key end the run, a note holding HTML stays text.
`/docs` loads clean too (the service's own acceptance).

The shared fixtures and helpers: tests/console_browser.py."""

import csv
import time
from pathlib import Path

import console_browser as cb
import numpy as np
import pytest
from console_browser import LIVE, PAGE_WAIT_S, VIEWPORT, open_console, start_from_page, wait_js
from service_process import Service
from starlette.testclient import TestClient

from hil.loop.trace_file import load_trace
from hil.service.app import ServiceConfig, create_app

browser, page, service = cb.browser, cb.page, cb.service  # the shared fixtures

def test_page_loads_clean_with_its_csp(page, service):
    response = open_console(page, service, token=False)
    assert "default-src 'self'" in response.headers["content-security-policy"]
    # the symbol table of the stored setup came from the service, the default plot holds the
    # end-effectors' coordinates, and the e-stop's key is the documented one
    names = page.evaluate("window.hilConsole.symbols.map((s) => s.name)")
    assert "left.x" in names and "right.y" in names
    assert page.evaluate("window.hilConsole.plots[0].channels.map((c) => c.name)") == [
        "left.x", "left.y", "right.x", "right.y"]
    assert page.evaluate("window.hilConsole.estopKey") == "Escape"
    assert page.locator("#link").text_content() == "service: connected"
    assert page.locator("#estop").is_visible()
    # the token stays out of the URL and in the tab's sessionStorage
    page.fill("#token", service.token)
    assert service.token not in page.url
    assert page.evaluate("sessionStorage.getItem('hil.token')") == service.token
    page.fill("#search", "rad/s")
    shown = page.locator("#symbols li").all_text_contents()
    assert shown and all("rad/s" in s for s in shown)


def test_keyboard_reaches_every_control_and_both_sizes_render(page, service, tmp_path):
    open_console(page, service, token=False)
    page.wait_for_selector('#setup-form [data-path="controller.K"]')  # the setup's form
    controls = page.evaluate("""() => [...document.querySelectorAll(
        'button, input, select, textarea')].map((e) => e.id || e.value)""")
    reached = []
    for _ in range(len(controls) + 5):
        page.keyboard.press("Tab")
        reached.append(page.evaluate("document.activeElement.id || document.activeElement.value"))
    assert set(controls) <= set(reached), sorted(set(controls) - set(reached))
    assert reached[0] == "estop"  # the first stop of the tab order
    # the sections in the page's order: the run (a parameter group inside it), the traces,
    # the trigger, the history with its overlay, the setup's form
    order = ["start", "param", "group-apply", "notes", "search", "cap-symbol", "cap-arm",
             "refresh-runs", "overlay-show", "setup-save", "setup.controller.K"]
    assert [reached.index(c) for c in order] == sorted(reached.index(c) for c in order)
    for width, height in ((1280, 720), (1920, 1080)):
        page.set_viewport_size({"width": width, "height": height})
        box = page.locator("#estop").bounding_box()
        assert box and box["y"] + box["height"] <= height
        page.screenshot(path=str(tmp_path / f"console-{width}x{height}.png"))


def test_console_files_are_open_beyond_loopback_and_nothing_else_is(tmp_path):
    """In process: bound to a lab address, the page and its files load without a token (the
    page then sends the one typed into it), with the console's CSP; the API still needs one;
    only the console's own files are served."""
    app = create_app(ServiceConfig(data_dir=tmp_path, token="t", host="192.168.1.20"))
    # starlette's client runs the app on a thread of its own (this module's Playwright holds
    # an event loop on this one); no lifespan: no rig is needed to serve files
    client = TestClient(app, base_url="http://192.168.1.20")
    for path, kind in (("/", "text/html"), ("/console/console.js", "text/javascript"),
                       ("/console/console.css", "text/css"),
                       ("/vendor/uplot/uPlot.esm.js", "text/javascript")):
        got = client.get(path)
        assert got.status_code == 200, (path, got.text)
        assert got.headers["content-type"].startswith(kind)
        assert got.headers["content-security-policy"].startswith("default-src 'self'")
    assert client.get("/api/runs").status_code == 401
    for path in ("/console/package.json", "/console/README.md", "/console/..%2Fpyproject.toml",
                 "/vendor/uplot/uPlot.cjs.js", "/vendor/uplot/..%2F..%2F..%2Fpackage.json"):
        assert client.get(path).status_code == 404, path


def test_docs_load_clean(page, service):
    page.goto(service.url + "/docs")
    page.wait_for_selector(".swagger-ui .opblock", timeout=PAGE_WAIT_S * 1000)
    assert page.locator(".swagger-ui .opblock").count() > 10


def test_live_points_arrive_in_the_plot(page, service):
    open_console(page, service)
    run_id = start_from_page(page, service, 4.0)
    # points arrive while the run still goes
    wait_js(page, "window.hilConsole.plots[0].data[0].length > 20")
    assert service.http.get(f"/api/runs/{run_id}").json()["state"] in LIVE
    wait_js(page, "window.hilConsole.stream.end", timeout_s=60)
    data = np.array(page.evaluate("window.hilConsole.plots[0].data"))
    stream = page.evaluate("window.hilConsole.stream")
    decimation = int(page.input_value("#decimation"))
    run = service.wait_run(run_id, ("done",))
    trace = load_trace(str(Path(run["run_dir"]) / "trace.htr"))
    wanted = trace.ticks % decimation == 0
    # the plot starts at the run's start and holds every decimated tick of the trace, with
    # the trace's values, unless the page was told it lost some
    assert stream["lost"] == 0 and stream["end"]["state"] == "done"
    assert len(data[0]) == int(wanted.sum()) == stream["samples"]
    np.testing.assert_allclose(data[0], trace["t"][wanted], rtol=0, atol=1e-12)
    for row, name in zip(data[1:], ("left.x", "left.y", "right.x", "right.y"), strict=True):
        np.testing.assert_array_equal(row, trace[name][wanted])
    # the XY view drew the same points as the trace's end-effector coordinates
    paths = page.evaluate("window.hilConsole.xy.paths")
    for arm in ("left", "right"):
        for axis in ("x", "y"):
            np.testing.assert_array_equal(paths[arm][axis], trace[f"{arm}.{axis}"][wanted])


def test_a_gain_changed_from_the_page_shows_in_the_trace(page, service):
    open_console(page, service)
    page.fill("#search", "ctrl.K_")
    page.check("#symbols input[value='ctrl.K_xx']")
    page.click("#add-plot")
    run_id = start_from_page(page, service, 60.0)
    wait_js(page, "window.hilConsole.plots.length === 2 "
                  "&& window.hilConsole.plots[1].data[0].length > 10")
    before = page.evaluate("window.hilConsole.plots[1].data[1].slice(-1)[0]")
    setup_k = service.http.get("/api/setups/line").json()["setup"]["controller"]["K"]
    assert before == pytest.approx(setup_k if np.isscalar(setup_k) else setup_k[0][0])
    page.select_option("#param", "ctrl.K_xx")
    page.fill("#param-value", "900")
    page.click("#apply")
    wait_js(page, "window.hilConsole.plots[1].data[1].slice(-1)[0] === 900")
    log = service.http.get(f"/api/runs/{run_id}").json()["param_log"]
    assert any(entry.get("values", {}).get("ctrl.K_xx") == 900 for entry in log), log


def test_a_csv_downloads_from_the_history(page, service, tmp_path):
    open_console(page, service)
    run_id = start_from_page(page, service, 1.0)
    run = service.wait_run(run_id, ("done",))
    wait_js(page, f"document.querySelector('#runs tr[data-run=\"{run_id}\"]')")
    with page.expect_download() as got:
        page.click(f"#runs tr[data-run='{run_id}'] button[data-file='trace.csv']")
    path = tmp_path / "trace.csv"
    got.value.save_as(path)
    trace = load_trace(str(Path(run["run_dir"]) / "trace.htr"))
    assert got.value.suggested_filename == f"run-{run_id}-trace.csv"
    lines = [line for line in path.read_text().splitlines() if line and line[0] != "#"]
    rows = list(csv.reader(lines))
    column = [i for i, name in enumerate(rows[0]) if name.split(" [")[0] == "left.x"]
    assert column, rows[0]
    assert len(rows) - 1 == len(trace)  # a header row, then one row a tick
    np.testing.assert_allclose([float(r[column[0]]) for r in rows[1:]], trace["left.x"],
                               rtol=1e-8, atol=1e-12)


def test_stop_from_the_page(page, service):
    open_console(page, service)
    run_id = start_from_page(page, service, 60.0)
    wait_js(page, "window.hilConsole.run.state === 'running' "
                  "&& window.hilConsole.run.tick > 1500", timeout_s=90)
    # a page opened mid-run attaches to it and draws it from its start (the replay)
    page.reload()
    wait_js(page, "window.hilConsole && window.hilConsole.run && window.hilConsole.plots.length "
                  "&& window.hilConsole.plots[0].data[0].length > 100")
    assert page.evaluate("window.hilConsole.run.id") == run_id
    assert page.evaluate("window.hilConsole.plots[0].data[0][0]") == 0.0
    # hold and resume from the page
    page.click("#hold")
    wait_js(page, "window.hilConsole.run.state === 'held'")
    assert service.http.get(f"/api/runs/{run_id}").json()["state"] == "held"
    page.click("#resume")
    wait_js(page, "window.hilConsole.run.state === 'running'")
    # a paused view keeps what it drew while the samples go on arriving
    page.click("#pause")
    drawn = page.evaluate("window.hilConsole.plots[0].draws")
    held = page.evaluate("window.hilConsole.plots[0].data[0].length")
    wait_js(page, f"window.hilConsole.plots[0].data[0].length > {held + 50}")
    assert page.evaluate("window.hilConsole.plots[0].draws") == drawn
    page.click("#pause")
    wait_js(page, f"window.hilConsole.plots[0].draws > {drawn}")
    page.click("#stop")
    run = service.wait_run(run_id, ("done", "stopped", "faulted"))
    assert run["state"] == "stopped"
    assert run["record"]["stopped_by"] == "admin"
    wait_js(page, "document.getElementById('run-state').textContent === 'stopped'")


def test_the_estop_key_sends_no_token_from_a_text_field(page, service):
    """The page's side alone: Escape typed into a field, the tab holding a token, asks
    POST /api/estop with no Authorization (the door refuses a stale token, and a stop must
    never wait for one). The browser's request is answered here, so no run is needed."""
    asked = []

    def answer(route):
        asked.append(route.request)
        route.fulfill(status=200, content_type="application/json", body='{"ok": true}')

    page.route("**/api/estop", answer)
    open_console(page, service)
    page.focus("#notes")
    page.keyboard.type("typing a note")
    page.keyboard.press("Escape")
    wait_js(page, "document.getElementById('message').textContent.startsWith('E-STOP sent')")
    assert [(r.method, r.headers.get("authorization")) for r in asked] == [("POST", None)]
    assert page.input_value("#notes") == "typing a note"


def test_estop_key_with_the_focus_in_a_text_field(page, service):
    open_console(page, service)
    run_id = start_from_page(page, service, 60.0)
    wait_js(page, "window.hilConsole.run.state === 'running'", timeout_s=90)
    page.focus("#notes")
    page.keyboard.type("a note, then")
    page.keyboard.press("Escape")
    run = service.wait_run(run_id, ("done", "stopped", "faulted"))
    assert run["state"] == "faulted" and run["fault"] == "estop_request"
    reset = service.http.post("/api/estop/reset", headers=service.auth)
    assert reset.is_success, reset.text


def test_a_note_holding_html_stays_text(page, service):
    note = '<img src=x onerror="window.pwned = 1"> <b>bold?</b>'
    open_console(page, service)
    run_id = start_from_page(page, service, 1.0)
    page.fill("#notes", note)
    page.click("#save-notes")
    wait_js(page, "document.getElementById('notes-shown').textContent.length > 0")
    shown = page.locator("#notes-shown")
    assert shown.text_content() == note
    assert shown.locator("img, b").count() == 0
    assert page.evaluate("window.pwned === undefined")
    assert service.http.get(f"/api/runs/{run_id}").json()["notes"] == note
    # the history shows it as text too
    cell = page.locator("#runs tr", has_text=f"{note}").first.locator("td.notes")
    assert cell.text_content() == note
    assert page.locator("#runs img, #runs b").count() == 0


def test_a_lost_service_is_shown_within_a_second(browser, tmp_path):
    """Its own service, killed under the page: the page says within 1 s that the link is
    gone and that its e-stop cannot reach the rig."""
    svc = Service(tmp_path / "data", "--rig", "lockstep")
    context = browser.new_context(viewport=VIEWPORT)
    try:
        tab = context.new_page()
        tab.goto(svc.url + "/")
        wait_js(tab, "window.hilConsole && window.hilConsole.linkUp")
        assert tab.locator("#lost").is_hidden()
        svc.proc.kill()
        svc.proc.wait()
        gone = time.monotonic()
        wait_js(tab, "!document.getElementById('lost').hidden", timeout_s=5)
        assert time.monotonic() - gone < 1.0
        assert "E-STOP cannot reach the rig" in tab.locator("#lost").text_content()
        assert tab.locator("#link").text_content() == "service: NO CONNECTION"
        tab.screenshot(path=str(tmp_path / "lost.png"))
    finally:
        context.close()
        assert not svc.kill(), "children of hil serve outlived it"

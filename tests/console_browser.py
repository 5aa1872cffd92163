"""What the console's browser tests share (tests/test_console*.py): a real `hil serve --rig
lockstep` process with the example setup stored as `line`, Debian's headless Chromium driven by
Playwright, a fresh tab per test that fails it on any browser console error, and the page's
helpers. Each test module imports the fixtures it uses (module-scoped: one service a module).

Playwright's own browsers are not used: /usr/bin/chromium is (tests/run.sh installs it)."""

import csv
import io
import re
import time
from pathlib import Path

import numpy as np
import pytest
from playwright.sync_api import sync_playwright
from service_process import ROOT, Service

CHROMIUM = Path("/usr/bin/chromium")
SETUP = ROOT / "examples" / "three-part-straight-line.toml"
TOML = {"content-type": "application/toml"}
VIEWPORT = {"width": 1280, "height": 720}
PAGE_WAIT_S = 30.0
LIVE = ("idle", "configuring", "armed", "running", "held", "stopping")
ENDED = ("done", "stopped", "faulted", "interrupted", "invalid")
# Chromium logs every HTTP answer >= 400 to the console as an error, a refusal the page asked
# for and shows included: a test names those it provokes (allow_refusals), any other fails it.
REFUSED = re.compile(r"Failed to load resource: the server responded with a status of (\d+)")
_allowed: dict[int, list[tuple[int, str]]] = {}


def allow_refusals(tab, status: int, path: str):
    """The page will be refused with `status` on a URL holding `path`: not a console error."""
    _allowed.setdefault(id(tab), []).append((status, path))


def _unexpected(tab, message) -> bool:
    got = REFUSED.match(message.text)
    url = (message.location or {}).get("url", "")
    return not (got and any(int(got[1]) == status and path in url
                            for status, path in _allowed.get(id(tab), ())))


def console_service(folder, rig: str = "lockstep") -> Service:
    """`hil serve --rig RIG` in `folder` with the example setup stored as `line`."""
    svc = Service(folder / "data", "--rig", rig)
    got = svc.http.post("/api/setups", params={"name": "line"}, content=SETUP.read_bytes(),
                        headers={**svc.auth, **TOML})
    assert got.status_code == 201, got.text
    # the first symbol table in a fresh tree compiles the loop's kernels: here, not in a page
    assert svc.http.get("/api/setups/line/symbols", timeout=300).status_code == 200
    return svc


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    svc = console_service(tmp_path_factory.mktemp("console"))
    yield svc
    assert not svc.kill(), "children of hil serve outlived it"


def trace_csv(service, run_id: int, channels: str) -> dict:
    """The run's CSV export as columns by name (the header's `name [unit]` without the unit)."""
    got = service.http.get(f"/api/runs/{run_id}/trace.csv", params={"channels": channels})
    assert got.status_code == 200, got.text
    rows = list(csv.reader(io.StringIO(got.text)))
    names = [h.split(" [")[0] for h in rows[0]]
    return {n: np.array([float(r[i]) for r in rows[1:]]) for i, n in enumerate(names)}


@pytest.fixture(scope="module")
def browser():
    assert CHROMIUM.is_file(), "no /usr/bin/chromium: apt-get install chromium (tests/run.sh)"
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=str(CHROMIUM), headless=True)
        yield b
        b.close()


@pytest.fixture
def page(browser, service, tmp_path):
    """A fresh tab (its own sessionStorage) at 1280 x 720; the test fails on any error the
    browser's console showed. A screenshot of the end goes to the test's folder."""
    context = browser.new_context(viewport=VIEWPORT)
    tab = context.new_page()
    errors = []
    tab.on("console", lambda m: errors.append(m.text)
           if m.type == "error" and _unexpected(tab, m) else None)
    tab.on("pageerror", lambda e: errors.append(f"uncaught: {e}"))
    yield tab
    tab.screenshot(path=str(tmp_path / "end.png"), full_page=True)
    context.close()
    _allowed.pop(id(tab), None)
    active = service.http.get("/api/health").json()["run"]
    if active is not None:  # leave the rig free for the next test
        service.http.post(f"/api/runs/{active}/stop", headers=service.auth)
        service.wait_run(active, ENDED)
    assert not errors, f"browser console errors: {errors}"


def wait_js(tab, expression: str, timeout_s: float = PAGE_WAIT_S):
    """Poll `expression` in the page until it is truthy; its value. (Playwright's own
    wait_for_function evaluates strings, which the page's CSP forbids.)"""
    end = time.monotonic() + timeout_s
    while True:
        value = tab.evaluate(expression)
        if value:
            return value
        assert time.monotonic() < end, f"still false after {timeout_s} s: {expression}"
        time.sleep(0.05)


def open_console(tab, service, token: bool = True):
    response = tab.goto(service.url + "/")
    assert response.status == 200
    if token:
        tab.fill("#token", service.token)
    wait_js(tab, "window.hilConsole && window.hilConsole.linkUp "
                 "&& window.hilConsole.plots.length > 0")
    return response


def start_from_page(tab, service, duration_s: float) -> int:
    tab.fill("#duration", str(duration_s))
    tab.click("#start")
    run_id = wait_js(tab, "window.hilConsole.run && window.hilConsole.run.id")
    assert service.http.get(f"/api/runs/{run_id}").json()["state"] in LIVE
    return run_id


SIZES = ((1280, 720), (1920, 1080))  # a laptop, a projector


def screenshots(tab, folder: Path, name: str, selector: str):
    """`selector` in view at both sizes, saved as NAME-WxH.png in `folder`; the page needs no
    sideways scrolling at either."""
    for width, height in SIZES:
        tab.set_viewport_size({"width": width, "height": height})
        tab.locator(selector).scroll_into_view_if_needed()
        assert tab.evaluate("document.documentElement.scrollWidth") <= width, (name, width)
        tab.screenshot(path=str(folder / f"{name}-{width}x{height}.png"))
    tab.set_viewport_size(VIEWPORT)

"""The console's rig panel (web/rig.js) in headless Chromium against a real `hil serve --rig
sim` (its own `hil sim` process), judged against the stand-in's own plant state (GET /api/rig
`standin`, the ground truth): unhomed shown and a move refused for it, homing from the page; a
jog held on the + button (pointer) and on a key moves the joint and its release stops it; the
arms drawn in the XY view are the forward kinematics of the status the page drew them from; a
move to joint angles arrives and one out of reach is refused at its field; the panel's tab
order; during a run the arms follow the streamed angles, the trace's. Fixtures and helpers:
tests/console_browser.py."""

import math
import threading
import time
from pathlib import Path

import console_browser as cb
import numpy as np
import pytest
from console_browser import (
    ENDED,
    allow_refusals,
    open_console,
    screenshots,
    start_from_page,
    wait_js,
)

from hil.loop.trace_file import load_trace

browser, page = cb.browser, cb.page  # the shared fixtures; `service` is this module's own
pytestmark = pytest.mark.timeout(900)
RIG = "window.hilConsole.rig"
LEFT_Q1 = (0, 0)  # [arm, joint] of left.q1 in the rig's lists
RIGHT_Q2 = (1, 1)
# the session's stalls on a shared machine (its loop's own checks, not the page's doing)
STALLS = ("deadline", "sensor_stale")


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    """`hil serve --rig sim`, never homed, with the example setup stored (the page's plots)."""
    svc = cb.console_service(tmp_path_factory.mktemp("rig-console"), "sim")
    yield svc
    assert not svc.kill(), "children of hil serve outlived it"


def truth(service) -> np.ndarray:
    """The stand-in's own joint angles ([arm, joint] rad)."""
    return np.array(service.http.get("/api/rig").json()["standin"]["q"])


def open_rig(tab, service):
    open_console(tab, service)
    wait_js(tab, f"{RIG}.status && {RIG}.status.kind === 'sim'")


def homed(service):
    if not service.http.get("/api/rig").json()["homing"]["homed"]:
        got = service.http.post("/api/rig/home", headers=service.auth, timeout=300)
        assert got.status_code == 200, got.text


def running_session(tab, service):
    """A rig session the page has seen running with measured angles: a jog at 0 rad/s starts
    one when none runs (a stall of the shared machine may have ended the last)."""
    for _ in range(5):
        got = service.http.post("/api/rig/jog", headers=service.auth, timeout=300,
                                json={"joint": "left.q1", "speed_rad_s": 0.0})
        assert got.status_code == 200, got.text
        try:
            return wait_js(tab, f"{RIG}.status.session.state === 'running' "
                                f"&& Array.isArray({RIG}.status.session.q)", timeout_s=5)
        except AssertionError:
            continue
    raise AssertionError(f"no running rig session: {service.http.get('/api/rig').json()}")


class SessionWatch:
    """GET /api/rig every 0.1 s on a thread while a jog is held: whether the session ended
    meanwhile (then the hold says nothing about the page)."""

    def __init__(self, service):
        self.http, self.ended, self.stop = service.http, [], threading.Event()
        self.thread = threading.Thread(target=self.watch)

    def watch(self):
        while not self.stop.wait(0.1):
            session = self.http.get("/api/rig").json()["session"]
            if session.get("ended"):
                self.ended.append(session["ended"])

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join()


def held_jog(tab, service, hold, joint: tuple[int, int]) -> tuple[float, float]:
    """`hold()` holds a jog button for about 1 s and lets go; (how far the joint moved while
    held, how far it moved over 0.5 s after 0.5 s of settling), rad, by the stand-in's own
    angles. Tried again (at most three times) only when the rig session ended under it."""
    for _ in range(3):
        running_session(tab, service)
        releases = tab.evaluate(f"{RIG}.jog.releases")
        q0 = truth(service)[joint]
        with SessionWatch(service) as watch:
            hold()
            wait_js(tab, f"{RIG}.jog.releases > {releases} || {RIG}.jog.error", timeout_s=60)
            time.sleep(0.5)
            settled = truth(service)[joint]
            time.sleep(0.5)
            after = truth(service)[joint]
        if not watch.ended:
            assert tab.evaluate(f"{RIG}.jog.error") is None
            return settled - q0, after - settled
        assert all(any(s in e for s in STALLS) for e in watch.ended), watch.ended
    raise AssertionError(f"the rig session ended under every hold: {watch.ended}")


def test_unhomed_shown_a_move_refused_then_homed_from_the_page(page, service, tmp_path):
    allow_refusals(page, 409, "/api/rig/move")
    open_rig(page, service)
    wait_js(page, "document.getElementById('rig-homed').textContent.startsWith('NOT homed')")
    assert page.locator("#jog-left-q1-plus").is_visible()
    # the drives' rows come from the status: one per axis
    assert page.locator("#rig-drives tr td:first-child").all_text_contents() == [
        "0", "1", "2", "3"]
    page.select_option("#move-by", "q")
    page.fill("#move-left-0", "1.9")
    page.fill("#move-left-1", "-1.5")
    page.click("#move-go")
    wait_js(page, "document.getElementById('move-error').textContent.includes('not homed')")
    page.click("#rig-home")
    # the operation takes seconds (a rig session comes up): the page says it works meanwhile
    assert page.locator("#rig-op").text_content() == "homing: working…"
    wait_js(page, f"{RIG}.op.state !== 'working'", timeout_s=300)
    assert page.locator("#rig-op").text_content().startswith("homing: homed at "), (
        page.locator("#rig-op").text_content())
    status = service.http.get("/api/rig").json()
    assert status["homing"]["homed"] is True
    wait_js(page, "document.getElementById('rig-homed').textContent.startsWith('homed ')")
    assert status["homing"]["utc"] in page.locator("#rig-homed").text_content()
    assert page.locator("#rig-last").text_content().startswith("home done")
    screenshots(page, tmp_path, "rig", "#rig")


def test_a_held_button_jogs_and_its_release_stops_the_joint(page, service, tmp_path):
    homed(service)
    open_rig(page, service)
    page.fill("#jog-speed", "0.2")
    button = page.locator("#jog-left-q1-plus")

    def hold():
        button.hover()
        page.mouse.down()
        # renewed while held: the page's requests keep coming
        wait_js(page, f"{RIG}.jog.held === 'left.q1' && {RIG}.jog.renewals > 3", timeout_s=60)
        time.sleep(1.0)
        page.mouse.up()

    moved, drift = held_jog(page, service, hold, LEFT_Q1)
    assert moved > 0.05, moved  # about 0.2 rad/s for 1 s
    assert abs(drift) < 2e-3, drift
    assert page.evaluate(f"{RIG}.jog.held") is None
    assert "released" in page.locator("#jog-state").text_content()
    screenshots(page, tmp_path, "jog", "#rig")


def test_a_held_key_jogs_and_a_blur_releases(page, service):
    homed(service)
    open_rig(page, service)
    page.fill("#jog-speed", "0.2")

    def hold():
        page.focus("#jog-right-q2-minus")
        page.keyboard.down("Space")
        wait_js(page, f"{RIG}.jog.held === 'right.q2' && {RIG}.jog.renewals > 3", timeout_s=60)
        time.sleep(1.0)
        page.keyboard.up("Space")

    moved, drift = held_jog(page, service, hold, RIGHT_Q2)
    assert moved < -0.05, moved
    assert abs(drift) < 2e-3, drift
    # Enter held, then the focus goes elsewhere with the key still down: released
    releases = page.evaluate(f"{RIG}.jog.releases")
    page.focus("#jog-right-q2-plus")
    page.keyboard.down("Enter")
    wait_js(page, f"{RIG}.jog.held === 'right.q2'")
    page.focus("#jog-speed")
    wait_js(page, f"{RIG}.jog.releases > {releases}", timeout_s=60)
    assert page.evaluate(f"{RIG}.jog.held") is None
    page.keyboard.up("Enter")


def fk_by_hand(base, lengths, q) -> list:
    """[base, elbow, end-effector] (m) of an arm at `base` (x, y, angle) with link lengths
    `lengths` and joint angles `q` (rad)."""
    a1, a12 = base[2] + q[0], base[2] + q[0] + q[1]
    elbow = [base[0] + lengths[0] * math.cos(a1), base[1] + lengths[0] * math.sin(a1)]
    return [base[:2], elbow, [elbow[0] + lengths[1] * math.cos(a12),
                              elbow[1] + lengths[1] * math.sin(a12)]]


def test_the_arms_drawn_are_the_measured_pose(page, service, tmp_path):
    homed(service)
    open_rig(page, service)
    running_session(page, service)
    wait_js(page, f"{RIG}.pose && {RIG}.pose.source === 'rig status'")
    # one evaluate: the status and the points drawn from it, the same moment
    got = page.evaluate(f"({{status: {RIG}.status, pose: {RIG}.pose, "
                        f"arms: window.hilConsole.xy.arms}})")
    q = got["status"]["session"]["q"]
    assert got["pose"]["q"] == q
    geometry = got["status"]["geometry"]["arms"]
    for a, arm in enumerate(("left", "right")):
        g = geometry[arm]
        want = fk_by_hand(g["base"], g["link_lengths_m"], q[a])
        np.testing.assert_allclose(got["arms"][arm], want, rtol=0, atol=1e-6, err_msg=arm)
        # and where the stand-in's arm stands (its own angles, a moment later)
        at_truth = fk_by_hand(g["base"], g["link_lengths_m"], truth(service)[a])
        np.testing.assert_allclose(got["arms"][arm], at_truth, rtol=0, atol=5e-3, err_msg=arm)
    screenshots(page, tmp_path, "xy", "#xy-view")


def test_a_move_out_of_reach_is_refused_at_its_field(page, service):
    allow_refusals(page, 422, "/api/rig/move")
    homed(service)
    open_rig(page, service)
    page.select_option("#move-by", "x")
    page.fill("#move-right-0", "0.9")
    page.fill("#move-right-1", "0.0")
    page.click("#move-go")
    field = page.locator('#move-form .field-error[data-field="x.right"]')
    wait_js(page, "document.querySelector('#move-form .field-error[data-field=\"x.right\"]')"
                  ".textContent.includes('out of reach')")
    assert "0.9" in field.text_content()
    assert page.locator("#move-error").text_content() == ""
    # a half-filled arm is the page's own refusal, at the same field, nothing sent
    page.fill("#move-right-1", "")
    page.click("#move-go")
    assert "two numbers" in field.text_content()


def test_tab_reaches_every_rig_control_in_order(page, service):
    open_rig(page, service)
    controls = page.evaluate("""() => [...document.querySelectorAll(
        '#rig button, #rig input, #rig select')].map((e) => e.id)""")
    page.focus("#save-notes")  # the run's last control, before the rig panel
    reached = []
    for _ in controls:
        page.keyboard.press("Tab")
        reached.append(page.evaluate("document.activeElement.id"))
    assert reached == controls


def test_during_a_run_the_arms_follow_the_streamed_angles(page, service):
    """A run on the sim rig from the page: the arms are drawn from the streamed left.q1 ...
    right.q2, which are the trace's at the tick they were drawn for."""
    homed(service)
    open_rig(page, service)
    run_id = start_from_page(page, service, 3.0)
    wait_js(page, f"{RIG}.pose && {RIG}.pose.source === 'stream'", timeout_s=120)
    got = page.evaluate(f"({{pose: {RIG}.pose, status: {RIG}.status, "
                        f"arms: window.hilConsole.xy.arms}})")
    assert got["status"]["run"] is not None
    geometry = got["status"]["geometry"]["arms"]
    for a, arm in enumerate(("left", "right")):
        g = geometry[arm]
        want = fk_by_hand(g["base"], g["link_lengths_m"], got["pose"]["q"][a])
        np.testing.assert_allclose(got["arms"][arm], want, rtol=0, atol=1e-6, err_msg=arm)
    run = service.wait_run(run_id, ENDED, timeout_s=120)
    trace = load_trace(str(Path(run["run_dir"]) / "trace.htr"))
    at = int(np.searchsorted(trace["tick"], got["pose"]["tick"]))
    assert trace["tick"][at] == got["pose"]["tick"]
    for a, arm in enumerate(("left", "right")):
        assert got["pose"]["q"][a] == [trace[f"{arm}.q1"][at], trace[f"{arm}.q2"][at]], arm


def test_a_move_to_joint_angles_from_the_page(page, service):
    """The form filled from the measured pose, left.q1 0.15 rad further: the stand-in's own
    left.q1 arrives there, the other joints hold. Tried again only when the rig session ended
    under the move."""
    homed(service)
    open_rig(page, service)
    page.select_option("#move-by", "q")
    for _ in range(3):
        running_session(page, service)
        wait_js(page, f"{RIG}.pose && {RIG}.pose.source === 'rig status'")
        page.click("#move-fill")
        start = truth(service)
        goal = float(page.input_value("#move-left-0")) + 0.15
        page.fill("#move-left-0", f"{goal:.4f}")
        with SessionWatch(service) as watch:
            page.click("#move-go")
            wait_js(page, "document.getElementById('move-state').textContent"
                          ".startsWith('moving at tick')", timeout_s=60)
            end = time.monotonic() + 30
            while time.monotonic() < end and not watch.ended:
                now = truth(service)
                if abs(now[LEFT_Q1] - goal) < 5e-3:
                    break
                time.sleep(0.1)
        if not watch.ended:
            assert abs(now[LEFT_Q1] - goal) < 5e-3, (now, goal)
            np.testing.assert_allclose(now[[0, 1, 1], [1, 0, 1]], start[[0, 1, 1], [1, 0, 1]],
                                       atol=0.01)
            assert page.locator("#move-error").text_content() == ""
            return
        assert all(any(s in e for s in STALLS) for e in watch.ended), watch.ended
    raise AssertionError(f"the rig session ended under every move: {watch.ended}")

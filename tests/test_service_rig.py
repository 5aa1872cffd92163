"""The rig routes against a real `hil serve --rig sim` (its own `hil sim` process), judged
against the stand-in's own plant state (`hil sim`'s pose answer, the ground truth): a run
refused unhomed; homing, then a jog that moves within 0.5 s and stops once not renewed; a move
to an end-effector position; the calibration; a whole experiment by REST (drive set-up,
start, stream, a gain changed, stop, every format downloaded and read back); a second run with
another `[start]` that starts from where the first left the arm. The lockstep rig refuses the
operations with its reason."""

import math
import threading
import time

import httpx
import numpy as np
import pytest
from service_process import ROOT, Service
from trace_formats import read_back
from websockets.sync.client import connect

from hil.loop.trace_file import load_trace
from hil.stream_format import decode

pytestmark = pytest.mark.timeout(900)
TOML = {"content-type": "application/toml"}
# Table D-3's joint-axis distances (m): the reference the geometry is checked against.
L1, L2 = 0.2207, 0.1603
RESOLVER_RAD = 2 * math.pi / 614400  # one count of the 24-bit x4 counters
START_A = {"left": [-0.20, 0.22], "right": [0.20, 0.22]}
START_B = {"left": [-0.25, 0.17], "right": [0.25, 0.17]}
FORMATS = ("txt", "csv", "mat", "h5", "mcap", "mf4")
CHANNELS = ["left.x", "left.q1", "right.tau2"]


def _setup_toml(start: dict) -> bytes:
    text = (ROOT / "examples" / "joint-pd.toml").read_text()
    return (text + f"\n[start]\nleft = {start['left']}\nright = {start['right']}\n").encode()


def _fk(base, q) -> np.ndarray:
    """End-effector (m) of an arm at `base` (x, y, angle) with angles q (rad), by hand."""
    a1, a12 = base[2] + q[0], base[2] + q[0] + q[1]
    return np.array([base[0] + L1 * math.cos(a1) + L2 * math.cos(a12),
                     base[1] + L1 * math.sin(a1) + L2 * math.sin(a12)])


def _truth(http) -> np.ndarray:
    return np.array(http.get("/api/rig").json()["standin"]["q"])


def _wait(predicate, timeout_s: float, what: str, step_s: float = 0.02):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        got = predicate()
        if got:
            return got
        time.sleep(step_s)
    raise AssertionError(f"not {what} within {timeout_s} s")


@pytest.fixture(scope="module")
def sim_service(tmp_path_factory):
    svc = Service(tmp_path_factory.mktemp("rig") / "data", "--rig", "sim")
    yield svc
    assert not svc.kill(), "children of hil serve outlived it"


@pytest.fixture(scope="module")
def homed(sim_service):
    """The rig status before homing, a start refused unhomed, then homing and its answer."""
    http, auth = sim_service.http, sim_service.auth
    for name, start in (("a", START_A), ("b", START_B)):
        got = http.post("/api/setups", params={"name": name}, content=_setup_toml(start),
                        headers={**auth, **TOML})
        assert got.status_code == 201, got.text
    before = http.get("/api/rig").json()
    unhomed_run = http.post("/api/runs", headers=auth, json={"setup": "a"})
    unhomed_move = http.post("/api/rig/move", headers=auth,
                             json={"q": {"left": [1.9, -1.5]}})
    no_token = http.post("/api/rig/home")
    home = http.post("/api/rig/home", headers=auth, timeout=300)
    assert home.status_code == 200, home.text
    return {"before": before, "unhomed_run": unhomed_run, "unhomed_move": unhomed_move,
            "no_token": no_token, "home": home.json(), "after": http.get("/api/rig").json()}


def test_the_status_before_homing_and_what_is_refused(homed):
    before = homed["before"]
    assert before["persistent"] and before["kind"] == "sim"
    assert before["homing"]["homed"] is False
    for arm in before["geometry"]["arms"].values():
        assert arm["link_lengths_m"] == [L1, L2]
    assert before["limits"]["stop_to_rest_s"] > 0 and before["profile"] == "vm"
    assert [d["axis"] for d in before["drives"]] == [0, 1, 2, 3]
    run, move = homed["unhomed_run"], homed["unhomed_move"]
    assert run.status_code == 409 and run.json()["state"] == "unhomed", run.text
    assert run.json()["allowed"] == ["home"]
    assert move.status_code == 409 and move.json()["state"] == "unhomed", move.text
    assert homed["no_token"].status_code == 401


def test_homing_reads_the_true_angles(sim_service, homed):
    """After homing at the stand-in's power-up pose the session's angles are the plant's."""
    after = homed["after"]
    assert after["homing"]["homed"] is True and after["session"]["state"] == "running"
    assert all(d["torque_mode"] and d["analog_mode"] and d["alarm"] is False
               for d in after["drives"]), after["drives"]
    q, truth = np.array(after["session"]["q"]), np.array(after["standin"]["q"])
    np.testing.assert_allclose(q, truth, atol=2 * RESOLVER_RAD)
    counters = after["session"]["counters"]
    assert counters["seq"] > 0 and counters["drive_alarms"] == 0 and counters["enabled"] == 2


def test_a_jog_moves_within_half_a_second_and_stops_unrenewed(sim_service, homed):
    http, auth = sim_service.http, sim_service.auth
    q0 = _truth(http)
    answers = []

    def renew():  # every 0.1 s for 1 s, as a held key would
        with httpx.Client(base_url=sim_service.url, headers=auth, timeout=30) as own:
            for _ in range(10):
                answers.append(own.post("/api/rig/jog", json={"joint": "left.q1",
                                                               "speed_rad_s": 0.2}))
                time.sleep(0.1)

    t0 = time.monotonic()
    renewer = threading.Thread(target=renew)
    renewer.start()
    # the first poll that sees the plant's own joint moved: an upper bound of the delay
    moved_at = _wait(lambda: abs(_truth(http)[0, 0] - q0[0, 0]) > 1e-3
                     and time.monotonic() - t0, 1.0, "moved")
    renewer.join()
    assert all(a.status_code == 200 for a in answers), [a.text for a in answers]
    assert moved_at <= 0.5, moved_at
    assert _truth(http)[0, 0] - q0[0, 0] > 0.05  # about 0.2 rad/s for 1 s
    time.sleep(0.6)  # the renewal missed: the jog has ended and the arm settled
    held = _truth(http)
    time.sleep(0.5)
    assert abs(_truth(http)[0, 0] - held[0, 0]) < 2e-3
    # the joints not jogged stayed (the low-gain PD holds them)
    np.testing.assert_allclose(held[[0, 1, 1], [1, 0, 1]], q0[[0, 1, 1], [1, 0, 1]],
                               atol=0.01)
    release = http.post("/api/rig/jog", headers=auth,
                        json={"joint": "left.q1", "speed_rad_s": 0.0})
    assert release.status_code == 200


def test_a_move_to_an_end_effector_position(sim_service, homed):
    http, auth = sim_service.http, sim_service.auth
    goal = [0.16, 0.24]
    got = http.post("/api/rig/move", headers=auth, json={"x": {"right": goal}})
    assert got.status_code == 200, got.text
    base = http.get("/api/rig").json()["geometry"]["arms"]["right"]["base"]
    # at 0.2 rad/s, then the integral takes the rest of what friction leaves the PD short
    seen = []

    def arrived():
        seen.append(_fk(base, _truth(http)[1]))
        return np.abs(seen[-1] - goal).max() < 2e-3

    try:
        _wait(arrived, 15, "at the goal by the plant's own angles")
    except AssertionError:
        raise AssertionError(f"not at {goal}: last {seen[-1]}, session "
                             f"{http.get('/api/rig').json()['session']}") from None
    assert http.get("/api/rig").json()["session"]["motion"] == "holding"
    far = http.post("/api/rig/move", headers=auth, json={"x": {"right": [0.9, 0.0]}})
    assert far.status_code == 422 and far.json()["field"] == "x.right", far.text
    beyond = http.post("/api/rig/move", headers=auth, json={"q": {"left": [1.9, 3.0]}})
    assert beyond.status_code == 422 and beyond.json()["field"] == "q.left", beyond.text
    assert "range" in beyond.json()["reason"]


def test_calibration_is_kept(sim_service, homed):
    http, auth = sim_service.http, sim_service.auth
    got = http.post("/api/rig/calibrate", headers=auth, timeout=300)
    assert got.status_code == 200, got.text
    bias = got.json()["accel_bias"]
    assert set(bias) == {"left.x", "left.y", "right.x", "right.y"}
    assert http.get("/api/rig").json()["calibration"]["accel_bias"] == bias


def _stream(url: str, origin: str, out: dict):
    try:
        with connect(url, open_timeout=30, origin=origin) as ws:
            out["messages"] = [decode(m) for m in ws]
    except Exception as exc:  # handed to the test thread
        out["error"] = exc


def test_a_whole_experiment_by_rest_and_a_second_run_from_where_the_first_ended(
        sim_service, homed, tmp_path):
    http, auth = sim_service.http, sim_service.auth
    setup = http.post("/api/rig/setup", headers=auth, timeout=300)
    assert setup.status_code == 200, setup.text
    assert all(d["torque_mode"] for d in setup.json()["drives"].values())
    start = http.post("/api/runs", headers=auth, json={"setup": "a", "duration_s": 20.0})
    assert start.status_code == 201, start.text
    rid = start.json()["id"]
    during = http.post("/api/rig/jog", headers=auth,
                       json={"joint": "left.q1", "speed_rad_s": 0.1})
    assert during.status_code == 409, during.text
    sim_service.wait_run(rid, ("running",))
    ticket = http.post(f"/api/runs/{rid}/stream-ticket", headers=auth).json()["ticket"]
    stream = {}
    url = (sim_service.url.replace("http", "ws") + f"/api/runs/{rid}/stream?channels="
           f"left.x,right.x&from_tick=0&ticket={ticket}")
    reader = threading.Thread(target=_stream, args=(url, sim_service.url, stream))
    reader.start()
    symbols = http.get(f"/api/runs/{rid}/symbols").json()["symbols"]
    gain = next(s["name"] for s in symbols if s.get("writable") and ".K" in s["name"])
    old = next(s["value"] for s in symbols if s["name"] == gain)
    changed = http.post(f"/api/runs/{rid}/params", headers=auth,
                        json={"values": {gain: old * 0.9}})
    assert changed.status_code == 200, changed.text
    time.sleep(1.0)
    assert http.post(f"/api/runs/{rid}/stop", headers=auth).status_code == 200
    ended = sim_service.wait_run(rid, ("stopped",), timeout_s=120)
    reader.join(60)
    assert "error" not in stream, stream.get("error")
    trace = load_trace(ended["run_dir"] + "/trace.htr")
    # the stream's values are the trace file's at the same ticks
    rows = np.concatenate([m.samples for m in stream["messages"][1:-1]])
    index = np.searchsorted(trace["tick"], rows[:, 0])
    np.testing.assert_array_equal(rows[:, 1], trace["left.x"][index])
    assert stream["messages"][-1]["lost"] == 0
    # the gain change is in the trace, from the tick the loop applied it
    change = ended["record"]["param_log"][0]["changes"][0]
    assert change["name"] == gain and change["new"] == pytest.approx(old * 0.9)
    at = int(np.searchsorted(trace["tick"], change["tick"]))
    assert trace[gain][at - 1] == old and trace[gain][at] == pytest.approx(old * 0.9)
    for fmt in FORMATS:
        got = http.get(f"/api/runs/{rid}/trace.{fmt}", params={"channels": ",".join(CHANNELS)})
        assert got.status_code == 200, (fmt, got.text)
        columns = read_back(fmt, got.content, tmp_path, CHANNELS)
        np.testing.assert_array_equal(columns["tick"], trace["tick"], err_msg=fmt)
        for name in CHANNELS:
            np.testing.assert_array_equal(columns[name], trace[name], err_msg=f"{fmt} {name}")
    # where run a ended is the plant's pose: the angles were read against the homing
    end_truth = _truth(http)
    np.testing.assert_allclose([trace["left.q1"][-1]], [end_truth[0, 0]], atol=5e-3)
    home = np.array(homed["after"]["session"]["q"])
    assert np.abs(end_truth - home).max() > 0.05  # re-cleared counters would be this wrong

    second = http.post("/api/runs", headers=auth, json={"setup": "b", "duration_s": 1.0})
    assert second.status_code == 201, second.text
    record = sim_service.wait_run(second.json()["id"], ("done",), timeout_s=120)
    trace_b = load_trace(record["run_dir"] + "/trace.htr")
    for arm in ("left", "right"):  # it moved from where a ended to b's start
        x0 = np.array([trace_b[f"{arm}.x"][0], trace_b[f"{arm}.y"][0]])
        np.testing.assert_allclose(x0, START_B[arm], atol=0.01, err_msg=arm)
    base = homed["after"]["geometry"]["arms"]
    truth = _truth(http)  # the plant, judged by hand, stands where the trace says
    for a, arm in enumerate(("left", "right")):
        x_end = [trace_b[f"{arm}.x"][-1], trace_b[f"{arm}.y"][-1]]
        np.testing.assert_allclose(_fk(base[arm]["base"], truth[a]), x_end, atol=3e-3)
    after = http.get("/api/rig").json()
    assert after["run"] is None and after["homing"]["homed"]


def test_the_lockstep_rig_refuses_rig_operations_with_its_reason(tmp_path):
    svc = Service(tmp_path / "data")
    try:
        status = svc.http.get("/api/rig").json()
        assert status["persistent"] is False and status["homing"]["homed"] is None
        for op in ("home", "calibrate", "setup"):
            got = svc.http.post(f"/api/rig/{op}", headers=svc.auth)
            assert got.status_code == 409 and "lockstep" in got.json()["detail"], got.text
    finally:
        assert not svc.kill()


def test_the_estop_ends_a_jog_and_latches_the_rig(sim_service, homed):
    """The e-stop (no token) while a jog is renewed: the session faults `estop_request` (its
    loop's flag, zero torque from the next tick); every rig operation is refused until the
    authenticated reset, then a jog starts a new session."""
    http, auth = sim_service.http, sim_service.auth
    jog = {"joint": "right.q1", "speed_rad_s": -0.1}
    assert http.post("/api/rig/jog", headers=auth, json=jog).status_code == 200
    assert http.post("/api/estop").status_code == 200
    session = _wait(lambda: (s := http.get("/api/rig").json()["session"]).get("ended") and s,
                    10, "ended by the e-stop")
    assert session["state"] == "faulted" and "estop_request" in session["ended"], session
    for op, body in (("jog", jog), ("move", {"q": {"left": [1.9, -1.6]}}), ("home", None)):
        refused = http.post(f"/api/rig/{op}", headers=auth, json=body)
        assert refused.status_code == 409 and "e-stop" in refused.json()["detail"], op
    assert http.post("/api/estop/reset", headers=auth).status_code == 200
    again = http.post("/api/rig/jog", headers=auth, json=jog, timeout=300)
    assert again.status_code == 200, again.text
    assert http.get("/api/rig").json()["session"]["state"] == "running"

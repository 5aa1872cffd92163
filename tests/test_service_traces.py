"""A run's traces through a real `hil serve` process (lockstep rig): a run started by REST, its
stream over a WebSocket with a ticket (the `websockets` library) equal to the trace file at the
same ticks, tickets used up, a foreign Origin refused; its symbol table, a trigger armed and
its capture; every export format downloaded and read back with its own library (numpy.loadtxt,
csv, scipy.io.loadmat, h5py, mcap's reader, asammdf), values equal to the trace file's; the
refusals (unknown run, channel, range; a pruned trace); the run's figure. The ticket rule of a
service bound beyond loopback is checked in process (binding 0.0.0.0 in a test would open the
machine's network)."""

import threading
import time
import tomllib
import xml.etree.ElementTree as ET

import httpx
import numpy as np
import pytest
from matplotlib.image import imread
from service_process import ROOT, Service
from starlette.testclient import TestClient, WebSocketDenialResponse
from trace_formats import read_back
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from hil.client import Client
from hil.errors import SetupInvalid
from hil.loop.trace_file import load_trace
from hil.service.app import ServiceConfig, create_app
from hil.service.security import VIEWER, digest
from hil.stream_format import decode

pytestmark = pytest.mark.timeout(600)

EXAMPLE = ROOT / "examples" / "obstacle-avoidance.toml"
TOML = {"content-type": "application/toml"}
STREAMED = ["left.x", "left.y", "left.q1", "right.tau2"]
EXPORTED = ["left.x", "left.q1", "right.tau2"]
DURATION_S = 3.0


def _stream(url: str, out: dict, **kw):
    """Every message of one stream, decoded, into out["messages"] (out["error"] on failure)."""
    try:
        with connect(url, open_timeout=30, **kw) as ws:
            out["messages"] = [decode(m) for m in ws]
    except Exception as exc:  # handed to the test thread, which asserts on it
        out["error"] = exc


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    svc = Service(tmp_path_factory.mktemp("traces") / "data")
    yield svc
    assert not svc.kill(), "children of hil serve outlived it"


@pytest.fixture(scope="module")
def run(service):
    """A paced run of the obstacle example started by REST; while it goes: a stream from tick
    0 with a ticket, the live symbol table, a trigger armed on `loop.tick` and its capture,
    a refused trigger; then its end and the trace file."""
    http, auth = service.http, service.auth
    got = http.post("/api/setups", params={"name": "obstacle"}, content=EXAMPLE.read_bytes(),
                    headers={**auth, **TOML})
    assert got.status_code == 201, got.text
    start = http.post("/api/runs", headers=auth,
                      json={"setup": "obstacle", "duration_s": DURATION_S})
    assert start.status_code == 201, start.text
    rid = start.json()["id"]
    running = service.wait_run(rid, ("running",))
    out = {"id": rid}
    ticket = http.post(f"/api/runs/{rid}/stream-ticket", headers=auth)
    assert ticket.status_code == 200, ticket.text
    out["ticket"] = ticket.json()["ticket"]
    ws_url = service.url.replace("http", "ws") + f"/api/runs/{rid}/stream"
    out["ws_url"] = ws_url
    stream = {}
    reader = threading.Thread(target=_stream, args=(
        f"{ws_url}?channels={','.join(STREAMED)}&from_tick=0&ticket={out['ticket']}", stream),
        kwargs={"origin": service.url})
    reader.start()
    out["live_symbols"] = http.get(f"/api/runs/{rid}/symbols").json()
    out["level"] = http.get(f"/api/runs/{rid}").json()["tick"] + 400
    out["arm"] = http.post(f"/api/runs/{rid}/captures", headers=auth, json={
        "symbol": "loop.tick", "kind": "rising", "level": out["level"], "points": 150,
        "pre": 0.2, "decimation": 3, "channels": ["left.x", "left.q1"]})
    out["arm_bad"] = http.post(f"/api/runs/{rid}/captures", headers=auth,
                               json={"symbol": "no.such.symbol"})
    out["arm_no_token"] = http.post(f"/api/runs/{rid}/captures", json={"symbol": "loop.tick"})
    capture = None
    while capture is None or capture.status_code == 404:
        assert http.get(f"/api/runs/{rid}").json()["state"] == "running", "no capture in time"
        capture = http.get(f"/api/runs/{rid}/captures/latest")
    out["capture"] = capture
    out["ended"] = service.wait_run(rid, ("done",), timeout_s=120)
    reader.join(120)
    assert "error" not in stream, stream.get("error")
    out["stream"] = stream["messages"]
    out["trace"] = load_trace(str(running["run_dir"]) + "/trace.htr")
    return out


def test_the_stream_equals_the_trace_file(run):
    messages, trace = run["stream"], run["trace"]
    start, end = messages[0], messages[-1]
    assert start["type"] == "start" and end["type"] == "end"
    assert [c["name"] for c in start["channels"]] == STREAMED
    assert {c["name"]: c["unit"] for c in start["channels"]}["left.x"] == "m"
    rows = np.concatenate([m.samples for m in messages[1:-1]])
    ticks = rows[:, 0].astype(np.int64)
    np.testing.assert_array_equal(ticks, trace["tick"].astype(np.int64))
    for i, name in enumerate(STREAMED):
        np.testing.assert_array_equal(rows[:, 1 + i], trace[name], err_msg=name)
    assert end["state"] == "done" and end["lost"] == 0 and end["samples"] == len(trace)
    assert len(trace) == round(DURATION_S / 0.001)


def test_the_clients_stream_replays_the_ended_run_as_its_trace(service, run):
    """hil.client's stream (its ticket taken with the token) of the ended run, every 7th
    tick: the trace's rows at those ticks; an unknown channel raises SetupInvalid."""
    trace = run["trace"]
    with Client(service.url, token=service.token) as hil:
        items = list(hil.stream(run["id"], ["left.x", "right.tau2"], decimation=7,
                                from_tick=0))
        with pytest.raises(SetupInvalid) as refused:
            list(hil.stream(run["id"], ["no.such"]))
    assert items[0]["type"] == "start" and items[-1]["type"] == "end"
    rows = np.concatenate([f.samples for f in items[1:-1]])
    keep = trace["tick"].astype(np.int64) % 7 == 0
    np.testing.assert_array_equal(rows[:, 0], trace["tick"][keep])
    np.testing.assert_array_equal(rows[:, 1], trace["left.x"][keep])
    np.testing.assert_array_equal(rows[:, 2], trace["right.tau2"][keep])
    assert refused.value.errors[0].field == "channels"


def test_a_ticket_is_used_up_and_a_foreign_origin_refused(service, run):
    url = run["ws_url"]
    for query in (f"?ticket={run['ticket']}", "?ticket=not-a-ticket"):
        with pytest.raises(InvalidStatus) as got:
            connect(url + query, open_timeout=30)
        assert got.value.response.status_code == 403
    with pytest.raises(InvalidStatus) as got:
        connect(url, origin="http://evil.example", open_timeout=30)
    assert got.value.response.status_code == 403
    with pytest.raises(InvalidStatus) as got:  # DNS rebinding: a foreign Host
        connect(url, additional_headers={"Host": "evil.example"}, open_timeout=30)
    assert got.value.response.status_code == 403
    # On loopback a stream needs no ticket; an ended run replays from its file.
    with connect(url + "?channels=left.x&decimation=1000&from_tick=0", origin=service.url) as ws:
        got = [decode(m) for m in ws]
    assert [int(t) for m in got[1:-1] for t in m.ticks] == [0, 1000, 2000]
    assert http_status(service, "/api/runs/999/stream-ticket", "post") == 404


def http_status(service, path: str, method: str = "get", **kw) -> int:
    return getattr(service.http, method)(path, headers=service.auth, **kw).status_code


def test_a_ticket_is_needed_beyond_loopback(tmp_path):
    """In process: the app as `hil serve --host 0.0.0.0` builds it (no run in its store)."""
    app = create_app(ServiceConfig(data_dir=tmp_path, token="t0k3n", host="0.0.0.0",
                                   allowed_hosts=("testserver",)))
    client = TestClient(app)
    for query, status in (("", 401), ("?ticket=made-up", 403)):
        with pytest.raises(WebSocketDenialResponse) as got, \
                client.websocket_connect(f"/api/runs/1/stream{query}"):
            pass
        assert got.value.status_code == status, query
    ticket = app.state.hil.tickets.issue("1", "admin")
    with pytest.raises(WebSocketDenialResponse) as got, \
            client.websocket_connect(f"/api/runs/1/stream?ticket={ticket}"):
        pass  # the ticket taken: the run is unknown
    assert got.value.status_code == 404
    assert client.post("/api/runs/1/stream-ticket").status_code == 401
    assert client.post("/api/runs/1/stream-ticket",
                       headers={"authorization": "Bearer t0k3n"}).status_code == 404
    # A viewer's token passes the door for a ticket (404: no run 1), not for a write.
    app.state.hil.store.add_token("wall", digest("v1ewer"), VIEWER)
    viewer = {"authorization": "Bearer v1ewer"}
    assert client.post("/api/runs/1/stream-ticket", headers=viewer).status_code == 404
    assert client.post("/api/runs/1/stop", headers=viewer).status_code == 403


def test_the_symbol_table_live_and_after(service, run):
    live = {s["name"]: s for s in run["live_symbols"]["symbols"]}
    after = service.http.get(f"/api/runs/{run['id']}/symbols").json()["symbols"]
    assert [s["name"] for s in after] == list(live)
    assert live["left.q1"]["unit"] == "rad" and "left.x" in live
    assert run["trace"].symbols == after


def test_a_capture_is_the_trace_at_its_ticks(run):
    assert run["arm"].status_code == 200 and run["arm"].json()["ok"], run["arm"].text
    bad = run["arm_bad"]
    assert bad.status_code == 422
    assert bad.json()["errors"][0]["field"] == "symbol"
    assert run["arm_no_token"].status_code == 401
    cap = run["capture"].json()
    trace = run["trace"]
    ticks = np.array(cap["ticks"])
    assert len(ticks) == 150 and set(np.diff(ticks)) == {3}
    assert ticks[cap["trigger_index"]] == cap["trigger_tick"] and cap["trigger_index"] == 30
    row = {int(t): i for i, t in enumerate(trace["tick"])}
    at = np.array([row[t] for t in ticks])
    # The trigger: loop.tick crossed the level, rising, at the trigger tick (from the file).
    k = row[cap["trigger_tick"]]
    assert trace["loop.tick"][k - 1] < run["level"] <= trace["loop.tick"][k]
    assert [c["name"] for c in cap["channels"]] == ["left.x", "left.q1"]
    assert [c["unit"] for c in cap["channels"]] == ["m", "rad"]
    for name in ("left.x", "left.q1"):
        np.testing.assert_array_equal(cap["samples"][name], trace[name][at], err_msg=name)


def _download(service, run, fmt: str, **params) -> httpx.Response:
    got = service.http.get(f"/api/runs/{run['id']}/trace.{fmt}",
                           params={"channels": ",".join(EXPORTED), **params})
    assert got.status_code == 200, got.text
    assert got.headers["content-disposition"].startswith("attachment")
    assert f"run-{run['id']}.{fmt}" in got.headers["content-disposition"]
    return got


MEDIA = {"txt": "text/plain", "csv": "text/csv", "mat": "application/x-matlab-data",
         "h5": "application/x-hdf5", "mcap": "application/x-mcap", "mf4": "application/x-mdf"}


@pytest.mark.parametrize("fmt", list(MEDIA))
def test_every_format_reads_back_equal_to_the_trace_file(service, run, fmt, tmp_path):
    got = _download(service, run, fmt)
    assert got.headers["content-type"].split(";")[0] == MEDIA[fmt]
    columns = read_back(fmt, got.content, tmp_path, EXPORTED)
    trace = run["trace"]
    np.testing.assert_array_equal(columns["tick"], trace["tick"])
    for name in EXPORTED:
        np.testing.assert_array_equal(columns[name], trace[name], err_msg=f"{fmt} {name}")


def test_a_range_and_max_points(service, run, tmp_path):
    got = _download(service, run, "csv", from_s=0.5, to_s=1.5, max_points=100)
    columns = read_back("csv", got.content, tmp_path, EXPORTED)
    ticks = columns["tick"].astype(np.int64)
    assert ticks[0] == 500 and ticks[-1] <= 1500 and len(ticks) <= 100
    step = int(np.diff(ticks)[0])
    assert set(np.diff(ticks)) == {step} and len(range(500, 1501, step - 1)) > 100
    trace = run["trace"]
    np.testing.assert_array_equal(columns["left.x"], trace["left.x"][ticks])
    # The metadata of that export (what `hil export` writes beside a CSV).
    meta = service.http.get(f"/api/runs/{run['id']}/trace.json", params={
        "channels": ",".join(EXPORTED), "from_s": 0.5, "to_s": 1.5, "max_points": 100}).json()
    assert [c["name"] for c in meta["columns"]] == list(columns)
    units = {c["name"]: c["unit"] for c in meta["columns"]}
    assert [units[n] for n in EXPORTED] == [trace.unit(n) for n in EXPORTED]
    assert meta["range"]["rows"] == len(ticks) and meta["range"]["first_tick"] == 500
    spec = tomllib.loads(EXAMPLE.read_text())
    assert meta["setup"]["obstacles"][0]["position"] == spec["obstacles"][0]["position"]


def test_export_refusals(service, run):
    base = f"/api/runs/{run['id']}"
    assert service.http.get("/api/runs/999/trace.csv").status_code == 404
    for params, field in (({"channels": "left.nothing"}, "channels"),
                          ({"from_s": 2.0, "to_s": 1.0}, "to_s"),
                          ({"from_s": 100.0}, "from_s"),
                          ({"from_s": -1}, "from_s"),
                          ({"max_points": 0}, "max_points")):
        got = service.http.get(f"{base}/trace.csv", params=params)
        assert got.status_code == 422, (params, got.text)
        assert got.json()["errors"][0]["field"] == field, (params, got.text)
        assert got.json()["errors"][0]["reason"]
    assert service.http.get(f"{base}/trace.xls").status_code == 422
    assert service.http.get(f"{base}/figure.jpg").status_code == 422


def test_the_figure(service, run, tmp_path):
    png = service.http.get(f"/api/runs/{run['id']}/figure.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    (tmp_path / "f.png").write_bytes(png.content)
    assert imread(tmp_path / "f.png").shape[:2] == (480, 640)
    svg = service.http.get(f"/api/runs/{run['id']}/figure.svg")
    assert svg.headers["content-type"].startswith("image/svg+xml")
    root = ET.fromstring(svg.content)
    ns = "{http://www.w3.org/2000/svg}"
    assert root.tag == f"{ns}svg" and len(list(root.iter(f"{ns}path"))) > 10
    assert any(g.get("id") == "obstacle" for g in root.iter(f"{ns}g"))


def test_a_pruned_trace_is_gone(tmp_path):
    """A service whose disk budget is one byte prunes every run's trace once it has ended."""
    svc = Service(tmp_path / "data", "--disk-budget", "1")
    try:
        http, auth = svc.http, svc.auth
        assert http.post("/api/setups", params={"name": "obstacle"}, headers={**auth, **TOML},
                         content=EXAMPLE.read_bytes()).status_code == 201
        rid = http.post("/api/runs", headers=auth, json={"setup": "obstacle",
                                                         "duration_s": 0.2}).json()["id"]
        svc.wait_run(rid, ("done",))
        end = time.monotonic() + 30
        while not http.get(f"/api/runs/{rid}").json()["trace_pruned"]:
            assert time.monotonic() < end, "the trace was not pruned"
            time.sleep(0.05)
        for route in ("trace.csv", "trace.h5", "figure.png", "symbols"):
            assert http.get(f"/api/runs/{rid}/{route}").status_code == 410, route
    finally:
        assert not svc.kill(), "children of hil serve outlived it"

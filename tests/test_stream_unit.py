"""The stream's handover in one process: a real trace ring written by the test, a trace file
written by hand behind it (a recorder that lags), the router in an in-process ASGI client;
tickets, the Origin rule, the frame codec and the lost counts of a bounded queue."""

import json
import struct
import threading
import time

import numpy as np
import pytest
from fastapi import FastAPI
from starlette.testclient import TestClient, WebSocketDenialResponse

from hil import stream_format
from hil.errors import NotFound
from hil.experiment.rundir import RunDirectory
from hil.loop import trace_file
from hil.loop.ring import RingReader, TraceRing
from hil.loop.symbols import SymbolTable
from hil.service import stream
from hil.service.frames import TicketStore, origin_allowed
from hil.service.stream import StreamSource, Subscriber


class Rig:
    """A ring and a trace file like a run's: the test publishes ticks into the ring and
    copies them into the file as a recorder would, later."""

    def __init__(self, prefix, tmp_path, capacity):
        table = SymbolTable()
        for name in ("left.q1", "left.q2", "right.q1"):
            table.add(name, unit="rad")
        self.table = table.create()
        self.ring = TraceRing.create(f"{prefix}_ring", self.table, capacity, 1e-3,
                                     meta={"period_s": 1e-3})
        self.out = RunDirectory(tmp_path / "run").create()
        self.reader = RingReader(self.ring.name)  # the "recorder": copies what it reads
        header = trace_file.file_header(self.reader.columns, self.reader.symbols,
                                        self.reader.meta)
        self.out.trace.write_bytes(trace_file.encode_header(header))
        self.tick = 0
        self.unread = []

    def publish(self, n):
        for i in range(n):
            k = self.tick
            self.table.values[:] = [np.sin(k * 1e-3), k * 0.5, -k]
            self.ring.publish(k, k * 1e-3, 5.0, 0.1, 0, self.table.values)
            self.tick += 1
            if i % 128 == 127:  # the recorder keeps up with the ring, its file does not
                self.unread.append(self.reader.read().records)
        self.unread.append(self.reader.read().records)

    def record(self):
        """The recorder's flush: everything published so far into the file."""
        with open(self.out.trace, "ab") as f:
            for rows in self.unread:
                f.write(trace_file.encode_records(rows))
        self.unread = []

    def end(self):
        self.ring.close_writer()
        self.out.loop_result.write_text(json.dumps({"state": "done", "ticks": self.tick}))

    def close(self):
        self.reader.close()
        self.ring.close()
        self.ring.unlink()
        self.table.close()
        self.table.unlink()

    def expected(self, names):
        rows = trace_file.load_trace(str(self.out.trace)).read(["tick"] + names)
        return rows


@pytest.fixture
def rig(prefix, tmp_path, request):
    r = Rig(prefix, tmp_path, getattr(request, "param", 4096))
    yield r
    r.close()


def app_for(rig, **kw):
    app = FastAPI()
    tickets = TicketStore(ttl_s=kw.pop("ttl_s", 30.0))

    def resolve(run_id):
        if run_id != "r1":
            raise NotFound(f"no run {run_id!r}")
        return StreamSource(rig.out, lambda: rig.ring.name)

    app.include_router(stream.stream_router(resolve, allowed_hosts=["localhost"],
                                            tickets=tickets, poll_s=0.005, **kw))
    return TestClient(app), tickets


def collect(ws):
    """Frames and text messages until the server closes; (samples, messages, close)."""
    rows, messages = [], []
    while True:
        msg = ws.receive()
        if msg["type"] == "websocket.close":
            return (np.concatenate(rows) if rows else np.zeros((0, 0)), messages,
                    (msg["code"], msg.get("reason")))
        if msg.get("bytes") is not None:
            f = stream_format.decode_frame(msg["bytes"])
            rows.append(f.samples)
        else:
            messages.append(json.loads(msg["text"]))


def later(delay, *steps):
    def go():
        for step in steps:
            time.sleep(delay)
            step()
    t = threading.Thread(target=go, daemon=True)
    t.start()
    return t


def test_replay_from_the_file_then_history_then_live(rig):
    """The file lags 2000 ticks behind the ring: the history fills them in, then live."""
    rig.publish(1000)
    rig.record()
    rig.publish(2000)  # not in the file yet
    client, _ = app_for(rig)
    with client, client.websocket_connect("/api/runs/r1/stream?from_tick=0&channels="
                                          "left.q2,right.q1") as ws:
        assert json.loads(ws.receive_text())["type"] == "start"
        t = later(0.1, lambda: rig.publish(500), rig.record, lambda: rig.publish(300),
                  rig.record, rig.end)
        samples, messages, close = collect(ws)
        t.join()
    np.testing.assert_array_equal(samples, rig.expected(["left.q2", "right.q1"]))
    assert len(samples) == 3800
    assert messages[-1] == {"type": "end", "state": "done", "fault": None,
                            "fault_detail": None, "fault_tick": None, "stopped_by": None,
                            "ticks": 3800, "lost": 0, "samples": 3800}
    assert close == (1000, "run ended")


@pytest.mark.parametrize("rig", [512], indirect=True)
def test_replay_waits_for_the_file_when_the_history_does_not_reach_back(rig):
    """The ring (512 records) no longer holds what the file lacks: the replay waits for the
    recorder's next flush instead of leaving a gap."""
    rig.publish(300)
    rig.record()
    rig.publish(1500)  # ticks 300.. are in no file yet, and only the last 511 in the ring
    client, _ = app_for(rig)
    with client, client.websocket_connect("/api/runs/r1/stream?from_tick=100&decimation=3"
                                          "&channels=left.q1") as ws:
        ws.receive_text()
        t = later(0.4, rig.record, lambda: rig.publish(200), rig.record, rig.end)
        samples, messages, _ = collect(ws)
        t.join()
    rows = rig.expected(["left.q1"])
    want = rows[(rows[:, 0] >= 100) & (rows[:, 0] % 3 == 0)]
    np.testing.assert_array_equal(samples, want)
    assert messages[-1]["lost"] == 0


@pytest.mark.parametrize("rig", [512], indirect=True)
def test_a_gap_no_file_fills_is_counted_lost(rig, monkeypatch):
    """A recorder that never catches up: after CATCH_UP_S the stream goes on live and counts
    the ticks that nothing holds as lost (for its decimation)."""
    monkeypatch.setattr(stream, "CATCH_UP_S", 0.3)
    rig.publish(300)
    rig.record()
    rig.publish(1500)
    client, _ = app_for(rig)
    with client, client.websocket_connect("/api/runs/r1/stream?from_tick=0&decimation=2"
                                          "&channels=left.q1") as ws:
        ws.receive_text()
        t = later(0.8, lambda: rig.publish(100), rig.end)
        samples, messages, _ = collect(ws)
        t.join()
    ticks = samples[:, 0].astype(int)
    first_held = 1800 - 511  # the ring's oldest record when the stream joined
    assert np.array_equal(ticks, np.r_[np.arange(0, 300, 2), np.arange(first_held + 1,
                                                                         1900, 2)])
    assert messages[-1]["lost"] == len(range(300, first_held, 2))


def test_refusals(rig):
    client, tickets = app_for(rig, ticket_required=lambda: True, ttl_s=30.0)
    with client:
        for url, headers, status in [
                ("/api/runs/r1/stream", {}, 401),
                ("/api/runs/r1/stream?ticket=forged", {}, 403),
                (f"/api/runs/r1/stream?ticket={tickets.issue('r1', 'x')}",
                 {"origin": "http://evil.example"}, 403),
                (f"/api/runs/r9/stream?ticket={tickets.issue('r9', 'x')}", {}, 404)]:
            with pytest.raises(WebSocketDenialResponse) as denied:
                with client.websocket_connect(url, headers=headers):
                    pass
            assert denied.value.status_code == status, url
        good = tickets.issue("r1", "x")
        with client.websocket_connect(f"/api/runs/r1/stream?ticket={good}&channels=a,left.q1",
                                      headers={"origin": "http://localhost:8000"}) as ws:
            err = json.loads(ws.receive_text())
            close = ws.receive()
    assert err["errors"][0]["field"] == "channels" and "'a'" in err["errors"][0]["reason"]
    assert close["code"] == 4422 and "'a'" in close["reason"]


def test_tickets_single_use_time_limited_per_run():
    store = TicketStore(ttl_s=0.2)
    a, b, c = (store.issue("r1", "alice") for _ in range(3))
    assert len({a, b, c}) == 3
    assert store.check(a, "r1") == "alice"
    assert store.check(a, "r1") is None  # used
    assert store.check(b, "r2") is None  # another run's
    assert store.check(b, "r1") is None  # a refused check uses it up too
    time.sleep(0.25)
    assert store.check(c, "r1") is None  # expired
    assert store.check(None, "r1") is None


@pytest.mark.parametrize("origin, ok", [
    (None, True), ("http://localhost:5173", True), ("https://LOCALHOST", True),
    ("http://[::1]:8000", True), ("http://127.0.0.1", True),
    ("http://localhost.evil.example", False), ("null", False), ("http://evil.example", False),
    ("http://127.0.0.2:8000", False)])
def test_origin_rule(origin, ok):
    assert origin_allowed(origin, ["localhost", "127.0.0.1", "[::1]"]) is ok


def test_frame_round_trip_and_layout():
    samples = np.column_stack([np.arange(7, 10), np.random.default_rng(1).normal(size=(3, 2))])
    blob = stream_format.encode_frame(samples, lost=42)
    assert blob[:4] == b"HILS" and len(blob) == 32 + 3 * 3 * 8
    # the layout of docs/stream.md, read with the standard library's struct
    assert struct.unpack_from("<HHqIIQ", blob, 4) == (1, 1, 7, 3, 2, 42)
    got = stream_format.decode_frame(blob)
    np.testing.assert_array_equal(got.samples, samples)
    assert (got.first_tick, got.lost, list(got.ticks)) == (7, 42, [7, 8, 9])
    with pytest.raises(ValueError):
        stream_format.decode_frame(b"XXXX" + blob[4:])
    with pytest.raises(ValueError):
        stream_format.decode_frame(blob[:-8])


def test_bounded_queue_drops_oldest_and_counts_them():
    sub = Subscriber([0, 1], decimation=1, from_tick=0, limit=25)
    blocks = [np.column_stack([np.arange(k, k + 10), np.arange(k, k + 10) * 2.0])
              for k in range(0, 60, 10)]
    for b in blocks:
        sub.offer(b)
    kept = sub.take(1000)
    assert sub.lost == 40 and sub.queued == 0  # 60 offered, the newest 20 kept
    np.testing.assert_array_equal(kept[:, 0], np.arange(40, 60))


@pytest.mark.parametrize("first, stop, from_tick, dec", [
    (0, 10, 0, 1), (0, 10, 0, 3), (5, 23, 0, 4), (5, 23, 9, 4), (5, 23, 30, 2), (1, 2, 0, 7)])
def test_wanted_counts_the_decimated_ticks(first, stop, from_tick, dec):
    brute = sum(1 for k in range(first, stop) if k >= from_tick and k % dec == 0)
    assert stream._wanted(first, stop, from_tick, dec) == brute

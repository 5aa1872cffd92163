"""The live stream over a real uvicorn process (tests/stream_app.py) and a real paced lockstep
run: values equal to the trace file's, a mid-run replay with no gap and no duplicate, a slow
client's lost count against the trace, the end record, and the refusals (Origin, tickets,
unknown channels)."""

import asyncio
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

from hil.loop.trace_file import load_trace
from hil.service.frames import listening_socket
from hil.stream_format import SampleFrame, decode

ROOT = Path(__file__).resolve().parent.parent
SETUP = ROOT / "examples" / "joint-pd.toml"
DURATION_S = 5.0
FEW = ["left.q1", "left.q2", "right.q1", "left.tau1"]
TICKET_TTL_S = 0.5  # the expiring ticket's


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """The test app under `python3 -m uvicorn` on a loopback socket of this process's making
    (a fixed send buffer, as hil.service.stream.listening_socket gives the service)."""
    sock = listening_socket("127.0.0.1", 0)
    port = sock.getsockname()[1]
    env = dict(os.environ, STREAM_APP_DIR=str(tmp_path_factory.mktemp("stream")),
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen(
        [sys.executable, "-m", "uvicorn", "--factory", "tests.stream_app:make_app",
         "--fd", str(sock.fileno()), "--ws-per-message-deflate", "false",
         "--log-level", "warning"], cwd=ROOT, env=env, pass_fds=[sock.fileno()])
    sock.close()
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                httpx.get(base + "/runs/none", timeout=2)
                break
            except httpx.TransportError:
                assert proc.poll() is None, "the test app exited"
                assert time.monotonic() < deadline, "the test app did not come up"
                time.sleep(0.1)
        yield base
    finally:
        proc.terminate()
        proc.wait(20)


def ticket(base: str, run_id: str, ttl_s: float | None = None) -> str:
    r = httpx.post(f"{base}/runs/{run_id}/stream-ticket",
                   params={} if ttl_s is None else {"ttl_s": ttl_s})
    r.raise_for_status()
    return r.json()["ticket"]


def url(base: str, run_id: str, tkt: str | None, **params) -> str:
    query = {k: v for k, v in params.items() if v is not None}
    if tkt is not None:
        query["ticket"] = tkt
    q = "&".join(f"{k}={v}" for k, v in query.items())
    return base.replace("http", "ws") + f"/api/runs/{run_id}/stream?{q}"


class Received:
    """Everything one client got: its text messages, its frames, the close code and reason,
    the run's tick when it connected."""

    def __init__(self):
        self.messages: list[dict] = []
        self.frames: list[SampleFrame] = []
        self.close = None
        self.tick_at_connect = None

    @property
    def samples(self) -> np.ndarray:
        return np.concatenate([f.samples for f in self.frames])

    @property
    def ticks(self) -> np.ndarray:
        return self.samples[:, 0].astype(np.int64)

    def kind(self, kind: str) -> list[dict]:
        return [m for m in self.messages if m["type"] == kind]


async def receive(ws, got: Received, stall_after_tick=None, stall_s=0.0):
    async for message in ws:
        item = decode(message)
        if isinstance(item, dict):
            got.messages.append(item)
            continue
        got.frames.append(item)
        if stall_after_tick is not None and item.ticks[-1] >= stall_after_tick:
            stall_after_tick = None
            await asyncio.sleep(stall_s)  # stops reading: the server's sends back up
    got.close = (ws.close_code, ws.close_reason)


async def client(base, run_id, *, wait_tick=None, stall_after_tick=None, small_buffers=False,
                 **params) -> Received:
    got = Received()
    while wait_tick is not None:
        tick = httpx.get(f"{base}/runs/{run_id}").json()["tick"]
        if tick is not None and tick >= wait_tick:
            got.tick_at_connect = tick
            break
        await asyncio.sleep(0.05)
    sock = None
    if small_buffers:  # a client that stops reading must not have the kernel read for it
        host, port = base.rsplit("/", 1)[-1].split(":")
        sock = socket.create_connection((host, int(port)))
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 32 << 10)
    async with connect(url(base, run_id, ticket(base, run_id), **params), sock=sock,
                       compression=None, max_queue=1 if small_buffers else 16,
                       open_timeout=60) as ws:
        await receive(ws, got, stall_after_tick, 2.0)
    return got


@pytest.fixture(scope="module")
def streamed(server):
    """One paced run watched by: `full` (from tick 0, a few channels, attached at once),
    `slow` (live, every channel, stops reading for 2 s), `mid` (from tick 0, every channel,
    attached mid-run), `decimated` (every 10th tick)."""
    run_id = httpx.post(f"{server}/runs", json={"setup": str(SETUP),
                                                "duration_s": DURATION_S}).json()["id"]

    async def watch():
        return await asyncio.gather(
            client(server, run_id, from_tick=0, channels=",".join(FEW)),
            client(server, run_id, stall_after_tick=800, small_buffers=True),
            client(server, run_id, wait_tick=2500, from_tick=0),
            client(server, run_id, from_tick=0, decimation=10, channels="left.q1"))

    full, slow, mid, decimated = asyncio.run(asyncio.wait_for(watch(), 240))
    deadline = time.monotonic() + 120
    while (info := httpx.get(f"{server}/runs/{run_id}").json())["record"] is None:
        assert time.monotonic() < deadline, "the run's record never came"
        time.sleep(0.1)
    trace = load_trace(info["trace"])
    return {"id": run_id, "trace": trace, "record": info["record"], "full": full, "slow": slow,
            "mid": mid, "decimated": decimated}


def test_stream_values_equal_the_trace_file(streamed):
    trace, full = streamed["trace"], streamed["full"]
    assert len(trace) > 1000
    start = full.kind("start")[0]
    assert [c["name"] for c in start["channels"]] == FEW
    assert start["period_s"] == pytest.approx(1e-3)
    np.testing.assert_array_equal(full.samples, trace.read(["tick"] + FEW))


def test_mid_run_attach_from_tick_0_has_every_tick_once(streamed):
    trace, mid = streamed["trace"], streamed["mid"]
    assert mid.tick_at_connect >= 2500  # it really joined mid-run, the past from the file
    np.testing.assert_array_equal(mid.ticks, np.arange(len(trace)))
    names = [c["name"] for c in mid.kind("start")[0]["channels"]]
    assert len(names) > 50
    np.testing.assert_array_equal(mid.samples, trace.read(["tick"] + names))
    assert mid.kind("end")[0]["lost"] == 0


def test_slow_client_loses_counted_samples_others_none(streamed):
    trace, slow = streamed["trace"], streamed["slow"]
    ticks = slow.ticks
    assert np.all(np.diff(ticks) > 0)  # no tick twice, in order
    due = trace.ticks[trace.ticks >= ticks[0]]  # every tick from its first one
    assert set(ticks) <= set(due)
    missed = len(due) - len(ticks)
    end = slow.kind("end")[0]
    assert missed > 0, "the stalled client lost nothing: the test did not stall it"
    assert end["lost"] == missed
    # each frame's header counts what was lost before it
    for frame in slow.frames:
        before = np.count_nonzero((due >= ticks[0]) & (due < frame.first_tick))
        assert frame.lost == before - np.count_nonzero(ticks < frame.first_tick)
    for other in ("full", "mid", "decimated"):
        assert streamed[other].kind("end")[0]["lost"] == 0
        assert all(f.lost == 0 for f in streamed[other].frames)


def test_decimation_takes_every_nth_tick(streamed):
    trace, dec = streamed["trace"], streamed["decimated"]
    rows = trace.read(["tick", "left.q1"])
    np.testing.assert_array_equal(dec.samples, rows[rows[:, 0] % 10 == 0])


def test_stream_ends_with_the_end_record(streamed):
    record, trace = streamed["record"], streamed["trace"]
    for name in ("full", "slow", "mid", "decimated"):
        got = streamed[name]
        assert got.messages[-1]["type"] == "end"
        end = got.messages[-1]
        assert end["state"] == record["state"] == "done"
        assert end["fault"] is None
        assert end["ticks"] == len(trace)
        assert end["samples"] == len(got.ticks)
        assert got.close == (1000, "run ended")


def test_after_the_end_the_stream_replays_the_file(server, streamed):
    async def late():
        return await client(server, streamed["id"], from_tick=1234, channels="left.q2")

    got = asyncio.run(late())
    rows = streamed["trace"].read(["tick", "left.q2"])
    np.testing.assert_array_equal(got.samples, rows[1234:])
    assert got.messages[-1]["type"] == "end" and got.messages[-1]["state"] == "done"


async def _status(ws_url: str, **kw) -> int:
    with pytest.raises(InvalidStatus) as refused:
        async with connect(ws_url, open_timeout=30, **kw):
            pass
    return refused.value.response.status_code


def test_foreign_origin_refused_before_the_handshake(server, streamed):
    run_id, port = streamed["id"], server.rsplit(":", 1)[1]

    async def go():
        foreign = await _status(url(server, run_id, ticket(server, run_id)),
                                origin="http://evil.example:8000")
        async with connect(url(server, run_id, ticket(server, run_id), channels="left.q1"),
                           origin=f"http://localhost:{port}") as ws:
            first = json.loads(await ws.recv())
        return foreign, first

    foreign, first = asyncio.run(go())
    assert foreign == 403
    assert first["type"] == "start"


def test_missing_bad_used_expired_and_foreign_tickets_refused(server, streamed):
    run_id = streamed["id"]
    other = httpx.post(f"{server}/runs", json={"setup": str(SETUP), "duration_s": 0.2}
                       ).json()["id"]

    async def go():
        codes = {"none": await _status(url(server, run_id, None)),
                 "bad": await _status(url(server, run_id, "not-a-ticket"))}
        used = ticket(server, run_id)
        async with connect(url(server, run_id, used, channels="left.q1")) as ws:
            assert json.loads(await ws.recv())["type"] == "start"
        codes["used"] = await _status(url(server, run_id, used))
        codes["other run"] = await _status(url(server, run_id, ticket(server, other)))
        old = ticket(server, run_id, TICKET_TTL_S)
        await asyncio.sleep(TICKET_TTL_S + 0.3)
        codes["expired"] = await _status(url(server, run_id, old))
        return codes

    codes = asyncio.run(go())
    assert codes == {"none": 401, "bad": 403, "used": 403, "other run": 403, "expired": 403}


@pytest.mark.parametrize("params, field, word", [
    ({"channels": "left.q1,no.such_channel"}, "channels", "no.such_channel"),
    ({"decimation": "0"}, "decimation", "0"),
    ({"from_tick": "soon"}, "from_tick", "soon"),
])
def test_bad_parameters_refused_with_the_field_named(server, streamed, params, field, word):
    run_id = streamed["id"]

    async def go():
        async with connect(url(server, run_id, ticket(server, run_id), **params)) as ws:
            message = json.loads(await ws.recv())
            await ws.wait_closed()
            return message, ws.close_code, ws.close_reason

    message, code, reason = asyncio.run(go())
    assert message["type"] == "error"
    assert [e["field"] for e in message["errors"]] == [field]
    assert word in message["errors"][0]["reason"]
    assert code == 4422 and reason.startswith(field) and word in reason


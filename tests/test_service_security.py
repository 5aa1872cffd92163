"""The service's door in process (httpx's ASGI transport into create_app, a real store file):
hosts and origins, the e-stop's path open and its reset not, reads needing a token when the
service is bound beyond loopback, viewer tokens, and bodies counted on the bytes that arrive."""

import asyncio

import httpx
import pytest
from starlette.applications import Starlette
from starlette.routing import WebSocketRoute
from starlette.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from hil.service.app import ServiceConfig, create_app
from hil.service.security import (
    Door,
    TokenBook,
    default_hosts,
    digest,
    host_name,
    origin_allowed,
)
from hil.service.store import Store

TOKEN = "the-service-token"
AUTH = {"authorization": f"Bearer {TOKEN}"}


def _call(app, method, path, host="127.0.0.1", **kwargs) -> httpx.Response:
    async def go():
        transport = httpx.ASGITransport(app=app, client=("10.1.2.3", 5555))
        async with httpx.AsyncClient(transport=transport, base_url=f"http://{host}") as c:
            return await c.request(method, path, **kwargs)
    return asyncio.run(go())


@pytest.fixture
def app(tmp_path):
    return create_app(ServiceConfig(data_dir=tmp_path, token=TOKEN))


def test_host_names_and_origins():
    assert host_name("LocalHost:8000") == "localhost"
    assert host_name("[::1]:8000") == "[::1]" and host_name("[::1]") == "[::1]"
    assert host_name("127.0.0.1") == "127.0.0.1"
    hosts = default_hosts("192.168.1.20")
    assert set(hosts) == {"localhost", "127.0.0.1", "[::1]", "192.168.1.20"}
    assert "0.0.0.0" not in default_hosts("0.0.0.0")
    assert origin_allowed(None, hosts)  # a script, not a page
    assert origin_allowed("http://localhost:8000", hosts)
    assert origin_allowed("https://192.168.1.20", hosts)
    for origin in ("http://evil.example", "null", "file://", "http://localhost.evil.example",
                   "ftp://localhost"):
        assert not origin_allowed(origin, hosts), origin


def test_the_estop_path_needs_no_token_and_its_reset_does(app):
    """The e-stop is accepted with no token, a wrong one or a body past the limit (a token
    only names who pressed it); its reset needs a valid token."""
    for headers, body in (({}, b""), ({"authorization": "Bearer wrong"}, b""),
                          ({}, b"x" * (2 << 20))):
        got = _call(app, "POST", "/api/estop", headers=headers, content=body)
        assert got.status_code == 200 and got.json()["accepted"], got.text
    assert _call(app, "POST", "/api/estop/reset").status_code == 401
    assert _call(app, "POST", "/api/estop/reset", headers={"authorization": "Bearer wrong"}
                 ).status_code == 403
    reset = _call(app, "POST", "/api/estop/reset", headers=AUTH)
    assert reset.status_code == 200 and reset.json()["was"]["client"], reset.text
    assert _call(app, "GET", "/api/health", host="rebinding.example").status_code == 421


def test_beyond_loopback_reads_need_a_token_and_viewers_only_read(tmp_path):
    app = create_app(ServiceConfig(data_dir=tmp_path, token=TOKEN, host="0.0.0.0"))
    store = Store(tmp_path)
    store.add_token("wall", digest("viewer-token"), "viewer")
    viewer = {"authorization": "Bearer viewer-token"}
    assert _call(app, "GET", "/api/health").status_code == 200
    assert _call(app, "GET", "/api/setups").status_code == 401
    assert _call(app, "GET", "/api/setups", headers={"authorization": "Bearer x"}
                 ).status_code == 403
    assert _call(app, "GET", "/api/setups", headers=viewer).status_code == 200
    assert _call(app, "GET", "/api/runs/1", headers=viewer).status_code == 404
    assert _call(app, "POST", "/api/runs", headers=viewer, json={"setup": "a"}
                 ).status_code == 403
    assert _call(app, "POST", "/api/runs", headers=AUTH, json={"setup": "a"}).status_code == 404


def test_bodies_are_counted_on_the_bytes_that_arrive(app):
    async def chunks(n):
        for _ in range(n):
            yield b"z" * (256 << 10)

    # no Content-Length: only the count of what arrives can refuse it
    assert _call(app, "PUT", "/api/setups/a", headers=AUTH, content=chunks(5)
                 ).status_code == 413
    got = _call(app, "PUT", "/api/setups/a", headers=AUTH, content=chunks(2))
    assert got.status_code == 422 and got.json()["errors"][0]["field"] == "body"
    assert _call(app, "PUT", "/api/setups/a", content=chunks(5)).status_code == 401


def test_a_websocket_from_a_foreign_origin_is_refused(tmp_path):
    async def echo(ws):
        await ws.accept()
        await ws.send_text("ok")
        await ws.close()

    inner = Starlette(routes=[WebSocketRoute("/ws", echo)])
    # the test client's WebSockets say `Host: testserver`: as if --allowed-host named it
    door = Door(inner, tokens=TokenBook(TOKEN, Store(tmp_path)),
                allowed_hosts=(*default_hosts("127.0.0.1"), "testserver"), loopback=True)
    client = TestClient(door, base_url="http://localhost")
    with client.websocket_connect("/ws", headers={"origin": "http://localhost:8000"}) as ws:
        assert ws.receive_text() == "ok"
    with pytest.raises(WebSocketDisconnect), client.websocket_connect(
            "/ws", headers={"origin": "http://evil.example"}) as ws:
        ws.receive_text()


def test_the_error_tree_and_a_loop_that_does_not_answer_map_to_json():
    """hil.service.errors on a bare app: each kind of the tree at its status with its body,
    a TimeoutError (the loop's reply missing) 504 with its words, never a 500."""
    from fastapi import FastAPI

    from hil.errors import Busy, IllegalStateMove, NotFound, SetupInvalid
    from hil.service import errors

    app = FastAPI()
    errors.install(app)
    raised = {"invalid": SetupInvalid([("seed", "must be >= 0")]), "missing": NotFound("no x"),
              "busy": Busy("held", {"pid": 7}), "move": IllegalStateMove("done", "stop", ()),
              "timeout": TimeoutError("no reply to params within 5.0 s (state running)")}
    def route(exc):
        def raise_it():
            raise exc
        return raise_it

    for name, exc in raised.items():
        app.add_api_route(f"/{name}", route(exc))
    with TestClient(app, raise_server_exceptions=False) as client:
        got = {name: client.get(f"/{name}") for name in raised}
    assert {n: r.status_code for n, r in got.items()} == {
        "invalid": 422, "missing": 404, "busy": 409, "move": 409, "timeout": 504}
    assert got["invalid"].json()["errors"] == [{"field": "seed", "reason": "must be >= 0"}]
    assert got["busy"].json()["holder"] == {"pid": 7}
    assert got["timeout"].json()["detail"].startswith("no reply to params")

"""A small client of the service for lab scripts (httpx; docs/service.md "From Python"):

    from hil.client import Client
    with Client("http://127.0.0.1:8000", data_dir="hil-data") as hil:
        hil.put_setup("examples/joint-pd.toml", name="joint-pd")
        run = hil.start("joint-pd", duration_s=2.0)
        for item in hil.stream(run["id"], ["left.x", "left.y"], from_tick=0):
            ...                                 # a SampleFrame, then the `end` message
        record = hil.wait(run["id"])            # the `hil run --json` record
        hil.download(run["id"], "trace.csv", "joint-pd.csv")

The service's refusals come back as the project's errors (hil.errors): SetupInvalid with its
{field, reason} list (422), NotFound (404), Busy with the holder or IllegalStateMove with the
state and the allowed moves (409); anything else as httpx.HTTPStatusError. Imports nothing of
the project but that vocabulary.
"""

import os
import time
from collections.abc import Iterator
from pathlib import Path
from urllib.parse import urlencode, urlsplit

import httpx
from websockets.sync.client import connect

from hil.errors import Busy, HilError, IllegalStateMove, NotFound, SetupInvalid
from hil.outcome import RunState
from hil.stream_format import SampleFrame, decode

DEFAULT_URL = "http://127.0.0.1:8000"
ENDED = tuple(s.label for s in RunState if s.ended)


def _error(response: httpx.Response) -> Exception | None:
    """The project's error for a refusal of the service, None for a success."""
    if response.is_success:
        return None
    try:
        body = response.json()
    except ValueError:
        body = {}
    kind, detail = body.get("error"), body.get("detail", response.text)
    if response.status_code == 422 and body.get("errors"):
        return SetupInvalid([(e["field"], e["reason"]) for e in body["errors"]])
    if response.status_code == 404 and kind == "NotFound":
        return NotFound(detail)
    if response.status_code == 409 and kind == "Busy":
        return Busy(detail, body.get("holder"))
    if response.status_code == 409 and "state" in body:
        return IllegalStateMove(body["state"], body.get("wanted", ""), body.get("allowed", ()))
    if kind is not None and response.status_code < 500 and response.status_code not in (
            401, 403, 413):
        return HilError(detail)
    return httpx.HTTPStatusError(f"{response.status_code} {kind or ''}: {detail}",
                                 request=response.request, response=response)


class Client:
    """The service at `url`; the token is `token`, else HIL_TOKEN, else DATA_DIR/token."""

    def __init__(self, url: str = DEFAULT_URL, token: str | None = None, data_dir=None,
                 timeout_s: float = 30.0):
        token = token or os.environ.get("HIL_TOKEN")
        if token is None and data_dir is not None:
            token = (Path(data_dir) / "token").read_text().strip()
        headers = {} if token is None else {"authorization": f"Bearer {token}"}
        self.http = httpx.Client(base_url=url, headers=headers, timeout=timeout_s)

    def close(self):
        self.http.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc):
        self.close()

    def _call(self, method: str, path: str, **kwargs):
        response = self.http.request(method, path, **kwargs)
        error = _error(response)
        if error is not None:
            raise error
        return None if response.status_code == 204 else response.json()

    # -- the service and its setups -----------------------------------------------------------
    def health(self) -> dict:
        return self._call("GET", "/api/health")

    def put_setup(self, setup, name: str | None = None) -> dict:
        """Store a setup: a path of a .toml or .json file, TOML text, or a dict (its JSON
        form); `name` its name in URLs (default: from the setup's `name`). The stored
        version."""
        params = {} if name is None else {"name": name}
        if isinstance(setup, dict):
            return self._call("POST", "/api/setups", params=params, json=setup)
        path = Path(setup) if isinstance(setup, os.PathLike) or (
            isinstance(setup, str) and "\n" not in setup and Path(setup).is_file()) else None
        text = path.read_text() if path is not None else str(setup)
        kind = "application/json" if path is not None and path.suffix == ".json" \
            else "application/toml"
        return self._call("POST", "/api/setups", params=params, content=text.encode(),
                          headers={"content-type": kind})

    def setups(self) -> list[dict]:
        return self._call("GET", "/api/setups")

    # -- runs -------------------------------------------------------------------------------
    def start(self, setup: str, *, version: int | None = None, duration_s: float | None = None,
              paced: bool = True, profile: str | None = None) -> dict:
        """Start a run of the stored setup `setup`: the run (its `id`)."""
        body = {"setup": setup, "version": version, "duration_s": duration_s, "paced": paced,
                "profile": profile}
        return self._call("POST", "/api/runs",
                          json={k: v for k, v in body.items() if v is not None})

    def run(self, run_id: int) -> dict:
        return self._call("GET", f"/api/runs/{run_id}")

    def runs(self, **filters) -> dict:
        """A page of the run history (limit, cursor, setup, state, since, until)."""
        return self._call("GET", "/api/runs", params={k: v for k, v in filters.items()
                                                      if v is not None})

    def wait(self, run_id: int, timeout_s: float = 600.0, poll_s: float = 0.2) -> dict:
        """Until the run has ended and its record is stored: the record (`hil run --json`'s
        line); TimeoutError after `timeout_s` s."""
        end = time.monotonic() + timeout_s
        while True:
            run = self.run(run_id)
            if run["state"] in ENDED and run.get("record") is not None:
                return run["record"]
            if time.monotonic() > end:
                raise TimeoutError(f"run {run_id} is still {run['state']} after {timeout_s} s")
            time.sleep(poll_s)

    def hold(self, run_id: int) -> dict:
        return self._call("POST", f"/api/runs/{run_id}/hold")

    def resume(self, run_id: int) -> dict:
        return self._call("POST", f"/api/runs/{run_id}/resume")

    def stop(self, run_id: int) -> dict:
        return self._call("POST", f"/api/runs/{run_id}/stop")

    def params(self, run_id: int, values: dict, at_tick: int | None = None,
               ramp_ticks: int = 0) -> dict:
        """One parameter group (symbol name: value, SI): the loop's reply."""
        body = {"values": values, "ramp_ticks": ramp_ticks}
        if at_tick is not None:
            body["at_tick"] = at_tick
        return self._call("POST", f"/api/runs/{run_id}/params", json=body)

    def download(self, run_id: int, name: str, dest) -> Path:
        """GET /api/runs/{run_id}/{name} (a trace export, a figure) into the file `dest`,
        streamed; its path."""
        dest = Path(dest)
        with self.http.stream("GET", f"/api/runs/{run_id}/{name}") as response:
            if not response.is_success:
                response.read()
                raise _error(response)
            with dest.open("wb") as f:
                for chunk in response.iter_bytes():
                    f.write(chunk)
        return dest

    def stream(self, run_id: int, channels: list[str] | None = None, *, decimation: int = 1,
               from_tick: int | None = None) -> Iterator[SampleFrame | dict]:
        """The run's live stream (docs/stream.md): the `start` message (a dict), then a
        SampleFrame per frame (`ticks`, `samples` [n, 1 + channels], `lost`), then the `end`
        message; an `error` message raises SetupInvalid with its {field, reason} list. The
        ticket it needs comes from POST /api/runs/{id}/stream-ticket with the token."""
        query = {"decimation": decimation, "ticket": self._call(
            "POST", f"/api/runs/{run_id}/stream-ticket")["ticket"]}
        if channels:
            query["channels"] = ",".join(channels)
        if from_tick is not None:
            query["from_tick"] = from_tick
        url = urlsplit(str(self.http.base_url))
        scheme = "wss" if url.scheme == "https" else "ws"
        with connect(f"{scheme}://{url.netloc}/api/runs/{run_id}/stream?{urlencode(query)}",
                     max_size=None) as ws:
            for message in ws:
                item = decode(message)
                if isinstance(item, dict) and item.get("type") == "error":
                    raise SetupInvalid([(e["field"], e["reason"]) for e in item["errors"]])
                yield item
                if isinstance(item, dict) and item.get("type") == "end":
                    return

"""`hil serve [--host 127.0.0.1] [--port 8000] [--data-dir DIR] [--rig lockstep|sim|FILE]
[--profile NAME] [--allowed-host NAME ...] [--disk-budget 20GB] [--max-duration S] [--demo]`:
the service (docs/service.md) on uvicorn, with one rig: `lockstep` (each run's stand-in in its loop
process, paced), `sim` (a `hil sim` process owned for the service's lifetime, runs free
against it) or the connection file of a real rig. The token is HIL_TOKEN's, else made now,
printed once and written to DATA_DIR/token (mode 0600). `--demo` starts a paced demo run
once the service is up."""

import argparse
import json
import logging
import math
import os
import re
import signal
import sys
import threading
from pathlib import Path

import httpx
import uvicorn

from hil.service.app import GB, ServiceConfig, create_app, service_log
from hil.service.frames import listening_socket
from hil.service.runs import MAX_DURATION_S, ROOT, Rig
from hil.service.security import new_token, write_token

UNITS = {"": 1, "b": 1, "kb": 10**3, "mb": 10**6, "gb": GB, "tb": 10**12, "kib": 1 << 10,
         "mib": 1 << 20, "gib": 1 << 30, "tib": 1 << 40}
DEMO_SETUP = ROOT / "examples" / "three-part-straight-line.toml"
DEMO_NAME = "demo"


def parse_size(text: str) -> int:
    """`20GB`, `500 MiB`, `1e9`: bytes (decimal units kB, MB, GB, TB; binary KiB ... TiB)."""
    m = re.fullmatch(r"\s*([0-9.eE+]+)\s*([A-Za-z]*)\s*", text)
    unit = m and m[2].lower()
    if m is None or unit not in UNITS:
        raise argparse.ArgumentTypeError(f"{text!r} is not a size (20GB, 500MiB, 1e9)")
    try:
        value = float(m[1]) * UNITS[unit]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a size (20GB, 500MiB, 1e9)") \
            from None
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r}: the budget must be more than 0 bytes")
    return int(value)


def rig_of(text: str) -> Rig:
    """`--rig`: lockstep, sim or a connection file (the JSON line `hil sim` prints, or a
    rig's)."""
    if text in ("lockstep", "sim"):
        return Rig(text)
    try:
        connection = json.loads(Path(text).read_text())
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: not lockstep, sim or a readable "
                                         f"connection file ({exc.strerror})") from None
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: the connection is not JSON ({exc})") \
            from None
    if not isinstance(connection, dict) or "bridge" not in connection:
        raise argparse.ArgumentTypeError(f"{text!r}: a connection is a JSON object with at "
                                         "least a 'bridge' link")
    return Rig("connection", connection, name=Path(text).name)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hil serve", description=__doc__.split("\n\n")[0])
    p.add_argument("--host", default="127.0.0.1",
                   help="bind address (default 127.0.0.1; beyond loopback reads need a token)")
    p.add_argument("--port", type=int, default=8000, help="TCP port (default 8000)")
    p.add_argument("--data-dir", type=Path, default=Path("hil-data"),
                   help="store, run directories, token and log (default ./hil-data)")
    p.add_argument("--rig", type=rig_of, default=Rig("lockstep"),
                   help="lockstep (default), sim, or a real rig's connection file")
    p.add_argument("--profile", choices=("rig", "lockstep", "vm"), default=None,
                   help="the loosest safety profile a run may ask for (default: the rig's "
                        "own default: lockstep, vm for sim, rig on a connection)")
    p.add_argument("--allowed-host", action="append", default=[], metavar="NAME",
                   help="a further name the Host header may carry (the machine's lab name)")
    p.add_argument("--disk-budget", type=parse_size, default=20 * GB,
                   help="the run directories' budget (default 20GB): the oldest unpinned "
                        "runs lose their traces first")
    p.add_argument("--max-duration", type=_seconds, default=MAX_DURATION_S, metavar="S",
                   help="the longest run a request may start, s (default one day): a "
                        "request or a setup longer than that is refused on duration_s")
    p.add_argument("--demo", action="store_true",
                   help="start a paced demo run once the service is up")
    return p


def _seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0 < value <= MAX_DURATION_S:
        raise argparse.ArgumentTypeError(f"a number of seconds in (0, {MAX_DURATION_S:g}], "
                                         f"got {text!r}")
    return value


def _say(text: str):
    print(f"hil serve: {text}", flush=True)


def _demo(base: str, token: str, server: uvicorn.Server):
    """Once the server is up: store the demo setup and start a paced run of it."""
    while not server.started:
        if server.should_exit:
            return
        threading.Event().wait(0.05)
    headers = {"authorization": f"Bearer {token}"}
    with httpx.Client(base_url=base, headers=headers, timeout=30) as http:
        got = http.post("/api/setups", params={"name": DEMO_NAME},
                        content=DEMO_SETUP.read_bytes(),
                        headers={"content-type": "application/toml"})
        if got.status_code != 201:
            _say(f"the demo setup was refused: {got.text}")
            return
        if http.get("/api/health").json().get("rig") == "sim":
            # the stand-in process powers up at its home pose: homed where it stands (a real
            # rig is homed by its operator, with the arms at their marks)
            homed = http.post("/api/rig/home", timeout=200)
            _say("homed the stand-in at its power-up pose" if homed.status_code == 200
                 else f"homing the stand-in was refused: {homed.text}")
        run = http.post("/api/runs", json={"setup": DEMO_NAME, "paced": True})
    if run.status_code != 201:
        _say(f"the demo run was refused: {run.text}")
        return
    rid = run.json()["id"]
    _say(f"demo run {rid} started (paced, {DEMO_SETUP.name}); follow it with\n"
         f"  curl -s {base}/api/runs/{rid}")


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    data = args.data_dir
    shown = f"[{args.host}]" if ":" in args.host else args.host
    try:  # first: a port in use changes nothing. Its connections' send buffers are fixed, so
        # a stalled stream is told what it lost.
        sock = listening_socket(args.host, args.port)
    except OSError as exc:
        print(f"hil serve: --port: cannot listen on {shown}:{args.port} ({exc.strerror})",
              file=sys.stderr)
        return 2
    data.mkdir(parents=True, exist_ok=True)
    log = service_log(data)
    for name in ("hil", "uvicorn"):
        logging.getLogger(name).addHandler(log)
        logging.getLogger(name).setLevel(logging.INFO)
    token = os.environ.get("HIL_TOKEN") or None
    config = ServiceConfig(data_dir=data, token=token or new_token(), host=args.host,
                           port=args.port, rig=args.rig, profile=args.profile,
                           allowed_hosts=tuple(args.allowed_host),
                           disk_budget=args.disk_budget, max_duration_s=args.max_duration)
    app = create_app(config)
    base = f"http://{'127.0.0.1' if args.host in ('0.0.0.0', '::') else shown}:{args.port}"
    if token is None:
        path = write_token(data, config.token)
        _say(f"token (shown once; also in {path}, readable by you only):\n  {config.token}")
    else:
        _say("token: HIL_TOKEN's")
    _say(f"rig {config.rig.kind}, data in {data}, disk budget {config.disk_budget / GB:g} GB")
    auth = f"$(cat {data / 'token'})" if token is None else "$HIL_TOKEN"
    _say(f"console   {base}/ (web/README.md)\n  API docs  {base}/docs\n"
         f"  the API   {base}/api (health: {base}/api/health)\n"
         f"  try       curl -s -H \"Authorization: Bearer {auth}\" {base}/api/runs")
    # No per-message deflate: compressing every stream frame costs CPU the loop shares.
    server = uvicorn.Server(uvicorn.Config(app, host=args.host, port=args.port,
                                           log_config=None, access_log=False,
                                           ws_per_message_deflate=False,
                                           timeout_graceful_shutdown=60))
    if args.demo:
        threading.Thread(target=_demo, args=(base, config.token, server), daemon=True,
                         name="hil-demo").start()
    try:
        with sock:
            server.run(sockets=[sock])
    except KeyboardInterrupt:  # uvicorn raises the Ctrl-C again once it has shut down
        _say("stopped (SIGINT)")
        return 128 + signal.SIGINT
    return 0


if __name__ == "__main__":
    sys.exit(main())

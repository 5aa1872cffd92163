"""The service's e-stop over HTTP against a real `hil serve --rig lockstep`: `POST /api/estop`
with no token (or a wrong one) ends a running run faulted `estop_request`; the stand-in's DACs
go to zero in the frame after the fault's tick (its events file, HIL_SIM_EVENTS, which the loop
child's in-process stand-in writes); the latch refuses a start until an authenticated reset,
and it survives a restart of the service."""

import json
import time

import numpy as np
from service_process import ROOT, Service
from test_safe_stop import TAU, output_events

from hil.experiment.rundir import RunDirectory
from hil.loop.recorder import load_trace

EXAMPLE = ROOT / "examples" / "joint-pd.toml"
TOML = {"content-type": "application/toml"}


def _start(svc: Service, name: str, duration_s: float = 30.0):
    return svc.http.post("/api/runs", headers=svc.auth,
                         json={"setup": name, "duration_s": duration_s})


def test_the_estop_needs_no_token_wins_and_latches(tmp_path):
    events = tmp_path / "standin-events.jsonl"
    data = tmp_path / "data"
    svc = Service(data, env={"HIL_SIM_EVENTS": str(events)})
    try:
        http, auth = svc.http, svc.auth
        got = http.post("/api/setups", params={"name": "jpd"}, content=EXAMPLE.read_bytes(),
                        headers={**auth, **TOML})
        assert got.status_code == 201, got.text
        run = _start(svc, "jpd")
        assert run.status_code == 201, run.text
        rid = run.json()["id"]
        svc.wait_run(rid, ("running",))
        end = time.monotonic() + 60
        while (http.get(f"/api/runs/{rid}").json().get("tick") or 0) < 300:
            assert time.monotonic() < end, "the run never reached tick 300"
            time.sleep(0.05)
        # a wrong token is no reason to refuse an e-stop
        stop = http.post("/api/estop", headers={"authorization": "Bearer wrong"})
        assert stop.status_code == 200, stop.text
        assert stop.json()["accepted"] and stop.json()["run"] == rid
        ended = svc.wait_run(rid, ("faulted", "stopped", "done", "interrupted"))
        assert ended["state"] == "faulted" and ended["fault"] == "estop_request", ended

        run_dir = RunDirectory(ended["run_dir"])
        k = json.loads(run_dir.loop_result.read_text())["fault_tick"]
        tr = load_trace(str(run_dir.trace))
        assert tr.ticks[-1] == k  # the data up to the fault kept
        tau = tr.read(TAU)
        assert np.abs(tau[k - 1]).max() > 0 and np.all(tau[k] == 0)  # zero from the fault tick
        zeros, servo_off = output_events(events)
        assert len(zeros) == 1, zeros
        assert zeros[0]["frame_seq"] == (int(tr.read(["rig.seq"])[k, 0]) + 1) & 0xFFFF
        assert len(servo_off) == 4  # every drive disabled

        # latched: no start, whoever asks, until an authenticated reset
        refused = _start(svc, "jpd", 1.0)
        assert refused.status_code == 409, refused.text
        assert refused.json()["holder"]["estop"]["since_utc"]
        assert http.get("/api/health").json()["estop_latched"] is True
        assert http.post("/api/estop/reset").status_code == 401
    finally:
        svc.kill()

    again = Service(data)  # the latch is a file in the data directory: a restart keeps it
    try:
        assert _start(again, "jpd", 1.0).status_code == 409
        reset = again.http.post("/api/estop/reset", headers=again.auth)
        assert reset.status_code == 200 and reset.json()["was"]["since_utc"], reset.text
        assert again.http.get("/api/estop").json() == {"latched": False, "latch": None}
        run = _start(again, "jpd", 1.0)
        assert run.status_code == 201, run.text
        done = again.wait_run(run.json()["id"], ("done", "faulted", "stopped"))
        assert done["state"] == "done", done
    finally:
        assert not again.kill(), "children of hil serve outlived it"

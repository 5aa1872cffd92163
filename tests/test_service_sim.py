"""`hil serve --rig sim`: the service owns one `hil sim` process for its lifetime and runs free
against it under the `vm` profile; a run asking for a looser profile is refused; at the end
the stand-in process goes with the service. `hil serve --rig FILE`: the `rig` profile, a
start refused unhomed, and the rig's claim held by another process refuses homing with that
holder."""

import json
import os
from pathlib import Path

import pytest
from service_process import ROOT, Service, children

from hil.client import Client
from hil.experiment.claim import claim_connection
from hil.standin import SimProcess

pytestmark = pytest.mark.timeout(600)


def _command(pid: int) -> str:
    return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()


def test_the_sim_rig_lives_with_the_service_and_runs_go_free_on_it(tmp_path):
    svc = Service(tmp_path / "data", "--rig", "sim")
    try:
        health = svc.http.get("/api/health").json()
        assert (health["rig"], health["profile"]) == ("sim", "vm")
        sims = [p for p in children(svc.proc.pid) if " sim " in _command(p)]
        assert len(sims) == 1
        http, auth = svc.http, svc.auth
        assert http.post("/api/setups", params={"name": "jpd"}, headers={
            **auth, "content-type": "application/toml"},
            content=(ROOT / "examples" / "joint-pd.toml").read_bytes()).status_code == 201
        loose = http.post("/api/runs", headers=auth, json={"setup": "jpd", "profile":
                                                           "lockstep"})
        assert loose.status_code == 422 and loose.json()["field"] == "profile"
        # the stand-in powers up at its home pose: homed there, as an operator would
        assert http.post("/api/rig/home", headers=auth, timeout=300).status_code == 200
        with Client(svc.url, data_dir=svc.data_dir) as hil:
            rid = hil.start("jpd", duration_s=1.0)["id"]
            record = hil.wait(rid, timeout_s=120)
            run = hil.run(rid)
        assert record == run["record"]
        assert record["ticks"] == 1000, (record["state"], record["fault"], record["fault_detail"])
        assert (run["state"], run["mode"], run["profile"]) == ("done", "free", "vm"), run
        assert [p for p in children(svc.proc.pid) if " sim " in _command(p)] == sims
    finally:
        left = svc.kill()
    assert not left, f"outlived the service: {left}"


def test_a_rig_claimed_by_someone_else_refuses_the_start_with_its_holder(tmp_path):
    """A connection file (here a `hil sim` this test started): the `rig` profile, and a start
    while this process holds the rig's claim (as a `hil run` from a shell would) is 409 with
    this process as the holder; nothing runs."""
    with SimProcess(("--period", "0.001")) as sim:
        connection = tmp_path / "rig.json"
        connection.write_text(json.dumps(sim.connection))
        svc = Service(tmp_path / "data", "--rig", str(connection))
        try:
            health = svc.http.get("/api/health").json()
            assert (health["rig"], health["profile"]) == ("connection", "rig")
            http, auth = svc.http, svc.auth
            assert http.post("/api/setups", params={"name": "jpd"}, headers={
                **auth, "content-type": "application/toml"},
                content=(ROOT / "examples" / "joint-pd.toml").read_bytes()).status_code == 201
            loose = http.post("/api/runs", headers=auth, json={"setup": "jpd", "profile": "vm"})
            assert loose.status_code == 422 and "looser than 'rig'" in loose.json()["reason"]
            unhomed = http.post("/api/runs", headers=auth, json={"setup": "jpd"})
            assert unhomed.status_code == 409 and unhomed.json()["state"] == "unhomed"
            with claim_connection(sim.connection):
                got = http.post("/api/rig/home", headers=auth, timeout=120)
            assert got.status_code == 409 and got.json()["holder"]["pid"] == os.getpid()
            assert http.get("/api/runs").json()["runs"] == []
        finally:
            left = svc.kill()
    assert not left

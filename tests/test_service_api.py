"""Every route of the service over HTTP against a real `hil serve` process (lockstep rig,
paced runs of a second or two): health, setups and their versions, the schema and the symbol
table, whole runs driven only by REST (two concurrent starts, live state, hold, resume, a
parameter group, stop), the run history, notes, pins, deletions, and the door: tokens,
body limits, hosts."""

import json
import subprocess
import sys
import threading
import time
import tomllib

import httpx
import pytest
from service_process import ROOT, Service

from hil.loop.recorder import load_trace

pytestmark = pytest.mark.timeout(600)

EXAMPLE = ROOT / "examples" / "joint-pd.toml"
TOML = {"content-type": "application/toml"}


def _hil(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=300)


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    svc = Service(tmp_path_factory.mktemp("service") / "data")
    yield svc
    assert not svc.kill(), "children of hil serve outlived it"


@pytest.fixture(scope="module")
def setup_name(service):
    got = service.http.post("/api/setups", params={"name": "jpd"},
                            content=EXAMPLE.read_bytes(), headers={**service.auth, **TOML})
    assert got.status_code == 201, got.text
    return got.json()["name"]


@pytest.fixture(scope="module")
def long_run(service, setup_name):
    """Two concurrent starts of a 30 s run; with the one that started: the live state, a
    hold, a resume, a parameter group, a refused one, a refused deletion, then a stop."""
    http, auth, out = service.http, service.auth, {}
    answers = []

    def start():
        with httpx.Client(base_url=service.url, timeout=30) as c:
            answers.append(c.post("/api/runs", headers=auth,
                                  json={"setup": setup_name, "duration_s": 30.0}))

    threads = [threading.Thread(target=start) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    out["answers"] = sorted(answers, key=lambda r: r.status_code)
    rid = out["answers"][0].json()["id"]
    out["id"] = rid
    out["running"] = service.wait_run(rid, ("running",))
    out["third"] = http.post("/api/runs", headers=auth, json={"setup": setup_name})
    out["delete_active"] = http.delete(f"/api/runs/{rid}", headers=auth)
    out["hold"] = http.post(f"/api/runs/{rid}/hold", headers=auth)
    out["held"] = http.get(f"/api/runs/{rid}").json()
    out["hold_again"] = http.post(f"/api/runs/{rid}/hold", headers=auth)
    out["resume"] = http.post(f"/api/runs/{rid}/resume", headers=auth)
    tick = http.get(f"/api/runs/{rid}").json()["tick"]
    out["at"] = tick + 300
    out["params"] = http.post(f"/api/runs/{rid}/params", headers=auth, json={
        "values": {"pd.left.K1": 70.0}, "at_tick": out["at"]})
    out["params_bad"] = http.post(f"/api/runs/{rid}/params", headers=auth, json={
        "values": {"no.such.symbol": 1.0}})
    while http.get(f"/api/runs/{rid}").json()["tick"] < out["at"] + 50:
        time.sleep(0.05)
    out["stop"] = http.post(f"/api/runs/{rid}/stop", headers=auth)
    out["ended"] = service.wait_run(rid, ("stopped", "done", "faulted"))
    return out


@pytest.fixture(scope="module")
def short_run(service, setup_name, long_run):
    got = service.http.post("/api/runs", headers=service.auth,
                            json={"setup": setup_name, "duration_s": 1.0})
    assert got.status_code == 201, got.text
    return service.wait_run(got.json()["id"], ("done", "faulted", "stopped", "invalid"))


# -- the service ------------------------------------------------------------------------------
def test_health_needs_no_token(service):
    got = service.http.get("/api/health")
    assert got.status_code == 200
    body = got.json()
    assert body["rig"] == "lockstep" and body["state"] == "idle"
    assert body["version"] == tomllib.loads((ROOT / "pyproject.toml").read_text())[
        "project"]["version"]


def test_docs_are_served_by_the_service_with_a_strict_policy(service):
    page = service.http.get("/docs")
    assert page.status_code == 200
    csp = page.headers["content-security-policy"]
    assert "script-src 'self'" in csp and "unsafe" not in csp and "http" not in csp
    assets = [a for a in ("/docs/assets/swagger-ui.css", "/docs/assets/swagger-ui-bundle.js",
                          "/docs/init.js") if a.rsplit("/", 1)[1] in page.text]
    assert len(assets) == 3
    for asset in assets:
        assert service.http.get(asset).status_code == 200, asset
    assert "http" not in page.text.replace("</html>", "")  # nothing from elsewhere
    doc = service.http.get("/openapi.json").json()
    assert {"/api/runs", "/api/setups", "/api/health"} <= set(doc["paths"])


def test_the_schema_is_hil_schemas(service):
    assert service.http.get("/api/schema/setup").json() == json.loads(_hil("schema").stdout)


# -- setups -----------------------------------------------------------------------------------
def test_a_setup_keeps_every_version(service, setup_name):
    http, auth = service.http, service.auth
    first = http.get(f"/api/setups/{setup_name}").json()
    changed = dict(first["setup"], seed=7)
    put = http.put(f"/api/setups/{setup_name}", headers=auth, json=changed)
    assert put.status_code == 200 and put.json()["version"] == first["version"] + 1
    old = http.get(f"/api/setups/{setup_name}/versions/{first['version']}").json()
    new = http.get(f"/api/setups/{setup_name}").json()
    assert old["setup"]["seed"] == 0 and new["setup"]["seed"] == 7
    assert old["source"] == EXAMPLE.read_text()  # the TOML text as it came
    listed = {s["name"]: s for s in http.get("/api/setups").json()}
    assert listed[setup_name]["version"] == new["version"]
    assert http.get(f"/api/setups/{setup_name}/versions/99").status_code == 404


def test_a_name_is_derived_or_refused(service):
    http, auth = service.http, service.auth
    got = http.post("/api/setups", headers={**auth, **TOML}, content=EXAMPLE.read_bytes())
    assert got.status_code == 201 and got.json()["name"] == "joint-pd-to-cartesian-targets"
    bad = http.post("/api/setups", params={"name": "Not A Slug"},
                    headers={**auth, **TOML}, content=EXAMPLE.read_bytes())
    assert bad.status_code == 422 and bad.json()["errors"][0]["field"] == "name"
    assert http.get("/api/setups/UPPER").status_code == 422
    assert http.delete("/api/setups/joint-pd-to-cartesian-targets", headers=auth
                       ).status_code == 204
    assert http.get("/api/setups/joint-pd-to-cartesian-targets").status_code == 404
    assert "joint-pd-to-cartesian-targets" not in {s["name"] for s in http.get(
        "/api/setups").json()}


def test_an_invalid_setup_is_refused_as_hil_run_refuses_it(service, tmp_path):
    text = 'noise = "yes"\n' + EXAMPLE.read_text().replace("period_s = 0.001",
                                                            "period_s = 0.5")
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    cli = json.loads(_hil("run", str(bad), "--json").stdout)
    got = service.http.post("/api/setups", params={"name": "bad"},
                            headers={**service.auth, **TOML}, content=text.encode())
    assert got.status_code == 422
    assert got.json()["errors"] == cli["errors"] and len(cli["errors"]) >= 2
    assert service.http.get("/api/setups/bad").status_code == 404


def test_the_symbol_table_is_hil_vars(service, setup_name):
    got = service.http.get(f"/api/setups/{setup_name}/symbols")
    spec = ROOT / "examples" / "joint-pd.toml"
    expected = json.loads(_hil("vars", str(spec), "--json").stdout)
    assert [s["name"] for s in got.json()["symbols"]] == [s["name"] for s in
                                                          expected["symbols"]]


# -- runs -------------------------------------------------------------------------------------
def test_two_concurrent_starts_one_201_one_409(long_run):
    first, second = long_run["answers"]
    assert (first.status_code, second.status_code) == (201, 409)
    assert second.json()["error"] == "Busy"
    assert second.json()["holder"]["run"] == first.json()["id"]
    assert long_run["third"].status_code == 409


def test_a_run_goes_live_holds_resumes_takes_a_group_and_stops(long_run):
    running = long_run["running"]
    assert running["tick"] >= 0 and "compute_us" in running and "overruns" in running
    assert long_run["hold"].status_code == 200 and long_run["held"]["state"] == "held"
    again = long_run["hold_again"]
    assert again.status_code == 409
    assert again.json()["state"] == "held" and again.json()["allowed"] == ["resume", "stop"]
    assert long_run["resume"].status_code == 200
    params = long_run["params"]
    assert params.status_code == 200 and params.json()["at_tick"] == long_run["at"]
    bad = long_run["params_bad"]
    assert bad.status_code == 422 and "no.such.symbol" in bad.json()["errors"][0]["reason"]
    assert long_run["delete_active"].status_code == 409
    assert long_run["stop"].status_code == 200
    ended = long_run["ended"]
    assert ended["state"] == "stopped" and ended["record"]["stopped_by"] == "admin"
    (group,) = [g for g in ended["record"]["param_log"] if g["accepted"]]
    assert group["values"] == {"pd.left.K1": 70.0} and group["applied_tick"] == long_run["at"]


def test_stop_of_an_ended_run_is_409_with_its_state(service, long_run):
    got = service.http.post(f"/api/runs/{long_run['id']}/stop", headers=service.auth)
    assert got.status_code == 409
    assert got.json()["state"] == "stopped" and got.json()["allowed"] == []


def test_a_whole_run_by_rest_ends_with_the_record_of_hil_run(service, short_run):
    assert short_run["state"] == "done", short_run
    record = short_run["record"]
    summary = json.loads((ROOT / short_run["run_dir"] / "summary.json").read_text())
    assert record == summary  # the same record finish() wrote, hil run --json's line
    assert short_run["metrics"]["ticks"] == record["ticks"] == 1000
    assert short_run["metrics"]["passed"] is True
    trace = load_trace(str(ROOT / short_run["run_dir"] / "trace.htr"))
    assert len(trace) == record["ticks"]
    assert short_run["git_commit"] and short_run["started_by"] == "admin"
    assert short_run["client"] == "127.0.0.1" and short_run["profile"] == "lockstep"


def test_the_history_pages_newest_first_and_filters(service, long_run, short_run):
    http = service.http
    page = http.get("/api/runs", params={"limit": 1}).json()
    assert [r["id"] for r in page["runs"]] == [short_run["id"]]
    rest = http.get("/api/runs", params={"limit": 1, "cursor": page["next"]}).json()
    assert [r["id"] for r in rest["runs"]] == [long_run["id"]]
    stopped = http.get("/api/runs", params={"state": "stopped"}).json()["runs"]
    assert [r["id"] for r in stopped] == [long_run["id"]]
    assert http.get("/api/runs", params={"setup": "other"}).json()["runs"] == []
    later = http.get("/api/runs", params={"since": short_run["created_utc"]}).json()["runs"]
    assert [r["id"] for r in later] == [short_run["id"]]
    assert http.get("/api/runs", params={"state": "sideways"}).status_code == 422


def test_notes_pins_and_deletion(service, short_run, long_run):
    http, auth, rid = service.http, service.auth, short_run["id"]
    assert http.put(f"/api/runs/{rid}/notes", headers=auth,
                    json={"notes": "gain too low"}).json()["notes"] == "gain too low"
    assert http.post(f"/api/runs/{rid}/pin", headers=auth).json()["pinned"] is True
    assert http.delete(f"/api/runs/{rid}/pin", headers=auth).json()["pinned"] is False
    got = http.get(f"/api/runs/{rid}").json()
    assert got["notes"] == "gain too low" and got["changed_by"] == "admin"
    run_dir = ROOT / got["run_dir"]
    assert http.delete(f"/api/runs/{rid}", headers=auth).status_code == 204
    assert http.get(f"/api/runs/{rid}").status_code == 404 and not run_dir.exists()
    assert http.post("/api/runs/999/hold", headers=auth).status_code == 404


# -- the door ---------------------------------------------------------------------------------
BODIES = {"valid": EXAMPLE.read_bytes(), "malformed": b"[[[ not toml", "oversized":
          b"x" * (2 << 20)}


@pytest.mark.parametrize("body", sorted(BODIES))
def test_no_token_401_wrong_token_403_and_nothing_created(service, body):
    http = service.http
    before = http.get("/api/setups").json()
    for auth, status in ((None, 401), ("Bearer wrong", 403), ("Basic abc", 401)):
        headers = {**TOML, **({} if auth is None else {"authorization": auth})}
        got = http.post("/api/setups", params={"name": "intruder"}, headers=headers,
                        content=BODIES[body])
        assert got.status_code == status, (auth, got.text)
        run = http.post("/api/runs", headers=headers, content=BODIES[body])
        assert run.status_code == status
    assert http.get("/api/setups").json() == before
    assert http.get("/api/health").json()["state"] in ("idle", "done")


def test_413_on_a_body_past_the_limit_also_chunked(service):
    http, auth = service.http, service.auth
    two_mib = b"x" * (2 << 20)
    assert http.post("/api/setups", headers={**auth, **TOML}, content=two_mib
                     ).status_code == 413

    def chunks():
        for _ in range(32):
            yield b"y" * (64 << 10)

    got = http.post("/api/setups", headers={**auth, **TOML}, content=chunks())
    assert got.status_code == 413


def test_a_foreign_host_is_refused(service):
    for host in ("evil.example", "evil.example:80", "127.0.0.1.evil.example"):
        got = service.http.get("/api/health", headers={"host": host})
        assert got.status_code == 421, host
    assert service.http.get("/api/health", headers={"host": f"localhost:{service.port}"}
                            ).status_code == 200


def test_named_tokens_and_read_only_viewers(service, setup_name):
    made = {}
    for name, extra in (("lab-pc", ()), ("wall", ("--viewer",))):
        got = _hil("token", name, *extra, "--data-dir", str(service.data_dir))
        assert got.returncode == 0, got.stderr
        made[name] = {"authorization": f"Bearer {got.stdout.strip()}"}
    http = service.http
    assert http.get("/api/setups", headers=made["wall"]).status_code == 200
    assert http.put(f"/api/setups/{setup_name}", headers={**made["wall"], **TOML},
                    content=EXAMPLE.read_bytes()).status_code == 403
    got = http.put(f"/api/setups/{setup_name}", headers={**made["lab-pc"], **TOML},
                   content=EXAMPLE.read_bytes())
    assert got.status_code == 200 and got.json()["created_by"] == "lab-pc"
    mode = (service.data_dir / "token").stat().st_mode & 0o777
    assert mode == 0o600


def test_the_demo_starts_a_paced_run_a_newcomer_can_watch(tmp_path):
    svc = Service(tmp_path / "data", "--demo")
    try:
        end = time.monotonic() + 60
        while not svc.http.get("/api/runs").json()["runs"]:  # started once the service is up
            assert time.monotonic() < end, svc.output()
            time.sleep(0.1)
        run = svc.wait_run(1, ("running", "done"))
        assert run["setup_name"] == "demo" and run["paced"] and run["started_by"] == "admin"
        out = svc.output()
        assert f"{svc.url}/docs" in out and "curl -s -H" in out and f"{svc.url}/api/runs/1" in out
        assert f"console   {svc.url}/ " in out
    finally:
        assert not svc.kill()

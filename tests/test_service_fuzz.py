"""schemathesis against the service's own OpenAPI document, bounded in examples and time,
against a real `hil serve --max-duration 2` process (lockstep): once without a token (no 5xx,
and nothing is created), once with one (no 5xx, and every response matches its documented
schema, the 422 body among them), `POST /api/runs` included: its starts are aimed at a stored
setup (tests/schemathesis_hooks.py, which also sends the generated `application/toml` bodies
as text), so runs start, are refused 409 while one goes, or 422 past the duration bound. The
e-stop routes are left out of both (a latched e-stop refuses every start after it;
test_service_estop.py tests them on their own)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
from schemathesis_hooks import STORED_SETUP
from service_process import ROOT, Service

pytestmark = pytest.mark.timeout(600)
BOUND = ("--max-examples", "4", "--max-time", "25", "--seed", "1", "--request-timeout", "30")
TESTS = Path(__file__).resolve().parent


def _fuzz(svc: Service, checks: str, *args) -> subprocess.CompletedProcess:
    """schemathesis run with the hooks, in the data directory's parent (it keeps a cache where
    it runs)."""
    env = {**os.environ, "SCHEMATHESIS_HOOKS": "schemathesis_hooks",
           "PYTHONPATH": os.pathsep.join(filter(None, (str(TESTS),
                                                       os.environ.get("PYTHONPATH"))))}
    return subprocess.run([sys.executable, "-m", "schemathesis.cli", "run",
                           f"{svc.url}/openapi.json", "--checks", checks, *BOUND, *args],
                          capture_output=True, text=True, timeout=300,
                          cwd=svc.data_dir.parent, env=env)


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    svc = Service(tmp_path_factory.mktemp("fuzz") / "data", "--max-duration", "2")
    yield svc
    assert not svc.kill()


ESTOP = "^/api/estop"


def test_without_a_token_no_5xx_and_nothing_created(service):
    got = _fuzz(service, "not_a_server_error", "--exclude-path-regex", ESTOP)
    assert got.returncode == 0, got.stdout[-4000:]
    assert service.http.get("/api/setups").json() == []
    assert service.http.get("/api/runs").json()["runs"] == []


def test_with_a_token_no_5xx_and_responses_match_their_schemas(service):
    stored = service.http.post("/api/setups", params={"name": STORED_SETUP},
                               headers={**service.auth, "content-type": "application/toml"},
                               content=(ROOT / "examples" / "joint-pd.toml").read_bytes())
    assert stored.status_code == 201, stored.text
    got = _fuzz(service, "not_a_server_error,response_schema_conformance",
                "--header", f"Authorization: Bearer {service.token}",
                "--exclude-path-regex", ESTOP)
    assert got.returncode == 0, got.stdout[-12000:]
    health = service.http.get("/api/health").json()
    assert health["status"] == "ok" and not health["estop_latched"]
    # and the starts on their own (in the pass over every route they may get few examples):
    # runs of the stored setup started (the fuzzing may delete them after: the log says)
    got = _fuzz(service, "not_a_server_error,response_schema_conformance",
                "--header", f"Authorization: Bearer {service.token}",
                "--include-path-regex", "^/api/runs$", "--include-method", "POST")
    assert got.returncode == 0, got.stdout[-12000:]
    log = (service.data_dir / "service.log").read_text()
    assert f"-{STORED_SETUP}/trace.htr" in log  # a loop and its recorder started

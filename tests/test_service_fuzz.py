"""schemathesis against the service's own OpenAPI document, bounded in examples and time,
against a real `hil serve` process: once without a token (no 5xx, and nothing is created),
once with one (no 5xx; `POST /api/runs` left out, the runs are tested in
test_service_api.py). The e-stop routes are left out of both (a latched e-stop refuses every
start after it; test_service_estop.py tests them on their own)."""

import subprocess
import sys

import pytest
from service_process import Service

pytestmark = pytest.mark.timeout(600)
BOUND = ("--checks", "not_a_server_error", "--max-examples", "4", "--max-time", "25",
         "--seed", "1", "--request-timeout", "30")


def _fuzz(svc: Service, *args) -> subprocess.CompletedProcess:
    """schemathesis run, in the data directory's parent (it keeps a cache where it runs)."""
    return subprocess.run([sys.executable, "-m", "schemathesis.cli", "run",
                           f"{svc.url}/openapi.json", *BOUND, *args], capture_output=True,
                          text=True, timeout=300, cwd=svc.data_dir.parent)


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    svc = Service(tmp_path_factory.mktemp("fuzz") / "data")
    yield svc
    assert not svc.kill()


ESTOP = "^/api/estop"


def test_without_a_token_no_5xx_and_nothing_created(service):
    got = _fuzz(service, "--exclude-path-regex", ESTOP)
    assert got.returncode == 0, got.stdout[-4000:]
    assert service.http.get("/api/setups").json() == []
    assert service.http.get("/api/runs").json()["runs"] == []


def test_with_a_token_no_5xx(service):
    got = _fuzz(service, "--header", f"Authorization: Bearer {service.token}",
                "--exclude-path-regex", f"^/api/runs$|{ESTOP}")
    assert got.returncode == 0, got.stdout[-4000:]
    health = service.http.get("/api/health").json()
    assert health["status"] == "ok" and not health["estop_latched"]

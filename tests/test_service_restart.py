"""SIGKILL of the service mid-run: the loop and the recorder end on their own (the loop
safe-stops, parent_lost), nothing outlives them; a service restarted on the same data
directory lists the run as interrupted and its trace downloads and reads. SIGTERM instead:
the service stops its run (stopped by `service`) and records it before it exits. Driven
through hil.client, the lab scripts' client."""

import re
import signal
from pathlib import Path

import pytest
from service_process import ROOT, Service, children

from hil.client import Client
from hil.errors import NotFound
from hil.loop.recorder import load_trace

pytestmark = pytest.mark.timeout(600)

TOKEN = "a-lab-token-from-the-environment"


def test_a_killed_service_leaves_an_interrupted_run_with_its_trace(tmp_path):
    data = tmp_path / "data"
    first = Service(data, env={"HIL_TOKEN": TOKEN})
    assert not (data / "token").exists()  # HIL_TOKEN's is not written anywhere
    try:
        with Client(first.url, token=TOKEN) as hil:
            hil.put_setup(ROOT / "examples" / "joint-pd.toml", name="jpd")
            rid = hil.start("jpd", duration_s=60.0)["id"]
            first.wait_run(rid, ("running",))
            kids = children(first.proc.pid)
            assert len(kids) >= 2  # the loop and the recorder
    finally:
        left = first.kill(signal.SIGKILL)
    assert not left, f"processes outlived the killed service: {left}"

    (prefix,) = re.findall(r"segments (hil_[0-9a-f]+)_\*", (data / "service.log").read_text())
    second = Service(data, env={"HIL_TOKEN": TOKEN})
    try:
        # the restarted service removed the shared memory the killed one's run left
        assert not list(Path("/dev/shm").glob(f"{prefix}_*"))
        with Client(second.url, token=TOKEN) as hil:
            run = hil.run(rid)
            assert run["state"] == "interrupted" and run["fault"] == "parent_lost"
            assert [r["id"] for r in hil.runs(state="interrupted")["runs"]] == [rid]
            trace = load_trace(str(hil.download(rid, "files/trace.htr", tmp_path / "t.htr")))
            assert len(trace) > 0 and trace["tick"][-1] > 0
            with pytest.raises(NotFound):
                hil.download(rid, "files/nothing.txt", tmp_path / "n")
            assert hil.health()["state"] == "idle"
    finally:
        assert not second.kill()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_a_terminated_service_stops_its_run_first(tmp_path, sig):
    """SIGTERM, or Ctrl-C in its terminal: the run ends stopped by the service, no child
    outlives it, and Ctrl-C gives the exit code 130 without a traceback."""
    data = tmp_path / "data"
    svc = Service(data)
    try:
        with Client(svc.url, data_dir=data) as hil:
            hil.put_setup(ROOT / "examples" / "joint-pd.toml", name="jpd")
            rid = hil.start("jpd", duration_s=60.0)["id"]
            svc.wait_run(rid, ("running",))
    finally:
        left = svc.kill(sig)
    assert not left, f"processes outlived the service: {left}"
    if sig == signal.SIGINT:
        out = (data.parent / f"serve-{svc.port}.out").read_text()
        assert svc.proc.returncode == 130 and "Traceback" not in out, out
    again = Service(data)
    try:
        run = again.http.get(f"/api/runs/{rid}").json()
        assert run["state"] == "stopped" and run["record"]["stopped_by"] == "service"
        assert 0 < run["record"]["ticks"] < 60_000
    finally:
        assert not again.kill()

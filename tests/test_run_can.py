"""`hil run` against `hil sim --drives cia402`: the thesis rig on four CiA-402 drives behind
the stand-in's CAN server (python-can-remote), with no rig file written by hand. A setup at
the rig's control period for CAN drives runs to done under the `vm` profile; one at a
shorter period is refused before anything starts, naming `period_s`."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from drivers.rig import CAN_REMOTE_PERIOD_S
from hil.standin import SimProcess

pytestmark = pytest.mark.timeout(300)

ROOT = Path(__file__).resolve().parent.parent


def setup(period_s: float) -> dict:
    return {"name": "can check", "period_s": period_s,
            "controller": {"kind": "three-part", "M": 20.0, "K": 1280.0, "B": 320.0},
            "phases": [{"name": "nudge", "duration_s": 1.5, "left": [-0.15, 0.23],
                        "right": [0.15, 0.23], "tolerance_m": 0.01}],
            "expect": {"fault": False}}


def hil_run(*args) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}
    proc = subprocess.run([sys.executable, "-m", "hil", "run", *map(str, args), "--json"],
                          capture_output=True, text=True, env=env, cwd=ROOT, timeout=240)
    lines = proc.stdout.splitlines()
    assert len(lines) == 1, (proc.stdout, proc.stderr[-3000:])
    return {"rc": proc.returncode, **json.loads(lines[0]), "stderr": proc.stderr}


def test_a_run_on_can_drives_at_the_rigs_period_ends_done_and_a_shorter_one_is_refused(
        tmp_path):
    with SimProcess(["--drives", "cia402"]) as sim:
        conn = sim.connection
        assert conn["nsk_chain"] is None and conn["can"]["nodes"] == [1, 2, 3, 4]
        assert conn["rig"]["min_period_s"] == CAN_REMOTE_PERIOD_S
        assert {j["drive"] for j in conn["rig"]["joints"]} == {"cia402"}
        rig = tmp_path / "connection.json"
        rig.write_text(json.dumps(conn))
        for period in (CAN_REMOTE_PERIOD_S, CAN_REMOTE_PERIOD_S / 2):
            (tmp_path / f"{period}.json").write_text(json.dumps(setup(period)))
        short = hil_run(tmp_path / f"{CAN_REMOTE_PERIOD_S / 2}.json", "--rig", rig,
                        "--profile", "vm", "--allow-loose-profile", "--out", tmp_path / "short")
        assert short["rc"] == 2 and short["state"] == "invalid"
        assert short["field"] == "period_s" and "thesis-cia402" in short["reason"]
        assert not (tmp_path / "short").exists()  # refused before anything was made
        line = hil_run(tmp_path / f"{CAN_REMOTE_PERIOD_S}.json", "--rig", rig,
                       "--profile", "vm", "--allow-loose-profile", "--duration", "0.6",
                       "--out", tmp_path / "run")
        assert line["status"] == "done", (line["fault"], line["fault_detail"],
                                          line["stderr"][-3000:])
        assert line["rc"] == 0 and line["mode"] == "free" and line["profile"] == "vm"
        assert line["ticks"] == round(0.6 / CAN_REMOTE_PERIOD_S)

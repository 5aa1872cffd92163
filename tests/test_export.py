"""`hil export`: a real run (loop process, recorder, a parameter change at a tick) exported in
every format by the command and read back with each format's own library (numpy.loadtxt,
csv, scipy.io.loadmat, h5py, mcap's reader, asammdf): the values equal the trace file's at the
same ticks, every unit, both times, the setup, the parameter-change log and the software
version are there; the channel, range and decimation options; the refusals."""

import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import scipy.io
from asammdf import MDF
from mcap.reader import make_reader

from hil.experiment.rundir import RunDirectory
from hil.experiment.session import RunSession
from hil.experiment.setup import setup_from_dict
from hil.loop.trace_file import load_trace, read_header
from hil.outcome import RunState

pytestmark = pytest.mark.timeout(300)

ROOT = Path(__file__).resolve().parent.parent
SETUP = {
    "name": "export check",
    "period_s": 0.001,
    "controller": {"kind": "three-part", "M": 20.0, "K": 1280.0, "B": 320.0},
    "phases": [{"name": "out", "duration_s": 0.6, "left": [-0.30, 0.12],
                "right": [0.30, 0.12]}],
}
GAIN_AT = 200  # the tick the parameter change applies at
CHANNELS = ["left.q1", "right.tau2", "left.x", "ctrl.K_xx", "rig.lost_frames"]


def env():
    return {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}


def hil_export(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil", "export", *map(str, args)],
                          capture_output=True, text=True, env=env(), cwd=ROOT, timeout=120)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A paced lockstep run with K_xx raised at tick GAIN_AT; the run directory, its trace,
    the Unix times (s) before its start and after its end."""
    out = RunDirectory(tmp_path_factory.mktemp("export") / "run")
    before = time.time()
    with RunSession(setup_from_dict(SETUP), out, paced=True) as session:
        assert session.start()
        reply = session.send("params", values={"ctrl.K_xx": 1500.0}, at_tick=GAIN_AT)
        assert reply["ok"], reply
        assert session.wait(60)
        record = session.finish()
    after = time.time()
    assert record["state"] == RunState.DONE.label
    return {"dir": out.path, "trace": load_trace(str(out.trace)), "before": before,
            "after": after}


def _export(run, tmp_path, fmt, *args) -> Path:
    path = tmp_path / f"out.{fmt}"
    proc = hil_export(run["dir"], "--format", fmt, "--channels", *CHANNELS, "-o", path, *args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip() == str(path)
    return path


def _check(run, got: dict, units: dict, meta: dict):
    """`got` {column: values} at the ticks got["tick"] against the trace file."""
    tr = run["trace"]
    ticks = got["tick"].astype(np.int64)
    np.testing.assert_array_equal(ticks, tr.ticks)  # every tick, in order
    for name in CHANNELS:
        np.testing.assert_array_equal(got[name], tr[name], err_msg=name)
    assert got["ctrl.K_xx"][GAIN_AT - 1] == 1280.0 and got["ctrl.K_xx"][GAIN_AT] == 1500.0
    np.testing.assert_array_equal(got["t"], tr["t"])  # nominal k T, as the loop wrote it
    for name in CHANNELS:  # every unit, as the symbol table has it
        assert units[name] == next(s["unit"] for s in tr.symbols if s["name"] == name)
    assert units["t"] == units["t_real"] == "s"
    _check_real_time(run, got["t_real"], got["t"], meta["t0_unix_s"])
    _check_meta(run, meta)


def _check_real_time(run, t_real, t, t0):
    """Real time: from tick 0's deadline, never before the nominal time (a tick starts at or
    after its deadline), in order, and inside the run's wall-clock window."""
    assert np.all(t_real >= t) and np.all(np.diff(t_real) > 0)
    started = read_header(str(run["dir"] / "trace.htr"))[0]["started_unix_s"]
    assert run["before"] <= started <= t0 + t_real[0] and t0 + t_real[-1] <= run["after"]


def _check_meta(run, meta):
    assert meta["setup"] == json.loads((run["dir"] / "setup.json").read_text())
    changes = [c for g in meta["param_log"] for c in g["changes"]]
    assert [(c["name"], c["new"], c["tick"]) for c in changes] == [
        ("ctrl.K_xx", 1500.0, GAIN_AT)]
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True,
                          text=True).stdout.strip()
    assert meta["software"]["commit"] == head and meta["software"]["package"]
    assert isinstance(meta["software"]["dirty"], bool)


def test_text(run, tmp_path):
    path = _export(run, tmp_path, "txt")
    lines = path.read_text().splitlines()
    names, units = lines[1].split()[1:], lines[2].split()[1:]
    data = np.loadtxt(path, comments="%")
    meta = json.loads(Path(str(path) + ".json").read_text())
    assert names == [c["name"] for c in meta["columns"]]
    _check(run, dict(zip(names, data.T, strict=True)),
           {n: "" if u == "-" else u.replace("*", " ") for n, u in zip(names, units,
                                                                        strict=True)}, meta)


def test_csv(run, tmp_path):
    path = _export(run, tmp_path, "csv")
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    heads = rows[0]
    names = [h.split(" [")[0] for h in heads]
    units = {n: h.split(" [")[1].rstrip("]") if " [" in h else "" for n, h in
             zip(names, heads, strict=True)}
    data = np.array(rows[1:], dtype=np.float64)
    np.testing.assert_array_equal(np.loadtxt(path, delimiter=",", skiprows=1), data)
    meta = json.loads(Path(str(path) + ".json").read_text())
    _check(run, dict(zip(names, data.T, strict=True)), units, meta)


def test_mat(run, tmp_path):
    m = scipy.io.loadmat(_export(run, tmp_path, "mat"), simplify_cells=True)
    names = m["hil_names"]  # MATLAB variable -> channel
    got = {names[v]: np.ravel(m[v]) for v in names}
    # MATLAB has no empty string but a 0 x 0 char array: loadmat gives it as an empty array.
    units = {names[v]: u if isinstance(u, str) else "" for v, u in m["hil_units"].items()}
    assert m["left_q1"].shape == (len(run["trace"]),)  # a column vector in MATLAB
    _check(run, got, units, json.loads(m["hil_meta"]))


def test_hdf5(run, tmp_path):
    with h5py.File(_export(run, tmp_path, "h5"), "r") as f:
        columns = {**{k: f["time"][k] for k in f["time"]},
                   **{k: f["channels"][k] for k in f["channels"]}}
        got = {k: d[()] for k, d in columns.items()}
        units = {k: d.attrs["unit"] for k, d in columns.items()}
        assert all(d.chunks is not None for d in columns.values())
        meta = json.loads(f["meta/export"][()])
        assert json.loads(f["meta/setup"][()]) == meta["setup"]
    _check(run, got, units, meta)


def test_mcap(run, tmp_path):
    with open(_export(run, tmp_path, "mcap"), "rb") as f:
        reader = make_reader(f)
        messages = list(reader.iter_messages(topics=["/hil/trace"]))
        schema, channel, _ = messages[0]
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
    props = json.loads(schema.data)["properties"]
    rows = [json.loads(m.data) for _, _, m in messages]

    def at(obj, name):
        for part in name.split("."):
            obj = obj[part]
        return obj

    names = ["tick", "t", "t_real", *CHANNELS]
    got = {n: np.array([at(r, n) for r in rows]) for n in names}
    units = {n: at({k: v for k, v in props.items()}, n.replace(".", ".properties."))["unit"]
             for n in names}
    meta = json.loads(metadata["hil.export"]["json"])
    _check(run, got, units, meta)
    # Log time: the tick's real time, as Unix ns.
    log_s = np.array([m.log_time for _, _, m in messages]) * 1e-9
    np.testing.assert_allclose(log_s, meta["t0_unix_s"] + got["t_real"], rtol=0, atol=2e-6)


def test_mf4(run, tmp_path):
    mdf = MDF(_export(run, tmp_path, "mf4"))
    try:
        signals = {n: mdf.get(n) for n in ["tick", "t", *CHANNELS]}
        attached = {a.file_name: i for i, a in enumerate(mdf.attachments)}
        meta = json.loads(bytes(mdf.extract_attachment(attached["export.json"])[0]))
        assert json.loads(bytes(mdf.extract_attachment(attached["setup.json"])[0])) == \
            meta["setup"]
    finally:
        mdf.close()
    got = {n: s.samples.astype(np.float64) for n, s in signals.items()}
    got["t_real"] = signals["tick"].timestamps  # the master channel
    units = {n: s.unit for n, s in signals.items()}
    units["t_real"] = "s"
    _check(run, got, units, meta)


def test_a_range_and_a_decimation(run, tmp_path):
    path = _export(run, tmp_path, "csv", "--from-s", 0.1, "--to-s", 0.3, "--max-points", 20)
    data = np.loadtxt(path, delimiter=",", skiprows=1)
    ticks = data[:, 0].astype(np.int64)
    # At most 20 of the ticks 100..300 (0.1 s to 0.3 s, both ends), evenly spaced from the
    # first, the smallest spacing that fits.
    step = np.diff(ticks)
    assert len(ticks) <= 20 and ticks[0] == 100 and ticks[-1] <= 300 < ticks[-1] + step[0]
    assert np.all(step == step[0]) and (step[0] - 1) * 20 < 201
    tr = run["trace"]
    np.testing.assert_array_equal(data[:, 3], tr["left.q1"][ticks])


def test_channels_by_glob_and_in_commas(run, tmp_path):
    path = tmp_path / "sel.csv"
    proc = hil_export(run["dir"], "--format", "csv", "--channels", "left.q*", "right.x,right.y",
                      "-o", path)
    assert proc.returncode == 0, proc.stderr
    heads = path.read_text().splitlines()[0].split(",")
    names = [h.split(" [")[0] for h in heads]
    trace_names = run["trace"].columns
    want = [c for c in trace_names if c.startswith("left.q")] + ["right.x", "right.y"]
    assert names == ["tick", "t", "t_real", *want]


@pytest.mark.parametrize("args, option, reason", [
    (("{missing}",), "RUN_DIR", "no such folder"),
    (("{plain}",), "RUN_DIR", "not a run directory"),
    (("{run}", "--channels", "left.nope"), "--channels", "no channel 'left.nope'"),
    (("{run}", "--from-s", "0.4", "--to-s", "0.2"), "--to-s", "before from_s"),
    (("{run}", "--from-s", "30"), "--from-s", "no tick between"),
    (("{run}", "--from-s", "-1"), "--from-s", "finite time >= 0"),
    (("{run}", "--max-points", "0"), "--max-points", ">= 1"),
    (("{run}", "--format", "xls"), "--format", "invalid choice"),
], ids=["missing", "not-a-run", "channel", "reversed", "past-the-end", "negative",
        "no-points", "format"])
def test_refusals_name_the_option(run, tmp_path, args, option, reason):
    plain = tmp_path / "plain"
    plain.mkdir()
    fill = {"missing": tmp_path / "nope", "plain": plain, "run": run["dir"]}
    argv = [a.format(**fill) for a in args]
    if "--format" not in argv:
        argv += ["--format", "csv"]
    out = tmp_path / "x.csv"
    proc = hil_export(*argv, "-o", out)
    assert proc.returncode == 2, proc.stderr
    assert f"hil export: {option}: " in proc.stderr and reason in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stderr and not out.exists()


def test_help_does_nothing_else(run, tmp_path):
    proc = subprocess.run([sys.executable, "-m", "hil", "export", str(run["dir"]), "--format",
                           "csv", "--help"], capture_output=True, text=True, env=env(),
                          cwd=tmp_path, timeout=60)
    assert proc.returncode == 0 and "usage: hil export" in proc.stdout
    assert not Path(str(run["dir"]) + ".csv").exists()

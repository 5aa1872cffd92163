"""The run's figure (hil.experiment.figure) and `hil plot`: real runs of the obstacle and the
string examples (`hil run --out`), drawn as PNG (decoded, its size) and SVG (parsed as XML,
its paths and groups); the drawing's artists against the setup files read with tomllib and
against the trace: the obstacle at its centre with its radius, the paths, each phase's straight
segment, the arms at the final pose ending at the measured end-effectors, the payload's string;
the refusals of `hil plot`."""

import os
import subprocess
import sys
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from hil.experiment.figure import read_paths, run_figure
from hil.loop.trace_file import load_trace

pytestmark = pytest.mark.timeout(300)

ROOT = Path(__file__).resolve().parent.parent
OBSTACLE = ROOT / "examples" / "obstacle-avoidance.toml"
STRING = ROOT / "examples" / "dual-arm-string.toml"


def hil(*args) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "hil", *map(str, args)], capture_output=True,
                          text=True, env=env, cwd=ROOT, timeout=240)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Run directories of the two examples (shortened: the drawing needs no whole run)."""
    base = tmp_path_factory.mktemp("figure")
    out = {}
    for key, setup, seconds in (("obstacle", OBSTACLE, 0.8), ("string", STRING, 0.4)):
        got = hil("run", setup, "--out", base / key, "--duration", seconds)
        assert got.returncode == 0, got.stderr
        out[key] = base / key
    return out


def _lines(fig, gid: str) -> list:
    return [line for line in fig.axes[0].lines if line.get_gid() == gid]


def test_png_and_svg_by_hil_plot(runs, tmp_path):
    png = tmp_path / "run.png"
    got = hil("plot", runs["obstacle"], "-o", png)
    assert got.returncode == 0, got.stderr
    assert got.stdout.strip() == str(png)
    assert imread(png).shape[:2] == (480, 640)
    got = hil("plot", runs["obstacle"], "--format", "svg")
    assert got.returncode == 0, got.stderr
    svg = Path(got.stdout.strip())
    assert svg == runs["obstacle"].with_name("obstacle.svg")
    root = ET.parse(svg).getroot()
    ns = "{http://www.w3.org/2000/svg}"
    assert root.tag == f"{ns}svg"
    assert len(list(root.iter(f"{ns}path"))) > 10
    groups = {g.get("id") for g in root.iter(f"{ns}g")}
    assert {"obstacle", "left.path", "right.path", "left.arm", "right.arm"} <= groups


def test_the_obstacle_is_drawn_at_its_centre_with_its_radius(runs):
    setup = tomllib.loads(OBSTACLE.read_text())
    fig = run_figure(runs["obstacle"])
    patches = {p.get_gid(): p for p in fig.axes[0].patches}
    (spec,) = setup["obstacles"]
    np.testing.assert_allclose(patches["obstacle"].center, spec["position"], rtol=0, atol=0)
    assert patches["obstacle"].radius == spec["radius_m"]
    assert patches["influence"].radius == spec["influence_m"]
    assert not _lines(fig, "payload")  # no string in this setup


def test_paths_segments_and_arms_against_the_trace(runs):
    setup = tomllib.loads(OBSTACLE.read_text())
    trace = load_trace(str(runs["obstacle"] / "trace.htr"))
    fig = run_figure(runs["obstacle"])
    for arm in ("left", "right"):
        (path,) = _lines(fig, f"{arm}.path")
        x, y = path.get_data()
        # Every tick, and the last once more (the last is always kept).
        np.testing.assert_array_equal(x[:-1], trace[f"{arm}.x"])
        np.testing.assert_array_equal(y[:-1], trace[f"{arm}.y"])
        (segment,) = _lines(fig, f"{arm}.segment")
        sx, sy = segment.get_data()
        target = setup["phases"][0][arm]
        assert (sx[0], sy[0]) == (trace[f"{arm}.x"][0], trace[f"{arm}.y"][0])
        assert (sx[1], sy[1]) == tuple(target)
        # The arm drawn from the joint angles ends where the controller measured its
        # end-effector at the last tick, its links as long as the rig's (Table D-3).
        (links,) = _lines(fig, f"{arm}.arm")
        ax_, ay_ = links.get_data()
        np.testing.assert_allclose((ax_[-1], ay_[-1]), (trace[f"{arm}.x"][-1],
                                                        trace[f"{arm}.y"][-1]), atol=1e-12)
        lengths = np.hypot(np.diff(ax_), np.diff(ay_))
        np.testing.assert_allclose(lengths, [0.2207, 0.1603], rtol=1e-12)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "x (m)" and ax.get_ylabel() == "y (m)"
    assert ax.get_aspect() == 1.0


def test_the_payload_string_joins_the_final_end_effectors(runs):
    trace = load_trace(str(runs["string"] / "trace.htr"))
    (line,) = _lines(run_figure(runs["string"]), "payload")
    x, y = line.get_data()
    np.testing.assert_array_equal(x, [trace["left.x"][-1], trace["right.x"][-1]])
    np.testing.assert_array_equal(y, [trace["left.y"][-1], trace["right.y"][-1]])


def test_a_long_trace_is_kept_to_max_points(runs):
    trace = load_trace(str(runs["obstacle"] / "trace.htr"))
    paths = read_paths(runs["obstacle"] / "trace.htr", max_points=100)
    assert len(paths.x) <= 101
    np.testing.assert_array_equal(paths.x[-1, 0], [trace["left.x"][-1], trace["left.y"][-1]])
    np.testing.assert_array_equal(paths.q_final[1], [trace["right.q1"][-1],
                                                     trace["right.q2"][-1]])


def test_hil_plot_refusals(runs, tmp_path):
    for args, field in (((tmp_path / "none",), "RUN_DIR"),
                        ((tmp_path,), "RUN_DIR"),
                        ((runs["obstacle"], "--format", "jpg"), "--format"),
                        ((runs["obstacle"], "-o", tmp_path / "no" / "f.png"), "--output")):
        got = hil("plot", *args)
        assert got.returncode == 2, (args, got.stderr)
        assert got.stderr.startswith(f"hil plot: {field}: "), got.stderr
        assert "Traceback" not in got.stderr
    got = hil("plot", "--help")
    assert got.returncode == 0 and "RUN_DIR" in got.stdout
    assert not list(tmp_path.iterdir())

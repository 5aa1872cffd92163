"""The drawing of a run: both end-effectors' XY paths in the common base frame, as the
thesis's figures draw them (5.1.5, 5.2.2). The project's one drawing of a run: `hil plot`, the
service's `GET /api/runs/{id}/figure.{png|svg}` and the console use it.

Drawn: each arm's measured path (`left.x`, `left.y`, ...), the straight segment of each phase
(from where the arm was at the phase's first tick to its target), the targets, the obstacles
with their physical radius (filled) and their influence (dashed), the payload's string between
the end-effectors at the end when the setup has one, the shoulder bases, and both arms at the
final pose from the measured joint angles and the rig's geometry (hil.maths.kinematics). Axes
in m, equal aspect. The trace is read in chunks (hil.loop.trace_file) and the paths kept at
most MAX_POINTS points each, so a long run draws in bounded memory.
"""

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from hil.errors import FieldError, SetupInvalid
from hil.experiment.rundir import RunDirectory, is_run_directory
from hil.experiment.setup import Setup, setup_from_dict
from hil.loop.symbols import arm_axis_names, arm_joint_names
from hil.loop.trace_file import load_trace
from hil.maths.kinematics import rig_kinematics

FIGURE_FORMATS = ("png", "svg")
SIZE_IN = (6.4, 4.8)  # inches
DPI = 100  # PNG: 640 x 480 pixels
MAX_POINTS = 20000  # points kept of each path
ARM_NAMES = ("left", "right")
COLOURS = ("tab:blue", "tab:red")
X_COLUMNS = arm_axis_names("")  # left.x, left.y, right.x, right.y
Q_COLUMNS = arm_joint_names("q")  # left.q1, left.q2, right.q1, right.q2
PHASE = "exp.phase"


@dataclass
class RunPaths:
    """What the drawing reads of a trace: `x` [n, arm, axis] (m, at most MAX_POINTS rows,
    the last tick always among them), `phase_starts` {phase: [arm, axis] m at its first tick}
    and `q_final` [arm, joint] (rad) at the last tick."""

    x: np.ndarray
    phase_starts: dict
    q_final: np.ndarray


def _refuse(reason: str):
    raise SetupInvalid([FieldError("RUN_DIR", reason)])


def read_paths(trace_path, max_points: int = MAX_POINTS) -> RunPaths:
    """The paths of the trace file `trace_path`, read chunk by chunk."""
    trace = load_trace(str(trace_path))
    missing = [c for c in X_COLUMNS + Q_COLUMNS if c not in trace]
    if missing:
        _refuse(f"{trace_path} has no {', '.join(missing)}: not a dual-arm run's trace")
    if not len(trace):
        _refuse(f"{trace_path} holds no records yet")
    names = X_COLUMNS + Q_COLUMNS + ([PHASE] if PHASE in trace else [])
    step = max(1, math.ceil(len(trace) / max_points))
    kept, starts, last, row, phase = [], {}, None, 0, None
    for block in trace.chunks(names):
        x = block[:, :4]
        if PHASE in trace:
            ph = block[:, 8].astype(np.int64)
            before = np.concatenate(([-1 if phase is None else phase], ph[:-1]))
            for i in np.flatnonzero(ph != before):
                starts.setdefault(int(ph[i]), x[i].reshape(2, 2).copy())
            phase = int(ph[-1])
        kept.append(x[np.arange((-row) % step, len(block), step)])
        row += len(block)
        last = block[-1]
    x = np.concatenate(kept + [last[None, :4]])
    if PHASE not in trace:
        starts = {0: x[0].reshape(2, 2)}
    return RunPaths(x.reshape(-1, 2, 2), starts, last[4:8].reshape(2, 2))


def _setup_of(out: RunDirectory) -> Setup:
    try:
        data = json.loads(out.setup.read_text())
    except (OSError, ValueError):
        data = load_trace(str(out.trace)).meta.get("setup")
        if not isinstance(data, dict):
            _refuse(f"{out.path} holds neither setup.json nor a setup in its trace")
    return setup_from_dict(data)


def draw(setup: Setup, paths: RunPaths, title: str | None = None) -> Figure:
    """The figure of the module's docstring for a run of `setup` that went along `paths`."""
    fig = Figure(figsize=SIZE_IN, dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)  # no pyplot: no global figure state, no GUI backend in a service
    ax = fig.add_subplot()
    kins = rig_kinematics()
    for obstacle in setup.obstacles:
        ax.add_patch(Circle(obstacle.position, obstacle.radius_m, facecolor="0.45",
                            edgecolor="0.2", zorder=3, gid="obstacle", label="obstacle"))
        if obstacle.influence_m > 0:
            ax.add_patch(Circle(obstacle.position, obstacle.influence_m, fill=False,
                                edgecolor="0.5", linestyle="--", linewidth=0.8, zorder=2,
                                gid="influence"))
        ax.plot(*obstacle.position, "+", color="0.1", zorder=4)
    if setup.plant.payload is not None:
        ends = paths.x[-1]
        ax.plot(ends[:, 0], ends[:, 1], color="tab:green", linewidth=1.5, zorder=5,
                gid="payload", label="payload string")
    for a, (arm, colour, kin) in enumerate(zip(ARM_NAMES, COLOURS, kins, strict=True)):
        ax.plot(paths.x[:, a, 0], paths.x[:, a, 1], color=colour, linewidth=1.2, zorder=4,
                gid=f"{arm}.path", label=f"{arm} end-effector")
        target = None
        for i, phase in enumerate(setup.phases):
            target = phase.targets[a] if phase.targets[a] is not None else target
            if target is None:
                continue
            ax.plot(*target, "x", color=colour, markersize=7, zorder=6, gid=f"{arm}.target",
                    label="target")
            start = paths.phase_starts.get(i)
            if start is not None and phase.targets[a] is not None:
                ax.plot([start[a, 0], target[0]], [start[a, 1], target[1]], color=colour,
                        linestyle=":", linewidth=1.0, zorder=3, gid=f"{arm}.segment",
                        label="straight path")
        q1, q2 = paths.q_final[a]
        phi1, phi2 = kin.base_angle + q1, kin.base_angle + q1 + q2
        elbow = (kin.base_x + kin.l1 * math.cos(phi1), kin.base_y + kin.l1 * math.sin(phi1))
        hand = (elbow[0] + kin.l2 * math.cos(phi2), elbow[1] + kin.l2 * math.sin(phi2))
        ax.plot([kin.base_x, elbow[0], hand[0]], [kin.base_y, elbow[1], hand[1]], "-o",
                color=colour, alpha=0.45, linewidth=3, markersize=4, zorder=2,
                gid=f"{arm}.arm")
        ax.plot(kin.base_x, kin.base_y, "s", color="0.15", markersize=7, zorder=5,
                gid=f"{arm}.base")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, linewidth=0.4, alpha=0.5)
    handles, labels = ax.get_legend_handles_labels()
    unique = dict(zip(labels, handles, strict=True))
    ax.legend(unique.values(), unique.keys(), loc="best", fontsize="small")
    ax.set_title(title if title is not None else setup.name)
    return fig


def run_figure(run_dir) -> Figure:
    """The figure of the run directory `run_dir` (its setup and trace); SetupInvalid (field
    `RUN_DIR`) for a folder that is no run directory or holds no trace."""
    out = RunDirectory(run_dir)
    if not out.path.is_dir() or not is_run_directory(out.path):
        _refuse(f"{out.path} is not a run directory")
    if not out.trace.is_file():
        _refuse(f"{out.path} holds no trace ({out.trace.name})")
    setup = _setup_of(out)
    try:
        state = json.loads(out.summary.read_text()).get("state")
    except (OSError, ValueError):
        state = None
    return draw(setup, read_paths(out.trace),
                f"{setup.name}" + (f" ({state})" if state else ""))


def save_figure(run_dir, path, fmt: str) -> Path:
    """Draw the run of `run_dir` into the file `path` as `fmt` (png or svg); the path."""
    if fmt not in FIGURE_FORMATS:
        raise SetupInvalid([FieldError("format", f"{fmt!r} is not one of "
                                                 f"{', '.join(FIGURE_FORMATS)}")])
    fig = run_figure(run_dir)
    fig.savefig(path, format=fmt, dpi=DPI, metadata={"Software": None} if fmt == "png"
                else {"Date": None})
    return Path(path)

"""`hil sweep plot DIR --metric M --x AXIS [--y AXIS]`: a sweep's metric against one axis (the
mean over the seeds, their spread as a band from the smallest to the largest, one line per
value of the other axes), or a heat map over two axes (the mean over the seeds and the other
axes; sampled axes as coloured points), with the claim's threshold drawn when the claim
judges that metric. PNG and SVG (matplotlib, Agg) into DIR, or --out STEM."""

import argparse
import json
import math
import sys
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after the backend is chosen)
import numpy as np  # noqa: E402

from hil.experiment.setup_model import EXPECT_KEYS  # noqa: E402
from hil.sweep.results import read_spec, read_table  # noqa: E402

FIGSIZE = (6.4, 4.4)  # inches
DPI = 100


def claim_threshold(spec: dict, metric: str) -> tuple[float, str] | None:
    """(limit, bound) of the sweep's claim when it judges `metric` (`left.x` for the per-arm
    tables), else None."""
    claim = spec.get("claim") or {}
    for key, limit in claim.items():
        if isinstance(limit, dict):
            (sub, value), = limit.items()
            name, bound = EXPECT_KEYS[sub]
            name, limit = f"{key}.{name}", value
        else:
            name, bound = EXPECT_KEYS[key]
        if name in (metric, metric.rpartition(".")[2]) and isinstance(limit, int | float) \
                and not isinstance(limit, bool):
            return float(limit), bound
    return None


def _number(v) -> float:
    if v is None:
        return math.nan
    if isinstance(v, bool):
        return float(v)
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _label(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def plot_axis(rows, grid_axes, metric, x, threshold, title, sampled=False):
    """The metric against axis x: per value of the other grid axes a line of the seeds' mean
    with the band of their spread; the points alone, unjoined, for a sampled axis x (its
    neighbours differ in the other sampled axes too)."""
    others = [a for a in grid_axes if a != x]
    groups = defaultdict(lambda: defaultdict(list))
    for r in rows:
        groups[tuple(r[a] for a in others)][r[x]].append(_number(r[metric]))
    fig, ax = plt.subplots(figsize=FIGSIZE)
    numeric = all(isinstance(v, int | float) for r in rows for v in [r[x]])
    for other, by_x in sorted(groups.items(), key=lambda kv: str(kv[0])):
        xs = sorted(by_x) if numeric else list(by_x)
        pos = np.array(xs, dtype=float) if numeric else np.arange(len(xs))
        vals = [np.array(by_x[v]) for v in xs]
        mean = np.array([np.nanmean(v) if np.isfinite(v).any() else np.nan for v in vals])
        label = ", ".join(f"{a} = {_label(v)}" for a, v in zip(others, other, strict=True))
        line, = ax.plot(pos, mean, "o" if sampled else "o-", label=label or None)
        if max(len(v) for v in vals) > 1:
            lo = [np.nanmin(v) if np.isfinite(v).any() else np.nan for v in vals]
            hi = [np.nanmax(v) if np.isfinite(v).any() else np.nan for v in vals]
            ax.fill_between(pos, lo, hi, color=line.get_color(), alpha=0.2)
        if not numeric:
            ax.set_xticks(pos, [_label(v) for v in xs])
    if threshold is not None:
        ax.axhline(threshold[0], color="red", ls="--", lw=1,
                   label=f"claim: {threshold[1]} {threshold[0]:g}")
    ax.set_xlabel(x)
    ax.set_ylabel(metric)
    if numeric and len({r[x] for r in rows}) > 2:
        xs = sorted({r[x] for r in rows})
        if xs[0] > 0 and xs[-1] / xs[0] > 20:
            ax.set_xscale("log")
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize="small")
    ax.set_title(title, fontsize="medium")
    return fig


def plot_map(rows, metric, x, y, threshold, title):
    """The metric over axes x and y: a heat map of the mean (over the seeds and the other
    axes) when the points form a grid, else the points coloured by it."""
    cells = defaultdict(list)
    for r in rows:
        cells[r[x], r[y]].append(_number(r[metric]))
    xs, ys = sorted({k[0] for k in cells}), sorted({k[1] for k in cells})
    fig, ax = plt.subplots(figsize=FIGSIZE)
    if len(cells) == len(xs) * len(ys):
        grid = np.array([[np.nanmean(cells[a, b]) if np.isfinite(cells[a, b]).any()
                          else np.nan for a in xs] for b in ys])
        image = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
        ax.set_xticks(range(len(xs)), [_label(v) for v in xs])
        ax.set_yticks(range(len(ys)), [_label(v) for v in ys])
        for j in range(len(ys)):
            for i in range(len(xs)):
                v = grid[j, i]
                fails = threshold is not None and np.isfinite(v) and not (
                    v <= threshold[0] if threshold[1] == "max" else v >= threshold[0])
                light = np.isfinite(v) and image.norm(v) > 0.6  # viridis is yellow up there
                ax.text(i, j, "fault" if not np.isfinite(v) else
                        f"{v:.3g}" + (" ✗" if fails else ""), ha="center", va="center",
                        color="black" if light else "white", fontsize="small")
        if threshold is not None and min(grid.shape) > 1 and np.isfinite(grid).all():
            ax.contour(grid, levels=[threshold[0]], colors="red", linestyles="--")
    else:
        pts = np.array([[a, b, np.nanmean(v)] for (a, b), v in cells.items()], dtype=float)
        image = ax.scatter(pts[:, 0], pts[:, 1], c=pts[:, 2], cmap="viridis", s=60)
        if threshold is not None:
            bad = ~(pts[:, 2] <= threshold[0] if threshold[1] == "max"
                    else pts[:, 2] >= threshold[0])
            ax.scatter(pts[bad, 0], pts[bad, 1], marker="x", color="red", s=80)
        ax.grid(True, alpha=0.3)
    bar = fig.colorbar(image, ax=ax)
    bar.set_label(metric)
    if threshold is not None:
        bar.ax.axhline(threshold[0], color="red", ls="--")
        title += f"\nclaim: {threshold[1]} {threshold[0]:g} (✗: not met)"
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    ax.set_title(title, fontsize="medium")
    return fig


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="hil sweep plot", description=__doc__.splitlines()[0])
    p.add_argument("dir", help="a sweep's output directory")
    p.add_argument("--metric", required=True, help="a metric column of the results")
    p.add_argument("--x", required=True, help="the axis along x")
    p.add_argument("--y", default=None, help="a second axis: a heat map")
    p.add_argument("--out", default=None, metavar="STEM",
                   help="write STEM.png and STEM.svg (default: DIR/plot-METRIC-X[-Y])")
    args = p.parse_args(argv)
    try:
        spec, table = read_spec(args.dir), read_table(args.dir)
    except (OSError, json.JSONDecodeError) as exc:
        print(f"hil sweep plot: {args.dir}: not a sweep's output directory ({exc})",
              file=sys.stderr)
        return 2
    rows = table.to_pylist()
    axes = list(spec["axes"])
    problems = []
    if args.metric not in table.column_names:
        problems.append(f"--metric {args.metric!r}: not a column (metrics: "
                        f"{', '.join(spec['metrics'])})")
    for flag, axis in (("--x", args.x), ("--y", args.y)):
        if axis is not None and axis not in axes:
            problems.append(f"{flag} {axis!r}: not an axis of this sweep ({', '.join(axes)})")
    if problems:
        print("hil sweep plot: " + "; ".join(problems), file=sys.stderr)
        return 2
    threshold = claim_threshold(spec, args.metric)
    title = f"{spec['name']}: {args.metric} ({len(rows)} points, {len(spec['seeds'])} seeds)"
    fig = (plot_map(rows, args.metric, args.x, args.y, threshold, title) if args.y
           else plot_axis(rows, spec["grid_axes"], args.metric, args.x, threshold, title,
                          args.x in spec["sampled_axes"]))
    stem = Path(args.out) if args.out else Path(args.dir) / "-".join(
        ["plot", args.metric, args.x] + ([args.y] if args.y else []))
    fig.tight_layout()
    for ext in ("png", "svg"):
        fig.savefig(stem.with_name(stem.name + "." + ext), dpi=DPI)
    plt.close(fig)
    print(f"{stem}.png", f"{stem}.svg")
    return 0


if __name__ == "__main__":
    sys.exit(main())

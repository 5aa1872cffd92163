"""A sweep spec (TOML): the base setup, the axes that vary it, the seeds, the metrics to collect
and optionally the claim to judge (docs/sweep.md has the keys). `load_spec` reads and checks
the file; `SweepSpec.points` expands it into points, each validated by the setup models
(hil.experiment.setup: both stages) before anything runs: every refusal is an
hil.errors.FieldError in the setup's path syntax, so a bad point is refused with its path and
reason.

Axis paths are the setup's field paths (`observer.gain`, `phases[0].left`,
`obstacles[1].gain_n_per_m`, `controller.inertia_factors[0][1]`); a 2 x 2 gain's entry is
named as in the symbol table, `controller.K_xx` .. `controller.K_yy`, and an off-diagonal entry
(`_xy`, `_yx`) sets its mirror too, so the matrix stays symmetric (a number in the base is the
isotropic gain, times the identity).
"""

import copy
import itertools
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from scipy.stats import qmc

from hil.errors import FieldError, SetupInvalid
from hil.experiment.setup import setup_from_dict
from hil.experiment.setup_model import EXPECT_KEYS, Expect
from hil.experiment.summary import TRACES
from hil.sweep.metrics import check_metric, metric_names

ENTRY = re.compile(r"^(?P<stem>.+)_(?P<entry>xx|xy|yx|yy)$")
SEGMENT = re.compile(r"^(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?P<index>(\[\d+\])*)$")
ENTRY_INDEX = {"xx": (0, 0), "xy": (0, 1), "yx": (1, 0), "yy": (1, 1)}
MAX_REPORTED = 10  # distinct point refusals listed (each with the first point showing it)


class Table(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


Number = Annotated[float, Field(allow_inf_nan=False)]


class Axis(Table):
    """One axis: `path` and exactly one of values, range, log (with num) or between (a
    sampled axis, with `[sample]`)."""

    path: str = Field(description="the setup key, in the setup's field-path syntax")
    values: list[Any] | None = Field(None, description="the values, as written")
    range: tuple[Number, Number] | None = Field(None, description="[start, stop]: num values "
                                                                  "evenly spaced, both ends in")
    log: tuple[Number, Number] | None = Field(None, description="[start, stop] > 0: num values "
                                                                "evenly spaced in log")
    num: int | None = Field(None, ge=1, description="how many values of range or log")
    between: tuple[Number, Number] | None = Field(None, description="[low, high]: sampled by "
                                                                    "[sample]")
    scale: Literal["linear", "log"] = Field("linear", description="a sampled axis's scale")

    @model_validator(mode="after")
    def _one_kind(self):
        kinds = [k for k in ("values", "range", "log", "between") if getattr(self, k) is not None]
        if len(kinds) != 1:
            raise ValueError(f"needs exactly one of values, range, log, between; got "
                             f"{', '.join(kinds) or 'none'}")
        if kinds[0] in ("range", "log") and self.num is None:
            raise ValueError(f"{kinds[0]} needs num (how many values)")
        if kinds[0] not in ("range", "log") and self.num is not None:
            raise ValueError("num applies to range and log only")
        if kinds[0] == "values" and not self.values:
            raise ValueError("values is empty")
        low = self.log if self.log is not None else self.between if self.scale == "log" \
            else None
        if low is not None and min(low) <= 0:
            raise ValueError(f"a log scale needs bounds > 0, got {list(low)}")
        return self


class Sample(Table):
    method: Literal["lhs", "random"] = Field(description="Latin hypercube (scipy.stats.qmc) or "
                                                         "independent uniform")
    n: int = Field(ge=1, description="how many samples")
    seed: int = Field(0, ge=0, description="the sampler's seed")


class SweepFile(Table):
    base: str | dict[str, Any] = Field(description="a setup file (relative to the spec) or "
                                                   "an inline setup table")
    duration_s: Number | None = Field(None, gt=0, description="replaces each point's duration")
    seeds: list[Annotated[int, Field(ge=0)]] | None = Field(
        None, min_length=1, description="the stand-in's noise seeds; default: the base's")
    metrics: list[str] | None = Field(None, min_length=1, description="the summary metrics "
                                                                      "collected")
    traces: list[str] = Field(default_factory=list, description="the traces kept per point")
    axes: list[Axis] = Field(default_factory=list)
    sample: Sample | None = None
    claim: dict[str, Any] | None = Field(None, description="one [expect] key and its threshold")


@dataclass(frozen=True)
class Point:
    """One run of the sweep: its index, its axis values and seed, its setup as plain data
    (validated)."""

    index: int
    values: dict
    seed: int
    setup: dict


@dataclass
class SweepSpec:
    """A checked spec: the base setup as plain data, the axes (grid axes as value lists, the
    sampled ones as one joint sample), seeds, metrics, traces, claim ({key: limit}) and the
    run duration (s, None: the setup's)."""

    name: str
    base: dict
    grid: list  # [(path, [values])]
    sampled: tuple  # ([paths], [[values per path] per sample])
    seeds: list
    metrics: list
    traces: list
    claim: dict | None
    duration_s: float | None

    @property
    def axes(self) -> list[str]:
        return [p for p, _ in self.grid] + list(self.sampled[0])

    def points(self) -> list[Point]:
        """Every point, validated; SetupInvalid listing each distinct refusal (the point's
        values, then the field and reason) if any is refused."""
        paths, samples = self.sampled
        combos = itertools.product(*[v for _, v in self.grid], samples or [()], self.seeds)
        points, errors, seen = [], [], set()
        for index, combo in enumerate(combos):
            *grid_values, sample, seed = combo
            values = dict(zip([p for p, _ in self.grid], grid_values, strict=True))
            values.update(zip(paths, sample, strict=True))
            try:
                data = copy.deepcopy(self.base)
                for path, value in values.items():
                    set_path(data, path, value)
                data["seed"] = seed
                setup = setup_from_dict(data).to_dict()
            except SetupInvalid as exc:
                where = ", ".join(f"{p} = {_text(v)}" for p, v in values.items())
                for e in exc.errors:
                    if (e.field, e.reason) not in seen:
                        seen.add((e.field, e.reason))
                        errors.append(FieldError(e.field, f"{e.reason} (point {index}: "
                                                          f"{where}, seed {seed})"))
                continue
            points.append(Point(index, values, seed, setup))
        if errors:
            more = len(errors) - MAX_REPORTED
            errors = errors[:MAX_REPORTED] + (
                [FieldError("points", f"... and {more} more refusals")] if more > 0 else [])
            raise SetupInvalid(errors)
        return points


def _text(v) -> str:
    return f"{v:.6g}" if isinstance(v, float) else repr(v)


def load_spec(path) -> SweepSpec:
    """Read and check a sweep spec; SetupInvalid naming every refused key of it (the base
    setup's file by its path, the spec's keys as `axes[1].num`)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise SetupInvalid([FieldError(str(path), f"not valid TOML: {exc}")]) from None
    except OSError as exc:
        raise SetupInvalid([FieldError(str(path), exc.strerror or str(exc))]) from None
    try:
        f = SweepFile.model_validate(data)
    except ValidationError as exc:
        raise SetupInvalid([FieldError(".".join(map(str, e["loc"])) or "spec",
                                       e["msg"].removeprefix("Value error, "))
                            for e in exc.errors(include_url=False)]) from None
    return _checked(f, path)


def _checked(f: SweepFile, path: Path) -> SweepSpec:
    errors = []
    base = f.base
    if isinstance(base, str):
        base_path = (path.parent / base)
        try:
            base = tomllib.loads(base_path.read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise SetupInvalid([FieldError("base", f"{base_path}: "
                                                   f"{getattr(exc, 'strerror', None) or exc}")]) \
                from None
    grid, sampled_paths, bounds = [], [], []
    for i, axis in enumerate(f.axes):
        if axis.path == "seed":
            errors.append(FieldError(f"axes[{i}].path", "the seed is swept by `seeds`"))
            continue
        if axis.path in [p for p, _ in grid] + sampled_paths:
            errors.append(FieldError(f"axes[{i}].path", f"{axis.path!r} is an axis already"))
            continue
        if axis.between is not None:
            if f.sample is None:
                errors.append(FieldError(f"axes[{i}].between", "a sampled axis needs [sample] "
                                                               "(method, n, seed)"))
                continue
            sampled_paths.append(axis.path)
            bounds.append((axis.between, axis.scale))
        elif axis.values is not None:
            grid.append((axis.path, list(axis.values)))
        elif axis.range is not None:
            grid.append((axis.path, np.linspace(*axis.range, axis.num).tolist()))
        else:
            grid.append((axis.path, np.geomspace(*axis.log, axis.num).tolist()))
    if f.sample is not None and not sampled_paths:
        errors.append(FieldError("sample", "no axis has `between`: nothing to sample"))
    metrics = list(f.metrics) if f.metrics is not None else metric_names()
    for i, m in enumerate(metrics):
        reason = check_metric(m)
        if reason:
            errors.append(FieldError(f"metrics[{i}]", reason))
    known = [*TRACES, "t", "phase"]
    for i, name in enumerate(f.traces):
        if name not in known:
            errors.append(FieldError(f"traces[{i}]", f"unknown trace {name!r} (known: "
                                                     f"{', '.join(known)})"))
    claim = None
    if f.claim is not None:
        claim, reason = _claim(f.claim)
        if reason:
            errors.append(FieldError("claim", reason))
    if errors:
        raise SetupInvalid(errors)
    samples = _samples(f.sample, bounds) if sampled_paths else []
    seeds = list(f.seeds) if f.seeds is not None else [int(base.get("seed", 0))]
    return SweepSpec(path.stem, base, grid, (sampled_paths, samples), seeds, metrics,
                     list(f.traces), claim, f.duration_s)


def _claim(data: dict) -> tuple[dict | None, str | None]:
    """The claim as a one-entry `[expect]` table ({key: limit}, the key `left.x` for the
    per-arm tables), or the reason it is refused."""
    try:
        Expect.model_validate(data)
    except ValidationError as exc:
        e = exc.errors(include_url=False)[0]
        return None, f"{'.'.join(map(str, e['loc']))}: {e['msg']}"
    flat = {f"{k}.{kk}": vv for k, v in data.items() if isinstance(v, dict)
            for kk, vv in v.items()}
    flat.update({k: v for k, v in data.items() if not isinstance(v, dict)})
    if len(flat) != 1:
        return None, (f"one [expect] key and its threshold (of {', '.join(EXPECT_KEYS)}), got "
                      f"{len(flat)}")
    return data, None


def _samples(sample: Sample, bounds) -> list[list]:
    d = len(bounds)
    if sample.method == "lhs":
        u = qmc.LatinHypercube(d=d, rng=np.random.default_rng(sample.seed)).random(sample.n)
    else:
        u = np.random.default_rng(sample.seed).random((sample.n, d))
    out = np.empty_like(u)
    for j, ((low, high), scale) in enumerate(bounds):
        if scale == "log":
            out[:, j] = np.exp(np.log(low) + u[:, j] * (np.log(high) - np.log(low)))
        else:
            out[:, j] = low + u[:, j] * (high - low)
    return out.tolist()


# -- setting a value at a field path ----------------------------------------------------------
def set_path(data: dict, path: str, value):
    """Set `value` at the field path `path` of the plain setup data (tables made as needed;
    the setup models refuse an unknown key afterwards). SetupInvalid for a path that cannot
    be followed: an index past a list's end, a matrix entry of no matrix."""
    segments = path.split(".")
    node = data
    where = ""
    for k, segment in enumerate(segments):
        m = SEGMENT.match(segment)
        if m is None:
            raise SetupInvalid([FieldError(path, f"{segment!r} is not a key or key[index]")])
        name, indices = m["name"], [int(i) for i in re.findall(r"\d+", m["index"])]
        last = k == len(segments) - 1
        entry = ENTRY.match(name) if last and not indices else None
        if entry is not None and entry["stem"] not in node:
            raise SetupInvalid([FieldError(_join(where, entry["stem"]),
                                           "the base setup has no value here to set the entry "
                                           f"{entry['entry']} of: write it in the base")])
        if entry is not None:
            _set_entry(node, entry["stem"], entry["entry"], value, _join(where, entry["stem"]))
            return
        where = _join(where, name)
        if not isinstance(node, dict):
            raise SetupInvalid([FieldError(where, "the base setup has a value here, not a "
                                                  "table")])
        if not indices:
            if last:
                node[name] = value
                return
            node = node.setdefault(name, {})
            continue
        container, key = node, name
        for i in indices:
            seq = container.get(key) if isinstance(container, dict) else container[key]
            if not isinstance(seq, list | tuple) or i >= len(seq):
                n = len(seq) if isinstance(seq, list | tuple) else 0
                raise SetupInvalid([FieldError(f"{where}[{i}]",
                                               f"no such entry (the base setup has {n})")])
            if isinstance(seq, tuple):
                seq = list(seq)
                container[key] = seq
            container, key = seq, i
            where = f"{where}[{i}]"
        if last:
            container[key] = value
            return
        node = container[key]


def _set_entry(node: dict, stem: str, entry: str, value, where: str):
    current = node[stem]
    if isinstance(current, int | float) and not isinstance(current, bool):
        matrix = [[float(current), 0.0], [0.0, float(current)]]
    elif (isinstance(current, list | tuple) and len(current) == 2
          and all(isinstance(r, list | tuple) and len(r) == 2 for r in current)):
        matrix = [list(r) for r in current]
    else:
        raise SetupInvalid([FieldError(where, f"a number or a 2 x 2 matrix in the base setup "
                                              f"has entries; got {current!r}")])
    i, j = ENTRY_INDEX[entry]
    matrix[i][j] = value
    matrix[j][i] = value  # the mirror: an off-diagonal entry keeps the matrix symmetric
    node[stem] = matrix


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


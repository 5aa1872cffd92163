"""A run's trace routes (docs/service.md "The routes"): its symbol table, the loop's triggers and
their captures, the trace in every export format (hil.experiment.export, the exporters of `hil
export`) and the run's figure (hil.experiment.figure, the drawing of `hil plot`).

Exports and figures are written to a temporary folder inside the run directory (its disk
budget counts them while they exist) and sent from the file in chunks, so a trace of any
length leaves the service's memory at about one chunk of records; the folder goes once the
response is sent. A run whose trace the disk budget pruned answers 410."""

import contextlib
import math
import shutil
import tempfile
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import FileResponse, Response
from pydantic import BaseModel, ConfigDict, Field
from starlette.background import BackgroundTask

from hil.errors import FieldError, IllegalStateMove, NotFound, SetupInvalid
from hil.experiment.export import FORMATS, ExportSource, export
from hil.experiment.figure import FIGURE_FORMATS, save_figure
from hil.experiment.rundir import RunDirectory
from hil.loop.trace_file import read_header
from hil.loop.trigger import KINDS, MODES, CaptureReader, TriggerConfig
from hil.service.runs_api import MAX_ID, RunId

router = APIRouter(prefix="/api", tags=["traces"])
MEDIA_TYPES = {
    "txt": "text/plain; charset=utf-8",
    "csv": "text/csv; charset=utf-8",
    "mat": "application/x-matlab-data",
    "h5": "application/x-hdf5",
    "mcap": "application/x-mcap",
    "mf4": "application/x-mdf",
    "png": "image/png",
    "svg": "image/svg+xml",
}
ExportFormat = Literal[tuple(FORMATS)]
FigureFormat = Literal[FIGURE_FORMATS]


class TriggerBody(BaseModel):
    """A trigger of the loop (hil.loop.trigger): N points every `decimation` ticks, `pre` of
    them before the trigger tick, when `symbol` meets `kind` at `level`."""

    model_config = ConfigDict(extra="forbid")
    symbol: str = Field(description="the symbol it watches")
    kind: Literal[KINDS] = Field("rising", description="rising, falling, above or below")
    level: float = Field(0.0, allow_inf_nan=False, description="the level (the symbol's unit)")
    mode: Literal[MODES] = Field("single", description="single: one capture; normal: re-arms "
                                                       "after each; auto: as normal, fires "
                                                       "by itself after auto_ticks")
    points: int = Field(1000, ge=1, le=MAX_ID, description="points per capture")
    pre: float = Field(0.25, ge=0, lt=1, description="the share of points before the trigger")
    decimation: int = Field(1, ge=1, le=MAX_ID, description="one point every this many ticks")
    channels: list[str] | None = Field(None, min_length=1, description="the symbols captured; "
                                                                       "default every one")
    auto_ticks: int | None = Field(None, ge=1, le=MAX_ID,
                                   description="auto mode: ticks without a trigger before it "
                                               "fires by itself")


def _service(request: Request):
    return request.app.state.hil


def _active(request: Request, run_id: int):
    """The active run's ActiveRun when it is run `run_id` and still holds its loop."""
    active = _service(request).runs.active
    if active is None or active.id != run_id or active.finishing or active.ended:
        return None
    return active


def _row(request: Request, run_id: int) -> dict:
    return _service(request).store.run(run_id, record=False)


def _trace_dir(request: Request, run_id: int) -> RunDirectory:
    """The run directory of a run with a trace file: 410 once the disk budget pruned it, 409
    while the run has not written one, or no record in it, yet."""
    row = _row(request, run_id)
    out = RunDirectory(row["run_dir"])
    if row["trace_pruned"]:
        raise HTTPException(410, f"run {run_id}'s trace was pruned by the disk budget (pin a "
                                 "run to keep its trace)")
    if not row["run_dir"] or not out.trace.is_file():
        raise IllegalStateMove(row["state"], "read the trace", ())
    with contextlib.suppress(OSError, ValueError):  # a header not yet whole: no records either
        _, first, size = read_header(str(out.trace))
        if size > first:
            return out
    raise IllegalStateMove(row["state"], "read the trace (no records yet)", ())


def _send_file(out: RunDirectory, write, name: str, fmt: str) -> FileResponse:
    """Write with `write(path)` into a temporary folder of the run directory, then send the
    file in chunks and remove the folder."""
    folder = Path(tempfile.mkdtemp(prefix=".download-", dir=out.path))
    try:
        path = write(folder / name)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return FileResponse(path, media_type=MEDIA_TYPES[fmt], filename=name,
                        background=BackgroundTask(shutil.rmtree, folder, ignore_errors=True))


@router.get("/runs/{run_id}/symbols", summary="the run's symbol table (live values while it "
                                              "goes)")
def run_symbols(request: Request, run_id: RunId) -> dict:
    active = _active(request, run_id)
    table = None if active is None or active.session.loop is None \
        else active.session.loop.symbols
    if table is not None:
        return table.to_dict()
    row = _row(request, run_id)
    trace = RunDirectory(row["run_dir"]).trace
    if not row["run_dir"] or not trace.is_file():
        if row["trace_pruned"]:
            raise HTTPException(410, f"run {run_id}'s trace, which held its symbol table, was "
                                     "pruned by the disk budget")
        raise IllegalStateMove(row["state"], "read the symbol table", ())
    return {"symbols": read_header(str(trace))[0].get("symbols", [])}


@router.post("/runs/{run_id}/captures", summary="arm the loop's trigger (the loop's reply)")
def arm_capture(request: Request, run_id: RunId, body: TriggerBody) -> dict:
    active = _active(request, run_id)
    if active is None:
        raise IllegalStateMove(_row(request, run_id)["state"], "captures", ("a running run",))
    config = TriggerConfig.from_dict(body.model_dump())
    try:
        reply = active.session.send("trigger_arm", config=config.to_dict())
    except IllegalStateMove as exc:
        raise IllegalStateMove(exc.current, "captures", ()) from None
    if not reply.get("ok"):
        reason = reply.get("reason") or "refused"
        raise SetupInvalid([FieldError(_field_of(reason), reason)])
    return {**reply, "config": config.to_dict()}


def _field_of(reason: str) -> str:
    """The body's field a refusal of the loop's trigger is about (what the body's model
    cannot know: the symbol table, the capture buffer's rows)."""
    if reason.startswith("trigger symbol"):
        return "symbol"
    if reason.startswith("channel"):
        return "channels"
    return "points" if reason.startswith("capture needs") else "trigger"


@router.get("/runs/{run_id}/captures/latest",
            summary="the newest completed capture: channels with units, ticks, samples")
def latest_capture(request: Request, run_id: RunId) -> dict:
    service = _service(request)
    active = _active(request, run_id)
    kept = service.captures.get(run_id)
    if active is not None:
        got = _read_capture(active)
        if got is not None:
            service.captures = {run_id: got}  # only the newest of the active run is kept
            return got
    if kept is not None:
        return kept
    _row(request, run_id)  # 404 for no such run
    raise NotFound(f"run {run_id} has no completed capture (POST /api/runs/{run_id}/captures "
                   "arms one; a capture is kept after the run only when it was read during it)")


def _read_capture(active) -> dict | None:
    loop = active.session.loop  # None until the session has started its loop
    table = None if loop is None else loop.symbols
    if table is None:
        return None
    with contextlib.suppress(FileNotFoundError, ValueError), \
            CaptureReader(loop.names["cap"]) as reader:
        capture, state = reader.latest(), reader.state
        if capture is None:
            return None
        period = float(active.session.setup.period_s)
        return {
            "run": active.id, "generation": capture.generation, "state": state,
            "trigger_tick": capture.trigger_tick, "trigger_index": capture.trigger_index,
            "decimation": capture.decimation, "forced": capture.forced, "period_s": period,
            "channels": [{"name": n, "unit": table.symbol(n).unit} for n in capture.names],
            "ticks": capture.ticks.tolist(),
            "samples": {n: _json_values(capture.data[:, i])
                        for i, n in enumerate(capture.names)},
        }
    return None


def _json_values(values: np.ndarray) -> list:
    """Floats for JSON: null where a value is not finite."""
    return [v if math.isfinite(v) else None for v in values.tolist()]


def _options(channels, from_s, to_s, max_points) -> dict:
    return {"channels": None if channels is None else [c for c in channels.split(",") if c],
            "from_s": from_s, "to_s": to_s, "max_points": max_points}


Channels = Annotated[str | None, Query(
    description="comma-separated names or globs (left.*); default every one")]
FromS = Annotated[float | None, Query(ge=0, allow_inf_nan=False,
                                      description="first nominal time (s)")]
ToS = Annotated[float | None, Query(ge=0, allow_inf_nan=False,
                                    description="last nominal time (s)")]
MaxPoints = Annotated[int | None, Query(ge=1, le=MAX_ID,
                                        description="at most this many ticks (every n-th)")]


# Before trace.{fmt}, which would take `json` as a format and refuse it.
@router.get("/runs/{run_id}/trace.json",
            summary="the metadata every export carries (the text and CSV sidecar)")
def trace_meta(request: Request, run_id: RunId, channels: Channels = None,
               from_s: FromS = None, to_s: ToS = None, max_points: MaxPoints = None) -> Response:
    out = _trace_dir(request, run_id)
    src = ExportSource(out.path, **_options(channels, from_s, to_s, max_points))
    return Response(src.meta_json(), media_type="application/json")


@router.get("/runs/{run_id}/trace.{fmt}", response_class=FileResponse,
            summary="the trace as txt, csv, mat, h5, mcap or mf4 (docs/export.md)")
def trace_export(request: Request, run_id: RunId, fmt: ExportFormat, channels: Channels = None,
                 from_s: FromS = None, to_s: ToS = None,
                 max_points: MaxPoints = None) -> FileResponse:
    out = _trace_dir(request, run_id)
    options = _options(channels, from_s, to_s, max_points)
    return _send_file(out, lambda path: export(out.path, fmt, path, **options),
                      f"run-{run_id}.{fmt}", fmt)


@router.get("/runs/{run_id}/figure.{fmt}", response_class=FileResponse,
            summary="the run's XY paths, drawn like the thesis's figures (hil plot)")
def figure(request: Request, run_id: RunId, fmt: FigureFormat) -> FileResponse:
    out = _trace_dir(request, run_id)  # a run that goes: drawn from what is recorded so far
    return _send_file(out, lambda path: save_figure(out.path, path, fmt), f"run-{run_id}.{fmt}",
                      fmt)

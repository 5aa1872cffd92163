"""The run routes: start (201 at once, 409 while the rig is claimed or a run goes), the run
history (paged newest first, filtered), a run (live, then its record), hold, resume, stop,
parameter groups, notes, pins, deletion."""

import math
from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import FileResponse
from pydantic import AllowInfNan, BaseModel, ConfigDict, Field, field_validator

from hil.errors import NotFound
from hil.experiment.rundir import RunDirectory
from hil.outcome import RunState
from hil.safety.profiles import PROFILE_NAMES
from hil.service.runs import MAX_DURATION_S, RunRequest

router = APIRouter(prefix="/api", tags=["runs"])
MAX_ID = 2**62  # ids, versions and ticks fit SQLite's and the loop's int64 with room
RunId = Annotated[int, Path(ge=1, le=MAX_ID, description="the run's id")]
STATES = tuple(s.label for s in RunState)


class StartBody(BaseModel):
    """A run of a stored setup."""

    model_config = ConfigDict(extra="forbid")
    setup: str = Field(description="the setup's name")
    version: int | None = Field(None, ge=1, le=MAX_ID,
                                description="its version; default the latest")
    duration_s: float | None = Field(None, gt=0, le=MAX_DURATION_S,
                                     description="run this many seconds instead of the "
                                                 "setup's duration (s)")
    paced: bool = Field(True, description="lockstep paced to real time (free runs always are)")
    profile: Literal[PROFILE_NAMES] | None = Field(None, description="the safety profile; "
                                                   "none looser than the rig's default unless "
                                                   "hil serve --profile allowed it")

    @field_validator("duration_s")
    @classmethod
    def _finite(cls, v):
        if v is not None and not math.isfinite(v):
            raise ValueError("must be a finite number of seconds")
        return v


class ParamsBody(BaseModel):
    """One parameter group: every value at one tick, or ramped over `ramp_ticks`."""

    model_config = ConfigDict(extra="forbid")
    values: dict[str, Annotated[float, AllowInfNan(False)]] = Field(
        min_length=1, description="symbol name: new value (SI)")
    at_tick: int | None = Field(None, ge=0, le=MAX_ID, description="the tick it applies at; "
                                                                   "default the next")
    ramp_ticks: int = Field(0, ge=0, le=MAX_ID, description="ticks to ramp over (0: a step)")


class NotesBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    notes: str = Field(max_length=65536, description="free text about the run")


def _manager(request: Request):
    return request.app.state.hil.runs


def _who(request: Request) -> dict:
    return request.scope.get("hil.who", {})


@router.post("/runs", status_code=201, summary="start a run of a stored setup")
def start_run(request: Request, body: StartBody) -> dict:
    return _manager(request).start(RunRequest(**body.model_dump()), _who(request))


@router.get("/runs", summary="the run history, newest first")
def list_runs(request: Request,
              limit: Annotated[int, Query(ge=1, le=500)] = 50,
              cursor: Annotated[int | None, Query(
                  ge=1, le=MAX_ID, description="the `next` of the page before")] = None,
              setup: str | None = None,
              state: Literal[STATES] | None = None,
              since: Annotated[str | None, Query(description="UTC ISO time: created at or "
                                                             "after")] = None,
              until: Annotated[str | None, Query(description="UTC ISO time: created "
                                                             "before")] = None) -> dict:
    rows = _manager(request).store.runs(limit, cursor, setup, state, since, until)
    return {"runs": rows, "next": rows[-1]["id"] if len(rows) == limit else None}


@router.get("/runs/{run_id}", summary="a run: live state while it goes, its record after")
def get_run(request: Request, run_id: RunId) -> dict:
    return _manager(request).get(run_id)


@router.post("/runs/{run_id}/hold", summary="hold the pose (the pose holder)")
def hold(request: Request, run_id: RunId) -> dict:
    return _manager(request).move(run_id, "hold", _who(request))


@router.post("/runs/{run_id}/resume", summary="go on after a hold")
def resume(request: Request, run_id: RunId) -> dict:
    return _manager(request).move(run_id, "resume", _who(request))


@router.post("/runs/{run_id}/stop", summary="stop the run (stopped_by: the token's name)")
def stop(request: Request, run_id: RunId) -> dict:
    return _manager(request).move(run_id, "stop", _who(request))


@router.post("/runs/{run_id}/params", summary="a parameter group: the loop's reply")
def params(request: Request, run_id: RunId, body: ParamsBody) -> dict:
    return _manager(request).params(run_id, body.values, body.at_tick, body.ramp_ticks,
                                    _who(request))


@router.put("/runs/{run_id}/notes", summary="the run's notes")
def notes(request: Request, run_id: RunId, body: NotesBody) -> dict:
    return _manager(request).notes(run_id, body.notes, _who(request))


@router.post("/runs/{run_id}/pin", summary="pin: the disk budget never prunes its trace")
def pin(request: Request, run_id: RunId) -> dict:
    return _manager(request).pin(run_id, True, _who(request))


@router.delete("/runs/{run_id}/pin", summary="unpin")
def unpin(request: Request, run_id: RunId) -> dict:
    return _manager(request).pin(run_id, False, _who(request))


@router.get("/runs/{run_id}/files/{name}", response_class=FileResponse,
            summary="one of the run directory's own files (trace.htr, summary.json, ...)")
def run_file(request: Request, run_id: RunId, name: str) -> FileResponse:
    row = _manager(request).store.run(run_id, record=False)
    own = {p.name: p for p in RunDirectory(row["run_dir"]).own_files()}
    path = own.get(name)
    if path is None or not path.is_file():
        pruned = " (pruned by the disk budget)" if row["trace_pruned"] else ""
        raise NotFound(f"run {run_id} has no file {name!r}{pruned}; its files: "
                       f"{', '.join(n for n, p in own.items() if p.is_file())}")
    return FileResponse(path, filename=name)


@router.post("/runs/{run_id}/stream-ticket",
             summary="a ticket for one WebSocket stream of the run (docs/stream.md)")
def stream_ticket(request: Request, run_id: RunId) -> dict:
    _manager(request).store.run(run_id, record=False)  # NotFound for no such run
    tickets = request.app.state.hil.tickets
    return {"ticket": tickets.issue(str(run_id), _who(request).get("name") or ""),
            "valid_s": tickets.ttl_s}


@router.delete("/runs/{run_id}", status_code=204, summary="remove an ended run and its files")
def delete_run(request: Request, run_id: RunId):
    _manager(request).delete(run_id)

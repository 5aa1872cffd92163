"""A small FastAPI app around the stream router, for the stream's tests and benchmark: real
run sessions (paced lockstep of an example setup), served by a real uvicorn process.

    STREAM_APP_DIR=/tmp/x python3 -m uvicorn --factory tests.stream_app:make_app --port N

Routes: `POST /runs` {"setup": path, "duration_s": s} starts a run in a thread (session start,
then finish) and returns its id; `GET /runs/{id}` its state, tick, ring and files; `POST
/runs/{id}/stop`; `POST /runs/{id}/stream-ticket?ttl_s=` a ticket; the stream router at
`/api`. Tickets are required, as on a service bound beyond loopback.
"""

import itertools
import os
import threading
from pathlib import Path

from fastapi import FastAPI, HTTPException

from hil.errors import NotFound
from hil.experiment.rundir import RunDirectory
from hil.experiment.session import RunSession
from hil.experiment.setup import load_setup
from hil.service.frames import TicketStore
from hil.service.stream import StreamSource, stream_router

ALLOWED_HOSTS = ("localhost", "127.0.0.1", "[::1]")


def make_app() -> FastAPI:
    root = Path(os.environ["STREAM_APP_DIR"])
    tickets = TicketStore()
    sessions: dict[str, RunSession] = {}
    records: dict[str, dict] = {}
    ids = itertools.count(1)
    app = FastAPI()

    def resolve(run_id: str) -> StreamSource:
        if run_id not in sessions:
            raise NotFound(f"no run {run_id!r}")
        return StreamSource.of_session(sessions[run_id])

    app.include_router(stream_router(resolve, allowed_hosts=ALLOWED_HOSTS, tickets=tickets,
                                     ticket_required=lambda: True))

    def run(run_id: str, session: RunSession):
        with session:
            session.start()
            records[run_id] = session.finish()

    @app.post("/runs")
    def start(body: dict):
        run_id = str(next(ids))
        session = RunSession(load_setup(body["setup"]), RunDirectory(root / run_id),
                             duration_s=body.get("duration_s"), paced=True)
        sessions[run_id] = session
        threading.Thread(target=run, args=(run_id, session), daemon=True).start()
        return {"id": run_id}

    @app.get("/runs/{run_id}")
    def show(run_id: str):
        session = sessions.get(run_id)
        if session is None:
            raise HTTPException(404, f"no run {run_id!r}")
        return {"state": session.state.label, "tick": session.tick, "ring": session.ring_name,
                "trace": str(session.out.trace), "record": records.get(run_id)}

    @app.post("/runs/{run_id}/stop")
    def stop(run_id: str):
        if run_id not in sessions:
            raise HTTPException(404, f"no run {run_id!r}")
        return {"reply": sessions[run_id].stop(by="user")}

    @app.post("/runs/{run_id}/stream-ticket")
    def ticket(run_id: str, ttl_s: float | None = None):
        if run_id not in sessions:
            raise HTTPException(404, f"no run {run_id!r}")
        return {"ticket": tickets.issue(run_id, "test", ttl_s)}

    return app

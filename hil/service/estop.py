"""The service's e-stop: `POST /api/estop` (no token, always accepted) and its authenticated
reset (docs/service.md "E-stop").

The e-stop reaches the loop through the loop's own e-stop flag in shared memory
(hil.loop.estop, read every tick; RunSession.estop), never through the command queue, so it
does not wait behind commands and wins over any motion: the run faults `estop_request` from
the loop's next tick, zero torque, drives disabled, also while it configures or arms (its move
to the setup's start). It latches: the latch is a file in the data directory, so a restart of
the service keeps it, and no run starts until `POST /api/estop/reset`. The rig's hardware
enable chain is the real e-stop; this one is a convenience for the people at the screens.
"""

import json
import os
import threading
import time
from pathlib import Path

from fastapi import APIRouter, Request

from hil.experiment.session import RunSession
from hil.service.store import utc_now

LATCH_NAME = "estop.json"
# How often the e-stop tries again to reach a loop whose flag does not exist yet (s): a run
# whose loop process is still starting gets it as soon as the flag is there.
RETRY_S = 0.002

router = APIRouter(prefix="/api", tags=["e-stop"])


class EStopLatch:
    """The latch: who raised the e-stop and when, kept in DATA_DIR/estop.json until reset."""

    def __init__(self, data_dir):
        self.path = Path(data_dir) / LATCH_NAME
        self._lock = threading.Lock()

    @property
    def latched(self) -> dict | None:
        """{"since_utc", "by", "client"} while latched, else None."""
        try:
            return json.loads(self.path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return None if not self.path.exists() else {"since_utc": None, "by": None,
                                                         "client": None}

    def latch(self, who: dict) -> dict:
        with self._lock:
            current = self.latched
            if current is not None:
                return current
            state = {"since_utc": utc_now(), "by": who.get("name"), "client": who.get("client")}
            tmp = self.path.with_suffix(".tmp")
            tmp.write_text(json.dumps(state))
            os.replace(tmp, self.path)  # one file, whole or absent
            return state

    def reset(self) -> dict | None:
        """Clear the latch; what it was (None when it was not latched)."""
        with self._lock:
            was = self.latched
            self.path.unlink(missing_ok=True)
            return was


def stop_session(session: RunSession, until) -> bool:
    """Raise the e-stop flag of `session`'s loop; when the loop has no flag yet (its process
    is starting), keep trying from a thread until it has one or `until()` is true (the run
    has ended). True when the flag was raised at once."""
    if session.estop():
        return True

    def retry():
        while not until():
            if session.estop():
                return
            time.sleep(RETRY_S)

    threading.Thread(target=retry, name="hil-estop", daemon=True).start()
    return False


@router.post("/estop", summary="e-stop: zero torque from the next tick, latched (no token)")
def estop(request: Request) -> dict:
    who = request.scope.get("hil.who", {}) or {"client": _client(request)}
    return request.app.state.hil.runs.estop(who)


@router.post("/estop/reset", summary="reset the e-stop latch (a token); runs may start again")
def estop_reset(request: Request) -> dict:
    return request.app.state.hil.runs.estop_reset(request.scope.get("hil.who", {}))


@router.get("/estop", summary="the e-stop latch: who raised it and when, or not latched")
def estop_state(request: Request) -> dict:
    latched = request.app.state.hil.runs.estop_latch.latched
    return {"latched": latched is not None, "latch": latched}


def _client(request: Request) -> str | None:
    return None if request.client is None else f"{request.client.host}:{request.client.port}"

"""A run directory: the one place that names every file of a run, and the marker that says a
folder is one (so that a later overwrite may remove a run's own files, and nothing else:
`remove_own_files`).

    .hil-run            the marker: {"format": "hil-run", "version": 1}
    setup.json          the setup as run (plain data)
    loop.json           the loop's result (hil.loop.core.LoopResult)
    summary.json        the run record (the JSON line `hil run --json` prints), indented
    trace.htr           the trace (hil.loop.recorder), every tick
    trace.htr.end.json  the recorder's end record
    trace.flight.htr    the flight record, after a fault (hil.loop.flight_record)
    sim-rig.json        the rig description a `hil sim` started for the run powers up with
    connection.json     the links of a free run (the JSON line `hil sim` prints, or a rig's)
    sim-events.jsonl    the events of a `hil sim` started for the run (its watchdog's trips, its
                        tick 0 and each injected fault's beginning; firmware_sim.server)
"""

import json
import re
import time
from pathlib import Path

from hil.errors import SetupInvalid
from hil.loop.flight_record import flight_path

MARKER = ".hil-run"
FORMAT = "hil-run"
VERSION = 1


class RunDirectory:
    """The files of one run in the folder `path` (nothing is created until `create()`)."""

    def __init__(self, path):
        self.path = Path(path)

    def __repr__(self) -> str:
        return f"RunDirectory({str(self.path)!r})"

    def __fspath__(self) -> str:
        return str(self.path)

    @property
    def marker(self) -> Path:
        return self.path / MARKER

    @property
    def setup(self) -> Path:
        return self.path / "setup.json"

    @property
    def loop_result(self) -> Path:
        return self.path / "loop.json"

    @property
    def summary(self) -> Path:
        return self.path / "summary.json"

    @property
    def trace(self) -> Path:
        return self.path / "trace.htr"

    @property
    def end_record(self) -> Path:
        """The recorder writes it beside the trace (hil.loop.recorder.record)."""
        return Path(str(self.trace) + ".end.json")

    @property
    def flight_record(self) -> Path:
        return Path(flight_path(str(self.trace)))

    @property
    def sim_rig(self) -> Path:
        return self.path / "sim-rig.json"

    @property
    def connection(self) -> Path:
        return self.path / "connection.json"

    @property
    def sim_events(self) -> Path:
        return self.path / "sim-events.jsonl"

    def own_files(self) -> list[Path]:
        """Every file a run writes here, the marker last: what an overwrite of this run may
        remove (whether or not each exists now)."""
        return [self.setup, self.loop_result, self.summary, self.trace, self.end_record,
                self.flight_record, self.sim_rig, self.connection, self.sim_events,
                self.marker]

    def remove_own_files(self) -> list[Path]:
        """Before a rerun into this folder (`hil run --overwrite`): remove the files an earlier
        run wrote here (`own_files`, the flight record among them, the marker last) and
        nothing else; the paths removed. SetupInvalid (field `out`) for a folder that is not
        marked as one: nothing in it is known to be a run's."""
        if not is_run_directory(self.path):
            raise SetupInvalid([("out", f"{self.path} is not a run directory (no {MARKER} "
                                        "marker): nothing in it is a run's to remove")])
        removed = []
        for path in self.own_files():
            if path.is_file() or path.is_symlink():
                path.unlink()
                removed.append(path)
        return removed

    def create(self) -> "RunDirectory":
        """Make the folder (and its parents) and mark it as a run directory."""
        self.path.mkdir(parents=True, exist_ok=True)
        self.marker.write_text(json.dumps({"format": FORMAT, "version": VERSION}) + "\n")
        return self

    @classmethod
    def fresh(cls, root, name: str) -> "RunDirectory":
        """`root/<name-slug>-<YYYYmmdd-HHMMSS>` (a suffix when that exists already); not
        created yet."""
        slug = re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-") or "setup"
        base = Path(root) / f"{slug}-{time.strftime('%Y%m%d-%H%M%S')}"
        path, k = base, 1
        while path.exists():
            k += 1
            path = base.with_name(f"{base.name}-{k}")
        return cls(path)


def is_run_directory(path) -> bool:
    """True when `path` is a folder marked as a run directory of a format version this code
    reads."""
    try:
        mark = json.loads((Path(path) / MARKER).read_text())
    except (OSError, ValueError):
        return False
    return (isinstance(mark, dict) and mark.get("format") == FORMAT
            and isinstance(mark.get("version"), int) and 1 <= mark["version"] <= VERSION)

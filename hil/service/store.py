"""The service's store: one SQLite file in the data directory (`hil.db`, WAL, no server) with
the setups and every version of each, the runs and the named tokens; the run directories sit
beside it in `runs/`. docs/service.md "The store".

The schema has a version (`schema_version`); `MIGRATIONS` lists the steps from one version to
the next, applied in order when the file is opened, each in one transaction. A run's row keeps
its state, UTC times, the setup's name and version, the software version (package version,
git commit, dirty flag), seed, rig, profile, the metrics and the whole run record (`hil run
--json`), the fault code and detail, notes, pinned, whether its trace was pruned, and who
started and last changed it (token name, client address).
"""

import datetime
import json
import sqlite3
import threading
from pathlib import Path

from hil.errors import NotFound
from hil.outcome import LIVE_STATES, FaultCode, RunState

DB_NAME = "hil.db"

MIGRATIONS = (
    # 1: setups with their versions, runs, tokens
    """
    CREATE TABLE setups (
        name TEXT PRIMARY KEY,
        latest INTEGER NOT NULL,
        deleted INTEGER NOT NULL DEFAULT 0,
        created_utc TEXT NOT NULL,
        updated_utc TEXT NOT NULL
    );
    CREATE TABLE setup_versions (
        name TEXT NOT NULL REFERENCES setups(name),
        version INTEGER NOT NULL,
        created_utc TEXT NOT NULL,
        created_by TEXT,
        body TEXT NOT NULL,
        source TEXT,
        PRIMARY KEY (name, version)
    );
    CREATE TABLE runs (
        id INTEGER PRIMARY KEY AUTOINCREMENT,
        state TEXT NOT NULL,
        created_utc TEXT NOT NULL,
        started_utc TEXT,
        ended_utc TEXT,
        setup_name TEXT NOT NULL,
        setup_version INTEGER NOT NULL,
        duration_s REAL,
        paced INTEGER NOT NULL,
        mode TEXT NOT NULL,
        rig TEXT NOT NULL,
        profile TEXT NOT NULL,
        seed INTEGER NOT NULL,
        package_version TEXT,
        git_commit TEXT,
        git_dirty INTEGER,
        run_dir TEXT NOT NULL,
        metrics TEXT,
        record TEXT,
        fault TEXT,
        fault_detail TEXT,
        notes TEXT NOT NULL DEFAULT '',
        pinned INTEGER NOT NULL DEFAULT 0,
        trace_pruned INTEGER NOT NULL DEFAULT 0,
        started_by TEXT,
        client TEXT,
        changed_by TEXT,
        changed_client TEXT
    );
    CREATE INDEX runs_setup ON runs(setup_name);
    CREATE INDEX runs_state ON runs(state);
    CREATE TABLE tokens (
        name TEXT PRIMARY KEY,
        digest TEXT NOT NULL UNIQUE,
        role TEXT NOT NULL,
        created_utc TEXT NOT NULL
    );
    """,
)

# What the run list and a run's JSON carry of the row (record and metrics are parsed JSON).
RUN_FIELDS = ("id", "state", "created_utc", "started_utc", "ended_utc", "setup_name",
              "setup_version", "duration_s", "paced", "mode", "rig", "profile", "seed",
              "package_version", "git_commit", "git_dirty", "run_dir", "metrics", "fault",
              "fault_detail", "notes", "pinned", "trace_pruned", "started_by", "client",
              "changed_by", "changed_client")
BOOLS = ("paced", "git_dirty", "pinned", "trace_pruned")
# The metrics kept per run, from the run record: what a run list compares at a glance.
METRIC_KEYS = ("passed", "ticks", "experiment_ticks", "late_ticks", "overruns",
               "skipped_deadlines", "compute_us", "lateness_us", "saturated_ticks", "arms",
               "expect", "ee_distance_m", "sag_m", "min_obstacle_clearance_m",
               "min_ee_obstacle_clearance_m", "wall_s", "realtime_factor")
LIVE_LABELS = tuple(s.label for s in LIVE_STATES)


def utc_now() -> str:
    """The time now, UTC, ISO 8601 with microseconds and `Z`."""
    return datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


class Store:
    """The SQLite file `data_dir/hil.db`, opened (and migrated) once per service; every call
    takes the store's lock, so the HTTP threads and the run threads share one connection."""

    def __init__(self, data_dir):
        self.data_dir = Path(data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.data_dir / DB_NAME
        self._lock = threading.RLock()
        # `with self._db:` is one transaction (a setup's head and its version together)
        self._db = sqlite3.connect(self.path, check_same_thread=False)
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._migrate()

    def close(self):
        with self._lock:
            self._db.close()

    # -- schema -----------------------------------------------------------------------------
    @property
    def schema_version(self) -> int:
        with self._lock:
            row = self._db.execute("SELECT version FROM schema_version").fetchone()
        return 0 if row is None else int(row[0])

    def _migrate(self):
        with self._lock:
            self._db.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER)")
            if self._db.execute("SELECT version FROM schema_version").fetchone() is None:
                self._db.execute("INSERT INTO schema_version VALUES (0)")
            have = self.schema_version
            if have > len(MIGRATIONS):
                raise RuntimeError(f"{self.path} has schema version {have}, newer than this "
                                   f"service's {len(MIGRATIONS)}")
            for version, script in enumerate(MIGRATIONS[have:], start=have + 1):
                # executescript commits first; the migration and its version are one
                # transaction of their own
                self._db.executescript(f"BEGIN; {script}; UPDATE schema_version SET version = "
                                       f"{version}; COMMIT;")

    # -- setups -----------------------------------------------------------------------------
    def put_setup(self, name: str, body: dict, source: str | None, by: str | None) -> int:
        """Store a new version of setup `name` (created if new, revived if deleted): its
        number."""
        now = utc_now()
        with self._lock, self._db:
            row = self._db.execute("SELECT latest FROM setups WHERE name = ?",
                                   (name,)).fetchone()
            version = 1 if row is None else row[0] + 1
            if row is None:
                self._db.execute("INSERT INTO setups VALUES (?, ?, 0, ?, ?)",
                                 (name, version, now, now))
            else:
                self._db.execute("UPDATE setups SET latest = ?, deleted = 0, updated_utc = ? "
                                 "WHERE name = ?", (version, now, name))
            self._db.execute("INSERT INTO setup_versions VALUES (?, ?, ?, ?, ?, ?)",
                             (name, version, now, by, json.dumps(body), source))
        return version

    def setups(self) -> list[dict]:
        with self._lock:
            rows = self._db.execute(
                "SELECT s.name, s.latest, s.created_utc, s.updated_utc, v.body FROM setups s "
                "JOIN setup_versions v ON v.name = s.name AND v.version = s.latest "
                "WHERE s.deleted = 0 ORDER BY s.name").fetchall()
        return [{"name": r["name"], "version": r["latest"], "created_utc": r["created_utc"],
                 "updated_utc": r["updated_utc"],
                 "setup_name": json.loads(r["body"]).get("name")} for r in rows]

    def setup(self, name: str, version: int | None = None) -> dict:
        """Version `version` (default the latest) of setup `name`; NotFound when the setup
        is unknown or deleted (a deleted setup's versions stay readable by number: the runs
        that used them keep them)."""
        with self._lock:
            head = self._db.execute("SELECT latest, deleted FROM setups WHERE name = ?",
                                    (name,)).fetchone()
            if head is None or (version is None and head["deleted"]):
                raise NotFound(f"no setup named {name!r}")
            v = head["latest"] if version is None else version
            row = self._db.execute("SELECT * FROM setup_versions WHERE name = ? AND "
                                   "version = ?", (name, v)).fetchone()
        if row is None:
            raise NotFound(f"setup {name!r} has no version {version} (versions 1.."
                           f"{head['latest']})")
        return {"name": name, "version": row["version"], "latest": head["latest"],
                "created_utc": row["created_utc"], "created_by": row["created_by"],
                "setup": json.loads(row["body"]), "source": row["source"]}

    def delete_setup(self, name: str):
        with self._lock, self._db:
            cur = self._db.execute("UPDATE setups SET deleted = 1, updated_utc = ? WHERE "
                                   "name = ? AND deleted = 0", (utc_now(), name))
        if cur.rowcount == 0:
            raise NotFound(f"no setup named {name!r}")

    # -- runs -------------------------------------------------------------------------------
    def add_run(self, **fields) -> int:
        """A new run row (state, times, setup, software version, ...): its id."""
        fields.setdefault("created_utc", utc_now())
        keys = ", ".join(fields)
        marks = ", ".join("?" for _ in fields)
        with self._lock, self._db:
            cur = self._db.execute(f"INSERT INTO runs ({keys}) VALUES ({marks})",
                                   tuple(fields.values()))
        return int(cur.lastrowid)

    def update_run(self, run_id: int, **fields):
        if "metrics" in fields and not isinstance(fields["metrics"], str | None):
            fields["metrics"] = json.dumps(fields["metrics"])
        if "record" in fields and not isinstance(fields["record"], str | None):
            fields["record"] = json.dumps(fields["record"])
        sets = ", ".join(f"{k} = ?" for k in fields)
        with self._lock, self._db:
            cur = self._db.execute(f"UPDATE runs SET {sets} WHERE id = ?",
                                   (*fields.values(), run_id))
        if cur.rowcount == 0:
            raise NotFound(f"no run {run_id}")

    def run(self, run_id: int, record: bool = True) -> dict:
        """The run's row as plain data (`record`: with the whole run record, once ended)."""
        with self._lock:
            row = self._db.execute("SELECT * FROM runs WHERE id = ?", (run_id,)).fetchone()
        if row is None:
            raise NotFound(f"no run {run_id}")
        return _run_dict(row, record)

    def runs(self, limit: int = 50, cursor: int | None = None, setup: str | None = None,
             state: str | None = None, since: str | None = None,
             until: str | None = None) -> list[dict]:
        """Newest first: at most `limit` runs with ids below `cursor`, of setup `setup`, in
        state `state`, created at or after `since` and before `until` (UTC ISO texts)."""
        where, args = [], []
        for clause, value in (("id < ?", cursor), ("setup_name = ?", setup),
                              ("state = ?", state), ("created_utc >= ?", since),
                              ("created_utc < ?", until)):
            if value is not None:
                where.append(clause)
                args.append(value)
        sql = "SELECT * FROM runs" + (" WHERE " + " AND ".join(where) if where else "")
        with self._lock:
            rows = self._db.execute(sql + " ORDER BY id DESC LIMIT ?",
                                    (*args, limit)).fetchall()
        return [_run_dict(r, False) for r in rows]

    def delete_run(self, run_id: int):
        with self._lock, self._db:
            cur = self._db.execute("DELETE FROM runs WHERE id = ?", (run_id,))
        if cur.rowcount == 0:
            raise NotFound(f"no run {run_id}")

    def mark_interrupted(self) -> list[int]:
        """Runs left live by a service that died: `interrupted` with fault parent_lost (their
        loops safe-stop on their own when the service is gone); their ids."""
        marks = ", ".join("?" for _ in LIVE_LABELS)
        with self._lock, self._db:
            ids = [r[0] for r in self._db.execute(
                f"SELECT id FROM runs WHERE state IN ({marks})", LIVE_LABELS)]
            self._db.execute(
                f"UPDATE runs SET state = ?, fault = ?, fault_detail = ?, ended_utc = ? "
                f"WHERE state IN ({marks})",
                (RunState.INTERRUPTED.label, FaultCode.PARENT_LOST.value,
                 "the service ended while the run went; the loop safe-stops on its own "
                 "(parent_lost) and the trace written so far is kept", utc_now(),
                 *LIVE_LABELS))
        return ids

    def prunable_runs(self, active: int | None) -> list[dict]:
        """Ended, unpinned runs that still have their trace, oldest first, not `active`."""
        marks = ", ".join("?" for _ in LIVE_LABELS)
        with self._lock:
            rows = self._db.execute(
                f"SELECT * FROM runs WHERE pinned = 0 AND trace_pruned = 0 AND state NOT IN "
                f"({marks}) AND id != ? ORDER BY id", (*LIVE_LABELS, -1 if active is None
                                                       else active)).fetchall()
        return [_run_dict(r, False) for r in rows]

    def run_dirs(self) -> list[str]:
        with self._lock:
            return [r[0] for r in self._db.execute("SELECT run_dir FROM runs")]

    # -- tokens -----------------------------------------------------------------------------
    def add_token(self, name: str, digest: str, role: str):
        """A named token (its digest only; the token itself is shown once, never stored);
        replaces the token of that name."""
        with self._lock, self._db:
            self._db.execute("INSERT OR REPLACE INTO tokens VALUES (?, ?, ?, ?)",
                             (name, digest, role, utc_now()))

    def token(self, digest: str) -> dict | None:
        """{name, role} of the named token with this digest, or None."""
        with self._lock:
            row = self._db.execute("SELECT name, role FROM tokens WHERE digest = ?",
                                   (digest,)).fetchone()
        return None if row is None else {"name": row["name"], "role": row["role"]}


def _run_dict(row: sqlite3.Row, record: bool) -> dict:
    out = {k: row[k] for k in RUN_FIELDS}
    for k in BOOLS:
        out[k] = None if out[k] is None else bool(out[k])
    out["metrics"] = None if out["metrics"] is None else json.loads(out["metrics"])
    if record:
        out["record"] = None if row["record"] is None else json.loads(row["record"])
    return out

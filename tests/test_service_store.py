"""The service's store on a real SQLite file: the schema version and its migrations, WAL,
setup versions, runs a dead service left live marked interrupted, and the disk budget
pruning the oldest unpinned ended runs' traces first (never a pinned or the active one)."""

import sqlite3

import pytest

from hil.errors import NotFound
from hil.service.runs import prune
from hil.service.store import DB_NAME, MIGRATIONS, Store


def _run(store, tmp_path, state, trace_bytes, pinned=False):
    rid = store.add_run(state=state, setup_name="s", setup_version=1, paced=1,
                        mode="lockstep", rig="lockstep", profile="lockstep", seed=0, run_dir="",
                        pinned=int(pinned))
    folder = tmp_path / "runs" / f"{rid:06d}"
    folder.mkdir(parents=True)
    (folder / "trace.htr").write_bytes(b"\0" * trace_bytes)
    (folder / "summary.json").write_text("{}")
    store.update_run(rid, run_dir=str(folder))
    return rid, folder


def test_a_new_file_gets_every_migration_and_keeps_its_data(tmp_path):
    store = Store(tmp_path)
    assert store.schema_version == len(MIGRATIONS)
    version = store.put_setup("a", {"name": "A"}, None, "me")
    store.close()
    with sqlite3.connect(tmp_path / DB_NAME) as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    again = Store(tmp_path)
    assert again.schema_version == len(MIGRATIONS)
    assert again.setup("a")["version"] == version == 1
    again.close()


def test_a_file_from_a_newer_service_is_refused(tmp_path):
    Store(tmp_path).close()
    with sqlite3.connect(tmp_path / DB_NAME) as db:
        db.execute("UPDATE schema_version SET version = 99")
    with pytest.raises(RuntimeError, match="schema version 99"):
        Store(tmp_path)


def test_setup_versions_stay_readable_after_a_delete(tmp_path):
    store = Store(tmp_path)
    store.put_setup("a", {"seed": 1}, None, None)
    store.put_setup("a", {"seed": 2}, "seed = 2", None)
    store.delete_setup("a")
    with pytest.raises(NotFound):
        store.setup("a")
    assert store.setup("a", 1)["setup"] == {"seed": 1}
    assert store.setups() == []
    assert store.put_setup("a", {"seed": 3}, None, None) == 3  # the numbers go on
    with pytest.raises(NotFound):
        store.setup("a", 4)


def test_runs_left_live_are_interrupted_at_the_next_open(tmp_path):
    store = Store(tmp_path)
    live = [_run(store, tmp_path, s, 10)[0] for s in ("running", "configuring", "held")]
    done, _ = _run(store, tmp_path, "done", 10)
    store.close()
    again = Store(tmp_path)
    assert sorted(again.mark_interrupted()) == live
    for rid in live:
        run = again.run(rid)
        assert run["state"] == "interrupted" and run["fault"] == "parent_lost"
        assert run["ended_utc"] is not None
    assert again.run(done)["state"] == "done"


def test_the_budget_prunes_the_oldest_unpinned_ended_traces_first(tmp_path):
    store = Store(tmp_path)
    old_pinned, f1 = _run(store, tmp_path, "done", 4000, pinned=True)
    oldest, f2 = _run(store, tmp_path, "stopped", 3000)
    middle, f3 = _run(store, tmp_path, "faulted", 3000)
    newest, f4 = _run(store, tmp_path, "done", 3000)
    active, f5 = _run(store, tmp_path, "running", 5000)
    # 18 kB of traces + 5 x 2 B of summaries: within 12 010 B only once two 3 kB traces went
    assert prune(store, 12_010, active) == [oldest, middle]
    assert not (f2 / "trace.htr").exists() and not (f3 / "trace.htr").exists()
    assert (f2 / "summary.json").exists()  # the run stays, its record too
    assert all((f / "trace.htr").exists() for f in (f1, f4, f5))
    assert [store.run(r)["trace_pruned"] for r in (old_pinned, oldest, middle, newest)] == [
        False, True, True, False]
    # nothing prunable is left but the newest: the pinned and the active one stay, whatever
    # the budget
    assert prune(store, 0, active) == [newest]
    assert (f1 / "trace.htr").exists() and (f5 / "trace.htr").exists()

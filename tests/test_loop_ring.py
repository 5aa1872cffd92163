"""The trace ring: sequence counter, lost-sample detection, reading from another process."""

import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from hil.loop import shm
from hil.loop.ring import FIXED_COLUMNS, RingReader, TraceRing
from hil.loop.symbols import SymbolTable


def make_table(n=3):
    t = SymbolTable()
    for i in range(n):
        t.add(f"sig.s{i}", unit="rad")
    return t.create()


def publish(ring, table, tick):
    table.values[:] = tick + np.arange(len(table)) * 0.5
    ring.publish(tick, tick * 1e-3, 10.0 + tick, 0.5, tick % 2, table.values)


def test_records_columns_and_sequence(prefix):
    table = make_table()
    ring = TraceRing.create(f"{prefix}_ring", table, 16, 1e-3, meta={"run": "x"})
    reader = RingReader(f"{prefix}_ring")
    assert reader.columns == list(FIXED_COLUMNS) + table.names
    assert reader.meta == {"run": "x"} and reader.period_s == pytest.approx(1e-3)
    assert [s["name"] for s in reader.symbols] == table.names
    assert reader.read().records.shape == (0, len(reader.columns))
    assert reader.latest() is None
    for k in range(5):
        publish(ring, table, k)
    got = reader.read()
    assert (got.first_seq, got.lost, reader.head) == (0, 0, 5)
    np.testing.assert_array_equal(got.records[:, 0], np.arange(5))
    np.testing.assert_allclose(got.records[3], [3, 3e-3, 13.0, 0.5, 1, 3.0, 3.5, 4.0])
    np.testing.assert_allclose(reader.latest()[:2], [4, 4e-3])
    for k in range(5, 8):
        publish(ring, table, k)
    got = reader.read(max_records=2)
    np.testing.assert_array_equal(got.records[:, 0], [5, 6])
    np.testing.assert_array_equal(reader.read().records[:, 0], [7])
    assert not reader.closed
    ring.close_writer()
    assert reader.closed
    reader.close()
    ring.close()
    ring.unlink()


def test_a_reader_that_fell_behind_knows_how_many_samples_it_lost(prefix):
    table = make_table()
    cap = 16
    ring = TraceRing.create(f"{prefix}_ring", table, cap, 1e-3)
    reader = RingReader(f"{prefix}_ring")
    for k in range(50):
        publish(ring, table, k)
    got = reader.read()
    # Usable depth is capacity - 1: the slot being written next is never handed out.
    assert got.lost == 50 - (cap - 1)
    assert got.first_seq == 50 - (cap - 1)
    np.testing.assert_array_equal(got.records[:, 0], np.arange(35, 50))
    np.testing.assert_allclose(got.records[:, 5], np.arange(35, 50))  # values intact
    assert reader.lost == 35
    for k in range(50, 53):
        publish(ring, table, k)
    got = reader.read()
    assert got.lost == 0 and got.records[:, 0].tolist() == [50, 51, 52]
    late = RingReader(f"{prefix}_ring", start="newest")
    assert late.read().records.shape[0] == 0
    publish(ring, table, 53)
    assert late.read().records[:, 0].tolist() == [53]
    late.close()
    reader.close()
    ring.close()
    ring.unlink()


WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    from hil.loop.ring import TraceRing
    from hil.loop.symbols import SymbolTable
    prefix, n, cap = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    t = SymbolTable()
    for i in range(40):
        t.add(f"sig.s{i}")
    t.create()
    ring = TraceRing.create(prefix + "_ring", t, cap, 1e-3)
    print("ready", flush=True)
    sys.stdin.readline()
    for k in range(n):
        t.values[:] = k  # every column of record k holds k: a torn read would show
        ring.publish(k, k * 1e-3, 0.0, 0.0, 0, t.values)
    ring.close_writer()
    ring.close()
""")


def test_reading_from_another_process_never_hands_out_a_torn_record(prefix):
    n, cap = 100_000, 256
    proc = subprocess.Popen([sys.executable, "-c", WRITER, prefix, str(n), str(cap)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        reader = RingReader(f"{prefix}_ring")
        proc.stdin.write("go\n")
        proc.stdin.flush()
        seqs, lost = [], 0
        end = time.monotonic() + 60
        while time.monotonic() < end:
            closed = reader.closed
            got = reader.read()
            lost += got.lost
            if len(got.records):
                vals = got.records[:, len(FIXED_COLUMNS):]
                np.testing.assert_array_equal(vals, np.repeat(got.records[:, :1], 40, axis=1))
                np.testing.assert_array_equal(got.records[:, 0],
                                              np.arange(got.first_seq,
                                                        got.first_seq + len(got.records)))
                seqs.append(got.records[:, 0])
            if closed and reader.next_seq == reader.head:
                break
        else:
            pytest.fail("the writer did not finish within 60 s")
        seen = np.concatenate(seqs) if seqs else np.array([])
        assert np.all(np.diff(seen) >= 1)
        assert len(seen) + lost == n  # every sample is either read or counted as lost
        assert seen[-1] == n - 1
        reader.close()
        assert proc.wait(30) == 0
    finally:
        proc.kill()
        proc.wait(10)
        shm.unlink_prefix(prefix)  # the test owns what its writer left


def test_writer_death_is_seen(prefix):
    code = ("import sys, time; from hil.loop.ring import TraceRing;"
            "from hil.loop.symbols import SymbolTable;"
            "t = SymbolTable(); t.add('a.b'); t.create();"
            f"TraceRing.create('{prefix}_ring', t, 8, 1e-3); print('ready', flush=True);"
            "time.sleep(60)")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        reader = RingReader(f"{prefix}_ring")
        assert reader.writer_pid == proc.pid and reader.writer_alive()
        proc.kill()
        proc.wait(10)
        assert not reader.writer_alive()
        reader.close()
    finally:
        proc.kill()
        proc.wait(10)
        shm.unlink_prefix(prefix)


def test_a_time_given_first_as_an_int_is_still_recorded_exactly_later(prefix):
    """The record's body is one compiled call for declared kinds (compiled.calls): an int
    compute time on the first record must not make later float times integers."""
    table = make_table()
    ring = TraceRing.create(f"{prefix}_ring", table, 8, 1e-3)
    reader = RingReader(f"{prefix}_ring")
    for k in range(4):  # the first two with int times
        ring.publish(k, k * 1e-3, 7 if k < 2 else 7.25, 0 if k < 2 else 0.125, 0, table.values)
    got = reader.read().records
    np.testing.assert_array_equal(got[:, 2], [7.0, 7.0, 7.25, 7.25])
    np.testing.assert_array_equal(got[:, 3], [0.0, 0.0, 0.125, 0.125])
    reader.close()
    ring.close()
    ring.unlink()

"""Triggers evaluated tick by tick: pre-trigger, edges, levels, modes, force, decimation."""

import numpy as np
import pytest

from hil.loop.symbols import SymbolTable
from hil.loop.trigger import CaptureReader, Trigger, TriggerConfig


def make(rows=5000, shm_name=None):
    t = SymbolTable()
    t.add("sig.shown", unit="rad")
    t.add("sig.hidden", unit="V")
    t.add("sig.ramp")
    t.create()
    return t, Trigger(t, rows, shm_name)


def feed(table, trig, signal_hidden, signal_shown=None, start=0):
    """Feed ticks start.. with the given sample arrays (ramp = tick)."""
    v = table.values
    for i, h in enumerate(signal_hidden):
        k = start + i
        v[0] = k * 0.1 if signal_shown is None else signal_shown[i]
        v[1] = h
        v[2] = k
        trig.evaluate(k, v)


def square(n, edges, lo=0.0, hi=1.0):
    """A signal that toggles between lo and hi at each tick in `edges`."""
    s = np.full(n, lo)
    level = lo
    last = 0
    for e in list(edges) + [n]:
        s[last:e] = level
        level = hi if level == lo else lo
        last = e
    return s


def test_rising_edge_with_25_percent_pre_trigger_puts_the_edge_at_its_sample():
    table, trig = make()
    cfg = TriggerConfig(symbol="sig.hidden", kind="rising", level=0.5, points=200, pre=0.25)
    assert trig.arm(cfg) is None
    sig = square(1000, [437, 600])  # rises at tick 437
    feed(table, trig, sig)
    cap = trig.latest()
    assert cap is not None and trig.captures == 1
    assert cap.trigger_index == 50  # 25 % of 200
    assert cap.trigger_tick == 437
    np.testing.assert_array_equal(cap.ticks, np.arange(437 - 50, 437 + 150))
    assert cap.ticks[cap.trigger_index] == 437
    col = cap["sig.hidden"]
    assert col[49] == 0.0 and col[50] == 1.0  # the edge sits exactly at the trigger sample
    np.testing.assert_array_equal(cap["sig.ramp"], cap.ticks)
    assert not cap.forced
    trig.close()


def test_trigger_on_a_symbol_that_is_not_captured():
    table, trig = make()
    cfg = TriggerConfig(symbol="sig.hidden", kind="falling", level=0.5, points=40, pre=0.5,
                        channels=("sig.shown", "sig.ramp"))
    assert trig.arm(cfg) is None
    feed(table, trig, square(400, [100, 250]))  # rises at 100, falls at 250
    cap = trig.latest()
    assert cap.names == ["sig.shown", "sig.ramp"]
    assert cap.trigger_tick == 250 and cap.ticks[cap.trigger_index] == 250
    np.testing.assert_allclose(cap["sig.shown"], cap.ticks * 0.1)
    with pytest.raises(KeyError):
        cap["sig.hidden"]
    trig.close()


def test_decimation_keeps_the_trigger_exact_to_the_tick():
    table, trig = make()
    cfg = TriggerConfig(symbol="sig.hidden", kind="rising", level=0.5, points=20, pre=0.25,
                        decimation=7)
    trig.arm(cfg)
    feed(table, trig, square(600, [333]))
    cap = trig.latest()
    assert cap.trigger_tick == 333 and cap.trigger_index == 5
    np.testing.assert_array_equal(cap.ticks, 333 + 7 * np.arange(-5, 15))
    assert cap["sig.hidden"][4] == 0.0 and cap["sig.hidden"][5] == 1.0
    trig.close()


def test_the_pre_trigger_history_fills_before_the_trigger_is_evaluated():
    table, trig = make()
    trig.arm(TriggerConfig(symbol="sig.hidden", kind="rising", level=0.5, points=100, pre=0.5))
    feed(table, trig, square(300, [20, 30, 120]))  # an edge at 20: history not yet full
    cap = trig.latest()
    assert cap.trigger_tick == 120
    np.testing.assert_array_equal(cap.ticks, np.arange(70, 170))
    trig.close()


@pytest.mark.parametrize("kind,level,expect", [("above", 2.5, 103), ("below", -1.0, 205)])
def test_level_conditions(kind, level, expect):
    table, trig = make()
    sig = np.zeros(400)
    sig[103:110] = 3.0
    sig[205] = -2.0
    trig.arm(TriggerConfig(symbol="sig.hidden", kind=kind, level=level, points=10, pre=0.1))
    feed(table, trig, sig)
    assert trig.latest().trigger_tick == expect
    trig.close()


def test_single_captures_once_normal_rearms():
    table, trig = make()
    edges = [100, 150, 300, 350, 500, 550]
    cfg = TriggerConfig(symbol="sig.hidden", kind="rising", level=0.5, points=20, pre=0.25)
    trig.arm(cfg)
    feed(table, trig, square(700, edges))
    assert trig.captures == 1 and trig.latest().trigger_tick == 100
    assert trig.state == 4  # done
    table2, trig2 = make()
    trig2.arm(TriggerConfig(**{**cfg.to_dict(), "mode": "normal"}))
    got = []
    v = table2.values
    sig = square(700, edges)
    for k in range(700):
        v[1] = sig[k]
        v[2] = k
        trig2.evaluate(k, v)
        c = trig2.latest()
        if c is not None and (not got or got[-1] != c.trigger_tick):
            got.append(c.trigger_tick)
    assert got == [100, 300, 500]
    trig.close()
    trig2.close()


def test_auto_fires_by_itself_and_force_fires_now():
    table, trig = make()
    trig.arm(TriggerConfig(symbol="sig.hidden", kind="rising", level=0.5, points=10, pre=0.2,
                           mode="auto", auto_ticks=50))
    feed(table, trig, np.zeros(80))
    cap = trig.latest()
    # history of 2 ticks fills at ticks 0-1, waiting from tick 1, fires 50 ticks later.
    assert cap.forced and cap.trigger_tick == 51
    table2, trig2 = make()
    trig2.arm(TriggerConfig(symbol="sig.hidden", kind="rising", level=0.5, points=10, pre=0.2))
    feed(table2, trig2, np.zeros(30))
    assert trig2.latest() is None
    trig2.force()
    feed(table2, trig2, np.zeros(30), start=30)
    cap = trig2.latest()
    assert cap.forced and cap.trigger_tick == 30
    assert cap.ticks[cap.trigger_index] == 30
    trig.close()
    trig2.close()


def test_refusals_change_nothing():
    table, trig = make(rows=100)
    good = TriggerConfig(symbol="sig.hidden", points=50)
    assert trig.arm(good) is None
    bad = [(TriggerConfig(symbol="nope"), "not in the symbol table"),
           (TriggerConfig(symbol="sig.ramp", kind="sideways"), "kind"),
           (TriggerConfig(symbol="sig.ramp", mode="sometimes"), "mode"),
           (TriggerConfig(symbol="sig.ramp", pre=1.0), "pre-trigger"),
           (TriggerConfig(symbol="sig.ramp", points=0), "points"),
           (TriggerConfig(symbol="sig.ramp", level=float("nan")), "level"),
           (TriggerConfig(symbol="sig.ramp", channels=("x.y",)), "channel"),
           (TriggerConfig(symbol="sig.ramp", points=100, pre=0.5, decimation=3), "rows")]
    for cfg, why in bad:
        assert why in trig.arm(cfg)
        assert trig.config is good
    trig.close()


def test_another_process_reads_captures_from_shared_memory(prefix):
    table, trig = make(shm_name=f"{prefix}_cap")
    reader = CaptureReader(f"{prefix}_cap")
    assert reader.latest() is None and reader.state == "idle"
    trig.arm(TriggerConfig(symbol="sig.hidden", kind="rising", level=0.5, points=30, pre=0.25,
                           mode="normal"))
    assert reader.state == "filling"
    feed(table, trig, square(200, [60]))
    cap = reader.latest()
    assert cap.trigger_tick == 60 and cap.ticks[cap.trigger_index] == 60
    assert reader.captures == 1 and reader.state in ("filling", "waiting")
    reader.close()
    trig.close()
    trig.unlink()

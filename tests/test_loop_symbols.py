"""The symbol table: registration, ranges, shared memory attachable by name, listings."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from hil.loop import shm
from hil.loop.symbols import SymbolTable, arm_joint_names


def table_with_symbols():
    t = SymbolTable()
    t.add("loop.tick", description="tick")
    q = t.add_array(arm_joint_names("q"), (2, 2), unit="rad", initial=[[1, 2], [3, 4]])
    t.add("ctrl.K_xx", "N/m", 0.0, 5000.0, writable=True, initial=300.0, description="stiffness")
    return t, q


def test_register_and_index():
    t, q = table_with_symbols()
    t.create()
    assert len(t) == 6
    assert t.names[:3] == ["loop.tick", "left.q1", "left.q2"]
    assert t.index("right.q2") == 4
    np.testing.assert_allclose(t.view(q), [[1, 2], [3, 4]])
    t.view(q)[1, 0] = 9.0  # a view: writes reach the table
    assert t.get("right.q1") == 9.0
    assert t.symbol("ctrl.K_xx").unit == "N/m"


@pytest.mark.parametrize("name", ["1abc", "a..b", "a b", "", "a.", "x-y"])
def test_bad_names_refused(name):
    with pytest.raises(ValueError, match="dotted identifier"):
        SymbolTable().add(name)


def test_duplicates_ranges_and_frozen_layout():
    t = SymbolTable()
    t.add("a.b")
    with pytest.raises(ValueError, match="already registered"):
        t.add("a.b")
    with pytest.raises(ValueError, match="empty"):
        t.add("a.c", lo=2, hi=1)
    with pytest.raises(ValueError, match="initial value"):
        t.add("a.d", lo=0, hi=1, initial=2)
    t.create()
    with pytest.raises(RuntimeError, match="already fixed"):
        t.add("a.e")


def test_set_checks_writable_range_and_finite():
    t, _ = table_with_symbols()
    t.create()
    t.set("ctrl.K_xx", 1000.0)
    assert t.get("ctrl.K_xx") == 1000.0
    with pytest.raises(ValueError, match="read-only"):
        t.set("left.q1", 0.0)
    with pytest.raises(ValueError, match="outside"):
        t.set("ctrl.K_xx", 6000.0)
    for bad in (math.nan, math.inf):
        with pytest.raises(ValueError, match="not finite"):
            t.set("ctrl.K_xx", bad)
    assert t.get("ctrl.K_xx") == 1000.0
    with pytest.raises(KeyError, match="no symbol"):
        t.get("nope")


def test_shared_memory_attach_in_this_and_another_process(prefix):
    t, q = table_with_symbols()
    t.create(f"{prefix}_sym")
    other = SymbolTable.attach(f"{prefix}_sym")
    assert other.names == t.names
    assert other.symbol("ctrl.K_xx").hi == 5000.0
    t.values[t.index("ctrl.K_xx")] = 123.5
    assert other.get("ctrl.K_xx") == 123.5
    code = ("import sys; from hil.loop.symbols import SymbolTable;"
            f"t = SymbolTable.attach('{prefix}_sym');"
            "print(t.get('ctrl.K_xx'), t.get('right.q2'));"
            "t.values[t.index('loop.tick')] = 77; t.close()")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.split() == ["123.5", "4.0"]
    assert t.get("loop.tick") == 77.0  # the other process wrote into the same block
    assert shm.segments(prefix) == [f"{prefix}_sym"]  # the reader did not unlink it
    other.close()
    t.close()
    t.unlink()


def test_attach_refuses_foreign_segment(prefix):
    seg = shm.create(f"{prefix}_junk", 4096)
    try:
        with pytest.raises(ValueError, match="not a symbol table"):
            SymbolTable.attach(f"{prefix}_junk")
    finally:
        shm.close(seg)
        shm.unlink(f"{prefix}_junk")


def test_listings():
    t, _ = table_with_symbols()
    t.create()
    text = t.listing()
    lines = text.splitlines()
    assert lines[0].split()[:6] == ["index", "name", "unit", "range", "access", "value"]
    row = next(line for line in lines if "ctrl.K_xx" in line)
    assert "N/m" in row and "rw" in row and "[0, 5000]" in row and "stiffness" in row
    assert "ro" in next(line for line in lines if "left.q1" in line)
    d = json.loads(t.to_json())
    k = next(s for s in d["symbols"] if s["name"] == "ctrl.K_xx")
    assert k == {"name": "ctrl.K_xx", "index": 5, "unit": "N/m", "lo": 0.0, "hi": 5000.0,
                 "writable": True, "description": "stiffness", "initial": 300.0, "value": 300.0}
    q = next(s for s in d["symbols"] if s["name"] == "left.q1")
    assert q["lo"] is None and q["hi"] is None  # infinite bounds are JSON null

"""numba's disk cache keyed by what a kernel reaches (compiled.cache): a kernel module and
a helper module it inlines, run in fresh processes with caching, the helper edited in
between; without the package's locators numba would load the stale kernel."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

HELPER = """
from numba import njit

SCALE = {scale}


@njit(cache=True, inline="always")
def scaled(x):
    return SCALE * x
"""

KERNELS = """
from numba import njit

import helper


@njit(cache=True)
def doubled(x):
    return helper.scaled(x) + 0.0
"""

UNRELATED = """
from numba import njit


@njit(cache=True)
def unrelated(x):
    return x + 1.0
"""

RUN = """
import json
import sys
{first}
import kernels
import unrelated

out = {{"doubled": kernels.doubled(3.0), "unrelated": unrelated.unrelated(3.0)}}
for name, fn in (("doubled", kernels.doubled), ("unrelated", unrelated.unrelated)):
    out[name + "_hits"] = sum(fn.stats.cache_hits.values())
    out[name + "_misses"] = sum(fn.stats.cache_misses.values())
print(json.dumps(out))
"""


def _write(tmp_path, scale):
    (tmp_path / "helper.py").write_text(HELPER.format(scale=scale))


def _run(tmp_path, keyed: bool) -> dict:
    env = dict(os.environ, PYTHONPATH=f"{tmp_path}{os.pathsep}{ROOT}",
               PYTHONDONTWRITEBYTECODE="1")
    env.pop("NUMBA_CACHE_DIR", None)
    env.pop("NUMBA_CACHE_LOCATOR_CLASSES", None)
    script = RUN.format(first="import compiled" if keyed else "")
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], cwd=tmp_path,
                          env=env, capture_output=True, text=True, timeout=120, check=False)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def _modules(tmp_path):
    _write(tmp_path, "2.0")
    (tmp_path / "kernels.py").write_text(KERNELS)
    (tmp_path / "unrelated.py").write_text(UNRELATED)


def test_an_edited_inlined_helper_recompiles_its_kernel_only(tmp_path):
    _modules(tmp_path)
    first = _run(tmp_path, keyed=True)
    assert (first["doubled"], first["doubled_misses"]) == (6.0, 1)
    again = _run(tmp_path, keyed=True)
    assert (again["doubled_hits"], again["unrelated_hits"]) == (1, 1)
    nbc = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "__pycache__").glob("*.nbc")}
    _write(tmp_path, "30.0")  # another size too: no stamp could take it for the old file
    edited = _run(tmp_path, keyed=True)
    assert edited["doubled"] == 90.0
    assert (edited["doubled_misses"], edited["doubled_hits"]) == (1, 0)
    assert (edited["unrelated_hits"], edited["unrelated_misses"]) == (1, 0)
    after = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "__pycache__").glob("*.nbc")}
    unrelated = [n for n in nbc if n.startswith("unrelated.")]
    assert unrelated and all(after[n] == nbc[n] for n in unrelated)


def test_numbas_own_stamp_alone_keeps_the_stale_kernel(tmp_path):
    """What the locators are for: with numba's own, the edit is not seen."""
    _modules(tmp_path)
    assert _run(tmp_path, keyed=False)["doubled"] == 6.0
    _write(tmp_path, "30.0")
    assert _run(tmp_path, keyed=False)["doubled"] == 6.0

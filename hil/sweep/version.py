"""The software a sweep's points run on, and the key of a point: the package version, the git
commit of the source tree the `hil` package is imported from, and whether that tree differs
from its commit (the dirty flag, as the hash of the difference so that two different edits
are two different versions). A point is keyed by a hash of its complete setup, its duration
and this version: the same key is the same run, bit for bit in lockstep."""

import functools
import hashlib
import json
import subprocess
from importlib import metadata
from pathlib import Path

import hil

DISTRIBUTION = "dual-arm-hil"  # pyproject.toml [project] name
SOURCE_ROOT = Path(hil.__file__).resolve().parent.parent


def _git(*args) -> str | None:
    try:
        done = subprocess.run(["git", "-C", str(SOURCE_ROOT), *args], capture_output=True,
                              text=True, timeout=30, check=True)
    except (OSError, subprocess.SubprocessError):
        return None
    return done.stdout


@functools.cache
def software_version() -> dict:
    """{package, commit, dirty} of this process's `hil`: the distribution's version, the
    commit of its source tree (None outside a git checkout) and None for a clean tree, else
    the sha256 (16 hex digits) of `git diff HEAD`. Untracked files do not count: a sweep's
    own output directory inside the tree must not change the version between two calls."""
    try:
        package = metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:
        package = None
    commit = _git("rev-parse", "HEAD")
    dirty = None
    if commit is not None:
        diff = _git("diff", "HEAD")
        if diff:
            dirty = hashlib.sha256(diff.encode()).hexdigest()[:16]
    return {"package": package, "commit": None if commit is None else commit.strip(),
            "dirty": dirty}


def version_text(v: dict) -> str:
    """A version in one line: `0.1.0 @ 1a2b3c4d5e6f` (+ `dirty <hash>`)."""
    commit = (v["commit"] or "no git")[:12]
    return f"{v['package']} @ {commit}" + (f" dirty {v['dirty']}" if v["dirty"] else "")


def point_key(setup: dict, duration_s: float | None, version: dict) -> str:
    """The point's key: sha256 (20 hex digits) of its setup's plain data, the duration asked
    for (s) and the software version, as canonical JSON."""
    text = json.dumps({"setup": setup, "duration_s": duration_s, "version": version},
                      sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:20]

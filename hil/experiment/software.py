"""The software a run, a file or a sweep's point was made with: the package's version and, in
a git checkout, the commit, whether tracked files differ from it (`dirty`) and a hash of that
difference (`diff`, so that two different edits are two different versions; untracked files do
not count, so a sweep's output folder inside the tree does not change it). The exports carry
it, the service records it with each run, a sweep keys its points by it."""

import functools
import hashlib
import subprocess
from importlib import metadata
from pathlib import Path

import hil

DISTRIBUTION = "dual-arm-hil"  # pyproject.toml [project] name
GIT_TIMEOUT_S = 30.0
SOURCE_ROOT = Path(hil.__file__).resolve().parent.parent


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(SOURCE_ROOT), *args], capture_output=True,
                             text=True, timeout=GIT_TIMEOUT_S, check=False)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout if out.returncode == 0 else None


@functools.cache
def software_version() -> dict:
    """{"package": the distribution's version (None when not installed), "commit": the
    checkout's HEAD, "dirty": True when tracked files differ from it, "diff": the sha256 (16
    hex digits) of `git diff HEAD` when dirty}; commit, dirty and diff are None outside git.
    Taken once per process: the code a process runs is the code it imported."""
    try:
        package = metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:
        package = None
    commit = _git("rev-parse", "HEAD")
    if commit is None:
        return {"package": package, "commit": None, "dirty": None, "diff": None}
    diff = _git("diff", "HEAD") or ""
    return {"package": package, "commit": commit.strip(), "dirty": bool(diff),
            "diff": hashlib.sha256(diff.encode()).hexdigest()[:16] if diff else None}

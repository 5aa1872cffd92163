"""The software a file was made with: the package's version and, in a git checkout, the
commit and whether the tree had changes (`dirty`). The exports carry it; the service records it
with each run."""

import subprocess
from pathlib import Path

import hil

GIT_TIMEOUT_S = 5.0
_ROOT = Path(hil.__file__).resolve().parent.parent


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(_ROOT), *args], capture_output=True, text=True,
                             timeout=GIT_TIMEOUT_S, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout if out.returncode == 0 else None


def software_version() -> dict:
    """{"package": hil's version, "commit": the checkout's HEAD (None outside git),
    "dirty": True when tracked files differ from it (None outside git)}."""
    commit = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {"package": hil.__version__, "commit": commit.strip() if commit else None,
            "dirty": None if status is None else bool(status.strip())}

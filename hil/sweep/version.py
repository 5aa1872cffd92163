"""The software a sweep's points run on (hil.experiment.software) in one line, and the key of a
point. A point is keyed by a hash of its complete setup, its duration
and this version: the same key is the same run, bit for bit in lockstep."""

import hashlib
import json


def version_text(v: dict) -> str:
    """A version in one line: `0.1.0 @ 1a2b3c4d5e6f` (+ `dirty <hash>`)."""
    commit = (v["commit"] or "no git")[:12]
    return f"{v['package']} @ {commit}" + (f" dirty {v['diff']}" if v["dirty"] else "")


def point_key(setup: dict, duration_s: float | None, version: dict) -> str:
    """The point's key: sha256 (20 hex digits) of its setup's plain data, the duration asked
    for (s) and the software version, as canonical JSON."""
    text = json.dumps({"setup": setup, "duration_s": duration_s, "version": version},
                      sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:20]

"""`hil vars SETUP`: the symbol table a run of SETUP would have (TRACE30's .MAP), as text or
JSON. SETUP is `demo` (the joint PD on the in-process stand-in) or a loop factory
"module:function" (returning hil.loop.core.LoopParts); experiment setups plug in here once the
runner has a factory for them."""

import argparse
import sys

from hil.loop.core import Loop, LoopConfig
from hil.loop.process import build_parts

BUILTIN = {"demo": "hil.loop.joint_pd:lockstep_demo"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="hil vars", description=__doc__.splitlines()[0])
    ap.add_argument("setup", help="demo, or a loop factory module:function")
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout")
    args = ap.parse_args(argv)
    factory = BUILTIN.get(args.setup, args.setup)
    try:
        parts = build_parts(factory)
    except (ImportError, AttributeError, ValueError, TypeError) as exc:
        print(f"hil vars: cannot build {args.setup!r}: {exc}", file=sys.stderr)
        return 2
    loop = Loop(parts, LoopConfig(ring_capacity=2, capture_rows=1))
    try:
        print(loop.table.to_json() if args.json else loop.table.listing(), end="")
    finally:
        loop.close(unlink=True)
    if args.json:
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""`hil token NAME [--viewer] [--data-dir DIR]`: a named token for the service of that data
directory, printed once (the store keeps its SHA-256 digest only); `--viewer` makes a
read-only one. A new token of an existing name replaces the old one."""

import argparse
import re
import sys
from pathlib import Path

from hil.service.security import OPERATOR, VIEWER, digest, new_token
from hil.service.store import Store

NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="hil token", description=__doc__.split("\n\n")[0])
    p.add_argument("name", help="who holds it (kept with every run it starts or changes)")
    p.add_argument("--viewer", action="store_true", help="read-only: it changes nothing")
    p.add_argument("--data-dir", type=Path, default=Path("hil-data"),
                   help="the service's data directory (default ./hil-data)")
    args = p.parse_args(argv)
    if not NAME.fullmatch(args.name) or args.name == "admin":
        print(f"hil token: NAME must match {NAME.pattern} and not be 'admin' (the service's "
              f"own), got {args.name!r}", file=sys.stderr)
        return 2
    token = new_token()
    store = Store(args.data_dir)
    try:
        store.add_token(args.name, digest(token), VIEWER if args.viewer else OPERATOR)
    finally:
        store.close()
    print(token)
    return 0


if __name__ == "__main__":
    sys.exit(main())

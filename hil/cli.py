"""The `hil` command line."""

import argparse
import sys


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="hil", description="Dual-arm HIL controller service")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("demo", help="joint PD demo run on the in-process stand-in")
    args = parser.parse_args(argv)
    if args.command == "demo":
        from hil.demo import main as demo

        return demo()
    return 2


if __name__ == "__main__":
    sys.exit(main())

"""`hil export RUN_DIR --format txt|csv|mat|h5|mcap|mf4 [--channels NAME ...] [--from-s S]
[--to-s S] [--max-points N] [-o FILE]`: a run's trace in the format a tool reads
(hil.experiment.export; docs/export.md gives each format's layout). Prints the path written;
exit 0, or 2 with the option and the reason for a refused one (no such run directory, an
unknown channel, a bad range)."""

import argparse
import sys
from pathlib import Path

from hil.errors import FieldError, SetupInvalid
from hil.experiment.arguments import FieldArgumentParser, UsageRefused, output_refused, refuse
from hil.experiment.export import FORMATS, default_path, export

PROG = "hil export"


def parser() -> argparse.ArgumentParser:
    p = FieldArgumentParser(
        prog=PROG, description=__doc__.splitlines()[0].split(": ", 1)[-1],
        epilog="exit codes: 0 written, 2 refused (the option and the reason on stderr)")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory (`hil run --out`)")
    p.add_argument("--format", required=True, choices=list(FORMATS),
                   help="txt (TRACE30-style text), csv, mat (MATLAB v5), h5 (HDF5), mcap, mf4 "
                        "(ASAM MDF 4)")
    p.add_argument("--channels", nargs="+", default=None, metavar="NAME",
                   help="channels by name or shell-style glob (left.* ctrl.K_*), also comma "
                        "separated; default every one (the time columns tick, t, t_real always)")
    p.add_argument("--from-s", type=float, default=None, help="first nominal time k T (s)")
    p.add_argument("--to-s", type=float, default=None, help="last nominal time k T (s)")
    p.add_argument("--max-points", type=int, default=None,
                   help="at most this many ticks, every n-th one kept (a preview)")
    p.add_argument("-o", "--output", type=Path, default=None,
                   help="the file to write (default RUN_DIR.<format>, beside the run "
                        "directory); txt and csv write FILE.json beside it")
    return p


def main(argv=None) -> int:
    try:
        args = parser().parse_args(sys.argv[1:] if argv is None else argv)
    except UsageRefused as exc:
        return refuse(PROG, exc.error)
    channels = None if args.channels is None else [
        c for arg in args.channels for c in arg.split(",") if c]
    out = args.output if args.output is not None else default_path(args.run_dir, args.format)
    refused = output_refused(out)
    if refused is not None:
        return refuse(PROG, refused)
    try:
        path = export(args.run_dir, args.format, out, channels=channels, from_s=args.from_s,
                      to_s=args.to_s, max_points=args.max_points)
    except SetupInvalid as exc:  # the fields are ExportSource's option names
        return refuse(PROG, *(FieldError(e.field if e.field == "RUN_DIR" else
                                         "--" + e.field.replace("_", "-"), e.reason)
                              for e in exc.errors))
    except OSError as exc:
        return refuse(PROG, FieldError("--output", f"{out}: {exc.strerror or exc}"))
    print(path)
    return 0

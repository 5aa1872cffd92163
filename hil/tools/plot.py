"""`hil plot RUN_DIR [--format png|svg] [-o FILE]`: the run's figure (hil.experiment.figure):
both end-effectors' XY paths with the targets, each phase's straight segment, the obstacles,
the payload's string, the bases and the arms at the final pose. Prints the path written; exit
0, or 2 with the option and the reason for a refused one."""

import argparse
import sys
from pathlib import Path

from hil.errors import FieldError, SetupInvalid
from hil.experiment.arguments import FieldArgumentParser, UsageRefused, output_refused, refuse
from hil.experiment.figure import FIGURE_FORMATS, save_figure

PROG = "hil plot"


def parser() -> argparse.ArgumentParser:
    p = FieldArgumentParser(
        prog=PROG, description=__doc__.split("\n\n")[0].split(": ", 1)[-1],
        epilog="exit codes: 0 written, 2 refused (the option and the reason on stderr)")
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory (`hil run --out`)")
    p.add_argument("--format", choices=FIGURE_FORMATS, default="png",
                   help="png (640 x 480 pixels, the default) or svg")
    p.add_argument("-o", "--output", type=Path, default=None,
                   help="the file to write (default RUN_DIR.<format>, beside the run "
                        "directory)")
    return p


def main(argv=None) -> int:
    try:
        args = parser().parse_args(sys.argv[1:] if argv is None else argv)
    except UsageRefused as exc:
        return refuse(PROG, exc.error)
    run = Path(args.run_dir).resolve()
    out = args.output if args.output is not None else run.with_name(f"{run.name}.{args.format}")
    refused = output_refused(out)
    if refused is not None:
        return refuse(PROG, refused)
    try:
        path = save_figure(args.run_dir, out, args.format)
    except SetupInvalid as exc:
        return refuse(PROG, *exc.errors)
    except OSError as exc:
        return refuse(PROG, FieldError("--output", f"{out}: {exc.strerror or exc}"))
    print(path)
    return 0

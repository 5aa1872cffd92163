"""Command lines whose refusals name their option, like every other refusal of the project:
argparse's `argument -o/--output: why` becomes the field `--output` with the reason `why`
(hil.errors.FieldError), which `hil run`, `hil export` and `hil plot` report in their own
words (exit 2, one JSON line with `--json`); `refuse` prints refusals as `hil export` and `hil
plot` do, `output_refused` checks their `--output`."""

import argparse
import re
import sys
from pathlib import Path

from hil.errors import FieldError


class UsageRefused(Exception):
    """argparse refused the command line: `error` names the option and the reason."""

    def __init__(self, error: FieldError):
        self.error = error
        super().__init__(f"{error.field}: {error.reason}")


class FieldArgumentParser(argparse.ArgumentParser):
    """argparse, raising UsageRefused instead of printing its usage and exiting."""

    def error(self, message):
        named = re.match(r"argument (\S+): (.*)", message, re.S)
        raise UsageRefused(FieldError(named[1].split("/")[-1], named[2]) if named
                           else FieldError("arguments", message))


def refuse(prog: str, *errors: FieldError) -> int:
    """Print each refusal as `prog: field: reason` on stderr; the exit code of a refusal (2)."""
    for e in errors:
        print(f"{prog}: {e.field}: {e.reason}", file=sys.stderr)
    return 2


def output_refused(out: Path) -> FieldError | None:
    """`--output` refused when it is a folder or its folder does not exist; None when fine."""
    if out.is_dir() or not out.absolute().parent.is_dir():
        return FieldError("--output", f"{out}: not a file in an existing folder")
    return None

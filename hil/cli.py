"""The `hil` command line: each subcommand lives in its own module with its own arguments."""

import importlib
import sys

# subcommand -> (module with main(argv) -> int, one-line help)
COMMANDS = {
    "demo": ("hil.tools.demo", "joint PD demo run on the in-process stand-in"),
    "sim": ("hil.tools.sim", "run the stand-in of the rig as its own process (ptys, CAN server)"),
    "run": ("hil.experiment.runner", "run an experiment setup headless and print its summary"),
    "export": ("hil.tools.export", "a run's trace as txt, csv, mat, h5, mcap or mf4"),
    "plot": ("hil.tools.plot", "a run's figure: the XY paths, targets, obstacles (png or svg)"),
    "vars": ("hil.tools.vars", "the symbol table of a setup (TRACE30's .MAP)"),
    "schema": ("hil.tools.schema", "the setup file's JSON Schema (--markdown: its key table)"),
    "clean": ("hil.tools.clean", "remove shared memory left by runs whose processes all died"),
    "bench": ("hil.tools.bench", "benchmarks of the loop against the machine's floor (cyclictest)"),
    "sweep": ("hil.sweep.cli", "batch sweeps of lockstep runs on Dask (local or a cluster)"),
    "serve": ("hil.service.serve", "the service: HTTP API for setups, runs and their history"),
    "token": ("hil.service.token", "make a named bearer token for the service (--viewer)"),
}


def usage() -> str:
    lines = ["usage: hil COMMAND [options]", "", "commands:"]
    lines += [f"  {name:<8}{help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"hil: unknown command {name!r}\n\n{usage()}", file=sys.stderr)
        return 2
    module = importlib.import_module(COMMANDS[name][0])
    return module.main(rest)


if __name__ == "__main__":
    sys.exit(main())

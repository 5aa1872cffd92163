"""`hil sim`: the stand-in of the rig as its own process.

It creates the ptys of the NSK drive chain and the I/O bridge and, when the rig description
puts any joint on a CiA-402 drive, a python-can-remote server on 127.0.0.1; prints exactly
one JSON line on stdout with everything a host needs to connect (give it to
drivers.connect.open_rig_io); then runs the plant free on its own clock until SIGINT or
SIGTERM. `hil.standin.SimProcess` starts it as a
child process from Python, with `--parent-pid`: then it ignores the terminal's signals (its
parent stops it after the loop's safe stop) and exits PARENT_GRACE_S after its parent died.

`--fault` times count from the tick 0 of the run that drives it (`--fault-clock run`, the
default: the run marks its tick 0 on the control socket of the connection line, and nothing
begins before), or from this process's start (`--fault-clock standin`); docs/wire.md "Fault
injection".
"""

import argparse
import contextlib
import json
import signal
import sys
import threading
import time
import tomllib
from pathlib import Path

from drivers.rig import CAN_REMOTE_PERIOD_S, RigDescription
from hil.safety.processes import ignore_terminal_signals, parent_alive
from hil.safety.profiles import PROFILES, VM
from hil.standin import (
    FAULT_CLOCKS,
    FAULT_KINDS,
    LinkConfig,
    open_server,
    parse_faults,
    plant_config,
    standin_config,
)

# The profiles that say what a bridge's watchdog is (lockstep's link has none).
WATCHDOG_PROFILES = tuple(n for n, p in PROFILES.items() if p.bridge_watchdog_s is not None)
# How long a child stand-in runs on after its parent died (s): the loop's parent_lost stop
# zeroes the drives through it within a few ticks of the death.
PARENT_GRACE_S = 2.0
PARENT_POLL_S = 0.1


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hil sim", description=__doc__.split("\n\n")[0])
    p.add_argument("--rig", type=Path, help="rig description, JSON or TOML (default: thesis)")
    p.add_argument("--drives", choices=("cia402",), default=None,
                   help="cia402: every joint of the rig on a CiA-402 drive on CAN (node ids "
                        "1-4), behind a CAN server, with the rig's control period for CAN "
                        f"drives ({CAN_REMOTE_PERIOD_S * 1e3:g} ms; default: the drives the "
                        "rig describes, the thesis's NSK chain)")
    p.add_argument("--period", type=float, default=1e-3, help="plant tick, s (default 0.001)")
    p.add_argument("--profile", choices=WATCHDOG_PROFILES, default=VM.name,
                   help="safety profile whose bridge watchdog the stand-in has (hil.safety."
                        "profiles; default vm: a stand-in on a small VM)")
    p.add_argument("--watchdog", type=float, default=None,
                   help="I/O bridge watchdog, s without host frames (default: the profile's, "
                        f"{VM.bridge_watchdog_s:g} for vm)")
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.add_argument("--no-noise", action="store_true", help="noise-free sensors")
    p.add_argument("--no-friction", action="store_true", help="frictionless joints")
    p.add_argument("--fault", action="append", default=[], metavar="KIND@AT[+DUR][:TARGET][=V]",
                   help="inject a fault (repeatable); --list-faults shows the kinds")
    p.add_argument("--fault-clock", choices=FAULT_CLOCKS, default="run",
                   help="what a fault's AT counts from: run (default) the tick 0 of the run "
                        "driving this stand-in (the run marks it on the control socket; no "
                        "fault begins before), standin this process's start")
    p.add_argument("--list-faults", action="store_true", help="print the fault kinds and exit")
    p.add_argument("--bridge-baudrate", type=int, help="model the bridge link's byte time")
    p.add_argument("--bridge-latency", type=float, default=0.0, help="bridge link latency, s")
    p.add_argument("--chain-baudrate", type=int, help="model the drive chain's byte time")
    p.add_argument("--chain-latency", type=float, default=0.0, help="drive chain latency, s")
    p.add_argument("--can-port", type=int, default=0, help="CAN server TCP port (0: any free)")
    p.add_argument("--antialias-r-ohm", type=float, default=1000.0,
                   help="anti-aliasing filter resistor, ohm (3.4.4; default 1000: ~118 Hz)")
    p.add_argument("--events", type=Path,
                   help="write events (watchdog trips, quick stops, ...) in plant time as JSON "
                        "lines to this file (default: $HIL_SIM_EVENTS, or none)")
    p.add_argument("--parent-pid", type=int, default=None, metavar="PID",
                   help="run as that process's child: ignore the terminal's signals and exit "
                        f"{PARENT_GRACE_S:g} s after it died (hil.standin.SimProcess)")
    return p


def _watch_parent(parent_pid: int, stop: threading.Event):
    """Set `stop` PARENT_GRACE_S after process `parent_pid` stopped being this one's parent."""
    while not stop.is_set():
        if not parent_alive(parent_pid):
            if not stop.wait(PARENT_GRACE_S):
                stop.set()  # first: the parent's terminal may be gone with it
                with contextlib.suppress(OSError):
                    print(f"hil sim: parent process {parent_pid} is gone: stopped",
                          file=sys.stderr, flush=True)
            return
        time.sleep(PARENT_POLL_S)


def load_rig(path: Path) -> RigDescription:
    """A rig description from a JSON or TOML file."""
    text = path.read_text()
    data = tomllib.loads(text) if path.suffix == ".toml" else json.loads(text)
    return RigDescription.from_dict(data)


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    if args.parent_pid is not None:
        ignore_terminal_signals()
    if args.list_faults:
        for kind, (what, target, _) in FAULT_KINDS.items():
            print(f"{kind:<16}{what}" + (f" (target: {target})" if target else ""))
        return 0
    watchdog = args.watchdog if args.watchdog is not None else \
        PROFILES[args.profile].bridge_watchdog_s
    print(f"hil sim: bridge watchdog {watchdog * 1e3:g} ms ("
          f"{'--watchdog' if args.watchdog is not None else f'profile {args.profile}'})",
          file=sys.stderr, flush=True)
    try:
        rig = load_rig(args.rig) if args.rig else RigDescription()
        if args.drives == "cia402":
            rig = rig.on_can_drives()
        faults = parse_faults(args.fault)
        config = standin_config(rig, plant_config(friction=not args.no_friction),
                                antialias_r_ohm=args.antialias_r_ohm, seed=args.seed,
                                noise=not args.no_noise, faults=faults,
                                fault_clock=args.fault_clock)
        links = LinkConfig(period_s=args.period, watchdog_s=watchdog,
                           bridge_baudrate=args.bridge_baudrate,
                           bridge_latency_s=args.bridge_latency,
                           chain_baudrate=args.chain_baudrate,
                           chain_latency_s=args.chain_latency, can_port=args.can_port,
                           events_path=str(args.events) if args.events else None)
        server = open_server(rig, config, links)
    except (OSError, ValueError) as exc:
        print(f"hil sim: {exc}", file=sys.stderr)
        return 2
    if faults:
        print(f"hil sim: faults {', '.join(f.to_text() for f in faults)} counted from "
              + ("the tick 0 of the run that drives this stand-in" if args.fault_clock == "run"
                 else "this stand-in's start"), file=sys.stderr, flush=True)
    stop = threading.Event()
    # A child stops on its parent's SIGTERM only; the terminal's signals are the parent's.
    stop_signals = [signal.SIGTERM] + ([signal.SIGINT] if args.parent_pid is None else [])
    for sig in stop_signals:
        signal.signal(sig, lambda *_: stop.set())
    if args.parent_pid is not None:
        threading.Thread(target=_watch_parent, args=(args.parent_pid, stop), daemon=True,
                         name="hil-sim-parent").start()
    try:
        print(json.dumps({**server.connection(), "rig": rig.to_dict()}), flush=True)
        server.run(stop)
    finally:
        server.close()
    dropped = server.bridge_line.dropped + (server.chain_line.dropped if server.chain_line else 0)
    print(f"hil sim: stopped after {server.ticks} ticks ({server.late_ticks} late, "
          f"{server.lost_s:.3f} s lost, {dropped} bytes not taken by the host)", file=sys.stderr)
    return 0

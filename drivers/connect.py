"""Opening the rig's drivers on real links from one connection description.

The description is the JSON object `hil sim` prints (ptys and a python-can-remote server), or
the same keys written by hand for a rig (serial devices, socketcan):

    {"bridge": {"port": "/dev/ttyUSB0", "baudrate": 2000000},
     "nsk_chain": {"port": "/dev/ttyS0", "baudrate": 9600},
     "can": {"interface": "socketcan", "channel": "can0"}}

`baudrate` may be missing or null (a pty ignores it); `nsk_chain` and `can` may be missing
when no joint uses them. A `rig` key holds the rig description (`rig_from_connection`; the
thesis rig without one).

A link that will not open (a serial port that is not there, a CAN server that refuses the
connection) raises LinkOpenError naming the link, its address and the system's reason; it is
found by opening, not by probing beforehand: opening a serial port resets many USB boards, a
probe of the CAN server is a client of its own, and a probe that passed says nothing about
the open a moment later.
"""

import os
import sys

from drivers.bridge import BridgeBoard
from drivers.errors import LinkOpenError, RigDescriptionError
from drivers.nsk import NskChain
from drivers.rig import RigDescription
from drivers.rig_io import RigIO

BRIDGE_BAUDRATE = 2_000_000  # a USB-serial microcontroller link (CHOSEN)
CHAIN_BAUDRATE = 9600  # the NSK drivers' RS-232C line


def rig_from_connection(connection: dict) -> RigDescription:
    """The rig a connection describes (its "rig" table, as `hil sim` prints it), else the
    thesis rig."""
    data = connection.get("rig")
    return RigDescription.from_dict(data) if data else RigDescription()


def check_period(rig: RigDescription, period_s: float | None):
    """RigDescriptionError (field `period_s`) when the control period `period_s` (s) is
    shorter than the rig's `min_period_s` (None: nothing to check)."""
    bound = rig.min_period_s
    if period_s is not None and bound is not None and period_s < bound * (1 - 1e-9):
        raise RigDescriptionError("period_s", f"{period_s * 1e3:g} ms is shorter than the "
                                  f"control period rig {rig.name!r} sustains, "
                                  f"{bound * 1e3:g} ms (its min_period_s: the links' per-tick "
                                  f"cost, docs/wire.md)")


def check_links(rig: RigDescription, connection: dict,
                period_s: float | None = None) -> set[str]:
    """The drive kinds the rig uses; RigDescriptionError (the link's key) when the connection
    lacks a link they need, or (field `period_s`) when `period_s` is shorter than the rig
    sustains (`check_period`)."""
    check_period(rig, period_s)
    uses = {j.drive for j in rig.joints}
    if not isinstance(connection.get("bridge"), dict) or "port" not in connection["bridge"]:
        raise RigDescriptionError("bridge", "the connection needs a bridge link with a port")
    for kind, key in (("nsk", "nsk_chain"), ("cia402", "can")):
        if kind in uses and not connection.get(key):
            raise RigDescriptionError(key, f"the rig has {kind} joints but the connection "
                                           f"has no {key!r} link")
    return uses


def open_rig_io(rig: RigDescription, connection: dict, chain_timeout_s: float = 0.5,
                reply_timeout_s: float = 0.02, period_s: float | None = None,
                reply_budget_s: float | None = None, **cia402_options) -> RigIO:
    """RigIO over the links in `connection`; cia402_options go to Cia402Chain (mode,
    heartbeat_s, sync_timeout_s, pdo_timeout_s, ...).

    period_s: the control period (s) of the loop that will tick the rig. With it, a tick
    waits for the bridge's answer at most bridge.BUDGET_SHARE of the period (or
    `reply_budget_s`, s, when given); an answer later than that is taken at the next read.
    Without either, every exchange waits up to `reply_timeout_s` for its answer, as a
    caller that does not pace ticks (a script, a set-up tool) wants; a real-time loop
    should pass its period."""
    uses = check_links(rig, connection, period_s)
    links = []
    try:
        bridge = connection["bridge"]
        board = _opened("bridge", bridge["port"], lambda: BridgeBoard.open(
            bridge["port"], bridge.get("baudrate") or BRIDGE_BAUDRATE,
            reply_timeout_s=reply_timeout_s, period_s=period_s, reply_budget_s=reply_budget_s))
        links.append(board)
        chain = None
        if "nsk" in uses:
            c = connection["nsk_chain"]
            chain = _opened("nsk_chain", c["port"], lambda: NskChain.open(
                c["port"], c.get("baudrate") or CHAIN_BAUDRATE, chain_timeout_s))
            links.append(chain)
        drives = None
        if "cia402" in uses:
            c = connection["can"]
            nodes = sorted(j.axis for j in rig.joints if j.drive == "cia402")
            from drivers.cia402 import Cia402Chain  # python-can: only a rig with CAN drives

            drives = _opened("can", f"{c['interface']} {c['channel']}", lambda: Cia402Chain.open(
                c["interface"], c["channel"], nodes, **cia402_options))
        return RigIO(rig, board, chain, drives)
    except BaseException:
        for link in links:
            link.close()
        raise


def _opened(link: str, address: str, open_link):
    """open_link(), its failure to open as LinkOpenError (the innermost system error's words:
    pyserial and python-can wrap them in messages of their own)."""
    try:
        return open_link()
    except Exception as exc:
        if not isinstance(exc, OSError | _can_error()):
            raise
        raise LinkOpenError(link, address, _reason(exc)) from exc


def _can_error() -> type:
    """python-can's error class, when python-can is loaded (only a CAN link loads it)."""
    can = sys.modules.get("can")
    return can.CanError if can is not None else OSError


def _reason(exc: BaseException) -> str:
    reason, e = str(exc), exc
    while e is not None:
        if isinstance(e, OSError) and e.errno:
            reason = os.strerror(e.errno)
        e = e.__cause__ or e.__context__
    return reason

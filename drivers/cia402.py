"""Host driver of CiA-402 drives on CAN (python-can + canopen): set-up by SDO, torque by PDO.

Any python-can bus carries it: `virtual` within one process, `remote` (python-can-remote,
through `RemoteBus`, whose periodic tasks work) to the stand-in process, `socketcan` on a
rig. Set-up (`configure_torque_mode`, `servo`, `alarms`, `clear_alarms`) uses SDO, an SDO
round trip (~0.2 ms to the stand-in, more on a loaded bus) being fine there and too slow for
the tick. Every tick `sync` sends each drive's
RPDO (controlword, target torque), then SYNC, and waits up to `pdo_timeout_s` for every
drive's TPDO (statusword, torque actual, position actual). The host's own heartbeat goes out
from a thread; the drives quick-stop by themselves if it, or SYNC, stops. Each drive's EMCY
(COB-ID 0x80 + node, canopen's EmcyConsumer) lands in its `DriveFeedback` as it arrives:
a nonzero error code is an alarm before (or without) the statusword saying fault. Servo off
is the CiA-402 Quick stop command (`quick_stop`); a drive already in fault is left as it is
(it makes no torque) and reported, not raised. Objects and PDO layout: docs/wire.md.
"""

import functools
import logging
import struct
import threading
import time
from dataclasses import dataclass

import can
import can_remote
import canopen
from can.broadcastmanager import ThreadBasedCyclicSendTask

from drivers.errors import DriverError, DriveTimeoutError
from drivers.transport import DriveChain

# (index, subindex, struct format) of every object the host uses.
OBJECTS = {
    "device_type": (0x1000, 0, "<L"), "heartbeat_consumer": (0x1016, 1, "<L"),
    "heartbeat_producer": (0x1017, 0, "<H"), "rpdo1_cob": (0x1400, 1, "<L"),
    "tpdo1_cob": (0x1800, 1, "<L"), "sync_timeout_ms": (0x2100, 0, "<H"),
    "error_code": (0x603F, 0, "<H"), "abort_option": (0x6007, 0, "<h"),
    "controlword": (0x6040, 0, "<H"), "statusword": (0x6041, 0, "<H"),
    "quick_stop_option": (0x605A, 0, "<h"),
    "mode": (0x6060, 0, "<b"), "mode_display": (0x6061, 0, "<b"),
    "target_torque": (0x6071, 0, "<h"), "max_torque": (0x6072, 0, "<H"),
    "rated_torque_mnm": (0x6076, 0, "<L"), "supported_modes": (0x6502, 0, "<L"),
}
RPDO_MAP = (0x60400010, 0x60710010)  # controlword, target torque
TPDO_MAP = (0x60410010, 0x60770010, 0x60640020)  # statusword, torque actual, position
RPDO = struct.Struct("<Hh")
TPDO = struct.Struct("<Hhi")
SYNC_TAG_SHIFT = 14  # statusword bits 14-15: low bits of the SYNC counter the TPDO answers
SYNC_COUNTER_MAX = 240  # 0x1019
MODE_BITS = {4: 1 << 3, 10: 1 << 9}  # 0x6502 bit per supported mode
SHUTDOWN, SWITCH_ON, ENABLE_OPERATION, DISABLE_VOLTAGE, FAULT_RESET = 0x06, 0x07, 0x0F, 0x00, 0x80
QUICK_STOP = 0x02  # controlword Quick stop: bit 1 (enable voltage) set, bit 2 clear
FAULTED = ("fault", "fault reaction active")  # no torque; only a fault reset leaves them
logger = logging.getLogger(__name__)
HOST_NODE_ID = 0x7F
# The receive thread's longest wait: it bounds how long disconnecting takes (canopen: 1 s).
NOTIFIER_CYCLE_S = 0.05


class RemoteBus(can_remote.RemoteBus):
    """python-can-remote's client bus with python-can's own thread-based periodic tasks.

    python-can-remote 0.3's periodic task cannot be modified: its `modify_data` stops the
    task on the server, then fails (TypeError) before starting it again, so canopen's
    `PdoMap.start()` followed by a change of a mapped value (`rpdo[1]["Controlword"].raw =
    ...`, which BaseNode402 does on every state change) raises and leaves the PDO unsent
    (docs/wire.md). Here a periodic message is sent by a thread of this process through
    `send`, whose one lock keeps it and every other message whole on the websocket."""

    def __init__(self, channel, **config):
        self._send_lock = threading.Lock()
        super().__init__(channel, **config)

    def send(self, msg, timeout=None):
        with self._send_lock:
            super().send(msg, timeout)

    def _send_periodic_internal(self, msgs, period, duration=None, autostart=True,
                                modifier_callback=None):
        return can.BusABC._send_periodic_internal(self, msgs, period, duration, autostart,
                                                  modifier_callback)


def state_of(statusword: int) -> str:
    """The CiA-402 state named by a statusword."""
    sw = statusword & 0x6F
    if sw & 0x4F == 0x40:
        return "switch on disabled"
    if sw & 0x4F == 0x08:
        return "fault"
    if sw & 0x4F == 0x0F:
        return "fault reaction active"
    return {0x21: "ready to switch on", 0x23: "switched on", 0x27: "operation enabled",
            0x07: "quick stop active"}.get(sw, "not ready to switch on")


@dataclass
class DriveFeedback:
    """One drive's TPDO, in the drive's own frame: torque N m, position in counts."""

    statusword: int = 0  # without the SYNC tag bits
    torque_nm: float = 0.0
    position_counts: int = 0
    received: int = 0  # TPDOs so far
    tag: int = -1  # SYNC counter (low 2 bits) the last TPDO answered
    emcy_code: int = 0  # error code of the latest EMCY (0: none, or an error reset since)
    emcy_register: int = 0  # its error register (0x1001)
    emcies: int = 0  # EMCYs so far, error resets included

    @property
    def alarm(self) -> bool:
        """Fault, fault reaction or quick stop active, or an EMCY with a nonzero error code
        not reset since (the EMCY comes when the drive detects the error: it can be ahead of
        the statusword, or the only sign of a warning)."""
        return self.emcy_code != 0 or state_of(self.statusword) in (
            "fault", "fault reaction active", "quick stop active")


class Cia402Chain(DriveChain):
    """CiA-402 drives addressed by node id (the rig description's `axis`)."""

    def __init__(self, network: canopen.Network, node_ids, mode: int = 10,
                 heartbeat_s: float = 0.1, consumer_timeout_s: float = 0.5,
                 sync_timeout_s: float = 0.1, pdo_timeout_s: float = 0.02,
                 sdo_timeout_s: float = 0.3, quick_stop_option: int = 0, name: str = "CAN"):
        if mode not in MODE_BITS:
            raise ValueError(f"mode must be 4 (profile torque) or 10 (cyclic synchronous "
                             f"torque), got {mode}")
        self.network = network
        self.mode = mode
        self.heartbeat_s = heartbeat_s
        self.consumer_timeout_s = consumer_timeout_s
        self.sync_timeout_s = sync_timeout_s
        self.pdo_timeout_s = pdo_timeout_s
        # 0x605A, written by configure_torque_mode: how a quick stop (the host's servo off, or
        # the drive's own on lost SYNC / heartbeat) ends. 0: torque off at once, as an NSK
        # drive's servo off (stop category 0); 2: braked to rest, then off (category 1).
        self.quick_stop_option = quick_stop_option
        self.name = name
        self.nodes = {}
        self.feedback = {}
        self.rated_nm = {}
        self.max_permille = {}
        self.last_heartbeat = {}
        self.stopped = {}  # node id -> the state servo(off) / quick_stop left it in
        self._cw = {}
        self._target = {}
        self._arrived = threading.Condition()
        self._sync_count = 0
        self._started = set()  # nodes this host has NMT-started: they answer SYNC
        self.stats = {"syncs": 0, "missed": 0}
        for node_id in node_ids:
            node = network.add_node(node_id)
            node.sdo.RESPONSE_TIMEOUT = sdo_timeout_s
            self.nodes[node_id] = node
            self.feedback[node_id] = DriveFeedback()
            self._cw[node_id] = DISABLE_VOLTAGE
            self._target[node_id] = 0
            network.subscribe(0x180 + node_id, self._on_tpdo)
            node.emcy.add_callback(functools.partial(self._on_emcy, node_id))
            node.nmt.add_heartbeat_callback(functools.partial(self._heard, node_id))
        beat = can.Message(arbitration_id=0x700 + HOST_NODE_ID, data=[0x05],
                           is_extended_id=False)
        self._heartbeat = ThreadBasedCyclicSendTask(network.bus, network.send_lock, beat,
                                                    heartbeat_s)

    @classmethod
    def open(cls, interface: str, channel: str, node_ids, **options) -> "Cia402Chain":
        """Connect to a python-can bus (virtual, remote, socketcan, ...) and the drives;
        `remote` is python-can-remote through `RemoteBus`."""
        bus = RemoteBus(channel) if interface == "remote" else can.Bus(interface=interface,
                                                                        channel=channel)
        network = canopen.Network(bus)
        network.NOTIFIER_CYCLE = NOTIFIER_CYCLE_S
        network.connect()
        return cls(network, node_ids, name=f"CAN {interface}:{channel}", **options)

    # -- SDO ------------------------------------------------------------------------------
    def read(self, axis: int, name: str) -> int:
        index, sub, fmt = OBJECTS[name]
        return struct.unpack(fmt, self._sdo(axis, name, lambda s: s.upload(index, sub)))[0]

    def write(self, axis: int, name: str, value: int):
        index, sub, fmt = OBJECTS[name]
        self._sdo(axis, name, lambda s: s.download(index, sub, struct.pack(fmt, value)))

    def _sdo(self, axis, name, call):
        try:
            return call(self.nodes[axis].sdo)
        except canopen.SdoCommunicationError as exc:
            raise DriveTimeoutError(f"node {axis}: no SDO answer for {name} on {self.name} "
                                    f"({exc})") from exc
        except canopen.SdoAbortedError as exc:
            raise DriverError(f"node {axis}: SDO {name} refused: {exc}") from exc

    def _map(self, axis: int, index: int) -> tuple[int, ...]:
        n = struct.unpack("<B", self._sdo(axis, "PDO map", lambda s: s.upload(index, 0)))[0]
        return tuple(struct.unpack("<L", self._sdo(axis, "PDO map",
                                                   lambda s, k=k: s.upload(index, k)))[0]
                     for k in range(1, n + 1))

    # -- DriveChain -----------------------------------------------------------------------
    def configure_torque_mode(self, axis: int) -> dict:
        """Check the drive and its fixed PDOs, set the torque mode, the watchdogs and the
        heartbeat, then NMT start; returns what it read back."""
        if self.read(axis, "device_type") & 0xFFFF != 402:
            raise DriverError(f"node {axis}: not a CiA-402 drive")
        if not self.read(axis, "supported_modes") & MODE_BITS[self.mode]:
            raise DriverError(f"node {axis}: mode {self.mode} not supported")
        if (self._map(axis, 0x1600) != RPDO_MAP or self._map(axis, 0x1A00) != TPDO_MAP
                or self.read(axis, "rpdo1_cob") != 0x200 + axis
                or self.read(axis, "tpdo1_cob") != 0x180 + axis):
            raise DriverError(f"node {axis}: PDO layout is not the one docs/wire.md expects")
        self.write(axis, "controlword", DISABLE_VOLTAGE)
        self._cw[axis] = DISABLE_VOLTAGE
        self.write(axis, "mode", self.mode)
        self.write(axis, "target_torque", 0)
        self.write(axis, "abort_option", 3)  # quick stop on a lost SYNC or heartbeat
        self.write(axis, "quick_stop_option", self.quick_stop_option)
        self.write(axis, "sync_timeout_ms", round(self.sync_timeout_s * 1000))
        self.write(axis, "heartbeat_consumer",
                   HOST_NODE_ID << 16 | round(self.consumer_timeout_s * 1000))
        self.write(axis, "heartbeat_producer", round(self.heartbeat_s * 1000))
        self.rated_nm[axis] = self.read(axis, "rated_torque_mnm") / 1000
        self.max_permille[axis] = self.read(axis, "max_torque")
        self.nodes[axis].nmt.send_command(0x01)  # NMT start: PDOs from now on
        self._started.add(axis)
        mode = self.read(axis, "mode_display")
        return {"torque_mode": mode in MODE_BITS, "mode_of_operation": mode,
                "rated_torque_nm": self.rated_nm[axis],
                "max_torque_permille": self.max_permille[axis],
                "quick_stop_option": self.read(axis, "quick_stop_option")}

    def set_torque_limit(self, axis: int, limit_nm: float):
        """0x6072: the drive never makes more than limit_nm (N m)."""
        permille = min(1000, max(0, round(limit_nm / self.rated_nm[axis] * 1000)))
        self.write(axis, "max_torque", permille)
        self.max_permille[axis] = permille

    def servo(self, axis: int, on: bool) -> str | None:
        """On: Shutdown, Switch on, Enable operation, each checked in the statusword (from
        quick stop active, Disable voltage first: a quick stop the host asked for ends there).
        Off: `quick_stop`; returns the state it left the drive in."""
        if not on:
            return self.quick_stop(axis)
        self._target[axis] = 0
        self.write(axis, "target_torque", 0)
        if state_of(self.read(axis, "statusword")) == "quick stop active":
            self._command(axis, DISABLE_VOLTAGE, ("switch on disabled",))
        for cw, want in ((SHUTDOWN, "ready to switch on"), (SWITCH_ON, "switched on"),
                         (ENABLE_OPERATION, "operation enabled")):
            self._command(axis, cw, (want,))
        self.stopped.pop(axis, None)
        return None

    def quick_stop(self, axis: int) -> str:
        """Target torque 0 and the Quick stop command (controlword 0x02), checked in the
        statusword: from operation enabled the drive goes to quick stop active and, when
        0x605A's stop is done, to switch on disabled (option 0: at once); from ready to
        switch on / switched on straight to switch on disabled. The RPDO carries 0x02 from
        then on, so no later tick can re-enable the drive.

        A drive in fault (or fault reaction active) is not commanded, since it makes no
        torque and Quick stop is no transition out of fault: it is logged and returned as
        "fault (0x....)", with its 0x603F, instead of raised. Returns the state reached;
        `stopped[axis]` keeps it."""
        self._target[axis] = 0
        state = state_of(self.read(axis, "statusword"))
        if state in FAULTED:
            code = self.read(axis, "error_code")
            state = f"{state} (0x{code:04X})"
            logger.warning("node %d: %s at quick stop; no torque, left as it is", axis, state)
            self._cw[axis] = DISABLE_VOLTAGE  # bit 7 low: no fault reset by the RPDO
        else:
            self.write(axis, "target_torque", 0)
            state = self._command(axis, QUICK_STOP, ("quick stop active", "switch on disabled"))
        self.stopped[axis] = state
        return state

    def wait_state(self, axis: int, want: tuple[str, ...], timeout_s: float) -> str:
        """Poll the statusword (SDO) until the drive is in one of `want`, at most timeout_s
        (wall clock); returns the last state read (the caller checks it)."""
        deadline = time.monotonic() + timeout_s
        while (state := state_of(self.read(axis, "statusword"))) not in want and \
                time.monotonic() < deadline:
            time.sleep(0.005)
        return state

    def _command(self, axis: int, cw: int, want: tuple[str, ...]) -> str:
        """Write a controlword (SDO, and the RPDO's from now on); the state the statusword
        shows must be one of `want`."""
        self.write(axis, "controlword", cw)
        self._cw[axis] = cw
        got = state_of(self.read(axis, "statusword"))
        if got not in want:
            expected = " or ".join(f"'{w}'" for w in want)
            raise DriverError(f"node {axis}: controlword 0x{cw:02X} left the drive in "
                              f"'{got}', expected {expected}")
        return got

    def alarms(self, axis: int) -> list[str]:
        """The drive's error code 0x603F as hex (e.g. '0x8130'), and 'heartbeat lost' when
        its heartbeat has been missing for three periods."""
        out = []
        code = self.read(axis, "error_code")
        if code:
            out.append(f"0x{code:04X}")
        emcy = self.feedback[axis].emcy_code
        if emcy and emcy != code:  # an EMCY the error code no longer shows
            out.append(f"EMCY 0x{emcy:04X}")
        seen = self.last_heartbeat.get(axis)
        if seen is not None and time.monotonic() - seen > 3 * self.heartbeat_s:
            out.append("heartbeat lost")
        return out

    def clear_alarms(self, axis: int):
        """Fault reset: bit 7 of the controlword from 0 to 1, leaving the drive disabled."""
        for cw in (DISABLE_VOLTAGE, FAULT_RESET, DISABLE_VOLTAGE):
            self.write(axis, "controlword", cw)
        self._cw[axis] = DISABLE_VOLTAGE
        if not self.read(axis, "error_code"):  # reset: the EMCY it answered is history too
            with self._arrived:
                self.feedback[axis].emcy_code = self.feedback[axis].emcy_register = 0

    # -- every tick -----------------------------------------------------------------------
    def set_torque(self, axis: int, tau_nm: float):
        """Target torque (N m, the drive's frame) sent with the next sync()."""
        rated = self.rated_nm[axis]
        limit = self.max_permille[axis]
        self._target[axis] = min(limit, max(-limit, round(tau_nm / rated * 1000)))

    def sync(self) -> dict[int, DriveFeedback]:
        """RPDOs, SYNC (with its counter), and the TPDO answering it from every drive that
        configure_torque_mode started; where one does not come within pdo_timeout_s the
        previous one stays (and the miss is counted). A drive that has never answered
        raises DriveTimeoutError."""
        for axis in self._started:
            self.network.send_message(0x200 + axis, RPDO.pack(self._cw[axis],
                                                              self._target[axis]))
        self._sync_count = self._sync_count % SYNC_COUNTER_MAX + 1
        tag = self._sync_count & 0x3
        self.network.sync.transmit(self._sync_count)
        self.stats["syncs"] += 1
        with self._arrived:
            done = self._arrived.wait_for(
                lambda: all(self.feedback[a].tag == tag for a in self._started),
                self.pdo_timeout_s)
        if not done:
            self.stats["missed"] += 1
            silent = [a for a in sorted(self._started) if not self.feedback[a].received]
            if silent:
                raise DriveTimeoutError(f"node(s) {silent}: no TPDO on {self.name} within "
                                        f"{self.pdo_timeout_s} s of SYNC (NMT started?)")
        return self.feedback

    def _heard(self, node_id: int, state: int):
        self.last_heartbeat[node_id] = time.monotonic()

    def _on_emcy(self, node_id: int, entry: canopen.emcy.EmcyError):
        """canopen's EMCY consumer callback (the network's receive thread)."""
        with self._arrived:
            fb = self.feedback[node_id]
            fb.emcies += 1
            reset = entry.code & 0xFF00 == 0  # 0x00xx: error reset / no error (CiA 301)
            fb.emcy_code = 0 if reset else entry.code
            fb.emcy_register = entry.register
        if not reset:
            logger.warning("node %d: EMCY %s, error register 0x%02X", node_id, entry,
                           entry.register)

    def _on_tpdo(self, can_id, data, timestamp):
        axis = can_id - 0x180
        sw, permille, pos = TPDO.unpack_from(data)
        with self._arrived:
            fb = self.feedback[axis]
            fb.statusword = sw & ~(0x3 << SYNC_TAG_SHIFT)
            fb.tag = sw >> SYNC_TAG_SHIFT
            fb.torque_nm = permille / 1000 * self.rated_nm.get(axis, 0.0)
            fb.position_counts = pos
            fb.received += 1
            self._arrived.notify_all()

    def close(self):
        self._heartbeat.stop()
        self.network.disconnect()

"""A CiA-402 servo drive on CAN, one per joint, as the stand-in models it.

CANopen services (CiA 301) come from the `canopen` library's LocalNode (SDO server, NMT
slave, heartbeat producer, EMCY producer); the drive profile (CiA 402) is here: the
controlword / statusword state machine, modes 4 (profile torque) and 10 (cyclic synchronous
torque), quick stop after 0x605A, fixed PDOs exchanged on SYNC, EMCY on every fault and
lost connection, the communication watchdogs, and the NMT states and resets where CiA 301
asks more than LocalNode does (no SDO or EMCY in stopped; power-on values on reset). The
object dictionary is in `firmware_sim/cia402_od.py` (and its EDS files) and docs/wire.md.
What happens on the drive (faults, lost SYNC, the end
of a quick stop) is also kept, in plant time, in `events` for the stand-in process to report.

Torque units on the bus are per mille of the motor's rated torque 0x6076, which the stand-in
sets to the motor's maximum torque (Table D-1), so 1000 = 88.2 N m on a shoulder.
"""

import collections
import math
import struct
import threading
import time

import canopen
from canopen.sdo import SdoAbortedError

from firmware_sim.cia402_od import build_dictionary
from firmware_sim.faults import FaultPlan

# CiA 402 states and their statusword (bit 9 remote always set).
NOT_READY, SWITCH_ON_DISABLED, READY, SWITCHED_ON, ENABLED, QUICK_STOP, FAULT = range(7)
STATUSWORD = {NOT_READY: 0x0200, SWITCH_ON_DISABLED: 0x0240, READY: 0x0231,
              SWITCHED_ON: 0x0233, ENABLED: 0x0237, QUICK_STOP: 0x0217, FAULT: 0x0208}
MODE_PROFILE_TORQUE = 4
MODE_CYCLIC_TORQUE = 10
SUPPORTED_MODES = (MODE_PROFILE_TORQUE, MODE_CYCLIC_TORQUE)

# EMCY / 0x603F codes (CiA 301 and 402 code ranges; the particular choices are CHOSEN).
EMCY_HEARTBEAT = 0x8130  # life guard or heartbeat error
EMCY_SYNC = 0x8100  # communication, generic: SYNC lost
EMCY_OVER_SPEED = 0x8400  # velocity speed controller
EMCY_EXTERNAL = 0x9000  # external error (an injected drive alarm)
EMCY_WARNING = 0x4310  # excess temperature drive: the injected `drive-emcy`'s default code
ERROR_REGISTER = {EMCY_HEARTBEAT: 0x11, EMCY_SYNC: 0x11, EMCY_OVER_SPEED: 0x01,
                  EMCY_EXTERNAL: 0x01, EMCY_WARNING: 0x09}

ABORT_VALUE_RANGE = 0x06090030
# Quick stop option codes 0x605A the stand-in implements (CiA 402; in a torque mode the
# "slow down ramp" of 1 / 5 is read as the torque demand ramped to zero at 0x6087, CHOSEN):
#   0 disable drive function: torque off at once, then switch on disabled
#   1 torque ramped to zero at 0x6087, then switch on disabled   (5: stays in quick stop)
#   2 braked to rest (QUICK_STOP_GAIN), then switch on disabled  (6: stays in quick stop)
QUICK_STOP_OPTIONS = (0, 1, 2, 5, 6)
QUICK_STOP_STAYS = (5, 6)  # these allow Enable operation back from quick stop active
EVENTS_KEPT = 256  # drive events kept for the stand-in process (oldest dropped)
RPDO = struct.Struct("<Hh")  # controlword, target torque
TPDO = struct.Struct("<Hhi")  # statusword, torque actual, position actual
STOPPED_RAD_S = 0.02  # a quick stop ends when the joint is this slow
# Quick stop brakes with tau = -K tau_max / qd_max * qd (CHOSEN K: a shoulder at full speed
# stops in about 0.1 s; stable at the plant's 1 ms tick, K tau_max / qd_max * T << J).
QUICK_STOP_GAIN = 5.0
# Statusword bits 14-15 (manufacturer specific) carry the low bits of the SYNC counter the
# TPDO answers, so the host can tell a late TPDO from the one it is waiting for.
SYNC_TAG_SHIFT = 14
WARNING_BIT = 1 << 7  # statusword: a warning is latched (0x603F), the drive runs on
FOLLOWS_TARGET_BIT = 1 << 12  # statusword in mode 10: the target torque is followed


class Cia402Drive:
    """One joint's CiA-402 drive: CANopen node, state machine, torque and watchdogs.

    The CAN side runs in the network's receive thread (SDO, NMT, RPDO, SYNC); the plant side
    (`torque`, `supervise`) in the stand-in's; one lock keeps them apart. SYNC and fault
    times are plant time (s); heartbeats are wall-clock, as they are on a real bus.
    """

    def __init__(self, node_id: int, tau_max: float, qd_max: float, counts_per_rev: int,
                 direction: int = 1, origin_counts: int = 0, faults: FaultPlan | None = None,
                 name: str = ""):
        self.node_id = node_id
        self.tau_max = tau_max
        self.qd_max = qd_max
        self.counts_per_rev = counts_per_rev
        self.direction = direction
        self.origin_counts = origin_counts
        self.faults = faults or FaultPlan()
        self.name = name
        self.node = canopen.LocalNode(node_id, build_dictionary(node_id, round(tau_max * 1000)))
        self.node.add_read_callback(self._on_read)
        self.node.add_write_callback(self._on_write)
        self._lock = threading.RLock()
        self.heartbeat_consumer = 0  # 0x1016:1
        self._comm_lost = set()
        self._power_on_application()
        self._power_on_communication()
        self.torque_actual = 0.0  # N m the motor makes (motor frame)
        self.position = 0  # counts, motor frame
        self.qd = 0.0  # rad/s, motor frame
        self.t = 0.0  # plant time of the last supervise
        self._hb_silenced = False
        self.syncs = 0
        # Faults, lost connections, quick stops and their end, each a dict with its plant
        # time `t`: the stand-in process drains them into its events file (server.py).
        self.events = collections.deque(maxlen=EVENTS_KEPT)

    def _power_on_application(self):
        """The drive profile's objects (0x2000-0x9FFF), the state machine and the latched
        errors at their power-on values, the dictionary's defaults: at power-on and on NMT
        reset node."""
        od = self.node.object_dictionary
        self.state = SWITCH_ON_DISABLED  # not ready to switch on passes at once
        self.mode = od[0x6060].default
        self.controlword = od[0x6040].default
        self.target = od[0x6071].default  # per mille, applied
        self._rpdo = None  # (controlword, target) received, applied at the next SYNC
        self.max_torque = od[0x6072].default
        self.torque_slope = od[0x6087].default
        self.sync_timeout_ms = od[0x2100].default
        self.abort_option = od[0x6007].default
        self.quick_stop_option = od[0x605A].default
        self._qs_demand = 0.0  # per mille: the torque ramp of quick stop options 1 and 5
        self.error_code = od[0x603F].default
        self.error_register = od[0x1001].default
        self.warning = False  # statusword bit 7: an error latched that did not stop the drive
        self.demand = 0.0  # per mille, after the profile ramp

    def _power_on_communication(self):
        """The communication objects (0x1000-0x1FFF) at their power-on values, every value
        written to them by SDO forgotten (0x1017 producer heartbeat 0: none; 0x1016 consumer
        off), and the communication watchdogs idle: at power-on, on NMT reset node and on
        reset communication."""
        for index in [i for i in self.node.data_store if i < 0x2000]:
            del self.node.data_store[index]
        self._consume_heartbeat(self.node.object_dictionary[0x1016][1].default)
        self.last_sync_t: float | None = None  # plant time of the last SYNC watched
        self.last_heartbeat: float | None = None  # monotonic s
        self._comm_lost.clear()

    # -- CAN side -------------------------------------------------------------------------
    def attach(self, network: canopen.Network):
        """Put the drive on a network; it boots into NMT pre-operational."""
        network.add_node(self.node)
        # CiA 301: a node in NMT stopped takes part in NMT and heartbeat only, so its SDO
        # server goes behind the NMT state (canopen's answers in every state).
        network.unsubscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
        network.subscribe(self.node.sdo.rx_cobid, self._on_sdo)
        network.subscribe(0x200 + self.node_id, self._on_rpdo)
        network.subscribe(0x80, self._on_sync)
        network.subscribe(0, self._on_nmt)
        self._boot()

    def _boot(self):
        self.node.nmt.send_command(0x81)  # INITIALISING: sends the boot-up message
        self.node.nmt.send_command(0x80)  # PRE-OPERATIONAL: starts the heartbeat (0x1017)

    def _on_nmt(self, can_id, data, timestamp):
        """After canopen's NMT slave took the command: any NMT command restarts the SYNC
        watch (from the next SYNC in operational); reset node (0x81) restores every object's
        power-on value, reset communication (0x82) those of 0x1000-0x1FFF; both boot again."""
        cmd, node = struct.unpack_from("BB", data)
        if node not in (0, self.node_id):
            return
        with self._lock:
            self.last_sync_t = None
            if cmd == 0x81:
                self.node.data_store.clear()
                self._power_on_application()
            if cmd in (0x81, 0x82):
                self._power_on_communication()
        if cmd in (0x81, 0x82):
            self._boot()

    def _on_sdo(self, can_id, data, timestamp):
        if self.node.nmt.state != "STOPPED":
            self.node.sdo.on_request(can_id, data, timestamp)

    def _send_emcy(self, code: int, register: int):
        """An EMCY (code 0: error reset), unless NMT stopped, where a node sends none."""
        if self.node.nmt.state != "STOPPED":
            self.node.emcy.send(code, register)

    def _operational(self) -> bool:
        return self.node.nmt.state == "OPERATIONAL"

    def _on_rpdo(self, can_id, data, timestamp):
        if self._operational() and len(data) >= RPDO.size:
            self._rpdo = RPDO.unpack_from(data)

    def _on_sync(self, can_id, data, timestamp):
        if not self._operational():
            return
        with self._lock:
            self.syncs += 1
            self.last_sync_t = self.t
            self._comm_lost.discard(EMCY_SYNC)
            if self._rpdo is not None:
                cw, self.target = self._rpdo
                self._rpdo = None
                self._command(cw)
            tag = (data[0] if data else self.syncs) & 0x3
            pdo = TPDO.pack(self.statusword | tag << SYNC_TAG_SHIFT, self._torque_permille(),
                            _int32(self.position))
        self.node.network.send_message(0x180 + self.node_id, pdo)

    def heard_heartbeat(self, can_id, data, timestamp):
        """The host's heartbeat (subscribed for the configured consumer node)."""
        if not self._hb_silenced:
            self.last_heartbeat = time.monotonic()
            self._comm_lost.discard(EMCY_HEARTBEAT)

    def _on_read(self, index, subindex, od):
        with self._lock:
            live = {0x1001: self.error_register, 0x603F: self.error_code,
                    0x6040: self.controlword, 0x6041: self.statusword, 0x6060: self.mode,
                    0x6061: self.mode, 0x6064: _int32(self.position),
                    0x6071: self.target, 0x6072: self.max_torque,
                    0x6077: self._torque_permille(), 0x6087: self.torque_slope,
                    0x2100: self.sync_timeout_ms, 0x6007: self.abort_option,
                    0x605A: self.quick_stop_option}
            if index == 0x1016 and subindex == 1:
                return self.heartbeat_consumer
            return live.get(index)

    def _on_write(self, index, subindex, od, data):
        value = od.decode_raw(data)
        with self._lock:
            if index == 0x6040:
                self._command(value)
            elif index == 0x6060:
                if value not in SUPPORTED_MODES:
                    raise SdoAbortedError(ABORT_VALUE_RANGE)
                self.mode = value
            elif index == 0x6071:
                self.target = value
            elif index == 0x6072:
                if value > 1000:
                    raise SdoAbortedError(ABORT_VALUE_RANGE)
                self.max_torque = value
            elif index == 0x6087:
                self.torque_slope = value
            elif index == 0x2100:
                self.sync_timeout_ms = value
            elif index == 0x6007:
                if not 0 <= value <= 3:
                    raise SdoAbortedError(ABORT_VALUE_RANGE)
                self.abort_option = value
            elif index == 0x605A:
                if value not in QUICK_STOP_OPTIONS:
                    raise SdoAbortedError(ABORT_VALUE_RANGE)
                self.quick_stop_option = value
            elif index == 0x1016 and subindex == 1:
                self._consume_heartbeat(value)

    def _consume_heartbeat(self, value: int):
        old = (self.heartbeat_consumer >> 16) & 0x7F
        if old and self.heartbeat_consumer & 0xFFFF:
            self.node.network.unsubscribe(0x700 + old, self.heard_heartbeat)
        self.heartbeat_consumer = value
        self.last_heartbeat = None  # monitoring starts with the first heartbeat
        producer, ms = (value >> 16) & 0x7F, value & 0xFFFF
        if producer and ms:
            self.node.network.subscribe(0x700 + producer, self.heard_heartbeat)

    # -- state machine --------------------------------------------------------------------
    @property
    def statusword(self) -> int:
        """The state's statusword, with bit 7 (warning) while a warning is latched and bit 12
        in cyclic synchronous torque mode while operation is enabled: the drive follows the
        target torque (CiA 402 cst: "target torque used as input to the torque loop")."""
        sw = STATUSWORD[self.state]
        if self.warning:
            sw |= WARNING_BIT
        if self.state == ENABLED and self.mode == MODE_CYCLIC_TORQUE:
            sw |= FOLLOWS_TARGET_BIT
        return sw

    @property
    def alarm_output(self) -> bool:
        """The drive's fault relay (wired to an I/O bridge status bit like an NSK's)."""
        return self.state == FAULT

    def _command(self, cw: int, cause: str = "controlword"):
        """Apply a controlword (CiA 402 transitions; fault reset on bit 7's rising edge)."""
        rising_reset = bool(cw & 0x80) and not self.controlword & 0x80
        self.controlword = cw
        s = self.state
        if rising_reset:
            latched = self.error_code
            self.error_code = self.error_register = 0
            self.warning = False
            self._comm_lost.clear()
            if s == FAULT:
                self.state = SWITCH_ON_DISABLED
            if s == FAULT or latched:
                self._send_emcy(0, 0)  # EMCY 0x0000: no error any more (CiA 301)
            return
        if cw & 0x80:
            return
        if cw & 0x02 == 0:  # disable voltage
            if s in (READY, SWITCHED_ON, ENABLED, QUICK_STOP):
                self.state = SWITCH_ON_DISABLED
        elif cw & 0x04 == 0:  # quick stop
            if s == ENABLED:
                self._quick_stop(cause)
            elif s in (READY, SWITCHED_ON):
                self.state = SWITCH_ON_DISABLED
        elif cw & 0x01 == 0:  # shutdown
            if s in (SWITCH_ON_DISABLED, SWITCHED_ON, ENABLED):
                self.state = READY
        elif cw & 0x08 == 0:  # switch on / disable operation
            if s in (READY, ENABLED):
                self.state = SWITCHED_ON
        elif s in (READY, SWITCHED_ON) or (s == QUICK_STOP
                                           and self.quick_stop_option in QUICK_STOP_STAYS):
            self.state = ENABLED  # switch on + enable operation; from quick stop: 0x605A 5, 6
            self.demand = 0.0
            self.last_sync_t = None  # SYNC watched from the first one in operation enabled

    def _quick_stop(self, cause: str):
        """Operation enabled -> quick stop active; 0x605A says how it ends (option 0: at once
        switch on disabled, no torque)."""
        option = self.quick_stop_option
        self._qs_demand = self.torque_actual / self.tau_max * 1000  # option 1's ramp start
        self.state = SWITCH_ON_DISABLED if option == 0 else QUICK_STOP
        self._event("can_quick_stop", cause=cause, option=option,
                    state="switch on disabled" if option == 0 else "quick stop active")

    def _event(self, kind: str, **fields):
        self.events.append({"event": kind, "node": self.node_id, "joint": self.name,
                            "t": self.t, **fields})

    def fault(self, code: int):
        """Enter Fault (torque off), latch the error code, send EMCY."""
        with self._lock:
            if self.state == FAULT:
                return
            self.state = FAULT
            self.error_code = code
            self.error_register = ERROR_REGISTER.get(code, 0x01)
            self._event("can_fault", code=code)
        self._send_emcy(code, self.error_register)

    def warn(self, code: int):
        """An EMCY without a change of state (a warning: the drive runs on); 0x603F latches it
        until a fault reset."""
        with self._lock:
            self.error_code = code
            self.error_register = ERROR_REGISTER.get(code, 0x01)
            self.warning = True
            self._event("can_emcy", code=code)
        self._send_emcy(code, self.error_register)

    def _communication_lost(self, code: int):
        """0x6007's reaction to a lost SYNC or heartbeat: 1 fault, 2 disable voltage,
        3 quick stop (0: none). The EMCY goes out in every case."""
        self._comm_lost.add(code)
        what = "can_sync_lost" if code == EMCY_SYNC else "can_heartbeat_lost"
        if code == EMCY_SYNC:
            self._event(what, code=code, last_sync_t=self.last_sync_t,
                        timeout_s=self.sync_timeout_ms / 1000, abort_option=self.abort_option)
        else:  # the heartbeat is watched on the wall clock: no plant time to give
            self._event(what, code=code, abort_option=self.abort_option)
        if self.abort_option == 1:
            self.fault(code)
            return
        self.error_code = code
        self.error_register = ERROR_REGISTER[code]
        if self.abort_option == 0:  # no reaction: the drive runs on, warning
            self.warning = True
        elif self.abort_option == 2 and self.state in (READY, SWITCHED_ON, ENABLED):
            self.state = SWITCH_ON_DISABLED
        elif self.abort_option == 3:
            self._command(0x02, cause=what)
        self._send_emcy(code, self.error_register)

    # -- plant side -----------------------------------------------------------------------
    def _torque_permille(self) -> int:
        return round(self.torque_actual / self.tau_max * 1000)

    def torque(self) -> float:
        """Torque (N m, motor frame) the drive makes over the next plant step."""
        with self._lock:
            limit = self.max_torque / 1000 * self.tau_max
            if self.mode == MODE_CYCLIC_TORQUE:  # the target of the last SYNC, as it is
                self.demand = float(max(-self.max_torque, min(self.max_torque, self.target)))
            if self.state == ENABLED and self.mode in SUPPORTED_MODES:
                tau = self.demand / 1000 * self.tau_max
            elif self.state == QUICK_STOP and self.quick_stop_option in (1, 5):
                tau = self._qs_demand / 1000 * self.tau_max  # ramping down to zero
            elif self.state == QUICK_STOP:
                tau = -QUICK_STOP_GAIN * self.tau_max / self.qd_max * self.qd  # brake to rest
            else:
                tau = 0.0
            self.torque_actual = max(-limit, min(limit, tau))
            return self.torque_actual

    def supervise(self, t: float, q: float, qd: float, dt: float):
        """After a plant step of dt s ending at plant time t, with the joint at q rad and
        qd rad/s (joint frame): position, ramps, faults and the communication watchdogs."""
        emcy = []
        with self._lock:
            self.t = t
            self.qd = self.direction * qd
            self.position = self.origin_counts + self.direction * math.floor(
                q * self.counts_per_rev / (2 * math.pi) + 0.5)
            self.position += sum(int(f.value) for f in
                                 self.faults.active("encoder-glitch", t, self.name))
            if self.mode == MODE_PROFILE_TORQUE:  # towards the target at 0x6087
                target = max(-self.max_torque, min(self.max_torque, self.target))
                step = self.torque_slope * dt
                self.demand += max(-step, min(step, target - self.demand))
            if self.state == QUICK_STOP:
                self._quick_stopping(qd, dt)
            if abs(qd) > self.qd_max and self.state != FAULT:
                emcy.append(EMCY_OVER_SPEED)
            self._inject(t)
            # SYNC is watched only where it drives the torque, so a disabled or
            # pre-operational node owes no SYNC-lost EMCY: in operation enabled, from the
            # first SYNC taken in NMT operational since the last NMT command.
            if (self.last_sync_t is not None and EMCY_SYNC not in self._comm_lost
                    and self.state == ENABLED
                    and t - self.last_sync_t > self.sync_timeout_ms / 1000):
                self._communication_lost(EMCY_SYNC)
            ms = self.heartbeat_consumer & 0xFFFF
            if (ms and self.last_heartbeat is not None and EMCY_HEARTBEAT not in self._comm_lost
                    and time.monotonic() - self.last_heartbeat > ms / 1000):
                self._communication_lost(EMCY_HEARTBEAT)
        for code in emcy:
            self.fault(code)

    def _inject(self, t: float):
        if self.faults.active("heartbeat-loss", t, self.name):
            if not self._hb_silenced:
                self._hb_silenced = True
                self.node.nmt.stop_heartbeat()
        elif self._hb_silenced:
            self._hb_silenced = False
            self.node.nmt.start_heartbeat(self.node.sdo[0x1017].raw)
        if self.faults.fire_once("drive-alarm", t, self.name):
            self.fault(EMCY_EXTERNAL)
        for f in self.faults.fire_once("drive-emcy", t, self.name):
            self.warn(int(f.value))

    def _quick_stopping(self, qd: float, dt: float):
        """One plant step of quick stop active: option 1 / 5 ramp the torque to zero at
        0x6087, 2 / 6 brake until the joint is below STOPPED_RAD_S; 1 and 2 then go to switch
        on disabled, 5 and 6 stay (with no torque once stopped)."""
        option = self.quick_stop_option
        if option in (1, 5):
            step = self.torque_slope * dt
            self._qs_demand -= max(-step, min(step, self._qs_demand))
            done = self._qs_demand == 0.0
        else:
            done = abs(qd) < STOPPED_RAD_S
        if done and option not in QUICK_STOP_STAYS:
            self.state = SWITCH_ON_DISABLED
            self._event("can_quick_stop_done", state="switch on disabled", qd=qd)


def _int32(value: int) -> int:
    return (value + (1 << 31)) % (1 << 32) - (1 << 31)

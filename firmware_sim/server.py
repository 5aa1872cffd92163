"""The stand-in as its own process: the rig's hardware on real links, running free.

It owns two pty pairs (the NSK drive chain's RS-232C line and the I/O bridge's serial link)
and, when any joint is on a CiA-402 drive, a python-can-remote server on 127.0.0.1 that puts
remote clients on the drives' virtual CAN bus (this kernel has no vcan, and python-can's
virtual bus does not cross processes). The plant advances on the stand-in's own clock, one
period per tick in real time; when the host is late the plant runs on with the torque it
last had, and the bridge's watchdog zeroes the DACs when host frames stop.

With an events file (`LinkConfig.events_path`, or the environment variable HIL_SIM_EVENTS
for `hil sim`), it writes one JSON line per event, every time in plant time (the stand-in's
own clock, which a stall of the machine stops along with the plant, so the figures do not
depend on the VM's timing): the bridge watchdog's trips with the last good host frame before
them, the plant's state at fixed plant times after a trip, the CiA-402 drives' faults, lost
SYNC / heartbeat and quick stops, the NSK drives' servo switching and the DACs going to zero
(StandIn.log_outputs), the run's tick 0 and each injected fault as it begins, and a summary
at exit. docs/wire.md lists them. The in-process stand-in of a lockstep run writes the same
servo and DAC events to HIL_SIM_EVENTS (hil.standin.open_lockstep).

The control socket (a UDP port on 127.0.0.1, `control` in the connection) takes JSON
datagrams from the host. `{"op": "pose"}` is answered to its sender with the plant's own
time, joint angles and speeds (the stand-in's ground truth). `{"op": "run_start", "seq": U,
"host_seq": S, "period_s": T}` says a run's tick 0 read the I/O bridge's up frame U and
wrote host frame S (without S: the one after the frame U answered, which a stale U makes
early) and its ticks are T apart: the faults on the `run` clock then count the run's time in
host frames (one per tick) from S, not in plant time, so a loop that skips deadlines keeps
its faults on its ticks, and each host frame is answered with the faults due by then
(StandIn.answer). The mark is exact however late the datagram comes (the frames are counted
by their seq; a fault due before it came begins when it comes). The mark of another run
(another U) starts the faults again on its clock. Each fault's beginning is reported with
the seq of the first up frame sent after it and its number after U (`frames`), which the
run's trace (`rig.seq`) turns into the tick that read it.
"""

import contextlib
import json
import math
import os
import select
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np

from firmware_sim.board import N_DAC, StandIn, StandInConfig
from firmware_sim.bridge import BridgeDevice
from firmware_sim.links import ChainFaults, PtyLine

# Behind real time by more than this, the clock is re-anchored instead of caught up in a burst
# (the plant then loses that time; counted in `lost_s`).
MAX_CATCH_UP_S = 0.1
EVENTS_ENV = "HIL_SIM_EVENTS"  # `hil sim`'s events file when LinkConfig.events_path is None
# Plant time (s) after a watchdog trip at which the DACs, torques and joint speeds are
# reported: long enough for the joints to coast to rest on their friction.
AFTER_TRIP_S = (0.5, 1.0, 2.0, 3.0)
REST_RAD_S = 1e-3  # every |qd| below this: the plant is at rest
SEQ_SPAN = 1 << 16  # the bridge's up frame seq wraps here
CONTROL_HOST = "127.0.0.1"  # the control socket's address: the host is on this machine


class EventLog:
    """One JSON line per event, each written whole with one write() on an append-only file,
    so a reader polling the file never needs to wait for the writer to finish (it takes the
    lines that end in a newline)."""

    def __init__(self, path: str):
        self.path = path
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_APPEND, 0o644)

    def write(self, event: dict):
        os.write(self._fd, (json.dumps(event) + "\n").encode())

    def close(self):
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def read_events(path: str) -> list[dict]:
    """The whole lines of an events file written so far."""
    with open(path) as f:
        return [json.loads(line) for line in f if line.endswith("\n")]


@dataclass(frozen=True)
class LinkConfig:
    """How the stand-in process presents the rig: tick, watchdog, link timing, CAN server."""

    period_s: float = 1e-3  # the plant's tick (the control period or shorter)
    watchdog_s: float = 0.05  # bridge: DACs to zero after this long without a host frame
    bridge_baudrate: int | None = None  # None: no byte time modelled
    bridge_latency_s: float = 0.0
    chain_baudrate: int | None = None
    chain_latency_s: float = 0.0
    can_host: str = "127.0.0.1"
    can_port: int = 0  # 0: any free port
    events_path: str | None = None  # JSON lines of events in plant time (None: $HIL_SIM_EVENTS)


class StandInServer:
    """The stand-in with its links; `run(stop)` is the free-running loop."""

    def __init__(self, config: StandInConfig, links: LinkConfig | None = None):
        self.links = links or LinkConfig()
        if self.links.period_s <= 0:
            raise ValueError(f"period_s must be > 0, got {self.links.period_s}")
        self.standin = StandIn(config, period_s=self.links.period_s)
        s = self.standin
        self.bridge = BridgeDevice(self.links.watchdog_s, s.faults, config.seed)
        self.bridge_line = PtyLine(self.links.bridge_baudrate, self.links.bridge_latency_s)
        self.chain_line = None
        if s.chain is not None:
            self.chain_line = PtyLine(self.links.chain_baudrate, self.links.chain_latency_s)
            self._chain_faults = ChainFaults(s.faults, lambda: s.plant.t, config.seed + 1)
        self.can_server = None
        if s.can_network is not None:
            from firmware_sim.can_server import CanServer  # python-can: only with CAN drives

            self.can_server = CanServer(self.links.can_host, self.links.can_port,
                                           interface="virtual", channel=config.can_channel)
            self._can_thread = threading.Thread(target=self.can_server.serve_forever,
                                                name="can-remote", daemon=True)
            self._can_thread.start()
        s.set_dac(np.zeros(N_DAC, dtype=np.int64))
        # One tick at rest before the clock starts: the compiled plant loads on its first
        # call (a few hundred ms), which would otherwise be the first tick's.
        s.tick()
        self.ticks = 0
        self.late_ticks = 0  # ticks run behind their due time (caught up)
        self.lost_s = 0.0
        path = self.links.events_path or os.environ.get(EVENTS_ENV) or None
        self.events = EventLog(path) if path else None
        if self.events is not None:
            s.log_outputs(self.events.write)
        self._can_drives = s.cia402_drives
        self._trips_seen = self.bridge.trips
        self._after = None  # the watchdog trip being followed: what the plant did since
        self.control = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.control.bind((CONTROL_HOST, 0))
        self.control.setblocking(False)
        # Plant time (s) of the registers each up frame carried, by its seq (run_start).
        self._frame_t = np.full(SEQ_SPAN, np.nan)
        # The host frames received so far (not wrapped: their seq gaps counted) when each up
        # frame was sent, by its seq; -1: not sent.
        self._frame_host = np.full(SEQ_SPAN, -1, dtype=np.int64)
        self._host_frames = 0
        self._last_ack: int | None = None
        # What a tick makes goes out with the answer to the host's next frame: during a tick
        # the run's clock reads one frame ahead (_mark_run_start).
        self._ahead = 0
        self._replies = 0  # up frames sent, not wrapped
        self._start_reply = 0  # the number of the up frame the run's tick 0 read
        self.run_start: dict | None = None  # the run's tick 0, once marked
        # Each injected fault's beginning: {index, fault, t, run_t, seq}, seq once a frame went.
        self.fault_reports: list[dict] = []
        self._unreported = set(range(len(config.faults)))

    def connection(self) -> dict:
        """Everything a host needs to connect (the JSON line `hil sim` prints)."""
        s = self.standin
        info = {
            "pid": os.getpid(),
            "period_s": self.links.period_s,
            "bridge": {"port": self.bridge_line.path, "watchdog_s": self.links.watchdog_s,
                       "baudrate": self.links.bridge_baudrate,
                       "latency_s": self.links.bridge_latency_s},
            "nsk_chain": None,
            "can": None,
            "faults": [f.to_text() for f in s.config.faults],
        }
        if self.chain_line is not None:
            info["nsk_chain"] = {"port": self.chain_line.path, "axes": sorted(s.chain.drives),
                                 "baudrate": self.links.chain_baudrate,
                                 "latency_s": self.links.chain_latency_s}
        if self.can_server is not None:
            host, port = self.can_server.server_address[:2]
            info["can"] = {"interface": "remote", "channel": f"ws://{host}:{port}/",
                           "host": host, "port": port,
                           "nodes": sorted(w.axis for w in s.config.joints
                                           if w.drive == "cia402")}
        host, port = self.control.getsockname()[:2]
        info["control"] = {"host": host, "port": port, "fault_clock": s.config.fault_clock}
        if self.events is not None:
            info["events"] = self.events.path
        return info

    def run(self, stop: threading.Event):
        """Run the rig in real time until `stop` is set."""
        period = self.links.period_s
        lines = [ln for ln in (self.bridge_line, self.chain_line) if ln is not None]
        fds = [ln.master for ln in lines]
        self._next_tick = time.monotonic() + period
        if self.events is not None:
            self.events.write({"event": "start", "t": self.standin.plant.t, "period_s": period,
                               "watchdog_s": self.bridge.watchdog_s, "pid": os.getpid()})
        while not stop.is_set():
            now = time.monotonic()
            wake = min([self._next_tick] + [d for d in (ln.next_due() for ln in lines) if d])
            if wake > now:
                select.select(fds, [], [], wake - now)
            self._serve(self._catch_up(behind_only=True))
            self._catch_up()

    def _catch_up(self, behind_only: bool = False) -> float:
        """Run every tick due by now; returns now (monotonic s). behind_only: only when more
        than a period behind (a stall of this process), otherwise nothing.

        After a stall the ticks due run before the host is answered (here and before each
        answer): the answers then carry the plant at the time they are given, as those of a
        board whose clock never stopped (answered first, they would carry the plant of
        before the stall, and the ticks caught up after them would reach the host as a
        burst of motion in a few of its periods)."""
        period = self.links.period_s
        now = time.monotonic()
        if behind_only and now - self._next_tick <= period:
            return now
        if now - self._next_tick > MAX_CATCH_UP_S:
            self.lost_s += now - self._next_tick
            self._next_tick = now
        while now >= self._next_tick:
            if now - self._next_tick > period:
                self.late_ticks += 1
            self._tick()
            self._next_tick += period
        return now

    def _serve(self, now: float):
        s = self.standin
        data = self.bridge_line.receive(now)
        if data:
            good = self.bridge.receive(data, s.plant.t)
            if good:  # the host's frames, the ones it sent and this one lost included
                ack = self.bridge.ack
                self._host_frames += 1 if self._last_ack is None else (
                    (ack - self._last_ack) % SEQ_SPAN)
                self._last_ack = ack
            for codes in good:
                self._catch_up(behind_only=True)
                s.set_dac(codes)
                if self._unreported and s.faults.origin_s is not None:
                    self._begun()
                last = s.answer()
                self.bridge_line.send(self.bridge.reply(last.counters, last.adc, last.status,
                                                        s.plant.t), now)
                self._frame_t[self.bridge.seq] = s.plant.t  # the registers' latch time
                self._frame_host[self.bridge.seq] = self._host_frames
                self._replies += 1
                if self.fault_reports and self.fault_reports[-1]["seq"] is None:
                    self._frame_went(self.bridge.seq)
        self.bridge_line.flush(now)
        if self.chain_line is not None:
            data = self.chain_line.receive(now)
            if data:
                self.chain_line.send(self._chain_faults(s.chain.receive(data)), now)
            self.chain_line.flush(now)

    def _control(self):
        """Take the host's datagrams on the control socket (module docstring)."""
        while True:
            try:
                data, sender = self.control.recvfrom(4096)
            except BlockingIOError:
                return
            try:
                msg = json.loads(data)
                if msg.get("op") == "pose":
                    self._send_pose(sender)
                    continue
                seq = int(msg["seq"]) % SEQ_SPAN if msg.get("op") == "run_start" else None
                period = float(msg.get("period_s", self.links.period_s))
                host_seq = None if msg.get("host_seq") is None else int(msg["host_seq"])
            except (ValueError, TypeError, KeyError, AttributeError):
                seq = None
            if seq is None or not period > 0 or (self.run_start is not None
                                                 and self.run_start["seq"] == seq):
                continue  # not a mark, or this run's again
            self._mark_run_start(seq, period, host_seq)

    def _send_pose(self, sender):
        """The plant's own state, answered to whoever asked: the stand-in's ground truth
        (plant time t s, q rad, qd rad/s, [arm, joint]), for a check of the host's angles."""
        p = self.standin.plant
        reply = {"t": p.t, "q": p.q.tolist(), "qd": p.qd.tolist()}
        with contextlib.suppress(OSError):  # the asker went away: nobody to tell
            self.control.sendto(json.dumps(reply).encode(), sender)

    def _mark_run_start(self, seq: int, period: float, host_seq: int | None):
        """A run's tick 0 read up frame `seq` and wrote host frame `host_seq` (None: the
        one after the frame `seq` answered); its ticks are `period` s apart."""
        s = self.standin
        if host_seq is not None:  # its number: from the last frame's, back or on (signed)
            offset = (host_seq - (self._last_ack or 0)) % SEQ_SPAN
            offset -= SEQ_SPAN if offset >= SEQ_SPAN // 2 else 0
            before, exact = self._host_frames + offset - 1, self._last_ack is not None
        else:  # tick 0 read an answer to the frame before its own (a stale one: earlier)
            before = int(self._frame_host[seq])
            exact = before >= 0
            if not exact:  # a frame this stand-in never sent: count from now
                before = self._host_frames
        t0 = float(self._frame_t[seq])  # the registers tick 0 read: their plant time
        if math.isnan(t0):
            t0 = s.plant.t
        self._start_reply = self._replies - (self.bridge.seq - seq) % SEQ_SPAN
        if s.config.fault_clock == "run":  # a new run: its faults begin again
            # The run's time is its ticks, one host frame each, not the plant's: a loop that
            # skips deadlines stays on its own clock. The answer to host write n (the run's
            # tick n) is read at tick n + 1: that is its time on the run's clock; what a tick
            # after write n makes goes out with the answer to write n + 1 (`_ahead`).
            s.faults.follow(lambda: (self._host_frames - before + self._ahead) * period, t0)
            self._unreported = set(range(len(s.config.faults)))
        self.run_start = {"event": "run_start", "t": t0, "seq": seq, "host_seq": host_seq,
                          "exact": exact,
                          "period_s": period, "received_t": s.plant.t,
                          "fault_clock": s.config.fault_clock}
        if self.events is not None:
            self.events.write(self.run_start)

    def _begun(self):
        """The injected faults that have begun by now (after a tick, before an answer),
        reported once each."""
        plan = self.standin.faults
        mask = plan.active_mask(self.standin.plant.t)
        for i in sorted(k for k in self._unreported if mask >> k & 1):
            self._unreported.discard(i)
            t = self.standin.plant.t
            self.fault_reports.append({"event": "fault", "index": i,
                                       "fault": plan.faults[i].to_text(), "t": t,
                                       "run_t": plan.run_time(t), "seq": None,
                                       "frames": None})

    def _frame_went(self, seq: int):
        """Up frame `seq` is the first sent since these faults began: their report is whole
        (`frames`: up frames after the one the run's tick 0 read)."""
        for r in self.fault_reports:
            if r["seq"] is None:
                r["seq"], r["frames"] = seq, self._replies - self._start_reply
                if self.events is not None:
                    self.events.write(r)

    def _tick(self):
        s = self.standin
        self._control()  # once a tick: the mark is exact however late it is taken
        if self.bridge.watchdog(s.plant.t):
            s.set_dac(np.zeros(N_DAC, dtype=np.int64))
        self._ahead = 1
        s.tick()
        if self._unreported and s.faults.origin_s is not None:
            self._begun()
        self._ahead = 0
        self.ticks += 1
        if self.events is not None:
            self._report()

    def _report(self):
        """After a tick: the drives' events, a new watchdog trip, and the plant's state at
        AFTER_TRIP_S past the trip being followed (until a host frame clears it)."""
        s, b, log = self.standin, self.bridge, self.events
        t = s.plant.t
        for d in self._can_drives:
            while d.events:  # appended by the CAN thread too; deque pops are atomic
                log.write(d.events.popleft())
        a = self._after
        if a is not None and not b.tripped:  # a good host frame came: outputs live again
            log.write({"event": "watchdog_clear", "t": b.last_rx_t,
                       "since_trip_s": b.last_rx_t - a["trip_t"]})
            a = self._after = None
        if b.trips != self._trips_seen:  # zeroed before the tick just run
            self._trips_seen = b.trips
            log.write({"event": "watchdog_trip", "t": b.trip_t, "last_rx_t": b.last_rx_t,
                       "gap_s": b.trip_t - b.last_rx_t, "watchdog_s": b.watchdog_s,
                       "period_s": self.links.period_s, "trips": b.trips,
                       "dac": s.dac.tolist(), "qd": s.plant.qd.tolist(), "qd_t": t})
            a = self._after = {"trip_t": b.trip_t, "next": 0, "dac_max": 0, "tau_max": 0.0,
                               "rest": False}
        if a is None:
            return
        # The DACs held and the torques made over the tick just run.
        a["dac_max"] = max(a["dac_max"], int(np.abs(s.dac).max()))
        a["tau_max"] = max(a["tau_max"], float(np.abs(s.plant.tau).max()))
        since = t - a["trip_t"]
        qd = s.plant.qd
        if not a["rest"] and float(np.abs(qd).max()) < REST_RAD_S:
            a["rest"] = True
            log.write({"event": "plant_at_rest", "t": t, "since_trip_s": since,
                       "rest_rad_s": REST_RAD_S, "qd": qd.tolist()})
        while a["next"] < len(AFTER_TRIP_S) and since >= AFTER_TRIP_S[a["next"]] - 1e-9:
            log.write({"event": "after_trip", "t": t, "since_trip_s": since,
                       "dac": s.dac.tolist(), "dac_max_abs_since_trip": a["dac_max"],
                       "tau": s.plant.tau.tolist(), "tau_max_abs_since_trip": a["tau_max"],
                       "qd": qd.tolist(), "q": s.plant.q.tolist()})
            a["next"] += 1

    def close(self):
        self.control.close()
        if self.events is not None:
            for r in self.fault_reports:
                if r["seq"] is None:  # begun after the host's last frame
                    self.events.write(r)
            self.events.write({"event": "exit", "t": self.standin.plant.t, "ticks": self.ticks,
                               "late_ticks": self.late_ticks, "lost_s": self.lost_s,
                               "trips": self.bridge.trips})
            self.events.close()
            self.events = None
        if self.can_server is not None:
            self.can_server.shutdown()
            self.can_server.server_close()
            self._can_thread.join(timeout=2)
        self.standin.close()
        self.bridge_line.close()
        if self.chain_line is not None:
            self.chain_line.close()

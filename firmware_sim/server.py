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
SYNC / heartbeat and quick stops, and a summary at exit. docs/wire.md lists them.
"""

import json
import os
import select
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
from can_remote import RemoteServer

from firmware_sim.board import N_DAC, StandIn, StandInConfig
from firmware_sim.bridge import BridgeDevice
from firmware_sim.cia402 import Cia402Drive
from firmware_sim.links import ChainFaults, PtyLine

# Behind real time by more than this, the clock is re-anchored instead of caught up in a burst
# (the plant then loses that time; counted in `lost_s`).
MAX_CATCH_UP_S = 0.1
EVENTS_ENV = "HIL_SIM_EVENTS"  # `hil sim`'s events file when LinkConfig.events_path is None
# Plant time (s) after a watchdog trip at which the DACs, torques and joint speeds are
# reported: long enough for the joints to coast to rest on their friction.
AFTER_TRIP_S = (0.5, 1.0, 2.0, 3.0)
REST_RAD_S = 1e-3  # every |qd| below this: the plant is at rest


class CanServer(RemoteServer):
    """python-can-remote's server, quiet about a client that vanished: a killed host ends its
    connection with an OSError in can_remote's handler thread, which is expected here."""

    def handle_error(self, request, client_address):
        if not isinstance(sys.exc_info()[1], OSError):
            super().handle_error(request, client_address)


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
        self._can_drives = [d for d in s.drives.values() if isinstance(d, Cia402Drive)]
        self._trips_seen = self.bridge.trips
        self._after = None  # the watchdog trip being followed: what the plant did since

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
            for codes in self.bridge.receive(data, s.plant.t):
                self._catch_up(behind_only=True)
                s.set_dac(codes)
                last = s.last
                self.bridge_line.send(self.bridge.reply(last.counters, last.adc, last.status,
                                                        s.plant.t), now)
        self.bridge_line.flush(now)
        if self.chain_line is not None:
            data = self.chain_line.receive(now)
            if data:
                self.chain_line.send(self._chain_faults(s.chain.receive(data)), now)
            self.chain_line.flush(now)

    def _tick(self):
        s = self.standin
        if self.bridge.watchdog(s.plant.t):
            s.set_dac(np.zeros(N_DAC, dtype=np.int64))
        s.tick()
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
        if self.events is not None:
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

"""The stand-in as its own process: the rig's hardware on real links, running free.

It owns two pty pairs (the NSK drive chain's RS-232C line and the I/O bridge's serial link)
and, when any joint is on a CiA-402 drive, a python-can-remote server on 127.0.0.1 that puts
remote clients on the drives' virtual CAN bus (this kernel has no vcan, and python-can's
virtual bus does not cross processes). The plant advances on the stand-in's own clock, one
period per tick in real time; when the host is late the plant runs on with the torque it
last had, and the bridge's watchdog zeroes the DACs when host frames stop.
"""

import os
import select
import threading
import time
from dataclasses import dataclass

import numpy as np
from can_remote import RemoteServer

from firmware_sim.board import N_DAC, StandIn, StandInConfig
from firmware_sim.bridge import BridgeDevice
from firmware_sim.links import ChainFaults, PtyLine

# Behind real time by more than this, the clock is re-anchored instead of caught up in a burst
# (the plant then loses that time; counted in `lost_s`).
MAX_CATCH_UP_S = 0.1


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
            self.can_server = RemoteServer(self.links.can_host, self.links.can_port,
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
        return info

    def run(self, stop: threading.Event):
        """Run the rig in real time until `stop` is set."""
        period = self.links.period_s
        lines = [ln for ln in (self.bridge_line, self.chain_line) if ln is not None]
        fds = [ln.master for ln in lines]
        next_tick = time.monotonic() + period
        while not stop.is_set():
            now = time.monotonic()
            wake = min([next_tick] + [d for d in (ln.next_due() for ln in lines) if d])
            if wake > now:
                select.select(fds, [], [], wake - now)
                now = time.monotonic()
            self._serve(now)
            if now >= next_tick:
                if now - next_tick > MAX_CATCH_UP_S:
                    self.lost_s += now - next_tick
                    next_tick = now
                elif now - next_tick > period:
                    self.late_ticks += 1
                self._tick()
                next_tick += period

    def _serve(self, now: float):
        s = self.standin
        data = self.bridge_line.receive(now)
        if data:
            for codes in self.bridge.receive(data, s.plant.t):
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

    def close(self):
        if self.can_server is not None:
            self.can_server.shutdown()
            self.can_server.server_close()
            self._can_thread.join(timeout=2)
        self.standin.close()
        self.bridge_line.close()
        if self.chain_line is not None:
            self.chain_line.close()

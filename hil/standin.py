"""Starting the software stand-in of the rig: the only place in hil that imports firmware_sim.

The stand-in is wired the way the rig description says the real rig is wired, and it powers
up at the description's home pose (where the host clears the counters). In-process it is
stepped by the host (lockstep); `open_server` makes it the stand-in process's hardware on
ptys and a CAN server (`hil sim`); `SimProcess` starts `hil sim` as a child process.

Injected faults count on a clock (firmware_sim.faults.FAULT_CLOCKS): a run's faults on the
run's clock, from its tick 0, which the run marks through a fault clock: `LockstepFaultClock`
on the in-process stand-in (exact: the plant time of the registers tick 0 read), or
`SimFaultClock`, a datagram to the stand-in process's control socket naming the up frame
tick 0 read (firmware_sim.server).
"""

import dataclasses
import itertools
import json
import os
import select
import socket
import subprocess
import sys
import time
from pathlib import Path

from drivers.bridge import BridgeBoard
from drivers.nsk import NskChain
from drivers.rig import ARMS, RigDescription
from drivers.rig_io import RigIO
from drivers.transport import LockstepBoard, LockstepChain
from firmware_sim.board import AccelWiring, JointWiring, StandIn, StandInConfig
from firmware_sim.faults import FAULT_CLOCKS as FAULT_CLOCKS  # re-exported for hil.tools.sim
from firmware_sim.faults import FAULT_KINDS as FAULT_KINDS  # re-exported for hil.tools.sim
from firmware_sim.faults import Fault, parse_fault
from firmware_sim.links import bridge_line, chain_line
from firmware_sim.plant import PlantConfig, StringPayload
from firmware_sim.server import EVENTS_ENV, EventLog, StandInServer, read_events
from firmware_sim.server import LinkConfig as LinkConfig  # re-exported for hil.tools.sim
from hil.safety.processes import children_shielded


def standin_config(rig: RigDescription, plant: PlantConfig | None = None,
                   antialias_r_ohm: float = 1000.0, **options) -> StandInConfig:
    """A stand-in wired like `rig`; `antialias_r_ohm` is the resistor of the accelerometers'
    anti-aliasing filter (3.4.4: 1000 ohm = 118 Hz, 1559 ohm = 75.9 Hz with C = 0.1 uF);
    `options` set other StandInConfig fields (seed, noise, ...)."""
    joints = []
    for k, j in enumerate(sorted(rig.joints, key=lambda j: (ARMS.index(j.arm), j.joint))):
        joints.append(JointWiring(arm=ARMS.index(j.arm), joint=j.joint - 1,
                                  dac_channel=j.dac_channel, counter_channel=j.counter_channel,
                                  counts_per_rev=j.counts_per_rev, axis=j.axis,
                                  direction=j.direction, origin_counts=0x00F000 + 7919 * k,
                                  drive=j.drive))
    accels = [AccelWiring(arm=ARMS.index(a.arm), axis=a.axis, adc_channel=a.adc_channel,
                          sensor_type=a.sensor, radius=a.radius_m) for a in rig.accels]
    base = StandInConfig()
    # Keep the stand-in's own sensor offsets (the host does not know them: it calibrates).
    biases = [b.bias_g for b in base.accels] + [0.0] * max(0, len(accels) - len(base.accels))
    accels = [dataclasses.replace(a, bias_g=b) for a, b in zip(accels, biases, strict=False)]
    home = tuple(tuple(row) for row in rig.home_pose().tolist())
    plant = dataclasses.replace(plant or PlantConfig(), q0=home)
    if any(j.drive == "cia402" for j in rig.joints):
        # The virtual CAN bus is process-wide by channel name: one channel per stand-in.
        options.setdefault("can_channel", f"standin-{os.getpid()}-{next(_channels)}")
    return dataclasses.replace(base, plant=plant, joints=tuple(joints), accels=tuple(accels),
                               antialias_r_ohm=float(antialias_r_ohm), **options)


_channels = itertools.count()


def plant_config(friction: bool = True, extra_mass_kg=(0.0, 0.0),
                 payload: tuple[float, float, float] | None = None) -> PlantConfig:
    """The stand-in's plant from plain values: friction on/off, a point mass (kg) at each
    end-effector, and an elastic string between the end-effectors given as (stiffness N/m,
    damping N s/m, rest length m), or None."""
    return PlantConfig(friction=bool(friction),
                       extra_mass_kg=(float(extra_mass_kg[0]), float(extra_mass_kg[1])),
                       payload=None if payload is None else StringPayload(*map(float, payload)))


class LockstepFaultClock:
    """The run's clock of an in-process stand-in's faults (`open_lockstep(fault_clock=)`
    attaches it): `mark(seq)` at tick 0 (the registers that tick read were latched at the
    plant's present time: exact); every exchange with the board first publishes into the
    view given to `bind` (the trace's `sim.faults`) the faults active in the registers of
    the tick being run, bit i for fault i, so the record of every tick has them, a tick
    that faults before its step included. `faults`: their texts."""

    traced = True  # publishes sim.faults

    def __init__(self):
        self._standin = self._plan = self.view = None
        self.faults: tuple[str, ...] = ()

    def attach(self, standin: StandIn):
        self._standin, self._plan = standin, standin.faults
        self.faults = tuple(f.to_text() for f in self._plan.faults)

    def bind(self, view):
        self.view = view

    def mark(self, seq: int):
        self._standin.start_run_clock()

    def publish(self):
        if self.view is not None:
            self.view[0] = self._plan.active_mask(self._standin.plant.t)


class _FaultTracingBoard(LockstepBoard):
    """The lockstep board that shows a fault clock each tick's registers before the
    exchange replaces them (in a tick the exchange is the write, before the record)."""

    def __init__(self, standin: StandIn, clock: LockstepFaultClock):
        super().__init__(standin)
        self._clock = clock

    def _exchange(self, dac_codes):
        self._clock.publish()
        return super()._exchange(dac_codes)


def open_lockstep(rig: RigDescription, config: StandInConfig | None = None,
                  period_s: float = 1e-3, wire: bool = False,
                  fault_clock: LockstepFaultClock | None = None) -> tuple[RigIO, StandIn]:
    """The rig's drivers on a lockstep transport into a new in-process stand-in.

    wire=False: direct calls (fastest). wire=True: the NSK protocol and the bridge's frames
    on in-process byte streams, through the same host drivers as the stand-in process and
    the rig. Joints on CiA-402 drives always go over python-can's virtual bus. `fault_clock`
    (direct calls only) is attached to the stand-in and shown every tick's registers. With
    HIL_SIM_EVENTS set, the stand-in writes its servo and DAC events there (StandIn.log_outputs).
    """
    standin = StandIn(config or standin_config(rig), period_s=period_s)
    events = os.environ.get(EVENTS_ENV)
    if events:  # what reaches the drives, as `hil sim` reports it (firmware_sim.server)
        standin.log_outputs(EventLog(events).write)
    if wire:
        if fault_clock is not None:
            raise ValueError("a fault clock needs the direct-call board (wire=False)")
        board = BridgeBoard(bridge_line(standin))
        chain = NskChain(chain_line(standin)) if standin.chain is not None else None
    elif fault_clock is not None:
        fault_clock.attach(standin)
        board, chain = _FaultTracingBoard(standin, fault_clock), LockstepChain(standin)
    else:
        board, chain = LockstepBoard(standin), LockstepChain(standin)
    nodes = [j.axis for j in rig.joints if j.drive == "cia402"]
    can = None
    if nodes:
        from drivers.cia402 import Cia402Chain  # python-can: only a rig with CAN drives

        can = Cia402Chain.open("virtual", standin.config.can_channel, nodes)
    return RigIO(rig, board, chain, can), standin


def open_server(rig: RigDescription, config: StandInConfig | None = None,
                links: LinkConfig | None = None) -> StandInServer:
    """A stand-in wired like `rig` on its own links (ptys, CAN server), not yet running."""
    return StandInServer(config or standin_config(rig), links)


def parse_faults(texts) -> tuple[Fault, ...]:
    """Faults from `KIND@AT[+DURATION][:TARGET][=VALUE]` texts (FAULT_KINDS lists kinds)."""
    return tuple(parse_fault(t) for t in texts)


def fault_reports(events_path: str) -> tuple[dict | None, list[dict]]:
    """(the last run's `run_start` event, the `fault` events since) from a stand-in process's
    events file (firmware_sim.server); (None, []) when no run marked its tick 0 in it."""
    start, faults = None, []
    for e in read_events(events_path):
        if e.get("event") == "run_start":
            start, faults = e, []
        elif e.get("event") == "fault" and start is not None:
            faults.append(e)
    return start, faults


class SimFaultClock:
    """The run's clock of a stand-in process's faults: `mark(seq)` at tick 0 sends its
    control socket (`control` of its connection line) the seq of the up frame tick 0 read,
    the run's period (s) and, with `next_host_seq` (the bridge driver's `next_seq`), the
    seq of tick 0's own frame down; the stand-in counts the run's time in the host frames
    from that one and reports each fault's beginning in its events (firmware_sim.server). A
    datagram that cannot be sent is an OSError, which faults the run at tick 0
    (tick_exception): the faults asked for would never begin."""

    traced = False  # the stand-in process reports its faults in its events

    def __init__(self, control: dict, period_s: float, next_host_seq=None):
        self.period_s = float(period_s)
        self._next_host_seq = next_host_seq
        try:
            self.address = (str(control["host"]), int(control["port"]))
        except (TypeError, KeyError, ValueError):
            raise ValueError(f"a control socket is {{\"host\": ..., \"port\": ...}}, got "
                             f"{control!r}") from None
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._socket.setblocking(False)

    def mark(self, seq: int):
        msg = {"op": "run_start", "seq": int(seq), "period_s": self.period_s}
        if self._next_host_seq is not None:  # tick 0's own frame down, whatever it read
            msg["host_seq"] = int(self._next_host_seq())
        self._socket.sendto(json.dumps(msg).encode(), self.address)

    def close(self):
        self._socket.close()


def sim_pose(control: dict, timeout_s: float = 1.0) -> dict:
    """The stand-in process's own plant state, asked on its control socket (`control` of its
    connection line): `t` (s), `q` (rad) and `qd` (rad/s), [arm, joint] lists: the ground
    truth the host's angles are judged against. TimeoutError without an answer."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.settimeout(timeout_s)
        sock.sendto(b'{"op": "pose"}', (str(control["host"]), int(control["port"])))
        try:
            return json.loads(sock.recv(4096))
        except TimeoutError:
            raise TimeoutError(f"the stand-in at {control['host']}:{control['port']} did not "
                               f"answer a pose request within {timeout_s} s") from None


class SimProcess:
    """`hil sim ARGS` as a child process; `connection` is its JSON line.

    The child is started with `--parent-pid` of this process: it ignores the terminal's
    signals (this process stops the run and then the stand-in, after the loop's safe stop)
    and, should this process die, exits a grace after it (the loop's parent_lost stop needs
    the stand-in alive). It is tied to this process, not to the thread that started it."""

    def __init__(self, args=(), start_timeout_s: float = 60.0):
        self.args = tuple(args)
        self.start_timeout_s = start_timeout_s
        root = str(Path(__file__).resolve().parent.parent)
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            [root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])}
        with children_shielded():
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "hil.cli", "sim", *self.args,
                 "--parent-pid", str(os.getpid())], stdout=subprocess.PIPE, env=env, cwd=root)
        try:
            self.connection = json.loads(self._line())
        except BaseException:
            self.stop()
            raise

    def _line(self) -> bytes:
        deadline = time.monotonic() + self.start_timeout_s
        line = b""
        while not line.endswith(b"\n"):
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self.proc.stdout], [], [], left)[0]:
                raise TimeoutError(f"hil sim printed no connection line in "
                                   f"{self.start_timeout_s} s")
            chunk = os.read(self.proc.stdout.fileno(), 4096)
            if not chunk:
                raise RuntimeError(f"hil sim exited (code {self.proc.wait()}) before its "
                                   f"connection line")
            line += chunk
        return line

    def stop(self, timeout_s: float = 10.0) -> int:
        """SIGTERM, then SIGKILL if it has not exited within timeout_s; its exit code."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.proc.stdout.close()
        return self.proc.returncode

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()

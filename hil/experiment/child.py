"""The loop as its own process: spawned (multiprocessing 'spawn') or started as
`python -m hil.experiment.child SPEC.json`; the shared-memory names are handed over as a prefix.

The spec is plain JSON: the name of the factory that builds the rig I/O and the controller in
the child (one of `FACTORIES`, with keyword arguments), the LoopConfig, the prefix, and where
to write the result. The child builds parts only from that fixed registry: no input names a
module or a function to import. A name outside it is refused before anything is built: the
result says `invalid` with the error on the field `factory`, and the exit code is 2; so is
a link of the connection that will not open (field `connection.<link>`, the port or address
and the system's reason).

The child creates the segments; the parent attaches to them by name once `loop.state` says
armed (the table is created first, the state published last). The parent owns the segments'
lifetime: `cleanup()` unlinks them, after the recorder drained the ring, also when the child
was killed.

The child ignores the terminal's signals (hil.safety.processes): Ctrl-C, Ctrl-\\, Ctrl-Z and a
closed terminal reach the whole process group, and only the parent turns them into a stop.
`LoopProcess.start` starts it with them blocked, so they cannot kill it while it imports.
"""

import json
import multiprocessing as mp
import os
import sys
import time
from dataclasses import asdict, dataclass, field

from drivers.errors import LinkOpenError, RigDescriptionError
from hil.errors import SetupInvalid
from hil.experiment.controller import free_parts, lockstep_parts
from hil.experiment.demo_parts import free_demo, lockstep_demo
from hil.experiment.rig_operator import rig_parts
from hil.loop import shm
from hil.loop.commands import CommandClient
from hil.loop.core import Loop, LoopConfig, LoopParts, segment_names
from hil.loop.states import RunState
from hil.loop.symbols import SymbolTable
from hil.safety.processes import children_shielded, ignore_terminal_signals

# Every way the loop child can build its parts: name -> factory(**kwargs) -> LoopParts.
FACTORIES = {
    "setup.lockstep": lockstep_parts,  # a setup (plain data) on the in-process stand-in
    "setup.free": free_parts,  # a setup against `hil sim` or a rig (its connection)
    "demo.lockstep": lockstep_demo,  # the joint PD on the in-process stand-in
    "demo.free": free_demo,  # the joint PD against `hil sim` or a rig
    "rig.free": rig_parts,  # the rig operator of the warm rig session (jog, move)
}


@dataclass
class LoopSpec:
    factory: str  # a name in FACTORIES
    kwargs: dict = field(default_factory=dict)
    config: dict = field(default_factory=dict)  # LoopConfig.to_dict()
    prefix: str = ""
    result_path: str | None = None
    meta: dict = field(default_factory=dict)


def build_parts(factory: str, kwargs: dict | None = None) -> LoopParts:
    """The parts the registered factory `factory` builds from `kwargs`; SetupInvalid (field
    `factory`) for a name outside FACTORIES."""
    if factory not in FACTORIES:
        raise SetupInvalid([("factory", f"{factory!r} is not a registered loop factory "
                                        f"(registered: {', '.join(FACTORIES)})")])
    return FACTORIES[factory](**(kwargs or {}))


def loop_main(spec: dict) -> int:
    """The child: build, run, write the result; exit code 0 when the run ended done or
    stopped (as asked), 1 when it did not, 2 when the spec was refused before anything was
    built."""
    s = LoopSpec(**spec)
    try:
        try:
            parts = build_parts(s.factory, s.kwargs)
        except LinkOpenError as exc:  # the connection's fault, not the run's: refused
            raise SetupInvalid([(f"connection.{exc.link}",
                                    f"cannot open {exc.address}: {exc.reason}")]) from exc
        except RigDescriptionError as exc:  # the rig refuses the setup (its period_s)
            raise SetupInvalid([(exc.field, exc.reason)]) from exc
    except SetupInvalid as exc:
        print(f"hil loop: {exc}", file=sys.stderr, flush=True)
        _write_result(s.result_path, {"state": "invalid", "ticks": 0, **exc.to_dict()})
        return 2
    loop = Loop(parts, LoopConfig.from_dict(s.config), prefix=s.prefix, meta=s.meta)
    try:
        result = loop.run()
    finally:
        loop.close(unlink=False)
    _write_result(s.result_path, result.to_dict())
    return 0 if result.state in (RunState.DONE.label, RunState.STOPPED.label) else 1


def _write_result(path: str | None, result: dict):
    if path:
        with open(path, "w") as f:
            json.dump(result, f)


def _entry(spec: dict):
    ignore_terminal_signals()
    code = loop_main(spec)
    # The result is written and every segment closed: nothing is left to finalise but the
    # interpreter with its compiled kernels, which takes seconds the caller would wait for.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


class LoopProcess:
    """The parent's handle on a spawned loop process."""

    def __init__(self, factory: str, kwargs: dict | None = None,
                 config: LoopConfig | None = None, prefix: str | None = None,
                 result_path: str | None = None, meta: dict | None = None):
        self.prefix = prefix or shm.new_prefix()
        self.spec = LoopSpec(factory, dict(kwargs or {}), (config or LoopConfig()).to_dict(),
                             self.prefix, result_path, dict(meta or {}))
        self.names = segment_names(self.prefix)
        self.symbols: SymbolTable | None = None
        self._client: CommandClient | None = None
        self.process = None

    def start(self) -> "LoopProcess":
        # The child faults with parent_lost once this process is gone.
        if self.spec.config.get("parent_pid") is None:
            self.spec.config["parent_pid"] = os.getpid()

        self.process = mp.get_context("spawn").Process(target=_entry, args=(asdict(self.spec),),
                                                       name="hil-loop")
        with children_shielded():
            self.process.start()
        return self

    @property
    def pid(self) -> int | None:
        return self.process.pid if self.process else None

    def wait_state(self, states=(RunState.ARMED, RunState.RUNNING), timeout: float = 60.0
                   ) -> RunState:
        """Attach to the symbol table and wait until `loop.state` is one of `states` (or a
        end state); RuntimeError if the process exits first, TimeoutError after `timeout`."""
        end = time.monotonic() + timeout
        while True:
            if self.symbols is None:
                try:
                    self.symbols = SymbolTable.attach(self.names["sym"])
                except (FileNotFoundError, ValueError):
                    self.symbols = None
            if self.symbols is not None:
                state = RunState(int(self.symbols.get("loop.state")))
                if state in states or state.ended:
                    return state
            if self.process is not None and not self.process.is_alive():
                raise RuntimeError(f"loop process exited with code {self.process.exitcode} "
                                   "before reaching " + "/".join(s.label for s in states))
            if time.monotonic() > end:
                raise TimeoutError(f"loop not {'/'.join(s.label for s in states)} after "
                                   f"{timeout} s")
            time.sleep(0.01)

    def client(self) -> CommandClient:
        if self._client is None:
            self._client = CommandClient(self.names["cmd"])
        return self._client

    def join(self, timeout: float = 60.0) -> int | None:
        self.process.join(timeout)
        return self.process.exitcode

    def kill(self):
        """SIGKILL the loop (its segments stay: the recorder drains them)."""
        if self.process is not None and self.process.is_alive():
            self.process.kill()
            self.process.join(10)

    def cleanup(self) -> list[str]:
        """Kill the child if still alive, close this side, unlink every segment of the run."""
        self.kill()
        for part in (self._client, self.symbols):
            if part is not None:
                part.close()
        self._client = self.symbols = None
        return shm.unlink_prefix(self.prefix + "_")


def main(argv=None) -> int:
    """`python -m hil.experiment.child SPEC.json`: run one loop from a JSON spec file."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if len(argv) != 1:
        print("usage: python -m hil.experiment.child SPEC.json", file=sys.stderr)
        return 2
    with open(argv[0]) as f:
        return loop_main(json.load(f))


if __name__ == "__main__":
    sys.exit(main())

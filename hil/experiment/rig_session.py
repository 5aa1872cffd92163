"""The warm rig session: one loop process running the rig operator
(hil.experiment.rig_operator) on a persistent rig's links, holding the rig's claim between
runs, so that a jog or a move is a parameter group taken at the loop's next tick.

It starts like a run (the claim, then the loop child: drive set-up and read-back, the counters
cleared or read against the kept homing, the accelerometer biases measured or kept, enable),
writes its configure report where the parent reads it once armed, and runs until stopped:
stop -> rest -> zero torque -> servo off, as every run ends (docs/loop.md). Its ticks are
not recorded (nobody drains its ring); a fault writes the flight record into its folder, and
`loop.json` there says how it ended. The e-stop flag reaches it as it reaches a run.
"""

import contextlib
import json
import time
from pathlib import Path

from hil.errors import IllegalStateMove
from hil.experiment.child import LoopProcess
from hil.experiment.claim import Claim, claim_connection
from hil.experiment.rig_operator import MOTIONS
from hil.loop.core import LoopConfig
from hil.loop.estop import raise_estop
from hil.loop.states import RunState
from hil.loop.symbols import arm_joint_names
from hil.safety.profiles import PROFILES

# The bridge's and the drives' counters of the loop's rig signals (hil.loop.rig_signals).
COUNTERS = ("seq", "lost_frames", "stale_frames", "drive_alarms", "enabled")
START_TIMEOUT_S = 180.0  # a first start in a fresh tree compiles the loop's kernels


class RigSession:
    """The rig operator on `connection` under the safety profile `profile` (a name), with its
    files in `folder`; `homing` and `accel_bias` as hil.experiment.rig_operator.rig_parts."""

    def __init__(self, connection: dict, folder, profile: str, period_s: float = 1e-3,
                 homing: dict | None = None, accel_bias: dict | None = None):
        self.connection, self.folder = connection, Path(folder)
        self.profile = PROFILES[profile]
        self.period_s = period_s
        self.kwargs = {"connection": connection, "period_s": period_s, "profile": profile,
                       "homing": homing, "accel_bias": accel_bias}
        self.loop: LoopProcess | None = None
        self.claim: Claim | None = None
        self.report: dict | None = None  # the configure step's, once armed
        self.result: dict | None = None  # loop.json, once it has ended

    # -- start and end ------------------------------------------------------------------
    def start(self) -> dict:
        """Claim the rig, start the loop, wait until it runs: its configure report (drives'
        read-back, homing, accelerometer biases). hil.errors.Busy while someone else holds the
        rig; RuntimeError with the loop's reason when it did not come up."""
        self.folder.mkdir(parents=True, exist_ok=True)
        paths = {n: self.folder / n for n in ("configure.json", "loop.json",
                                              "flight-record.htr")}
        for p in paths.values():
            p.unlink(missing_ok=True)
        self.claim = claim_connection(self.connection)
        config = LoopConfig(**self.profile.loop_limits(), period_s=self.period_s, paced=True,
                            wait_for_start_s=60.0, ring_capacity=1024,
                            configure_report_path=str(paths["configure.json"]),
                            flight_record_path=str(paths["flight-record.htr"]))
        self.loop = LoopProcess("rig.free", self.kwargs, config,
                                result_path=str(paths["loop.json"]),
                                meta={"mode": "rig", "profile": self.profile.name})
        self.loop.start()
        try:
            state = self.loop.wait_state((RunState.ARMED,), timeout=START_TIMEOUT_S)
            if state == RunState.ARMED:
                reply = self.loop.client().request("start", timeout=30)
                if reply.get("ok") and self.loop.wait_state(
                        (RunState.RUNNING,), timeout=10) == RunState.RUNNING \
                        and self._first_tick(timeout_s=10):
                    self.report = json.loads(paths["configure.json"].read_text())
                    return self.report
        except (RuntimeError, TimeoutError) as exc:
            self.close()
            raise RuntimeError(f"the rig session did not start: {exc}") from None
        self.close()
        raise RuntimeError("the rig session did not start: " + self.end_reason())

    def _first_tick(self, timeout_s: float) -> bool:
        """Wait until tick 0 has published its measurement (`loop.tick` past 0), so that the
        first pose read is the rig's, not the table's zeros; False if the loop ended first."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end and self.alive:
            if self.loop.symbols.get("loop.tick") >= 1:
                return True
            time.sleep(0.001)
        return False

    def end_reason(self) -> str:
        """How the loop ended, from its result: the fault and its detail, or its state."""
        r = self.result or {}
        detail = r.get("fault_detail") or r.get("reason") or ""
        return f"{r.get('fault') or r.get('state') or 'no result'}" + (
            f": {detail}" if detail else "")

    @property
    def alive(self) -> bool:
        return self.loop is not None and self.loop.process is not None \
            and self.loop.process.is_alive()

    def close(self, timeout_s: float = 10.0) -> dict | None:
        """Stop the loop (stop -> rest -> zero, servo off), release the claim and the
        segments: the loop's result."""
        loop, self.loop = self.loop, None
        if loop is not None:
            if loop.process is not None and loop.process.is_alive():
                with contextlib.suppress(Exception):
                    loop.client().send("stop", by="rig session")
                loop.join(timeout_s)
            loop.cleanup()
            self._read_result()
        if self.claim is not None:
            self.claim.release()
            self.claim = None
        return self.result

    def _read_result(self):
        """loop.json, once the loop has written it (it has ended)."""
        if self.result is None:
            with contextlib.suppress(OSError, ValueError):
                self.result = json.loads((self.folder / "loop.json").read_text())

    def estop(self) -> bool:
        """Raise the loop's e-stop flag (zero torque from its next tick); False without a
        loop."""
        if self.loop is None:
            return False
        with contextlib.suppress(FileNotFoundError):
            raise_estop(self.loop.names["estop"])
            return True
        return False

    # -- while it goes ------------------------------------------------------------------
    def state(self) -> RunState:
        symbols = None if self.loop is None else self.loop.symbols
        if symbols is None or not self.alive:
            self._read_result()
            return RunState.IDLE if self.result is None else RunState[
                str(self.result.get("state", "faulted")).upper()]
        return RunState(int(symbols.get("loop.state")))

    def params(self, values: dict, timeout_s: float = 2.0) -> dict:
        """One parameter group, taken at the next tick: the loop's reply. IllegalStateMove
        when the session is not running; ValueError with the loop's reason when refused."""
        state = self.state()
        if self.loop is None or state != RunState.RUNNING:
            raise IllegalStateMove(state.label, "rig motion", ())
        client = self.loop.client()
        cmd = client.send("params", values=values)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:  # the other messages (applied events) are not kept
            for msg in client.replies():
                if msg.get("id") == cmd and "ok" in msg:
                    if not msg["ok"]:
                        raise ValueError(msg.get("reason") or "refused")
                    return msg
            time.sleep(0.001)
        raise TimeoutError(f"the rig session did not answer within {timeout_s} s")

    def pose(self) -> dict:
        """The measured angles, the operator's reference and goal ([arm, joint] rad lists),
        the joint speeds (rad/s), each joint's drive alarm (1 while it reports one), the
        motion, the tick and the rig's counters (COUNTERS: the
        bridge's frame seq, lost and stale frames, drives with an alarm, arms enabled); {}
        without a running loop."""
        symbols = None if self.loop is None else self.loop.symbols
        if symbols is None or not self.alive:
            return {}

        def arr(stem, prefix=""):
            v = [symbols.get(n) for n in arm_joint_names(stem, prefix)]
            return [v[0:2], v[2:4]]

        return {"q": arr("q"), "ref": arr("q", "rig.ref."), "goal": arr("q", "rig.goal."),
                "qd": arr("qd", "rig."), "alarm": arr("alarm", "rig."),
                "motion": MOTIONS[int(symbols.get("rig.motion"))],
                "tick": int(symbols.get("loop.tick")), "state": self.state().label,
                "counters": {k: int(symbols.get(f"rig.{k}")) for k in COUNTERS}}

"""The rig's own operations between runs (docs/service.md "The rig"): its status, the drive
set-up, homing, the accelerometer calibration, jog and move, in one warm rig session
(hil.experiment.rig_session) that the service keeps between operations and hands over to a run.

Homing and calibration are kept here for the service's lifetime on a persistent rig (`sim`, a
real rig's connection), and every run there reads its counters against the homing (a run
refuses to start unhomed) and takes the kept biases: a run starts from where the arm is and
moves to its `[start]`, never re-clearing the counters where the last run ended. A restart of
the service forgets them: the rig is homed again (its board may have lost power meanwhile).

Which operation restarts the session: the drive set-up (it is the session's configure step),
homing (the counters cleared where the arms stand) and calibration (the biases measured at
rest with zero torque); jog and move are parameter groups in the running session (taken at
its next tick). The lockstep rig has no plant that outlives a run: each run's stand-in powers
up at the setup's start, so its rig operations are refused with that reason.
"""

import contextlib
import logging
import threading
from dataclasses import asdict
from pathlib import Path

from drivers.connect import rig_from_connection
from drivers.rig import ARMS
from hil.errors import Busy, FieldError, IllegalStateMove, RigFailed, SetupInvalid
from hil.experiment.rig_operator import JOG_RENEW_S, SPEED_MAX, TORQUE_SHARE_MAX
from hil.experiment.rig_session import RigSession
from hil.maths.collision import LinkGeometry
from hil.maths.kinematics import BASES, LINK_LENGTHS, rig_kinematics
from hil.safety.checks import SafetyLimits
from hil.safety.profiles import PROFILES
from hil.service.store import utc_now
from hil.standin import sim_pose

_logger = logging.getLogger("hil.service")
LOCKSTEP_REFUSAL = ("the lockstep rig has no plant that outlives a run: each run's stand-in "
                    "powers up at the setup's start (homing, calibration, jog and move need "
                    "`hil serve --rig sim` or a real rig)")


def geometry() -> dict:
    """Both arms' bases (x m, y m, angle rad), joint-axis distances (m) and link outlines (the
    physical lengths, m, and the half-width, m): what a drawing of the arms needs."""
    g = LinkGeometry()
    return {"arms": {arm: {"base": list(BASES[a]), "link_lengths_m": list(LINK_LENGTHS)}
                     for a, arm in enumerate(ARMS)},
            "outline": {"length1_m": g.length1, "length2_m": g.length2,
                        "half_width_m": g.radius}}


class RigOperations:
    """The rig operations of the module's docstring on the service's rig (hil.service.runs.Rig),
    their files in `folder`; refused while the e-stop `latch` is latched."""

    def __init__(self, rig, folder, latch):
        self.rig, self.folder, self.latch = rig, Path(folder), latch
        self._lock = threading.RLock()
        self.session: RigSession | None = None
        self.run_holds: int | None = None  # the run that took the rig over, until it ends
        self.homing: dict | None = None  # {"record", "utc", "by"}
        self.calibration: dict | None = None  # {"accel_bias", "utc", "by"}
        self.drive_setup: dict | None = None  # {"drives", "utc", "by"}: the last read-back
        self.last: dict | None = None  # the last operation: {"op", "utc", "by", "ok", ...}
        self._jog_seq = 0

    @property
    def persistent(self) -> bool:
        return self.rig.kind != "lockstep"

    # -- the status -----------------------------------------------------------------------
    def status(self) -> dict:
        """GET /api/rig: what the rig is and how it stands (docs/service.md "The rig")."""
        profile = PROFILES[self.rig.default_profile]
        limits = {k: v for k, v in asdict(SafetyLimits()).items() if k != "link"}
        limits.update({k: profile.value(k) for k in ("max_late_ms", "bridge_watchdog_s",
                                                     "stop_to_rest_s", "rest_speed_rad_s")})
        out = {"kind": self.rig.kind, "name": self.rig.name, "persistent": self.persistent,
               "profile": profile.name, "geometry": geometry(), "limits": limits,
               "jog": {"renew_within_s": JOG_RENEW_S, "max_speed_rad_s": SPEED_MAX,
                       "max_torque_share": TORQUE_SHARE_MAX},
               "run": self.run_holds, "last_operation": self.last}
        if not self.persistent:
            return {**out, "homing": {"homed": None, "why": LOCKSTEP_REFUSAL},
                    "calibration": None, "drives": [], "session": None}
        session = self.session
        pose = session.pose() if session is not None else {}
        out.update(
            homing={"homed": self.homing is not None,
                    **({k: self.homing[k] for k in ("utc", "by")} if self.homing else {})},
            calibration=self.calibration, drives=self._drives(pose),
            session=pose or {"state": "idle" if session is None else session.state().label,
                             **({"ended": session.end_reason()} if session is not None
                                and session.result else {})})
        if self.rig.kind == "sim" and self.rig.connection and "control" in self.rig.connection:
            with contextlib.suppress(OSError, TimeoutError, ValueError):
                truth = sim_pose(self.rig.connection["control"], timeout_s=0.2)
                out["standin"] = {"t": truth["t"], "q": truth["q"], "qd": truth["qd"],
                                  "note": "the stand-in's own plant state (ground truth)"}
        return out

    def _drives(self, pose: dict) -> list:
        """Each drive's mode from the last set-up's read-back, its servo (on while a session
        or a run drives the rig) and its alarm as the session's loop reads it (None without
        a session)."""
        rig = rig_from_connection(self.rig.connection or {})
        readback = (self.drive_setup or {}).get("drives", {})
        servo = bool(pose) or self.run_holds is not None
        alarm = pose.get("alarm")
        out = []
        for j in rig.joints:
            got = readback.get(str((j.arm, j.joint)), {})
            out.append({"arm": j.arm, "joint": j.joint, "axis": j.axis, "drive": j.drive,
                        "torque_mode": got.get("torque_mode"),
                        "analog_mode": got.get("analog_mode"), "servo": servo,
                        "alarm": None if alarm is None
                        else bool(alarm[ARMS.index(j.arm)][j.joint - 1]),
                        "readback": got})
        return out

    # -- operations that (re)start the session ---------------------------------------------
    def _refuse(self, op: str):
        if not self.persistent:
            raise Busy(LOCKSTEP_REFUSAL, holder={"rig": "lockstep"})
        latched = self.latch.latched
        if latched is not None:
            raise Busy("the e-stop is latched: nothing moves until POST /api/estop/reset "
                       "(with a token)", holder={"estop": latched})
        if self.run_holds is not None:
            raise Busy(f"run {self.run_holds} holds the rig: {op} once it has ended",
                       holder={"run": self.run_holds})

    def _restart(self, op: str, who: dict, *, keep_homing: bool, keep_bias: bool) -> dict:
        """A new session (the old one stopped first): its configure report."""
        self._close_session()
        session = RigSession(
            self.rig.connection, self.folder, self.rig.default_profile,
            homing=self.homing["record"] if keep_homing and self.homing else None,
            accel_bias=(self.calibration["accel_bias"]
                        if keep_bias and self.calibration else None))
        self.session = session  # the e-stop reaches it from its first tick on
        try:
            report = session.start()
            if self.latch.latched is not None:  # an e-stop while it came up
                raise RuntimeError("the e-stop was latched while the session started")
        except RuntimeError as exc:
            self._close_session()
            self.last = {"op": op, "utc": utc_now(), "by": who.get("name"), "ok": False,
                         "reason": str(exc)}
            raise RigFailed(op, str(exc)) from None
        except BaseException:  # Busy (someone else's claim) among them: nothing stays up
            self._close_session()
            raise
        return report

    def _done(self, op: str, who: dict, **result) -> dict:
        self.last = {"op": op, "utc": utc_now(), "by": who.get("name"), "ok": True}
        _logger.info("rig %s by %s (%s)", op, who.get("name"), who.get("client"))
        return {**result, "session": self.session.pose() if self.session else {}}

    def setup(self, who: dict) -> dict:
        """The drive chain to torque mode with analog command, read back and compared (the
        session's configure step): each drive's read-back."""
        with self._lock:
            self._refuse("setup")
            report = self._restart("setup", who, keep_homing=True, keep_bias=True)
            self.drive_setup = {"drives": report.get("drives", {}), "utc": utc_now(),
                                "by": who.get("name")}
            return self._done("setup", who, drives=self.drive_setup["drives"], compared=True)

    def home(self, who: dict) -> dict:
        """Clear the counters where the arms stand, which is the home pose (the operator put
        them there): kept for every run after."""
        with self._lock:
            self._refuse("home")
            report = self._restart("home", who, keep_homing=False, keep_bias=True)
            self.homing = {"record": report["homing"], "utc": utc_now(), "by": who.get("name")}
            self.drive_setup = {"drives": report.get("drives", {}), "utc": utc_now(),
                                "by": who.get("name")}
            return self._done("home", who, homed=True, utc=self.homing["utc"])

    def calibrate(self, who: dict) -> dict:
        """The accelerometers' biases measured at rest with zero torque: kept for every run
        after (m/s^2 by arm.axis)."""
        with self._lock:
            self._refuse("calibrate")
            report = self._restart("calibrate", who, keep_homing=True, keep_bias=False)
            self.calibration = {"accel_bias": report["accel_bias"], "utc": utc_now(),
                                "by": who.get("name")}
            return self._done("calibrate", who, accel_bias=self.calibration["accel_bias"])

    # -- motion in the running session -------------------------------------------------------
    def _running(self, op: str, who: dict) -> RigSession:
        """The warm session, started (homing and biases kept) when there is none running."""
        self._refuse(op)
        session = self.session
        if session is None or not session.alive or session.state().ended:
            self._restart(op, who, keep_homing=True, keep_bias=True)
        return self.session

    def jog(self, joint: str, speed_rad_s: float, who: dict) -> dict:
        """Move `joint` ("left.q1" ...) at `speed_rad_s` (rad/s; 0 releases) while renewed at
        least every JOG_RENEW_S; stops on release or a missed renewal."""
        with self._lock:
            session = self._running("jog", who)
            arm, j = joint.split(".q")
            self._jog_seq += 1
            values = {f"rig.jog.{a}.qd{k}": (speed_rad_s if (a, str(k)) == (arm, j) else 0.0)
                      for a in ARMS for k in (1, 2)}
            values["rig.jog_seq"] = float(self._jog_seq)
            reply = self._params(session, values)
            self.last = {"op": "jog", "utc": utc_now(), "by": who.get("name"), "ok": True,
                         "joint": joint, "speed_rad_s": speed_rad_s}
            return {"tick": reply.get("at_tick"), "renew_within_s": JOG_RENEW_S,
                    "session": session.pose()}

    def move(self, q: dict | None, x: dict | None, speed_rad_s: float | None,
             torque_share: float | None, who: dict) -> dict:
        """Move to joint angles `q` ({arm: [q1, q2]} rad) or end-effector positions `x`
        ({arm: [x, y]} m, the home pose's elbow branch), the arms not named holding; at
        `speed_rad_s` and `torque_share` (the operator's defaults when None). Refused
        unhomed: the angles would be the counters' since wherever they were cleared."""
        with self._lock:
            self._refuse("move")
            if self.homing is None:
                raise IllegalStateMove("unhomed", "move", ("home",))
            goal = self._goal(q, x)
            session = self._running("move", who)
            values = {f"rig.goal.{arm}.q{k + 1}": v for arm, qs in goal.items()
                      for k, v in enumerate(qs)}
            if speed_rad_s is not None:
                values["rig.max_speed"] = speed_rad_s
            if torque_share is not None:
                values["rig.torque_share"] = torque_share
            reply = self._params(session, values)
            self.last = {"op": "move", "utc": utc_now(), "by": who.get("name"), "ok": True,
                         "goal": goal}
            return {"tick": reply.get("at_tick"), "goal": goal, "session": session.pose()}

    def _goal(self, q: dict | None, x: dict | None) -> dict:
        if (q is None) == (x is None):
            raise SetupInvalid([FieldError("q", "give either q (joint angles) or x "
                                                "(end-effector positions), not both")])
        if q is not None:
            goal = {arm: [float(v) for v in qs] for arm, qs in q.items()}
        else:
            kin = rig_kinematics()
            home = rig_from_connection(self.rig.connection).home_pose()
            goal = {}
            for arm, xy in x.items():
                a = ARMS.index(arm)
                try:
                    qs = kin[a].ik(xy, 1 if home[a][1] >= 0 else -1)
                except ValueError as exc:
                    raise SetupInvalid([FieldError(f"x.{arm}", str(exc))]) from None
                goal[arm] = [float(v) for v in qs]
        limits = SafetyLimits()  # a goal the safety monitor would fault on is refused here
        for arm, qs in goal.items():
            a = ARMS.index(arm)
            for j, v in enumerate(qs):
                lo, hi = limits.q_min[a][j], limits.q_max[a][j]
                if not lo <= v <= hi:
                    raise SetupInvalid([FieldError(f"{'q' if q is not None else 'x'}.{arm}", (
                        f"q{j + 1} = {v:.4f} rad is outside the joint's range [{lo:g}, "
                        f"{hi:g}] rad (hil.safety.checks.SafetyLimits)"))])
        return goal

    @staticmethod
    def _params(session: RigSession, values: dict) -> dict:
        try:
            return session.params(values)
        except ValueError as exc:
            raise SetupInvalid([FieldError("values", str(exc))]) from None

    # -- runs and the e-stop ----------------------------------------------------------------
    def hand_over(self) -> dict:
        """A run takes the rig over: the session is stopped (the claim released) and the
        run gets the kept homing and biases (RunSession's `homing`, `accel_bias`); rig
        operations are refused until `run_ended`. IllegalStateMove (state `unhomed`) on a
        persistent rig never homed."""
        with self._lock:
            if not self.persistent:
                return {}
            if self.homing is None:
                raise IllegalStateMove("unhomed", "start", ("home",))
            self._close_session()
            self.run_holds = 0  # the run's id once it has one
            return {"homing": self.homing["record"],
                    "accel_bias": (self.calibration or {}).get("accel_bias")}

    def run_ended(self):
        self.run_holds = None

    def estop(self) -> bool:
        """Raise the session's e-stop flag; False without a session."""
        session = self.session
        return session is not None and session.estop()

    def _close_session(self):
        session, self.session = self.session, None
        if session is not None:
            session.close()

    def close(self):
        with self._lock:
            self._close_session()


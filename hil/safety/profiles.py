"""Safety profiles: every limit that is bound to time, as one named set per kind of run, each
value with its source (documented) or marked as our proposal with its reason. docs/safety.md
"Safety profiles" is `profile_table()`.

| profile | for | |
|---|---|---|
| `rig` | every real connection (the default there) | limits as a real rig needs them |
| `lockstep` | in-process runs, paced or not (the default there) | the plant waits for the host |
| `vm` | free runs against a stand-in on a small VM (`--rig sim`'s default) | 25-50 ms stalls pass |

Where each value goes: `loop_limits()` into hil.loop.core.LoopConfig (lateness, stale and lost
frames, the heartbeat check's periods, a stop's bound and rest; the loop builds its RigChecks'
SafetyLimits from them),
`cia402_options()` into drivers.cia402.Cia402Chain (heartbeat producer and consumer times,
SYNC timeout) through drivers.connect.open_rig_io, `bridge_watchdog_s` into `hil sim
--watchdog` (firmware_sim LinkConfig.watchdog_s). A real bridge's watchdog is in its firmware:
the host cannot set it; `rig`'s value is what that firmware must have.

`choose_profile` is the one rule of which profile a run gets: the caller's (the command line),
else the setup's `profile`, else the default for the rig kind; on a real connection nothing
looser than `rig` unless the caller says `allow_loose` in words (`--allow-loose-profile`).

Imports nothing of numba or scipy: the setup models name the profiles.
"""

from dataclasses import dataclass

from hil.errors import FieldError, SetupInvalid

LIBFRANKA = ("documented: libfranka stops the robot (communication_constraints_violation) "
             "once 20 commands of its 1 kHz loop in a row missed their cycle: 20 ms")
CIA301_CONSUMER = ("documented: CiA 301, objects 1016h/1017h: the consumer heartbeat time must "
                   "be higher than the producer's (practice: 1.5-3 producer periods)")
TODAY = "today's value (before the profiles), kept"
FLAG_ONLY = ("proposal: T/10, flags late ticks in the trace only; a late tick that still makes "
             "its period loses no command")
IN_ROW_OFF = ("proposal: off; lateness is judged by max_late_ms, which counts lost cycles as "
              "libfranka does, not ticks later than T/10")
LOCKSTEP_TIME = ("proposal: off; in lockstep the stand-in's time advances only with the host's "
                 "frames, so a stall of the host stalls the plant too and loses no command")
LOCKSTEP_NOT_SET = ("not set by the profile: the in-process stand-in has no watchdog (a host "
                    "frame is what makes its time pass) and its drives keep the drivers' "
                    "defaults")
STOP_TO_REST = ("proposal: the pose holder (appendix C's joint PD at the worst-case inertia, "
                "settling time 0.25 s, damping 0.9) brings a joint from the monitor's speed "
                "limit (17 rad/s joint 1, 25 rad/s joint 2), within the drives' 88.2 / 9.8 N m "
                "and without friction, below the rest speed in 0.7-0.8 s; 1 s covers that "
                "worst case: an arm still moving then is held moving by something else (a "
                "push, a drive not following), and zero torque is the safer end")
REST_SPEED = ("proposal: 0.02 rad/s (1.1 deg/s), 20 times the one-count resolution of the "
              "loop's 10 ms speed window on joint 1 (614400 counts/rev): above the counters' "
              "quantisation, and slow enough that the joint coasts a fraction of a degree on "
              "zero torque")
REST_DWELL = ("proposal: 100 ms, twenty times rig's max_stale_s and twice the 25-50 ms stalls "
              "of a shared VM: a reading frozen by stale sensing or a stall is not taken for "
              "rest; the holder holds meanwhile, so a longer dwell costs only time")
AS_RIG = ("proposal: as `rig`: the plant is the rig's, and lockstep's time is the plant's, so "
          "the same value means the same plant time")


NOT_SET = "not set"


@dataclass(frozen=True)
class Limit:
    """One timing-bound limit: `key` as its owner names it, its unit, `where` it is used,
    and what a profile's None means for it (`none`)."""

    key: str
    unit: str
    where: str
    meaning: str
    none: str = "off"
    looser: str = "higher"  # which way a value allows more: "higher" or "lower"


LIMITS = (
    Limit("max_late_ms", "ms", "LoopConfig.max_late_ms (DeadlineCheck)",
          "lateness: a tick starting later than this after its deadline faults `deadline`"),
    Limit("late_tolerance_s", "s", "LoopConfig.late_tolerance_s",
          "a tick later than this is flagged late", none="T/10"),
    Limit("max_late_in_row", "ticks", "LoopConfig.max_late_in_row",
          "late ticks in a row that fault `deadline`"),
    Limit("max_lost_frames", "ticks", "SafetyLimits.max_lost_frames (via LoopConfig)",
          "stale sensor data: the same bridge frame this many ticks in a row ..."),
    Limit("max_stale_s", "s", "SafetyLimits.max_stale_s (via LoopConfig)",
          "... and, when the frame's age is known, at least this old: `sensor_stale`"),
    Limit("max_lost_frames_in_row", "frames", "SafetyLimits.max_lost_frames_in_row "
          "(via LoopConfig)", "lost frames: missing from the bridge's sequence in a row: "
          "`sensor_stale`"),
    Limit("heartbeat_s", "s", "Cia402Chain.heartbeat_s (0x1017, host and drives)",
          "CAN heartbeat producer time of the host and of the drives", none=NOT_SET),
    Limit("heartbeat_periods", "periods", "SafetyLimits.heartbeat_periods (via LoopConfig)",
          "the host's consumer time for a drive's heartbeat, in its producer periods: "
          "`can_heartbeat`"),
    Limit("consumer_timeout_s", "s", "Cia402Chain.consumer_timeout_s (0x1016)",
          "the drives' consumer time for the host's heartbeat (then their own quick stop)",
          none=NOT_SET),
    Limit("sync_timeout_s", "s", "Cia402Chain.sync_timeout_s",
          "the drives' own watchdog: a quick stop after this long without the host's SYNC",
          none=NOT_SET),
    Limit("bridge_watchdog_s", "s", "hil sim --watchdog (LinkConfig.watchdog_s); a real "
          "bridge's firmware", "the bridge watchdog: DACs to zero after this long without a "
          "host frame", none=NOT_SET),
    Limit("stop_to_rest_s", "s", "LoopConfig.stop_to_rest_s (hil.loop.stopping)",
          "a stop's bound: the pose holder brings the arms to rest for at most this long, "
          "then zero torque and servo off"),
    Limit("rest_speed_rad_s", "rad/s", "LoopConfig.rest_speed_rad_s (hil.loop.stopping)",
          "at rest: every joint slower than this ..."),
    Limit("rest_dwell_s", "s", "LoopConfig.rest_dwell_s (hil.loop.stopping)",
          "... for this long in a row (a shorter dwell ends the stop sooner)", looser="lower"),
)
LOOP_KEYS = ("max_late_ms", "late_tolerance_s", "max_late_in_row", "max_lost_frames",
             "max_stale_s", "max_lost_frames_in_row", "heartbeat_periods")
CIA402_KEYS = ("heartbeat_s", "consumer_timeout_s", "sync_timeout_s")


@dataclass(frozen=True)
class SafetyProfile:
    """One named set of the timing-bound limits (`LIMITS`; None: off, or not set by the
    profile) and, per limit key, the value's source (`sources`)."""

    name: str
    use: str
    max_late_ms: float | None
    late_tolerance_s: float | None
    max_late_in_row: int | None
    max_lost_frames: int
    max_stale_s: float
    max_lost_frames_in_row: int
    heartbeat_s: float | None
    heartbeat_periods: int
    consumer_timeout_s: float | None
    sync_timeout_s: float | None
    bridge_watchdog_s: float | None
    stop_to_rest_s: float
    rest_speed_rad_s: float
    rest_dwell_s: float
    sources: tuple  # (limit key, source) for every key of LIMITS

    def value(self, key: str):
        return getattr(self, key)

    def source(self, key: str) -> str:
        return dict(self.sources)[key]

    def loop_limits(self) -> dict:
        """The LoopConfig fields this profile sets: `LoopConfig(**p.loop_limits(), ...)`."""
        return {k: self.value(k) for k in LOOP_KEYS}

    def cia402_options(self) -> dict:
        """drivers.cia402.Cia402Chain keyword arguments (through open_rig_io); the ones the
        profile leaves to the drivers are left out."""
        return {k: self.value(k) for k in CIA402_KEYS if self.value(k) is not None}

    def looser_than(self, other: "SafetyProfile") -> list[str]:
        """The limit keys where this profile allows more than `other` (a longer time, more
        ticks, a check that is off while the other's is on)."""
        out = []
        for limit in LIMITS:
            mine, theirs = self.value(limit.key), other.value(limit.key)
            if limit.key == "late_tolerance_s" or theirs is None:
                continue  # flags only; or nothing to loosen
            if mine is None or (mine < theirs if limit.looser == "lower" else mine > theirs):
                out.append(limit.key)
        return out


RIG = SafetyProfile(
    name="rig", use="every real connection (the default there)",
    max_late_ms=20.0, late_tolerance_s=None, max_late_in_row=None,
    max_lost_frames=5, max_stale_s=0.005, max_lost_frames_in_row=20,
    heartbeat_s=0.05, heartbeat_periods=3, consumer_timeout_s=0.15, sync_timeout_s=0.02,
    bridge_watchdog_s=0.02, stop_to_rest_s=1.0, rest_speed_rad_s=0.02, rest_dwell_s=0.1,
    sources=(
        ("max_late_ms", LIBFRANKA),
        ("late_tolerance_s", FLAG_ONLY),
        ("max_late_in_row", IN_ROW_OFF),
        ("max_lost_frames", "proposal: a few periods of stale sensor data (5 ms at 1 kHz); "
                            "a tick that misses its answer's budget takes it at the next"),
        ("max_stale_s", "proposal: a few periods (5 ms at 1 kHz), a quarter of libfranka's "
                        "20 ms: sensing must fail before the commands do"),
        ("max_lost_frames_in_row", "proposal after libfranka: 20 frames (20 ms at 1 kHz)"),
        ("heartbeat_s", "proposal: 50 ms, so that three periods stay within the tens of ms "
                        "the drives' SYNC watchdog allows; 20 frames/s per node, a small share "
                        "of the bus"),
        ("heartbeat_periods", CIA301_CONSUMER + "; 3 rides out two lost heartbeats"),
        ("consumer_timeout_s", CIA301_CONSUMER + ": 3 x 50 ms"),
        ("sync_timeout_s", "proposal after libfranka: the drives stop on their own within its "
                           "20 ms when the host's SYNC stops"),
        ("bridge_watchdog_s", "proposal after libfranka: 20 ms without host frames; the "
                              "bridge's firmware must be built with it"),
        ("stop_to_rest_s", STOP_TO_REST),
        ("rest_speed_rad_s", REST_SPEED),
        ("rest_dwell_s", REST_DWELL),
    ))

LOCKSTEP = SafetyProfile(
    name="lockstep", use="in-process runs, paced or not (the default there)",
    max_late_ms=None, late_tolerance_s=None, max_late_in_row=None,
    max_lost_frames=5, max_stale_s=0.1, max_lost_frames_in_row=20,
    heartbeat_s=None, heartbeat_periods=3, consumer_timeout_s=None, sync_timeout_s=None,
    bridge_watchdog_s=None, stop_to_rest_s=1.0, rest_speed_rad_s=0.02, rest_dwell_s=0.1,
    sources=(
        ("max_late_ms", LOCKSTEP_TIME),
        ("late_tolerance_s", FLAG_ONLY),
        ("max_late_in_row", LOCKSTEP_TIME),
        ("max_lost_frames", TODAY + ": counted in ticks, which lockstep has as a rig has them "
                                    "(frames go stale there only by an injected fault)"),
        ("max_stale_s", TODAY + " (the in-process link does not time its answers: unused)"),
        ("max_lost_frames_in_row", TODAY + ": counted in frames, as on a rig"),
        ("heartbeat_s", LOCKSTEP_NOT_SET),
        ("heartbeat_periods", CIA301_CONSUMER),
        ("consumer_timeout_s", LOCKSTEP_NOT_SET),
        ("sync_timeout_s", LOCKSTEP_NOT_SET),
        ("bridge_watchdog_s", LOCKSTEP_NOT_SET),
        ("stop_to_rest_s", AS_RIG),
        ("rest_speed_rad_s", AS_RIG),
        ("rest_dwell_s", AS_RIG),
    ))

VM = SafetyProfile(
    name="vm", use="free runs against a stand-in on a small VM (--rig sim's default)",
    max_late_ms=100.0, late_tolerance_s=None, max_late_in_row=None,
    max_lost_frames=5, max_stale_s=0.1, max_lost_frames_in_row=20,
    heartbeat_s=0.1, heartbeat_periods=3, consumer_timeout_s=0.5, sync_timeout_s=0.1,
    bridge_watchdog_s=0.05, stop_to_rest_s=1.0, rest_speed_rad_s=0.02, rest_dwell_s=0.1,
    sources=(
        ("max_late_ms", TODAY + ": 100 ms passes the 25-50 ms stalls of a shared VM "
                                "(docs/bench.md)"),
        ("late_tolerance_s", FLAG_ONLY),
        ("max_late_in_row", IN_ROW_OFF),
        ("max_lost_frames", TODAY),
        ("max_stale_s", TODAY + ": passes the stand-in process or the pty's kernel worker "
                                "losing the CPU"),
        ("max_lost_frames_in_row", TODAY),
        ("heartbeat_s", TODAY + ": 3 x 50 ms tripped falsely where threads starve for "
                                "150 ms"),
        ("heartbeat_periods", CIA301_CONSUMER),
        ("consumer_timeout_s", TODAY + " (5 host periods)"),
        ("sync_timeout_s", TODAY),
        ("bridge_watchdog_s", TODAY + " (hil sim's default)"),
        ("stop_to_rest_s", "proposal: as `rig` (" + STOP_TO_REST.removeprefix("proposal: ")
                           + "); a stall spends part of it, as it does on a rig"),
        ("rest_speed_rad_s", "proposal: as `rig`: " + REST_SPEED.removeprefix("proposal: ")),
        ("rest_dwell_s", REST_DWELL),
    ))

PROFILES = {p.name: p for p in (RIG, LOCKSTEP, VM)}
PROFILE_NAMES = tuple(PROFILES)
DEFAULTS = {"lockstep": "lockstep", "sim": "vm", "connection": "rig"}
DEFAULT_WHY = {"lockstep": "the default for a lockstep run",
               "sim": "the default for a free run against a hil sim child on this machine",
               "connection": "the default for a real connection"}


def profile(name: str) -> SafetyProfile:
    """The profile `name`; SetupInvalid (field `profile`) for an unknown one."""
    if name not in PROFILES:
        raise SetupInvalid([("profile", f"must be one of {', '.join(PROFILE_NAMES)}, got "
                                        f"{name!r}")])
    return PROFILES[name]


def choose_profile(kind: str, asked: str | None = None, setup_profile: str | None = None,
                   allow_loose: bool = False) -> tuple[SafetyProfile, str]:
    """The profile of a run and why it is that one.

    kind: "lockstep" (in-process), "sim" (a stand-in the run starts) or "connection" (a real
    rig). asked: the caller's choice (the command line's `--profile`), which overrides the
    setup's `profile`; without either, `DEFAULTS[kind]`. On a connection a profile looser
    than `rig` is refused (SetupInvalid on `--profile` or `profile`, whichever named it)
    unless `allow_loose` (the command line's `--allow-loose-profile`)."""
    if kind not in DEFAULTS:
        raise ValueError(f"kind must be one of {', '.join(DEFAULTS)}, got {kind!r}")
    if asked is not None:
        field, name, why = "--profile", asked, "asked for"
    elif setup_profile is not None:
        field, name, why = "profile", setup_profile, "named by the setup"
    else:
        field, name, why = "profile", DEFAULTS[kind], DEFAULT_WHY[kind]
    if name not in PROFILES:
        raise SetupInvalid([(field, f"must be one of {', '.join(PROFILE_NAMES)}, got {name!r}")])
    chosen = PROFILES[name]
    looser = chosen.looser_than(RIG)
    if kind == "connection" and looser:
        if not allow_loose:
            raise SetupInvalid([FieldError(field, (
                f"{name!r} is looser than 'rig' ({', '.join(looser)}); a real connection runs "
                "under 'rig' unless the command line adds --allow-loose-profile"))])
        why += f", looser than 'rig' on a real connection ({', '.join(looser)}): allowed by " \
               "--allow-loose-profile"
    return chosen, why


def _cell(limit: Limit, v) -> str:
    return limit.none if v is None else f"{v:g}"


def profile_table() -> str:
    """docs/safety.md's table of the profiles: the values per limit, then every source."""
    names = PROFILE_NAMES
    rows = ["| limit | unit | used in | " + " | ".join(f"`{n}`" for n in names) + " |",
            "| --- | --- | --- | " + " | ".join("---" for _ in names) + " |"]
    for limit in LIMITS:
        rows.append(f"| `{limit.key}`: {limit.meaning} | {limit.unit} | {limit.where} | "
                    + " | ".join(_cell(limit, PROFILES[n].value(limit.key)) for n in names)
                    + " |")
    for n in names:
        p = PROFILES[n]
        rows += ["", f"`{n}`: {p.use}.", ""]
        rows += [f"- `{limit.key}`: {p.source(limit.key)}" for limit in LIMITS]
    return "\n".join(rows)


"""The motor driver of one joint (NSK Megatorque EE-type), as the stand-in models it.

Its register-level state is what the set-up commands of the drive chain change: control mode
(position PM / torque TM), command source (serial SC / analog AC), servo on/off, latched
alarms and a few parameters. Only in torque mode with the analog command selected and the
servo on does the analog input make torque. With the servo off the motor is unpowered and
free (zero torque), which is what a servo-off NSK drive does. With the servo on in position
mode the drive holds the position where the servo came on (servo lock, its own PG/VG loop)
and ignores the analog input; in torque mode with the serial command source it makes zero
torque (the stand-in implements no serial torque command).
"""

import math
from dataclasses import dataclass, field

from firmware_sim.sensors import DAC_FULL_SCALE_V

# Alarm codes (CHOSEN; the thesis does not list the driver's codes).
ALARM_OVER_SPEED = "A1"
ALARM_TORQUE_LIMIT = "A2"
ALARM_OVER_TRAVEL = "A3"
ALARM_INJECTED = "A9"
ALARM_TEXT = {ALARM_OVER_SPEED: "OVER SPEED", ALARM_TORQUE_LIMIT: "TORQUE LIMIT",
              ALARM_OVER_TRAVEL: "OVER TRAVEL", ALARM_INJECTED: "EXTERNAL"}

# A demand beyond the torque limit for this long latches the torque-limit alarm (CHOSEN: a
# short clamp is normal, a sustained one means the host is asking for what it cannot get).
OVERLOAD_S = 0.1


@dataclass
class DriveModel:
    """One joint's driver: set-up state, latched alarms, volts-to-torque conversion."""

    tau_max: float  # N m at +-10 V on the analog input (RIG.md: assumed full scale)
    qd_max: float  # rad/s, default over-speed alarm threshold
    counts_per_rev: int = 614400  # the drive's own resolver (Table D-1)
    torque_mode: bool = False
    analog_mode: bool = False
    servo_on: bool = False
    alarms: list[str] = field(default_factory=list)
    # Parameters (the drive chain's TL, OS, OTM, OTP, PG, VG).
    torque_limit_pct: float = 100.0  # % of tau_max
    over_speed_rps: float | None = None  # rev/s; None: qd_max
    over_travel_minus: int = 0  # resolver counts from q = 0; both 0: no over-travel check
    over_travel_plus: int = 0
    position_gain: float = 10.0  # 1/s, servo lock
    velocity_gain: float | None = None  # N m s/rad, servo lock; None: tau_max / 9
    # Last state seen by supervise (the drive's own resolver), and the servo-lock point.
    q: float = 0.0
    qd: float = 0.0
    demand: float = 0.0  # N m asked for by the analog input at the last torque() call
    _lock_q: float | None = None
    _overload_s: float = 0.0

    def __post_init__(self):
        if self.over_speed_rps is None:
            self.over_speed_rps = self.qd_max / (2 * math.pi)
        if self.velocity_gain is None:
            self.velocity_gain = self.tau_max / 9.0

    @property
    def active(self) -> bool:
        """True when the analog input commands torque."""
        return self.torque_mode and self.analog_mode and self.servo_on and not self.alarms

    @property
    def alarm_output(self) -> bool:
        """The driver's alarm output line (wired to an I/O board status bit)."""
        return bool(self.alarms)

    @property
    def torque_limit(self) -> float:
        """N m the drive never exceeds."""
        return self.tau_max * self.torque_limit_pct / 100.0

    @property
    def position_counts(self) -> int:
        """The drive's resolver position, counts from q = 0."""
        return math.floor(self.q * self.counts_per_rev / (2 * math.pi) + 0.5)

    def torque(self, volts: float) -> float:
        """Torque (N m) the motor makes now for an analog command (see the module text)."""
        self.demand = max(-1.0, min(1.0, volts / DAC_FULL_SCALE_V)) * self.tau_max
        if not self.servo_on or self.alarms:
            self._lock_q = None
            return 0.0
        limit = self.torque_limit
        if not self.torque_mode:
            if self._lock_q is None:
                self._lock_q = self.q
            tau = -self.velocity_gain * (self.qd + self.position_gain * (self.q - self._lock_q))
        elif self.analog_mode:
            tau = self.demand
        else:
            tau = 0.0
        return max(-limit, min(limit, tau))

    def raise_alarm(self, code: str):
        if code not in self.alarms:
            self.alarms.append(code)
        self.servo_on = False

    def clear_alarms(self):
        self.alarms.clear()
        self._overload_s = 0.0

    def alarm_cause_persists(self) -> bool:
        """True while an alarm's cause is still there (clearing it then is refused)."""
        return abs(self.qd) > self.over_speed_rps * 2 * math.pi

    def supervise(self, qd: float, q: float | None = None, dt: float = 0.0):
        """Latch alarms from the joint's true state after a step of dt s: over-speed from
        qd (rad/s); over-travel from q (rad) while moving outward past a configured limit;
        torque limit from a demand held beyond the limit for OVERLOAD_S."""
        self.qd = qd
        if q is not None:
            self.q = q
        if abs(qd) > self.over_speed_rps * 2 * math.pi:
            self.raise_alarm(ALARM_OVER_SPEED)
        lo, hi = self.over_travel_minus, self.over_travel_plus
        if (lo, hi) != (0, 0) and q is not None:
            c = self.position_counts
            if (c > hi and qd > 0) or (c < lo and qd < 0):
                self.raise_alarm(ALARM_OVER_TRAVEL)
        if self.active and abs(self.demand) > self.torque_limit:
            self._overload_s += dt
            if self._overload_s >= OVERLOAD_S:
                self.raise_alarm(ALARM_TORQUE_LIMIT)
        else:
            self._overload_s = 0.0

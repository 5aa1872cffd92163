"""The motor driver of one joint (NSK Megatorque EE-type), as the stand-in models it.

Its register-level state is what the set-up commands of the drive chain change: control mode
(position PM / torque TM), command source (serial SC / analog AC), servo on/off, latched
alarms and a few parameters. Only in torque mode with the analog command selected and the
servo on does the analog input make torque. With the servo off the motor is unpowered and
free (zero torque), which is what a servo-off NSK drive does. With the servo on in position
mode the drive holds the position where the servo came on (servo lock, its own PG/VG loop)
and ignores the analog input; in torque mode with the serial command source it makes zero
torque (the stand-in implements no serial torque command).

Where the numbers live: a drive's state is one float64 row of a drives' table (`DRV_*`
columns), and the rules that run every control tick (`drive_torque`, `drive_supervise`) are
compiled functions of that row. The stand-in's board keeps all its NSK drives in one table
and runs the rules inside its compiled tick (firmware_sim.board): as Python objects stepped
per drive, the four drives took longer than the compiled plant and sensors together
(docs/bench.md). `DriveModel` is the Python face of a row, for the drive chain
(firmware_sim.nsk_chain) and the drivers' lockstep set-up: the set-up values are kept as
they were set and mirrored into the row when set (they change only by set-up commands), what
the rules write (the drive's view of its joint, the demand, the servo-lock point, the
overload timer) is read from the row, and the alarm list tells the row whether any alarm is
latched. Alarms the compiled supervision raises come back as bits (`RAISED`) and join the
list at once (`DriveModel.latch`), before anyone can look.
"""

import math

import numpy as np
from numba import njit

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

# Columns of the drives' table. Set-up (mode flags 1.0 / 0.0, the chain's parameters TL, OS,
# OTM, OTP, PG, VG), written from Python when set:
(DRV_TAU_MAX, DRV_COUNTS_PER_REV, DRV_TORQUE_MODE, DRV_ANALOG_MODE, DRV_SERVO_ON,
 DRV_TORQUE_LIMIT_PCT, DRV_OVER_SPEED_RPS, DRV_OVER_TRAVEL_MINUS, DRV_OVER_TRAVEL_PLUS,
 DRV_POSITION_GAIN, DRV_VELOCITY_GAIN,
 # and state: any alarm latched, the joint as supervise last saw it, the demand of the last
 # torque() call, the servo-lock point (held or not, where), the time spent over the limit.
 DRV_ALARMED, DRV_Q, DRV_QD, DRV_DEMAND, DRV_LOCKED, DRV_LOCK_Q, DRV_OVERLOAD_S) = range(18)
DRV_FIELDS = 18
SET_UP_COLUMNS = {"tau_max": DRV_TAU_MAX, "counts_per_rev": DRV_COUNTS_PER_REV,
                  "torque_mode": DRV_TORQUE_MODE, "analog_mode": DRV_ANALOG_MODE,
                  "servo_on": DRV_SERVO_ON, "torque_limit_pct": DRV_TORQUE_LIMIT_PCT,
                  "over_speed_rps": DRV_OVER_SPEED_RPS,
                  "over_travel_minus": DRV_OVER_TRAVEL_MINUS,
                  "over_travel_plus": DRV_OVER_TRAVEL_PLUS,
                  "position_gain": DRV_POSITION_GAIN, "velocity_gain": DRV_VELOCITY_GAIN}

# The alarms drive_supervise raises, as bits of its result, in the order it checks them
# (the order they join the alarm list when more than one latches in one call).
RAISED_OVER_SPEED, RAISED_OVER_TRAVEL, RAISED_TORQUE_LIMIT = 1, 2, 4
RAISED = ((RAISED_OVER_SPEED, ALARM_OVER_SPEED), (RAISED_OVER_TRAVEL, ALARM_OVER_TRAVEL),
          (RAISED_TORQUE_LIMIT, ALARM_TORQUE_LIMIT))
RAISED_BITS = 3  # bits per drive when a whole table's raised alarms are packed in one int


# -- the rules, compiled (every helper is inlined into the stand-in's tick) -----------------
# Editing these recompiles board.tick_kernel (numba's cache keyed by what it reaches:
# compiled.cache).
@njit(cache=True, error_model="numpy", inline="always")
def _clamp(x, lo, hi):
    """max(lo, min(hi, x)) as Python evaluates it, signed zeros included (bit-for-bit the
    drive model it replaces)."""
    x = x if x < hi else hi
    return x if x > lo else lo


@njit(cache=True, error_model="numpy", inline="always")
def over_speed(qd, over_speed_rps):
    """True when |qd| (rad/s) is beyond the OS threshold (rev/s)."""
    return abs(qd) > over_speed_rps * 2.0 * math.pi


@njit(cache=True, error_model="numpy", inline="always")
def resolver_counts(q, counts_per_rev):
    """The drive's resolver position for q rad, counts from q = 0."""
    return math.floor(q * counts_per_rev / (2.0 * math.pi) + 0.5)


@njit(cache=True, error_model="numpy", inline="always")
def _torque_limit(drives, r):
    return drives[r, DRV_TAU_MAX] * drives[r, DRV_TORQUE_LIMIT_PCT] / 100.0


@njit(cache=True, error_model="numpy", inline="always")
def _active(drives, r):
    """The analog input commands torque: torque mode, analog command, servo on, no alarm."""
    return (drives[r, DRV_TORQUE_MODE] != 0.0 and drives[r, DRV_ANALOG_MODE] != 0.0
            and drives[r, DRV_SERVO_ON] != 0.0 and drives[r, DRV_ALARMED] == 0.0)


@njit(cache=True, error_model="numpy", inline="always")
def _raise(drives, r, bit):
    """Latch an alarm in the row (servo off at once); returns its RAISED bit."""
    drives[r, DRV_ALARMED] = 1.0
    drives[r, DRV_SERVO_ON] = 0.0
    return bit


@njit(cache=True, error_model="numpy", inline="always")
def drive_torque(drives, r, volts):
    """Torque (N m) the motor of row r makes now for an analog command of `volts` (see the
    module text); records the demand and takes or drops the servo-lock point."""
    drives[r, DRV_DEMAND] = _clamp(volts / DAC_FULL_SCALE_V, -1.0, 1.0) * drives[r, DRV_TAU_MAX]
    if drives[r, DRV_SERVO_ON] == 0.0 or drives[r, DRV_ALARMED] != 0.0:
        drives[r, DRV_LOCKED] = 0.0
        return 0.0
    limit = _torque_limit(drives, r)
    q, qd = drives[r, DRV_Q], drives[r, DRV_QD]
    if drives[r, DRV_TORQUE_MODE] == 0.0:  # position mode: servo lock where the servo came on
        if drives[r, DRV_LOCKED] == 0.0:
            drives[r, DRV_LOCKED] = 1.0
            drives[r, DRV_LOCK_Q] = q
        tau = -drives[r, DRV_VELOCITY_GAIN] * (qd + drives[r, DRV_POSITION_GAIN]
                                               * (q - drives[r, DRV_LOCK_Q]))
    elif drives[r, DRV_ANALOG_MODE] != 0.0:
        tau = drives[r, DRV_DEMAND]
    else:
        tau = 0.0
    return _clamp(tau, -limit, limit)


@njit(cache=True, error_model="numpy", inline="always")
def drive_supervise(drives, r, qd, q, dt):
    """Show the drive of row r its joint's true state after a step of dt s (qd rad/s, q rad)
    and latch alarms: over-speed from qd; over-travel while moving outward past a configured
    limit (OTM = OTP = 0: no check); torque limit from a demand held beyond the limit for
    OVERLOAD_S. Returns the alarms raised (RAISED bits; again while a cause persists)."""
    drives[r, DRV_QD] = qd
    drives[r, DRV_Q] = q
    raised = 0
    if over_speed(qd, drives[r, DRV_OVER_SPEED_RPS]):
        raised |= _raise(drives, r, RAISED_OVER_SPEED)
    lo, hi = drives[r, DRV_OVER_TRAVEL_MINUS], drives[r, DRV_OVER_TRAVEL_PLUS]
    if lo != 0.0 or hi != 0.0:
        c = resolver_counts(q, drives[r, DRV_COUNTS_PER_REV])
        if (c > hi and qd > 0.0) or (c < lo and qd < 0.0):
            raised |= _raise(drives, r, RAISED_OVER_TRAVEL)
    if _active(drives, r) and abs(drives[r, DRV_DEMAND]) > _torque_limit(drives, r):
        drives[r, DRV_OVERLOAD_S] += dt
        if drives[r, DRV_OVERLOAD_S] >= OVERLOAD_S:
            raised |= _raise(drives, r, RAISED_TORQUE_LIMIT)
    else:
        drives[r, DRV_OVERLOAD_S] = 0.0
    return raised


# -- the Python face --------------------------------------------------------------------------
def _telling(change):
    """A list method that changes the alarm codes, then tells the drive's row."""
    def method(self, *args):
        result = change(self, *args)
        self.tell()
        return result
    method.__name__ = change.__name__
    return method


class AlarmList(list):
    """A drive's latched alarm codes in the order they latched: a list, as it always was,
    that keeps the drive's row told whether any alarm is latched (all the compiled rules
    need of it), whoever changes it and how."""

    def __init__(self, codes, table: np.ndarray, row: int):
        super().__init__(codes)
        self._table, self._row = table, row
        self.tell()

    def tell(self):
        self._table[self._row, DRV_ALARMED] = 1.0 if self else 0.0

    append = _telling(list.append)
    extend = _telling(list.extend)
    insert = _telling(list.insert)
    remove = _telling(list.remove)
    pop = _telling(list.pop)
    clear = _telling(list.clear)
    __setitem__ = _telling(list.__setitem__)
    __delitem__ = _telling(list.__delitem__)
    __iadd__ = _telling(list.__iadd__)
    __imul__ = _telling(list.__imul__)


class DriveModel:
    """One joint's driver: set-up state, latched alarms, volts-to-torque conversion.

    table, row: the drives' table (n x DRV_FIELDS float64) and this drive's row in it; the
    stand-in's board passes its own, a drive on its own gets a table of one row.
    """

    def __init__(self, tau_max: float, qd_max: float, counts_per_rev: int = 614400, *,
                 table: np.ndarray | None = None, row: int = 0):
        self._table = np.zeros((1, DRV_FIELDS)) if table is None else table
        self._row = row
        self.tau_max = tau_max  # N m at +-10 V on the analog input (docs/rig.md: assumed scale)
        self.qd_max = qd_max  # rad/s, default over-speed alarm threshold
        self.counts_per_rev = counts_per_rev  # the drive's own resolver (Table D-1)
        self.torque_mode = False
        self.analog_mode = False
        self.servo_on = False
        self.alarms = []
        # Parameters (the drive chain's TL, OS, OTM, OTP, PG, VG).
        self.torque_limit_pct = 100.0  # % of tau_max
        self.over_speed_rps = qd_max / (2 * math.pi)  # rev/s
        self.over_travel_minus = 0  # resolver counts from q = 0; both 0: no over-travel check
        self.over_travel_plus = 0
        self.position_gain = 10.0  # 1/s, servo lock
        self.velocity_gain = tau_max / 9.0  # N m s/rad, servo lock

    on_servo = None  # called (drive, on) when the servo switches (the stand-in's events)

    def __setattr__(self, name, value):
        # A set-up value is kept as it was set (the chain reads it back in its own type) and
        # mirrored into the row, where the compiled rules read it.
        column = SET_UP_COLUMNS.get(name)
        if column is not None:
            self._table[self._row, column] = value
        was = self.__dict__.get(name)
        object.__setattr__(self, name, value)
        if name == "servo_on" and self.on_servo is not None and bool(was) != bool(value):
            self.on_servo(self, bool(value))

    def __repr__(self):
        set_up = ", ".join(f"{name}={getattr(self, name)!r}" for name in SET_UP_COLUMNS)
        return f"DriveModel({set_up}, alarms={list(self.alarms)!r})"

    @property
    def alarms(self) -> AlarmList:
        """Latched alarm codes, in the order they latched."""
        return self._alarms

    @alarms.setter
    def alarms(self, codes):
        self._alarms = AlarmList(codes, self._table, self._row)

    # Written by the compiled rules only: the joint as supervise last saw it (the drive's own
    # resolver) and the demand (N m asked for by the analog input at the last torque() call).
    @property
    def q(self) -> float:
        return float(self._table[self._row, DRV_Q])

    @property
    def qd(self) -> float:
        return float(self._table[self._row, DRV_QD])

    @property
    def demand(self) -> float:
        return float(self._table[self._row, DRV_DEMAND])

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
        return resolver_counts(self.q, self.counts_per_rev)

    def torque(self, volts: float) -> float:
        """Torque (N m) the motor makes now for an analog command (see the module text)."""
        return drive_torque(self._table, self._row, volts)

    def supervise(self, qd: float, q: float, dt: float = 0.0):
        """Latch alarms from the joint's true state (qd rad/s, q rad) after a step of dt s
        (drive_supervise)."""
        self.latch(drive_supervise(self._table, self._row, qd, q, dt))

    def latch(self, raised: int):
        """Put the alarms the compiled supervision raised (RAISED bits) on the list."""
        for bit, code in RAISED:
            if raised & bit:
                self.raise_alarm(code)

    def raise_alarm(self, code: str):
        if code not in self.alarms:
            self.alarms.append(code)
        self.servo_on = False

    def clear_alarms(self):
        self.alarms.clear()
        self._table[self._row, DRV_OVERLOAD_S] = 0.0

    def alarm_cause_persists(self) -> bool:
        """True while an alarm's cause is still there (clearing it then is refused)."""
        return over_speed(self.qd, self.over_speed_rps)

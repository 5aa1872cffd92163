"""The NSK drive models' compiled rules (firmware_sim/drive.py, and the stand-in's tick that
runs them for every joint) against the rules restated here in plain Python, on random
set-ups, commands and joint states that reach every mode and every alarm."""

import dataclasses
import math

import numpy as np

from firmware_sim.board import N_DAC, StandIn, StandInConfig
from firmware_sim.drive import DriveModel
from firmware_sim.plant import PlantConfig

TWO_PI = 2 * math.pi


class RestatedDrive:
    """The drive's rules as drive.py's module text and the drive chain state them.

    Torque: the analog input (+-10 V = +-tau_max) makes torque only in torque mode with the
    analog command, servo on and no alarm; torque mode with the serial command makes none;
    position mode holds the position where the servo came on (-VG (qd + PG (q - lock)));
    servo off or an alarm: none, and the lock is forgotten; everything within TL % of
    tau_max. Supervision: over-speed beyond OS rev/s; over-travel while moving outward past
    OTM / OTP (both 0: off); torque limit after a demand beyond TL held for 0.1 s while the
    analog input commands torque. An alarm latches once in the list and turns the servo off.
    """

    def __init__(self, tau_max, qd_max, counts_per_rev):
        self.tau_max, self.counts_per_rev = tau_max, counts_per_rev
        self.torque_mode = self.analog_mode = self.servo_on = False
        self.alarms = []
        self.tl_pct, self.os_rps = 100.0, qd_max / TWO_PI
        self.otm = self.otp = 0
        self.pg, self.vg = 10.0, tau_max / 9.0
        self.q = self.qd = self.demand = 0.0
        self.lock = None
        self.over_limit_s = 0.0

    def limit(self):
        return self.tau_max * self.tl_pct / 100.0

    def commanding(self):
        return self.torque_mode and self.analog_mode and self.servo_on and not self.alarms

    def torque(self, volts):
        self.demand = min(max(volts / 10.0, -1.0), 1.0) * self.tau_max
        if self.alarms or not self.servo_on:
            self.lock = None
            return 0.0
        if self.torque_mode:
            tau = self.demand if self.analog_mode else 0.0
        else:
            if self.lock is None:
                self.lock = self.q
            tau = -self.vg * (self.qd + self.pg * (self.q - self.lock))
        return min(max(tau, -self.limit()), self.limit())

    def counts(self):
        return math.floor(self.q * self.counts_per_rev / TWO_PI + 0.5)

    def too_fast(self):
        return abs(self.qd) > self.os_rps * TWO_PI

    def latch(self, code):
        if code not in self.alarms:
            self.alarms.append(code)
        self.servo_on = False

    def supervise(self, qd, q, dt):
        self.q, self.qd = q, qd
        if self.too_fast():
            self.latch("A1")
        if self.otm != 0 or self.otp != 0:
            if (qd > 0 and self.counts() > self.otp) or (qd < 0 and self.counts() < self.otm):
                self.latch("A3")
        if self.commanding() and abs(self.demand) > self.limit():
            self.over_limit_s += dt
            if self.over_limit_s >= 0.1:
                self.latch("A2")
        else:
            self.over_limit_s = 0.0

    def clear(self):
        self.alarms = []
        self.over_limit_s = 0.0


# Set-up changes, each applied alike to a drive model and to its restatement.
def _modes(rng, d, ref):
    d.torque_mode = ref.torque_mode = bool(rng.random() < 0.7)
    d.analog_mode = ref.analog_mode = bool(rng.random() < 0.8)


def _servo(rng, d, ref):
    d.servo_on = ref.servo_on = bool(rng.random() < 0.8)


def _torque_limit(rng, d, ref):
    d.torque_limit_pct = ref.tl_pct = int(rng.choice([0, 20, 50, 100]))


def _over_speed(rng, d, ref):
    d.over_speed_rps = ref.os_rps = float(rng.choice([0.1, 1.0, 3.0, 5.0]))


def _over_travel(rng, d, ref):
    """Either limit off (0) or near where the joint is; both 0: no check."""
    c = ref.counts()
    lo = 0 if rng.random() < 0.4 else c - int(rng.integers(0, 3000))
    hi = 0 if rng.random() < 0.4 else c + int(rng.integers(0, 3000))
    d.over_travel_minus, d.over_travel_plus = ref.otm, ref.otp = lo, hi


def _gains(rng, d, ref):
    d.position_gain = ref.pg = float(rng.uniform(0.0, 100.0))
    d.velocity_gain = ref.vg = float(rng.uniform(0.0, 20.0))


def _clear(rng, d, ref):
    d.clear_alarms()
    ref.clear()


def _alarm_list_by_hand(rng, d, ref):
    """The alarm list changed directly, not through the drive's methods."""
    if rng.random() < 0.5:
        d.alarms.append("A9")
        ref.alarms.append("A9")
    else:
        d.alarms.clear()
        ref.alarms.clear()


SET_UPS = (_modes, _servo, _torque_limit, _over_speed, _over_travel, _gains, _clear,
           _alarm_list_by_hand)


def _set_up_now_and_then(rng, d, ref, p=0.03):
    for change in SET_UPS:
        if rng.random() < p:
            change(rng, d, ref)


def _volts(rng):
    """Analog commands inside, at and beyond +-10 V, and zero."""
    return float(rng.choice([rng.uniform(-14.0, 14.0), 10.0, -10.0, 0.0, rng.uniform(-3, 3)]))


def _assert_same(d, ref):
    assert d.alarms == ref.alarms
    assert d.servo_on == ref.servo_on
    assert d.demand == ref.demand
    assert d.position_counts == ref.counts()
    assert d.active == ref.commanding()
    assert d.alarm_cause_persists() == ref.too_fast()


def test_compiled_drive_rules_match_their_restatement_on_random_inputs():
    rng = np.random.default_rng(8)
    seen = {"position": 0, "serial": 0, "analog": 0, "limited": 0, "A1": 0, "A2": 0, "A3": 0}
    for _ in range(60):
        tau_max, qd_max = float(rng.choice([88.2, 9.8])), float(rng.uniform(5.0, 30.0))
        cpr = int(rng.choice([614400, 409600]))
        d, ref = DriveModel(tau_max, qd_max, cpr), RestatedDrive(tau_max, qd_max, cpr)
        q, qd = float(rng.uniform(-3, 3)), 0.0
        for _ in range(400):
            _set_up_now_and_then(rng, d, ref)
            if ref.alarms and rng.random() < 0.1:  # the host resets the drive
                _clear(rng, d, ref)
                d.servo_on = ref.servo_on = True
            volts = _volts(rng)
            tau = d.torque(volts)
            assert tau == ref.torque(volts)
            if ref.servo_on and not ref.alarms:
                mode = ("analog" if ref.analog_mode else "serial") if ref.torque_mode else \
                    "position"
                seen[mode] += 1
                seen["limited"] += abs(tau) == ref.limit() and tau != 0.0
            # 0.05 and 0.025 add up to 0.1 exactly: the overload alarm's own edge.
            dt = float(rng.choice([1e-3, 0.05, 0.025, rng.uniform(0.0, 0.04)]))
            qd = float(np.clip(qd + rng.normal(0.0, 1.0), -30.0, 30.0))
            q += qd * dt
            before = list(ref.alarms)
            d.supervise(qd, q, dt)
            ref.supervise(qd, q, dt)
            for code in set(ref.alarms) - set(before):
                seen[code] += 1
            _assert_same(d, ref)
    assert min(seen.values()) > 0, seen


def _held_beyond_the_limit(d, ref):
    """Torque mode at a 20 % limit, no over-travel or low over-speed check, alarms cleared."""
    d.clear_alarms()
    ref.clear()
    d.torque_mode = d.analog_mode = d.servo_on = True
    ref.torque_mode = ref.analog_mode = ref.servo_on = True
    d.torque_limit_pct, d.over_speed_rps = ref.tl_pct, ref.os_rps = 20, 5.0
    d.over_travel_minus = d.over_travel_plus = ref.otm = ref.otp = 0


def test_the_boards_tick_drives_every_joint_by_the_same_rules():
    """Through StandIn's compiled tick: each joint's applied torque, its drive's alarms and
    the status word's alarm bits, tick by tick, with joints wired both ways round and the
    arms' e-stops opening and closing."""
    base = StandInConfig()
    joints = tuple(dataclasses.replace(w, direction=(1, -1, -1, 1)[k])
                   for k, w in enumerate(base.joints))
    s = StandIn(dataclasses.replace(base, joints=joints, noise=False,
                                    plant=PlantConfig(friction=True)))
    rng = np.random.default_rng(9)
    wired = []
    for k, w in enumerate(joints):
        d = s.drive(w.arm, w.joint)
        ref = RestatedDrive(d.tau_max, s.plant.params[w.arm].qd_max[w.joint], w.counts_per_rev)
        ref.supervise(w.direction * s.plant.qd[w.arm, w.joint],
                      w.direction * s.plant.q[w.arm, w.joint], 0.0)  # the power-up pose
        d.torque_mode = d.analog_mode = d.servo_on = True
        ref.torque_mode = ref.analog_mode = ref.servo_on = True
        wired.append((k, w, d, ref))
    stopped_ticks = 0
    latched = set()
    codes = np.zeros(N_DAC, dtype=np.int64)
    overload = range(1200, 1350)  # the Right elbow held beyond a low torque limit
    for tick in range(1500):
        for k, _, d, ref in wired:
            if k == 3 and tick in overload:
                if tick == overload.start:
                    _held_beyond_the_limit(d, ref)
                continue
            _set_up_now_and_then(rng, d, ref, p=0.004)
            if ref.alarms and rng.random() < 0.03:  # the host resets the drive
                _clear(rng, d, ref)
                d.servo_on = ref.servo_on = True
        s.enable_input[0] = not 900 <= tick < 1100
        s.enable_input[1] = not 300 <= tick < 450
        # Each command held for a while (a demand beyond the limit must last 0.1 s to latch).
        codes = np.where(rng.random(N_DAC) < 0.015, rng.integers(-2600, 2600, size=N_DAC), codes)
        if tick in overload:
            codes[joints[3].dac_channel] = 2000
        expected = {}
        for _, w, _, ref in wired:
            volts = max(-2048, min(2047, int(codes[w.dac_channel]))) * 10.0 / 2048
            on = s.enable_input[w.arm]
            expected[w] = w.direction * ref.torque(volts) if on else 0.0
            stopped_ticks += not on
        sample = s.exchange(codes)
        for k, w, d, ref in wired:
            assert s.plant.tau[w.arm, w.joint] == expected[w]
            ref.supervise(w.direction * s.plant.qd[w.arm, w.joint],
                          w.direction * s.plant.q[w.arm, w.joint], s.period_s)
            latched.update(ref.alarms)
            _assert_same(d, ref)
            assert bool(sample.status >> k & 1) == bool(ref.alarms)
    assert stopped_ticks > 0 and {"A1", "A2", "A3", "A9"} <= latched, latched

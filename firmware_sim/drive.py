"""The motor driver of one joint (NSK Megatorque EE-type), as the stand-in models it.

Its register-level state is what the set-up commands of the drive chain change: torque mode
(TM), analog-command mode (AC), servo on/off, latched alarms. Only in torque mode with the
analog command selected and the servo on does the analog input make torque; otherwise the
motor is unpowered and free (zero torque), which is what a servo-off NSK drive does.
"""

from dataclasses import dataclass, field

from firmware_sim.sensors import DAC_FULL_SCALE_V

# Alarm codes (CHOSEN; the thesis does not list the driver's codes).
ALARM_OVER_SPEED = "A1"
ALARM_TORQUE_LIMIT = "A2"
ALARM_OVER_TRAVEL = "A3"
ALARM_INJECTED = "A9"


@dataclass
class DriveModel:
    """One joint's driver: set-up state, latched alarms, volts-to-torque conversion."""

    tau_max: float  # N m at +-10 V on the analog input (RIG.md: assumed full scale)
    qd_max: float  # rad/s, over-speed alarm threshold
    torque_mode: bool = False
    analog_mode: bool = False
    servo_on: bool = False
    alarms: list[str] = field(default_factory=list)

    @property
    def active(self) -> bool:
        """True when the analog input commands torque."""
        return self.torque_mode and self.analog_mode and self.servo_on and not self.alarms

    @property
    def alarm_output(self) -> bool:
        """The driver's alarm output line (wired to an I/O board status bit)."""
        return bool(self.alarms)

    def torque(self, volts: float) -> float:
        """Torque (N m) the motor makes for an analog command, 0 unless active."""
        if not self.active:
            return 0.0
        return max(-1.0, min(1.0, volts / DAC_FULL_SCALE_V)) * self.tau_max

    def raise_alarm(self, code: str):
        if code not in self.alarms:
            self.alarms.append(code)
        self.servo_on = False

    def clear_alarms(self):
        self.alarms.clear()

    def supervise(self, qd: float):
        """Latch the over-speed alarm from the joint's true velocity."""
        if abs(qd) > self.qd_max:
            self.raise_alarm(ALARM_OVER_SPEED)

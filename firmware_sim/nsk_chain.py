"""The NSK drivers' daisy chain as its RS-232C line sees it: CR-terminated ASCII commands,
echo, a `:` prompt, readouts and `?` errors (the PROCOMM session of thesis appendix C).

Addressing (CHOSEN; the thesis does not describe it): every drive on the chain hears every
byte; `AXn` (n = 0..15, the drive's address switch) selects the drive that decodes and answers
the following commands, until the next `AXn`. At power-up the lowest address is selected.
The line echo is made by the chain's line interface, so the echo never depends on which drive
is selected. Byte for byte:

    received             sent back
    any byte             the same byte, except CR -> CR LF and BS -> BS SP BS
    a decoded command    readout lines (SP data CR LF), then the prompt ':'
    a refused command    SP message '?' CR LF, then ':'

Commands (to the selected drive): TM torque mode, PM position mode, AC analog command,
SC serial command, SV servo on, MO servo off, TA tell alarms, CL clear alarms, TS tell
settings, ?XX read parameter XX, XXn write parameter XX, /NSK ON password (valid for the one
command after it). Parameters: see PARAMETERS. docs/wire.md has the full table.
"""

import math
from dataclasses import dataclass

from firmware_sim.drive import ALARM_TEXT, DriveModel

CR, LF, BS = 0x0D, 0x0A, 0x08
PROMPT = b":"
PASSWORD = "/NSK ON"
MAX_LINE = 64  # bytes; a longer line is decoded as what it is (an unknown command)

ERR_RANGE = "RANGE OVER"
ERR_CONDITION = "COND. MISMATCH"
ERR_PASSWORD = "PASSWORD REQUIRED"
ERR_READ_ONLY = "READ ONLY"


class CommandError(Exception):
    """A command refused by a drive; the message is what goes on the line before '?'."""


@dataclass(frozen=True)
class Parameter:
    """One drive parameter on the line: text format, range, and whether writes need the
    password or are refused."""

    attribute: str
    kind: type  # int or float
    lo: float
    hi: float
    protected: bool = True
    read_only: bool = False
    decimals: int = 2


# Names and units are the stand-in's own (CHOSEN): TL % of maximum torque, OS rev/s,
# OTM / OTP resolver counts from q = 0 (both 0: over-travel check off), PG 1/s and VG
# N m s/rad (servo-lock loop of position mode), ID the address switch, RR resolver counts/rev.
PARAMETERS = {
    "TL": Parameter("torque_limit_pct", int, 0, 100),
    "OS": Parameter("over_speed_rps", float, 0.1, 10.0),
    "OTM": Parameter("over_travel_minus", int, -(1 << 23), (1 << 23) - 1),
    "OTP": Parameter("over_travel_plus", int, -(1 << 23), (1 << 23) - 1),
    "PG": Parameter("position_gain", float, 0.0, 100.0),
    "VG": Parameter("velocity_gain", float, 0.0, 100.0, decimals=3),
    "ID": Parameter("", int, 0, 15, read_only=True),
    "RR": Parameter("counts_per_rev", int, 0, 1 << 24, read_only=True),
}


class NskChain:
    """Drives at addresses 0..15 on one line; `receive(bytes)` returns what the line sends.

    Pure protocol: it is fed bytes by whoever owns the line (a pty, or an in-process stream
    for lockstep runs) and holds no clock.
    """

    def __init__(self, drives: dict[int, DriveModel]):
        if not drives:
            raise ValueError("a drive chain needs at least one drive")
        for axis in drives:
            if not 0 <= axis <= 15:
                raise ValueError(f"chain address {axis} outside 0..15")
        self.drives = dict(drives)
        self.selected = min(self.drives)
        self._line = bytearray()
        self._password = False

    def receive(self, data: bytes) -> bytes:
        """Feed received bytes; returns the echo and every answer they complete."""
        out = bytearray()
        for b in data:
            if b == CR:
                out += b"\r\n"
                out += self._decode(self._line.decode("latin-1"))
                self._line.clear()
            elif b == BS:
                if self._line:
                    self._line.pop()
                    out += b"\b \b"
            else:
                out.append(b)
                if len(self._line) < MAX_LINE:
                    self._line.append(b)
        return bytes(out)

    # -- decoding -------------------------------------------------------------------------
    def _decode(self, text: str) -> bytes:
        password, self._password = self._password, False
        command = text.strip().upper()
        if not command:
            return PROMPT
        try:
            if command == PASSWORD:
                self._password = True
                lines = []
            else:
                lines = self._execute(command, text.strip(), password)
        except CommandError as exc:
            return b" " + str(exc).encode("latin-1") + b"?\r\n" + PROMPT
        return b"".join(b" " + line.encode("latin-1") + b"\r\n" for line in lines) + PROMPT

    def _execute(self, command: str, typed: str, password: bool) -> list[str]:
        if command.startswith("AX") and command[2:].isdigit():
            axis = int(command[2:])
            if axis not in self.drives:
                raise CommandError(ERR_RANGE)
            self.selected = axis
            return []
        d = self.drives[self.selected]
        if command in ("TM", "PM", "AC", "SC"):
            if d.servo_on:
                raise CommandError(ERR_CONDITION)  # modes change only with the servo off
            if command in ("TM", "PM"):
                d.torque_mode = command == "TM"
            else:
                d.analog_mode = command == "AC"
            return []
        if command == "SV":
            if d.alarms:
                raise CommandError(ERR_CONDITION)
            d.servo_on = True
            return []
        if command == "MO":
            d.servo_on = False
            return []
        if command == "TA":
            return [f"{code} {ALARM_TEXT.get(code, 'ALARM')}" for code in d.alarms] or ["NORMAL"]
        if command == "CL":
            if d.alarm_cause_persists():
                raise CommandError(ERR_CONDITION)
            d.clear_alarms()
            return []
        if command == "TS":
            return self._settings(d)
        if command.startswith("?") and command[1:] in PARAMETERS:
            return [command[1:] + self._read(d, command[1:])]
        name = command.rstrip("0123456789.+-")
        if name in PARAMETERS and name != command:
            self._write(d, name, command[len(name):], typed, password)
            return []
        raise CommandError(typed)  # an unknown command is answered with its own text

    def _settings(self, d: DriveModel) -> list[str]:
        return [f"AX{self.selected}", "TM" if d.torque_mode else "PM",
                "AC" if d.analog_mode else "SC", "SV" if d.servo_on else "MO"] + \
            [name + self._read(d, name) for name in PARAMETERS if name not in ("ID", "RR")]

    def _read(self, d: DriveModel, name: str) -> str:
        p = PARAMETERS[name]
        value = self._get(d, name)
        return str(int(value)) if p.kind is int else f"{value:.{p.decimals}f}"

    def _get(self, d: DriveModel, name: str):
        if name == "ID":  # the address switch is the chain's, not the drive model's
            return self.selected
        return getattr(d, PARAMETERS[name].attribute)

    def _write(self, d: DriveModel, name: str, text: str, typed: str, password: bool):
        p = PARAMETERS[name]
        if p.read_only:
            raise CommandError(ERR_READ_ONLY)
        if p.protected and not password:
            raise CommandError(ERR_PASSWORD)
        try:
            value = p.kind(text)
        except ValueError:
            raise CommandError(typed) from None
        if not (math.isfinite(value) and p.lo <= value <= p.hi):
            raise CommandError(ERR_RANGE)
        setattr(d, p.attribute, value)


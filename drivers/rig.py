"""The rig description: which driver, channel, scaling, zero offset and sensor each joint
and accelerometer of each arm uses. The default is the thesis rig (appendix D, docs/rig.md).

A description is plain data (a TOML table or JSON object in the service); `RigDescription.
from_dict` refuses unknown keys and bad values with the field named.
"""

import dataclasses
import math
from dataclasses import asdict, dataclass, field, fields

import numpy as np

from drivers.errors import RigDescriptionError

ARMS = ("left", "right")
DRIVE_KINDS = ("nsk", "cia402")
# Datasheet values of Table D-2: volts at 0 g and V/g, the host's defaults per type.
ACCEL_DATASHEETS = {"NOVA": (2.5, 1.25), "ACCESS": (2.5, 2.0)}
N_DAC, N_COUNTERS, N_ADC = 8, 8, 8  # channels of the I/O bridge
# The shortest control period (s) of a rig of four CiA-402 drives behind the stand-in's CAN
# server (python-can-remote over TCP): one tick's RPDOs, SYNC and TPDOs, measured with
# bench/can_tick.py (docs/wire.md, "The CAN rig's control period").
CAN_REMOTE_PERIOD_S = 2e-3


@dataclass(frozen=True)
class JointConfig:
    """One joint: arm "left"/"right", joint 1 (shoulder) or 2 (elbow)."""

    arm: str
    joint: int
    drive: str = "nsk"
    axis: int = 0  # address on the drive chain (NSK, 0..15) or CANopen node id (CiA-402)
    dac_channel: int = 0  # NSK only: a CiA-402 drive takes its torque on CAN
    counter_channel: int = 0  # NSK only: a CiA-402 drive reports its position on CAN
    counts_per_rev: int = 614400
    direction: int = 1  # +1: counts and torque positive with q
    zero_offset_rad: float = 0.0  # q when the counters are cleared (the home pose)
    torque_at_10v_nm: float = 88.2  # analog-input scaling: +10 V commands this torque
    torque_limit_nm: float = 88.2  # the host never commands more


@dataclass(frozen=True)
class AccelConfig:
    """One accelerometer axis on link 2 of an arm."""

    arm: str
    axis: str  # "x" along link 2, "y" across it
    adc_channel: int
    sensor: str = "NOVA"
    zero_v: float | None = None  # None: the datasheet value of `sensor`
    sensitivity_v_per_g: float | None = None
    radius_m: float = 0.15  # distance from the elbow axis along link 2

    def volts_at_zero(self) -> float:
        return ACCEL_DATASHEETS[self.sensor][0] if self.zero_v is None else self.zero_v

    def sensitivity(self) -> float:
        s = self.sensitivity_v_per_g
        return ACCEL_DATASHEETS[self.sensor][1] if s is None else s


# CHOSEN home pose (the counters are cleared there): mirror-symmetric, elbows out (away from
# the other arm, so the elbow motor housings behind link 2 face outward), the end-effectors
# 0.24 m apart at y = 0.26 m in the common frame.
HOME_POSE = {"left": (1.9, -1.6), "right": (math.pi - 1.9, 1.6)}


def thesis_joints() -> tuple[JointConfig, ...]:
    spec = {1: (614400, 88.2), 2: (409600, 9.8)}  # Table D-1: counts/rev, max torque
    out = []
    for a, arm in enumerate(ARMS):
        for j in (1, 2):
            ch = 2 * a + (j - 1)
            cpr, tmax = spec[j]
            out.append(JointConfig(arm=arm, joint=j, axis=ch, dac_channel=ch, counter_channel=ch,
                                   counts_per_rev=cpr, zero_offset_rad=HOME_POSE[arm][j - 1],
                                   torque_at_10v_nm=tmax, torque_limit_nm=tmax))
    return tuple(out)


def thesis_accels() -> tuple[AccelConfig, ...]:
    return (AccelConfig("left", "x", 0, "NOVA"), AccelConfig("left", "y", 1, "ACCESS"),
            AccelConfig("right", "x", 2, "NOVA"), AccelConfig("right", "y", 3, "ACCESS"))


@dataclass(frozen=True)
class RigDescription:
    name: str = "thesis"
    joints: tuple[JointConfig, ...] = field(default_factory=thesis_joints)
    accels: tuple[AccelConfig, ...] = field(default_factory=thesis_accels)
    # The shortest control period (s) the rig's links sustain; a setup with a shorter
    # period_s is refused on it (drivers.connect.check_links). None: no bound stated.
    min_period_s: float | None = None

    def __post_init__(self):
        validate(self)

    def joint(self, arm: str, joint: int) -> JointConfig:
        for j in self.joints:
            if j.arm == arm and j.joint == joint:
                return j
        raise KeyError((arm, joint))

    def home_pose(self) -> np.ndarray:
        """[arm, joint] rad: the home pose, where the counters are cleared (the joints'
        zero offsets), arms in ARMS order."""
        return np.array([[self.joint(arm, j).zero_offset_rad for j in (1, 2)] for arm in ARMS],
                        dtype=np.float64)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "RigDescription":
        """Build from plain data; unknown keys and bad types are refused with the field."""
        _check_keys(data, {f.name for f in fields(cls)}, "rig")
        joints = tuple(_build(JointConfig, d, f"joints[{i}]")
                       for i, d in enumerate(data.get("joints", [])))
        accels = tuple(_build(AccelConfig, d, f"accels[{i}]")
                       for i, d in enumerate(data.get("accels", [])))
        period = data.get("min_period_s")
        if period is not None and (not isinstance(period, int | float)
                                   or isinstance(period, bool)):
            raise RigDescriptionError("rig.min_period_s", f"must be a number of seconds or "
                                                          f"null, got {period!r}")
        return cls(name=str(data.get("name", "rig")), joints=joints or thesis_joints(),
                   accels=accels if "accels" in data else thesis_accels(),
                   min_period_s=None if period is None else float(period))

    def on_can_drives(self) -> "RigDescription":
        """This rig with every joint on a CiA-402 drive, node ids 1..4 in the order left
        shoulder, left elbow, right shoulder, right elbow, and the control period of such a
        rig behind the stand-in's CAN server (CAN_REMOTE_PERIOD_S, or the rig's own if
        longer); named "<name>-cia402"."""
        order = sorted(self.joints, key=lambda j: (ARMS.index(j.arm), j.joint))
        axes = {(j.arm, j.joint): k + 1 for k, j in enumerate(order)}
        joints = tuple(dataclasses.replace(j, drive="cia402", axis=axes[(j.arm, j.joint)])
                       for j in self.joints)
        return dataclasses.replace(self, name=f"{self.name}-cia402", joints=joints,
                                   min_period_s=max(self.min_period_s or 0.0,
                                                    CAN_REMOTE_PERIOD_S))


def _check_keys(data, allowed, where):
    if not isinstance(data, dict):
        raise RigDescriptionError(where, f"must be a table, got {type(data).__name__}")
    for key in data:
        if key not in allowed:
            raise RigDescriptionError(f"{where}.{key}", "unknown key")


def _build(kind, data, where):
    _check_keys(data, {f.name for f in fields(kind)}, where)
    for f in fields(kind):
        if f.name in data:
            value = data[f.name]
            want = {int: int, float: (int, float), str: str}.get(f.type)
            if want is not None and (not isinstance(value, want) or isinstance(value, bool)):
                raise RigDescriptionError(f"{where}.{f.name}",
                                          f"must be {f.type}, got {value!r}")
    try:
        return kind(**data)
    except TypeError as exc:
        raise RigDescriptionError(where, str(exc)) from None


def validate(rig: RigDescription):
    """Raise RigDescriptionError naming the first bad field."""
    seen: dict[tuple[str, int], str] = {}
    if rig.min_period_s is not None and not (math.isfinite(rig.min_period_s)
                                             and rig.min_period_s > 0):
        raise RigDescriptionError("rig.min_period_s", f"must be a finite number of seconds > 0, "
                                                      f"got {rig.min_period_s}")

    def claim(kind, channel, limit, where):
        if not 0 <= channel < limit:
            raise RigDescriptionError(where, f"channel {channel} outside 0..{limit - 1}")
        key = (kind, channel)
        if key in seen:
            raise RigDescriptionError(where, f"duplicate channel {channel} "
                                             f"(already used by {seen[key]})")
        seen[key] = where.rsplit(".", 1)[0]

    joints_seen = {}
    axes_seen = {}
    for i, j in enumerate(rig.joints):
        w = f"joints[{i}]"
        if j.arm not in ARMS:
            raise RigDescriptionError(f"{w}.arm", f"must be one of {ARMS}, got {j.arm!r}")
        if j.joint not in (1, 2):
            raise RigDescriptionError(f"{w}.joint", f"must be 1 or 2, got {j.joint!r}")
        if (j.arm, j.joint) in joints_seen:
            raise RigDescriptionError(w, f"{j.arm} joint {j.joint} described twice "
                                         f"(also {joints_seen[(j.arm, j.joint)]})")
        joints_seen[(j.arm, j.joint)] = w
        if j.drive not in DRIVE_KINDS:
            raise RigDescriptionError(f"{w}.drive", f"must be one of {DRIVE_KINDS}, "
                                                    f"got {j.drive!r}")
        if (j.drive, j.axis) in axes_seen:
            first = axes_seen[(j.drive, j.axis)]
            raise RigDescriptionError(f"{w}.axis", f"duplicate {j.drive} axis {j.axis} "
                                                   f"(already used by {first})")
        axes_seen[(j.drive, j.axis)] = w
        if j.drive == "nsk":
            if not 0 <= j.axis <= 15:
                raise RigDescriptionError(f"{w}.axis", f"NSK chain address must be 0..15, "
                                                       f"got {j.axis}")
            claim("dac", j.dac_channel, N_DAC, f"{w}.dac_channel")
            claim("counter", j.counter_channel, N_COUNTERS, f"{w}.counter_channel")
        elif not 1 <= j.axis <= 126:  # 127 is the host's own node id (its heartbeat)
            raise RigDescriptionError(f"{w}.axis", f"CANopen node id must be 1..126, "
                                                   f"got {j.axis}")
        if j.counts_per_rev <= 0:
            raise RigDescriptionError(f"{w}.counts_per_rev",
                                      f"must be > 0, got {j.counts_per_rev}")
        if j.direction not in (-1, 1):
            raise RigDescriptionError(f"{w}.direction", f"must be +1 or -1, got {j.direction}")
        if not j.torque_at_10v_nm or not math.isfinite(j.torque_at_10v_nm):
            raise RigDescriptionError(f"{w}.torque_at_10v_nm",
                                      "scale must be finite and non-zero, "
                                      f"got {j.torque_at_10v_nm}")
        if not 0 < j.torque_limit_nm <= abs(j.torque_at_10v_nm):
            raise RigDescriptionError(f"{w}.torque_limit_nm",
                                      f"must be in (0, {abs(j.torque_at_10v_nm)}], "
                                      f"got {j.torque_limit_nm}")
        if not math.isfinite(j.zero_offset_rad):
            raise RigDescriptionError(f"{w}.zero_offset_rad", "must be finite")
    for arm in ARMS:
        for jn in (1, 2):
            if (arm, jn) not in joints_seen:
                raise RigDescriptionError("joints", f"{arm} joint {jn} is missing")
    accel_seen = {}
    for i, a in enumerate(rig.accels):
        w = f"accels[{i}]"
        if a.arm not in ARMS:
            raise RigDescriptionError(f"{w}.arm", f"must be one of {ARMS}, got {a.arm!r}")
        if a.axis not in ("x", "y"):
            raise RigDescriptionError(f"{w}.axis", f"must be 'x' or 'y', got {a.axis!r}")
        if (a.arm, a.axis) in accel_seen:
            raise RigDescriptionError(w, f"{a.arm} {a.axis} accelerometer described twice")
        accel_seen[(a.arm, a.axis)] = w
        if a.sensor not in ACCEL_DATASHEETS:
            raise RigDescriptionError(f"{w}.sensor", f"unknown sensor type {a.sensor!r}; "
                                                     f"known: {sorted(ACCEL_DATASHEETS)}")
        if a.sensitivity() == 0 or not math.isfinite(a.sensitivity()):
            raise RigDescriptionError(f"{w}.sensitivity_v_per_g",
                                      f"scale must be finite and non-zero, got {a.sensitivity()}")
        claim("adc", a.adc_channel, N_ADC, f"{w}.adc_channel")

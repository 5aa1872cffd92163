"""Setup keys of the estimation stack (the `estimation` table of a setup), validated like the
rig description: unknown keys and bad values are refused with the key named.

    [estimation]
    feed = "ekf_d"                    # which estimate feeds the observer: second_difference,
                                      # accelerometer, ekf_k or ekf_d (the others are logged)
    [estimation.second_difference]
    cutoff_hz = 20.0                  # Butterworth cut-off (Table 3-2 / 5-2 values at 1 / 6 ms)
    [estimation.accelerometer]
    cutoff_hz = 20.0
    bias = [[0, 0], [0, 0]]           # residual sensor bias [arm, (x, y)] m/s^2
    [estimation.ekf_k]                # and [estimation.ekf_d], same keys
    Q = [0, 0, 0, 0, 5e-5, 5e-5]      # 6 x 6 or its diagonal, positive semi-definite
    R = [1e-12, 1e-12, 0.8, 0.8]      # 4 x 4 or its diagonal, positive definite
    P0 = [1e-10, 1e-10, 1, 1, 100, 100]
    [estimation.ekf_d]
    model = "controller"              # "controller" (the ArmModel), "thesis" (SRCUA results
                                      # of 4.1.3) or a 2 x 6 table of eq. 4-18 rows
    [estimation.identification]
    enabled = false
    regressor = "4-18"                # or "4-15"
    algorithm = "srcua"               # or "rlsm"
    source = "ekf_d"                  # the acceleration it learns from (any feed name)
    r = [1e-2, 1e-4]                  # torque noise variance per joint (N m)^2
    P0 = 1.0                          # scalar, diagonal or n x n, positive definite
    forgetting = 1.0                  # (0, 1]
    min_speed = 0.02                  # rad/s: a joint's samples nearer rest are not used
    dtype = "float64"                 # or "float32"
"""

from dataclasses import dataclass, field

import numpy as np

from hil.estimation.ekf import covariance_matrix
from hil.estimation.ekf_kinematic import DEFAULT_P0, THESIS_Q, THESIS_R
from hil.estimation.identification import DEFAULT_MIN_SPEED, DEFAULT_R, REGRESSORS

FEEDS = ("second_difference", "accelerometer", "ekf_k", "ekf_d")
MODELS = ("controller", "thesis")


@dataclass(frozen=True)
class EkfSettings:
    Q: np.ndarray = field(default_factory=lambda: THESIS_Q.copy())
    R: np.ndarray = field(default_factory=lambda: THESIS_R.copy())
    P0: np.ndarray = field(default_factory=lambda: DEFAULT_P0.copy())


@dataclass(frozen=True)
class IdentificationSettings:
    enabled: bool = False
    regressor: str = "4-18"
    algorithm: str = "srcua"
    source: str = "ekf_d"
    r: tuple[float, float] = DEFAULT_R
    P0: np.ndarray = field(default_factory=lambda: np.array(1.0))
    forgetting: float = 1.0
    dtype: str = "float64"
    min_speed: float = DEFAULT_MIN_SPEED


@dataclass(frozen=True)
class EstimationSettings:
    feed: str = "ekf_d"
    second_difference_cutoff_hz: float = 20.0
    accelerometer_cutoff_hz: float = 20.0
    accelerometer_bias: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))
    ekf_k: EkfSettings = field(default_factory=EkfSettings)
    ekf_d: EkfSettings = field(default_factory=EkfSettings)
    ekf_d_model: str | np.ndarray = "controller"
    identification: IdentificationSettings = field(default_factory=IdentificationSettings)

    @classmethod
    def from_dict(cls, data: dict, where: str = "estimation") -> "EstimationSettings":
        """Build from plain data (a setup's `estimation` table); ValueError names the key."""
        _keys(data, {"feed", "second_difference", "accelerometer", "ekf_k", "ekf_d",
                     "identification"}, where)
        feed = data.get("feed", "ekf_d")
        if feed not in FEEDS:
            raise ValueError(f"{where}.feed: must be one of {FEEDS}, got {feed!r}")
        sd = data.get("second_difference", {})
        _keys(sd, {"cutoff_hz"}, f"{where}.second_difference")
        acc = data.get("accelerometer", {})
        _keys(acc, {"cutoff_hz", "bias"}, f"{where}.accelerometer")
        bias = np.asarray(acc.get("bias", np.zeros((2, 2))), dtype=np.float64)
        if bias.shape != (2, 2) or not np.all(np.isfinite(bias)):
            raise ValueError(f"{where}.accelerometer.bias: must be finite [arm, (x, y)] 2 x 2, "
                             f"got shape {bias.shape}")
        ekf_d = dict(data.get("ekf_d", {}))
        model = ekf_d.pop("model", "controller")
        if isinstance(model, str):
            if model not in MODELS:
                raise ValueError(f"{where}.ekf_d.model: must be one of {MODELS} or a 2 x 6 "
                                 f"table, got {model!r}")
        else:
            model = np.asarray(model, dtype=np.float64)
            if model.shape != (2, 6) or not np.all(np.isfinite(model)):
                raise ValueError(f"{where}.ekf_d.model: a table must be finite 2 x 6 (eq. 4-18 "
                                 f"rows), got shape {model.shape}")
        return cls(feed=feed,
                   second_difference_cutoff_hz=_positive(sd, "cutoff_hz", 20.0,
                                                         f"{where}.second_difference"),
                   accelerometer_cutoff_hz=_positive(acc, "cutoff_hz", 20.0,
                                                     f"{where}.accelerometer"),
                   accelerometer_bias=bias,
                   ekf_k=_ekf(data.get("ekf_k", {}), f"{where}.ekf_k"),
                   ekf_d=_ekf(ekf_d, f"{where}.ekf_d"),
                   ekf_d_model=model,
                   identification=_identification(data.get("identification", {}),
                                                  f"{where}.identification"))

    def check_period(self, period_s: float, where: str = "estimation"):
        """Refuse cut-offs at or above the Nyquist frequency of the sampling period."""
        for key, fc in (("second_difference.cutoff_hz", self.second_difference_cutoff_hz),
                        ("accelerometer.cutoff_hz", self.accelerometer_cutoff_hz)):
            if fc >= 0.5 / period_s:
                raise ValueError(f"{where}.{key}: {fc} Hz is not below the Nyquist frequency "
                                 f"{0.5 / period_s:g} Hz of a {period_s * 1e3:g} ms period")


def _keys(data, allowed, where):
    if not isinstance(data, dict):
        raise ValueError(f"{where}: must be a table, got {type(data).__name__}")
    for key in data:
        if key not in allowed:
            raise ValueError(f"{where}.{key}: unknown key")


def _positive(data, key, default, where):
    v = data.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(v) or v <= 0:
        raise ValueError(f"{where}.{key}: must be a finite number > 0, got {v!r}")
    return float(v)


def _ekf(data, where) -> EkfSettings:
    _keys(data, {"Q", "R", "P0"}, where)
    return EkfSettings(Q=covariance_matrix(f"{where}.Q", data.get("Q", THESIS_Q), 6),
                       R=covariance_matrix(f"{where}.R", data.get("R", THESIS_R), 4,
                                           definite=True),
                       P0=covariance_matrix(f"{where}.P0", data.get("P0", DEFAULT_P0), 6))


def _identification(data, where) -> IdentificationSettings:
    _keys(data, {"enabled", "regressor", "algorithm", "source", "r", "P0", "forgetting",
                 "dtype", "min_speed"}, where)
    enabled = data.get("enabled", False)
    if not isinstance(enabled, bool):
        raise ValueError(f"{where}.enabled: must be true or false, got {enabled!r}")
    regressor = data.get("regressor", "4-18")
    if regressor not in REGRESSORS:
        raise ValueError(f"{where}.regressor: must be one of {sorted(REGRESSORS)}, got "
                         f"{regressor!r}")
    algorithm = data.get("algorithm", "srcua")
    if algorithm not in ("rlsm", "srcua"):
        raise ValueError(f"{where}.algorithm: must be 'rlsm' or 'srcua', got {algorithm!r}")
    source = data.get("source", "ekf_d")
    if source not in FEEDS:
        raise ValueError(f"{where}.source: must be one of {FEEDS}, got {source!r}")
    r = np.asarray(data.get("r", DEFAULT_R), dtype=np.float64)
    if r.shape != (2,) or not np.all(np.isfinite(r)) or np.any(r <= 0):
        raise ValueError(f"{where}.r: must be two finite variances > 0, got {r.tolist()}")
    p0 = covariance_matrix(f"{where}.P0", data.get("P0", 1.0), REGRESSORS[regressor],
                           definite=True)
    lam = data.get("forgetting", 1.0)
    if isinstance(lam, bool) or not isinstance(lam, int | float) or not 0 < lam <= 1:
        raise ValueError(f"{where}.forgetting: must be in (0, 1], got {lam!r}")
    dtype = data.get("dtype", "float64")
    if dtype not in ("float64", "float32"):
        raise ValueError(f"{where}.dtype: must be 'float64' or 'float32', got {dtype!r}")
    vmin = data.get("min_speed", DEFAULT_MIN_SPEED)
    if isinstance(vmin, bool) or not isinstance(vmin, int | float) or not 0 <= vmin < np.inf:
        raise ValueError(f"{where}.min_speed: must be a finite number >= 0 rad/s, got {vmin!r}")
    return IdentificationSettings(enabled=enabled, regressor=regressor, algorithm=algorithm,
                                  source=source, r=(float(r[0]), float(r[1])), P0=p0,
                                  forgetting=float(lam), dtype=dtype, min_speed=float(vmin))

"""Estimation and identification (thesis 4.1.3, 5.5, appendices E and I, IMPEX of 3.3.1.4):
joint-acceleration estimators (second difference, accelerometers, EKF-K, EKF-D) run together
by EstimatorBank, RLSM / SRCUA identification on the regressors of eqs 4-15 and 4-18, and the
zero-order-hold import of linear controllers. See docs/estimation.md."""

from hil.estimation.accel_from_accelerometer import AccelerometerAcceleration
from hil.estimation.ekf import ExtendedKalmanFilter
from hil.estimation.ekf_dynamic import EkfDynamic
from hil.estimation.ekf_kinematic import EkfKinematic
from hil.estimation.estimators import EstimatorBank, signal_names
from hil.estimation.identification import RegressorIdentifier, identify_trace
from hil.estimation.linear_import import LinearBlock, discretize
from hil.estimation.second_difference import SecondDifference
from hil.estimation.settings import EstimationSettings

__all__ = ["AccelerometerAcceleration", "EkfDynamic", "EkfKinematic", "EstimationSettings",
           "EstimatorBank", "ExtendedKalmanFilter", "LinearBlock", "RegressorIdentifier",
           "SecondDifference", "discretize", "identify_trace", "signal_names"]

"""The accelerometers' output equation, written in the sensors' own frame.

The rig's two accelerometers of an arm sit on link 2, at radius r_x and r_y from the elbow
axis, and measure along link 2's x axis (along the link, away from the elbow) and y axis
(90 deg counter-clockwise from it). With phi1 = q1, phi2 = q1 + q2 (absolute link angles) the
point at radius r on link 2 is p = l1 e(phi1) + r e(phi2), e(phi) = (cos phi, sin phi), so

    p_dd = l1 (q1dd e_perp(phi1) - q1d^2 e(phi1)) + r (w2d e_perp(phi2) - w2^2 e(phi2)),
    w2 = q1d + q2d,  w2d = q1dd + q2dd.

In the frame of link 2, e(phi1) = (c2, -s2) and e_perp(phi1) = (s2, c2), hence

    a_x = l1 (q1dd s2 - q1d^2 c2) - r_x w2^2
    a_y = l1 (q1dd c2 + q1d^2 s2) + r_y (q1dd + q2dd)

(c2 = cos q2, s2 = sin q2). The outputs depend on q2 only, not on q1 or the base angle: the
sensor turns with the link. This is the output of EKF-K and EKF-D (thesis eq. I-3) written
where the sensors are; the thesis writes it in the base frame with its Jacobian I-4, whose
second row is printed with the wrong sign (-l1 C1 - l2 C12 for +l1 C1 + l2 C12).

State order everywhere in this package: x = (q1, q2, q1d, q2d, q1dd, q2dd) (thesis I-1).
"""

import math

from numba import njit


@njit(cache=True, error_model="numpy", inline="always")
def accel_output(l1, rx, ry, q2, q1d, q2d, q1dd, q2dd):
    """(a_x, a_y) in m/s^2 along link 2's axes, without bias or noise."""
    s2, c2 = math.sin(q2), math.cos(q2)
    w2 = q1d + q2d
    ax = l1 * (q1dd * s2 - q1d * q1d * c2) - rx * w2 * w2
    ay = l1 * (q1dd * c2 + q1d * q1d * s2) + ry * (q1dd + q2dd)
    return ax, ay


@njit(cache=True, error_model="numpy", inline="always")
def accel_output_jacobian(l1, rx, ry, q2, q1d, q2d, q1dd, q2dd, H):
    """d(a_x, a_y)/dx into the two rows of H (2 x 6, x = (q1, q2, q1d, q2d, q1dd, q2dd))."""
    s2, c2 = math.sin(q2), math.cos(q2)
    w2 = q1d + q2d
    H[0, 0] = 0.0
    H[0, 1] = l1 * (q1dd * c2 + q1d * q1d * s2)
    H[0, 2] = -2.0 * l1 * q1d * c2 - 2.0 * rx * w2
    H[0, 3] = -2.0 * rx * w2
    H[0, 4] = l1 * s2
    H[0, 5] = 0.0
    H[1, 0] = 0.0
    H[1, 1] = l1 * (-q1dd * s2 + q1d * q1d * c2)
    H[1, 2] = 2.0 * l1 * q1d * s2
    H[1, 3] = 0.0
    H[1, 4] = l1 * c2 + ry
    H[1, 5] = ry


@njit(cache=True, error_model="numpy", inline="always")
def joint_accel_from_accelerometers(l1, rx, ry, base_angle, q1, q2, q1d, q2d, ax, ay):
    """Thesis eq. 5-73, qdd = J^-1 (X_dd - J_d qd), from bias-free sensor-frame readings.

    The x reading is first moved to radius r_y (a_x(r_y) = a_x(r_x) + (r_x - r_y) w2^2, the
    only radius-dependent term along the link), so both components belong to one point; the
    reading is rotated from the sensor frame to the base frame by phi2 = base angle + q1 + q2;
    J is that point's base-frame Jacobian. det J = l1 r_y sin q2: returns (nan, nan) within
    |sin q2| < 1e-3 of the straight elbow, where the inverse does not exist.
    Returns (q1dd, q2dd) in rad/s^2.
    """
    w2 = q1d + q2d
    axp = ax + (rx - ry) * w2 * w2
    phi1 = base_angle + q1
    phi2 = phi1 + q2
    s1, c1 = math.sin(phi1), math.cos(phi1)
    s12, c12 = math.sin(phi2), math.cos(phi2)
    # Sensor frame -> base frame.
    xdd = c12 * axp - s12 * ay
    ydd = s12 * axp + c12 * ay
    r = ry
    j11 = -l1 * s1 - r * s12
    j12 = -r * s12
    j21 = l1 * c1 + r * c12
    j22 = r * c12
    # J_dot qd.
    bx = xdd - (-l1 * c1 * q1d * q1d - r * c12 * w2 * w2)
    by = ydd - (-l1 * s1 * q1d * q1d - r * s12 * w2 * w2)
    det = j11 * j22 - j12 * j21
    if abs(math.sin(q2)) < 1e-3:
        return math.nan, math.nan
    return (j22 * bx - j12 * by) / det, (j11 * by - j21 * bx) / det

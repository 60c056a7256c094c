"""An independent float64 numpy port of Pegasus' tutorial controller, for tests only.

Written from the tutorial's equations (the Pegasus tutorial's text), using scipy's rotations
(scalar-last quaternions, as Pegasus) and numpy's pinv, so it shares no code with quadjax.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
from scipy.spatial.transform import Rotation

IRIS_ROTORS = np.array(
    [[0.13799, -0.20672], [-0.12511, 0.21875], [0.13800, 0.20258], [-0.12415, -0.22235]]
)
IRIS_DIRS = np.array([-1.0, -1.0, 1.0, 1.0])
K_T = 8.54858e-6
K_M = 1e-6
W_MAX = 1100.0


def allocation(force, torque, xy=IRIS_ROTORS, dirs=IRIS_DIRS, k_t=K_T, k_m=K_M, w_max=W_MAX):
    """Pegasus' force_and_torques_to_velocities for rotors at ``xy`` (n, 2)."""
    n = len(dirs)
    A = np.zeros((4, n))
    A[0] = k_t
    A[1] = xy[:, 1] * k_t
    A[2] = -xy[:, 0] * k_t
    A[3] = k_m * dirs
    w2 = np.linalg.pinv(A) @ np.concatenate([[force], torque])
    w2 = np.where(w2 < 0, 0.0, w2)
    peak = np.max(w2)
    if peak >= w_max**2:
        w2 = w2 / (peak / w_max**2)
    return np.sqrt(w2)


def _vee(S):
    return np.array([-S[1, 2], S[0, 2], -S[0, 1]])


def control(p, q_xyzw, v, w, ref, integral, dt, Kp, Kd, Ki, Kr, Kw, m=1.5, g=9.81, feedforward_floor=0.0):
    """One update of the tutorial's controller; ``ref`` is (p, v, a, j, yaw, yaw_rate).
    ``feedforward_floor`` (quadjax's option, not the tutorial's): the jerk feed-forward scaled by
    ``min(1, (u1 / (floor m g))**2)``.

    Returns (rotor speeds, u1, tau, new integral, e_R, e_w).
    """
    p_ref, v_ref, a_ref, j_ref, yaw_ref, yaw_rate_ref = ref
    Rm = Rotation.from_quat(q_xyzw).as_matrix()
    ep = p - p_ref
    ev = v - v_ref
    integral = integral + ep * dt
    F_des = -np.diag(Kp) @ ep - np.diag(Kd) @ ev - np.diag(Ki) @ integral
    F_des = F_des + np.array([0.0, 0.0, m * g]) + m * a_ref
    Z_B = Rm[:, 2]
    u_1 = F_des @ Z_B
    Z_b_des = F_des / np.linalg.norm(F_des)
    X_c_des = np.array([np.cos(yaw_ref), np.sin(yaw_ref), 0.0])
    cross = np.cross(Z_b_des, X_c_des)
    Y_b_des = cross / np.linalg.norm(cross)
    X_b_des = np.cross(Y_b_des, Z_b_des)
    R_des = np.column_stack([X_b_des, Y_b_des, Z_b_des])
    e_R = 0.5 * _vee(R_des.T @ Rm - Rm.T @ R_des)
    hw = (m / u_1) * (j_ref - np.dot(Z_b_des, j_ref) * Z_b_des)
    if feedforward_floor > 0:
        hw = hw * min(1.0, (u_1 / (feedforward_floor * m * g)) ** 2)
    w_des = np.array([-np.dot(hw, Y_b_des), np.dot(hw, X_b_des), yaw_rate_ref * Z_b_des[2]])
    e_w = w - w_des
    tau = -np.diag(Kr) @ e_R - np.diag(Kw) @ e_w
    return allocation(u_1, tau), u_1, tau, integral, e_R, e_w


def row_schedule(t_rows, dt, num_steps, t0=0.0):
    """The seed's reference row at each update, in exact rational arithmetic: the time of update
    ``k`` is ``t0 + (k + 1) dt`` and the row advances (at most one a call) when it has reached the
    next row's time. (Pegasus' float64 running sum ``time += dt`` falls just below some exact
    ties, e.g. 5 steps of 0.004 s against a row at 0.02 s.) Times are taken as their decimals
    (9 places), as a CSV writes them."""
    def exact(x):
        return Fraction(str(round(float(x), 9)))

    rows = [exact(t) for t in t_rows]
    index, out = 0, []
    for k in range(num_steps):
        time = exact(t0) + (k + 1) * exact(dt)
        if index < len(rows) - 1 and time >= rows[index + 1]:
            index += 1
        out.append(index)
    return np.array(out)

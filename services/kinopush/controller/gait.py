"""Gait schedule and foot placement shared by the controller and the mapper.

Gait: alternating single support, period T = 0.4 s: phase in [0, 0.5) = left swing (right
stance), [0.5, 1) = right swing (left stance). The gait clock starts at the first controller
tick at or after the command start time, so contact switches coincide with MPC updates.
"""
from __future__ import annotations

import math

import numpy as np

GAIT_PERIOD = 0.4
SWING_TIME = GAIT_PERIOD / 2
#: Raibert velocity-feedback gain k (s).
K_RAIBERT = 0.08
MAX_STEP = 0.22   # m, max foothold offset from the predicted CoM (horizontal)


def gait_start_time(t_start: float, ctrl_dt: float) -> float:
    return math.ceil(t_start / ctrl_dt - 1e-9) * ctrl_dt


def phase_at(t: float, t0: float, period: float = GAIT_PERIOD) -> float:
    """Gait phase in [0, 1) at time t (t >= t0)."""
    return ((t - t0) / period) % 1.0


def stance_of_phase(phase: float) -> tuple[int, int]:
    """(left, right) stance flags for a walking phase."""
    return (0, 1) if phase < 0.5 else (1, 0)


def swing_progress(phase: float) -> float:
    """Progress s in [0, 1) of the current swing."""
    return (phase % 0.5) / 0.5


def foothold(*, p_c, v_c, v_des, offset, t_remaining: float, stance_time: float = SWING_TIME,
             k: float = K_RAIBERT) -> np.ndarray:
    """Raibert foothold with the optimal-pose capture-point offset (paper eq. foot placement).

    p_des = p_c(td) + (p_f_opt - p_c_opt) + v_c T_st / 2 + k (v_c - v_des), where p_c(td) =
    p_c + v_c t_remaining is the CoM predicted at touchdown (horizontal components; z = 0).
    """
    p_c = np.asarray(p_c, float)
    v = np.asarray(v_c, float)[:2]
    vd = np.asarray(v_des, float)[:2]
    base = p_c[:2] + v * t_remaining
    step = np.asarray(offset, float)[:2] + v * stance_time / 2 + k * (v - vd)
    d = step - np.asarray(offset, float)[:2]
    n = np.linalg.norm(d)
    if n > MAX_STEP:
        step = np.asarray(offset, float)[:2] + d * MAX_STEP / n
    return np.array([base[0] + step[0], base[1] + step[1], 0.0])


def clamp_foothold(p_xy, limit) -> np.ndarray:
    """Foothold (2,) moved back onto the half-plane n . p <= d if it lies beyond it (``limit`` =
    [n_x, n_y, d], unit n, W; MpcWrench.foot_limit_W): along -n, so its lateral position stays.
    The no-limit value [0, 0, 0] leaves every foothold unchanged."""
    p = np.asarray(p_xy, float)
    e = float(limit[0] * p[0] + limit[1] * p[1] - limit[2])
    if e <= 0.0:
        return p
    return np.array([p[0] - e * limit[0], p[1] - e * limit[1]])


def swing_point(p0, p1, s: float, *, height: float, duration: float, s_touchdown: float = 1.0):
    """Swing-foot position and velocity at progress s: cubic in xy, bump in z, both complete at
    ``s_touchdown`` (in (0, 1]; then held at p1, which may lie below the ground: the foot is on
    it before the stance starts, instead of arriving late and being slammed down by the stance
    torques)."""
    s = min(max(s, 0.0), 1.0)
    dur = duration * s_touchdown
    s = min(s / s_touchdown, 1.0)
    p0 = np.asarray(p0, float)
    p1 = np.asarray(p1, float)
    b = 3 * s * s - 2 * s ** 3
    db = (6 * s - 6 * s * s) / dur
    p = p0 + (p1 - p0) * b
    v = (p1 - p0) * db
    bump = 16 * s * s * (1 - s) ** 2
    dbump = 16 * (2 * s * (1 - s) ** 2 - 2 * s * s * (1 - s)) / dur
    p[2] = p0[2] + (p1[2] - p0[2]) * b + height * bump
    v[2] = (p1[2] - p0[2]) * db + height * dbump
    return p, v

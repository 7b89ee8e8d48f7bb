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
#: m^2: a squared step below this is below MAX_STEP however it is rounded
_MAX_STEP2_SURE = MAX_STEP * MAX_STEP * (1.0 - 1e-9)


def norm(v) -> float:
    """Euclidean norm of a 1-D float array: np.linalg.norm's arithmetic for a vector (the square
    root of v . v, so the same bits), without its dispatch."""
    return math.sqrt(v.dot(v))


def clip(x: float, lo: float, hi: float) -> float:
    """np.clip of one float with its comparisons (a NaN x passes through, a NaN bound wins, a tie
    keeps x: signed zeros come out as np.clip gives them), without its dispatch."""
    if x == x:
        if not x >= lo:
            x = lo
        if not x <= hi and x == x:
            x = hi
    return x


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
    Arrays (m, m/s, W); :func:`foothold_xy` is the same on floats.
    """
    p_c, v, vd, off = (np.asarray(x, float).tolist() for x in (p_c, v_c, v_des, offset))
    x, y = foothold_xy(p_c[0], p_c[1], v[0], v[1], (vd[0], vd[1]), (off[0], off[1]), t_remaining,
                       stance_time=stance_time, k=k)
    return np.array([x, y, 0.0])


def foothold_xy(c_x: float, c_y: float, v_x: float, v_y: float, v_des_xy, offset_xy,
                t_remaining: float, *, stance_time: float = SWING_TIME,
                k: float = K_RAIBERT) -> tuple[float, float]:
    """:func:`foothold`'s horizontal (x, y), m, W, from the CoM position (c_x, c_y) and velocity
    (v_x, v_y), the desired velocity and the pose offset as (x, y) pairs: the mapper's 1 kHz loop
    (Python floats: the same IEEE operations as the array form, so the same bits)."""
    vd_x, vd_y = v_des_xy
    o_x, o_y = offset_xy
    s_x = o_x + v_x * stance_time / 2 + k * (v_x - vd_x)
    s_y = o_y + v_y * stance_time / 2 + k * (v_y - vd_y)
    d_x, d_y = s_x - o_x, s_y - o_y
    # the norm matters only near MAX_STEP (then computed as np.linalg.norm does, for the same
    # bits); clearly below it the step is not clipped however either sum is rounded
    if d_x * d_x + d_y * d_y >= _MAX_STEP2_SURE:
        d = np.array([d_x, d_y])
        n = norm(d)
        if n > MAX_STEP:
            s_x = o_x + d[0] * MAX_STEP / n
            s_y = o_y + d[1] * MAX_STEP / n
    return (c_x + v_x * t_remaining) + s_x, (c_y + v_y * t_remaining) + s_y


def clamp_foothold(p_xy, limit) -> np.ndarray:
    """Foothold (2,) moved back onto the half-plane n . p <= d if it lies beyond it (``limit`` =
    [n_x, n_y, d], unit n, W; MpcWrench.foot_limit_W): along -n, so its lateral position stays.
    The no-limit value [0, 0, 0] leaves every foothold unchanged."""
    p = np.asarray(p_xy, float)
    xy = p.tolist()
    q = clamp_foothold_xy(xy, np.asarray(limit, float).tolist())
    return p if q is xy else np.array(q)


def clamp_foothold_xy(p_xy, limit):
    """:func:`clamp_foothold` on floats: the moved (x, y), or ``p_xy`` itself when inside."""
    e = limit[0] * p_xy[0] + limit[1] * p_xy[1] - limit[2]
    if e <= 0.0:
        return p_xy
    return (p_xy[0] - e * limit[0], p_xy[1] - e * limit[1])


def swing_point(p0, p1, s: float, *, height: float, duration: float, s_touchdown: float = 1.0):
    """Swing-foot position and velocity at progress s: cubic in xy, bump in z, both complete at
    ``s_touchdown`` (in (0, 1]; then held at p1, which may lie below the ground: the foot is on
    it before the stance starts, instead of arriving late and being slammed down by the stance
    torques). Arrays (3,), m and m/s; :func:`swing_point_lists` is the same on floats."""
    p, v = swing_point_lists(np.asarray(p0, float).tolist(), np.asarray(p1, float).tolist(), s,
                             height=height, duration=duration, s_touchdown=s_touchdown)
    return np.array(p), np.array(v)


def swing_point_lists(p0, p1, s: float, *, height: float, duration: float, s_touchdown: float = 1.0):
    """:func:`swing_point` with p0, p1 as 3 floats each; returns two lists of 3 floats."""
    s = min(max(s, 0.0), 1.0)
    dur = duration * s_touchdown
    s = min(s / s_touchdown, 1.0)
    b = 3 * s * s - 2 * s ** 3
    db = (6 * s - 6 * s * s) / dur
    bump = 16 * s * s * (1 - s) ** 2
    dbump = 16 * (2 * s * (1 - s) ** 2 - 2 * s * s * (1 - s)) / dur
    x0, y0, z0 = p0
    dx, dy, dz = p1[0] - x0, p1[1] - y0, p1[2] - z0
    p = [x0 + dx * b, y0 + dy * b, z0 + dz * b + height * bump]
    v = [dx * db, dy * db, dz * db + height * dbump]
    return p, v

"""ControllerPreview: what the MPC planned at its last update, for viewers and plots.

Read-only accessor over the controller core (it touches nothing the core uses next): the
prediction comes from the MPC's own ``predict`` on the inputs it just solved for, the references,
footholds and contact schedule from the stage data of that solve. Kept out of the core so the
core can change; if the core no longer holds what it reads, :func:`preview_message` returns
None and the node publishes no preview. It reads both MPC models: point feet (``StageData.r_f``)
and line feet with a toe and a heel point each (``StageData.r_p``, whose midpoint it publishes),
and the push state as the core's lower-case name ('none' when not pushing: published empty).
"""
from __future__ import annotations

import numpy as np

from kinopush.protocol import message_types

_T = message_types()
# state slices of the MPC (controller/mpc.py): CoM position, CoM velocity, box yaw/position/velocity
_P_C, _V_C, _YAW_O, _P_O, _V_O = slice(3, 6), slice(9, 12), 14, slice(15, 18), slice(21, 24)


def preview_message(core, wrench):
    """The ControllerPreview of ``core``'s last ``step`` (which returned ``wrench``), or None."""
    mpc, sd = getattr(core, "mpc", None), getattr(core, "last_sd", None)
    if mpc is None or sd is None:
        return None
    x_ref = np.asarray(sd.x_ref)
    n = x_ref.shape[0]
    solved = int(wrench.qp_status) == 0 and getattr(core, "prev_U", None) is not None
    X = np.asarray(mpc.predict(core.prev_U)) if solved else np.zeros((0, x_ref.shape[1]))
    feet = _foot_points(sd) + x_ref[:, None, _P_C]
    phase = str(getattr(core, "push_state", "") or "") if getattr(core, "has_box", False) else ""
    return _T["ControllerPreview"].make(
        tick=wrench.tick, dt=float(mpc.p.dt), p_com_W=X[:, _P_C], p_com_ref_W=x_ref[:, _P_C],
        p_box_W=X[:, _P_O], p_box_ref_W=x_ref[:, _P_O], v_com_ref_W=x_ref[0, _V_C],
        v_box_ref_W=x_ref[0, _V_O], yaw_box_ref=float(x_ref[0, _YAW_O]),
        p_foot_W=feet.reshape(n, 6), stance=np.asarray(sd.stance, float),
        phase="" if phase == "none" else phase)


def _foot_points(sd) -> np.ndarray:
    """(N, 2, 3) one point per foot (left, right) minus the CoM reference, per stage: the midpoint
    of the foot's toe and heel points when the MPC models line feet (``r_p``, (N, 2, 2, 3)), else
    its single foot point (``r_f``, (N, 2, 3))."""
    r_p = getattr(sd, "r_p", None)
    if r_p is not None:
        return np.asarray(r_p).mean(axis=2)
    return np.asarray(sd.r_f)

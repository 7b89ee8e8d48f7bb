"""Offset-free MPC: an estimate of the accelerations the model misses (kinopush.controller.model).

After each update the controller stores the model's one-step prediction of the state under the
inputs it sent (``predict``); at the next update the measured velocities minus the predicted
ones, over the update period, are the accelerations the model missed. The estimate ``c`` (27,
nonzero on the velocity rows: robot omega, v; box omega_z, v_xy) follows them with a first-order
filter (gain ``observer_gain`` per update) and is bounded; the MPC predicts with it
(``StageData.c_acc``), so a steady error (the hands not delivering the vertical force the MPC
commands, box friction other than modelled, a leg's unmodelled weight) is compensated instead of
being tracked with a steady offset. Box rows are estimated only while the hands are on the box and
the box model is in use; they reset when the hands let go.
"""
from __future__ import annotations

import numpy as np

from .model import NX, rollout

#: state rows estimated: robot omega (6:9), v (9:12); box omega_z (20), v_x, v_y (21, 22)
ROBOT_ROWS = np.r_[6:12]
BOX_ROWS = np.r_[20, 21, 22]
_ALL_ROWS = np.r_[ROBOT_ROWS, BOX_ROWS]
_LIN = np.r_[9:12, 21, 22]
_ANG = np.r_[6:9, 20]


class DisturbanceObserver:
    def __init__(self, *, gain: float, acc_max: float, ang_max: float, dt: float):
        self.gain, self.dt = float(gain), float(dt)
        self.lim = np.zeros(NX)
        self.lim[_LIN] = acc_max
        self.lim[_ANG] = ang_max
        self._neg_lim = -self.lim
        self.c = np.zeros(NX)
        self._pred = None        # (x_pred (27,), box rows live)

    def correct(self, x_meas, *, box_live: bool) -> np.ndarray:
        """Update the estimate from the state measured now; returns it (27,)."""
        if self.gain > 0 and self._pred is not None:
            x_pred, was_live = self._pred
            rows = _ALL_ROWS if box_live and was_live else ROBOT_ROWS
            e = (np.asarray(x_meas)[rows] - x_pred[rows]) / self.dt
            self.c[rows] += self.gain * e
        if not box_live:
            self.c[BOX_ROWS] = 0.0
        np.clip(self.c, self._neg_lim, self.lim, out=self.c)
        return self.c.copy()

    def predict(self, x0, A0, Bv0, u0, *, box_live: bool) -> None:
        """Store the model's prediction of the state one update ahead under the inputs u0 sent
        (A0 (27, 27), Bv0 (12, NU): the model's first stage)."""
        if self.gain <= 0:
            return
        x1 = rollout(x0, A0[None], Bv0[None], np.asarray(u0)[None], self.dt, self.c)[0]
        self._pred = (x1, box_live)

    def reset(self) -> None:
        self.c[:] = 0.0
        self._pred = None

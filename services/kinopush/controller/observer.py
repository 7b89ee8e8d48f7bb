"""Offset-free MPC: an estimate of the accelerations the model misses (kinopush.controller.model).

After each update the controller stores the model's one-step prediction of the state under the
inputs it sent (``predict``); at the next update the measured velocities minus the predicted
ones, over the update period, are the accelerations the model missed (the residual). The
estimate follows them and the MPC predicts with it (``StageData.c_acc``), so a steady error is
compensated instead of being tracked with a steady offset: the hands not delivering the force the
MPC commands, box friction other than modelled, and the legs, which the single rigid body model
leaves out (walking in place, the trunk's pitch runs ahead of the model by ~9 rad/s^2 on average,
and by -12..+7 rad/s^2 around that over a step).

Because that error repeats with the gait, the estimate has one value per gait-phase bin (the
update period's share of the gait period: 10 bins at 25 Hz and 0.4 s) on top of a common part:
each residual corrects every bin by ``gain`` (the common part) and its own bin by ``phase_gain``
(the repeating part; a bin is visited once per gait period), and each stage of the horizon is
predicted with the bin of its gait phase. Standing, the bins' mean is used. Rows estimated:
robot omega and v; box omega_z and v_xy only while the hands are on the box (reset when they let
go). Each value is bounded (acc_max, ang_max).
"""
from __future__ import annotations

import numpy as np

from .model import NX, VEL_ROWS, rollout

#: state rows estimated: robot omega (6:9), v (9:12); box omega_z (20), v_x, v_y (21, 22)
ROBOT_ROWS = np.r_[6:12]
BOX_ROWS = np.r_[20, 21, 22]
_LIN = np.r_[9:12, 21, 22]
_ANG = np.r_[6:9, 20]


class DisturbanceObserver:
    def __init__(self, *, gain: float, phase_gain: float, acc_max: float, ang_max: float, dt: float,
                 bins: int):
        self.gain, self.phase_gain, self.dt = float(gain), float(phase_gain), float(dt)
        self.bins = max(1, int(bins))
        self.lim = np.zeros(NX)
        self.lim[_LIN] = acc_max
        self.lim[_ANG] = ang_max
        self.c = np.zeros((self.bins, NX))
        self._pred = None        # (x_pred (27,), box rows live, bin or None)

    @property
    def on(self) -> bool:
        return self.gain > 0 or self.phase_gain > 0

    def bin_of(self, phase: float | None) -> int | None:
        """The bin of a gait phase in [0, 1) (None: standing)."""
        if phase is None:
            return None
        return int(np.floor(phase * self.bins + 0.5)) % self.bins

    def value(self, b: int | None) -> np.ndarray:
        """The estimate (27,) for a bin (None: the bins' mean)."""
        return self.c.mean(axis=0) if b is None else self.c[b].copy()

    def correct(self, x_meas, *, box_live: bool) -> None:
        """Update the estimate from the state measured now."""
        if self.on and self._pred is not None:
            x_pred, was_live, b = self._pred
            r = np.zeros(NX)
            r[VEL_ROWS] = (np.asarray(x_meas)[VEL_ROWS] - x_pred[VEL_ROWS]) / self.dt
            rows = np.r_[ROBOT_ROWS, BOX_ROWS] if (box_live and was_live) else ROBOT_ROWS
            self.c[:, rows] += self.gain * r[rows]
            if b is not None:
                self.c[b, rows] += self.phase_gain * r[rows]
        if not box_live:
            self.c[:, BOX_ROWS] = 0.0
        np.clip(self.c, -self.lim, self.lim, out=self.c)

    def horizon(self, phases) -> np.ndarray:
        """(N, 27): the estimate for each stage (its gait phase, or None standing)."""
        return np.array([self.value(self.bin_of(p)) for p in phases])

    def predict(self, x0, A0, Bv0, u0, *, box_live: bool, phase: float | None) -> None:
        """Store the model's prediction of the state one update ahead under the inputs u0 sent
        (A0 (27, 27), Bv0 (12, NU): the model's first stage; ``phase``: the gait phase now)."""
        if not self.on:
            return
        b = self.bin_of(phase)
        x1 = rollout(x0, A0[None], Bv0[None], np.asarray(u0)[None], self.dt, self.value(b)[None])[0]
        self._pred = (x1, box_live, b)

    def reset(self) -> None:
        self.c[:] = 0.0
        self._pred = None

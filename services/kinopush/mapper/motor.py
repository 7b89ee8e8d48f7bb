"""The motor-level command the mapper sends: pure torques, or joint targets and gains.

HECTOR's Unitree motors take, per joint, ``q, qd, kp, kd, tau`` and apply
``tau + kp (q - q_meas) + kd (qd - qd_meas)`` (the plant does the same at every physics step,
clipped to the motor limits: ``kinopush.plant.core``). A pure torque command is kp = kd = 0.
"""
from __future__ import annotations

import numpy as np

from kinopush.models import NJ, TAU_MAX
from kinopush.protocol import message_types

_JointCommand = message_types()["JointCommand"]
_TAU_LO = -TAU_MAX
#: q, qd, kp, kd of a pure torque command (shared, read-only)
_ZERO16 = np.zeros(NJ)
_ZERO16.setflags(write=False)


def _clip_tau(tau):
    """``np.clip(tau, -TAU_MAX, TAU_MAX)`` (same values) without np.clip's dispatch overhead."""
    return np.minimum(np.maximum(tau, _TAU_LO), TAU_MAX)


def torque_command(tick: int, tau) -> object:
    """JointCommand of pure torques ``tau`` (kp = kd = 0), clipped to the motor limits."""
    return _JointCommand.make_owned(tick=tick, q=_ZERO16, qd=_ZERO16, kp=_ZERO16, kd=_ZERO16,
                                    tau=_clip_tau(tau))


class JointPD:
    """Turns the Cartesian PD terms of the swing feet and the hands into the motor command's joint
    targets and gains (``MapperConfig.command = "motor_pd"``).

    For a limb with Jacobian ``J`` (its joint columns) and a Cartesian law whose stiffness part
    is ``F_P = K_P e`` and damping part ``F_D = K_D e_dot``, the joint gains are the diagonals of
    ``J^T K_P J`` and ``J^T K_D J`` (what a motor PD can represent of the joint-space stiffness),
    and the targets are where those diagonal springs give the same torques:
    ``q* = q + (J^T F_P) / kp``, ``qd* = qd + (J^T F_D) / kd``. The feed-forward torque is the
    rest. So the plant's motor PD, evaluated at the state the command was computed from, gives
    the Cartesian law's torque; evaluated later (a Jacobi tick, a late command in real time) it
    keeps pulling the limb toward its target with the limb's own stiffness instead of holding a
    stale torque.

    Gains: swing foot position kp_swing, kd_swing (3,), orientation kp_rot, kd_rot; hand kp_hand,
    kd_hand (scaled by the PD force clip and projected like the hybrid force/position control).
    """

    #: N m/rad, N m s/rad: below this a joint gets no gain (its torque stays feed-forward)
    MIN_GAIN = 1e-6

    def __init__(self, *, kp_swing, kd_swing, kp_rot: float, kd_rot: float, kp_hand: float,
                 kd_hand: float):
        self._Kp_sw = np.concatenate([np.asarray(kp_swing, float), np.full(3, float(kp_rot))])
        self._Kd_sw = np.concatenate([np.asarray(kd_swing, float), np.full(3, float(kd_rot))])
        self.kp_h, self.kd_h = float(kp_hand), float(kd_hand)
        self.reset()

    def reset(self) -> None:
        #: rows: kp, kd, J^T F_P, J^T F_D per joint
        self.acc = np.zeros((4, NJ))

    def add_swing(self, j0: int, J, e_p, e_v, e_R, omega) -> None:
        """Swing leg on joints j0..j0+4; J (6, 5) its foot Jacobian (linear rows, then angular);
        e_p, e_v: foot position and velocity errors (m, m/s, W), e_R: orientation error (rad),
        omega: the foot's angular velocity (rad/s, W; its target is 0); 3 floats each."""
        acc, j = self.acc, slice(j0, j0 + 5)
        JJ = J * J
        acc[0, j] += self._Kp_sw @ JJ
        acc[1, j] += self._Kd_sw @ JJ
        acc[2, j] += J.T @ (self._Kp_sw * np.array([*e_p, *e_R]))
        acc[3, j] += J.T @ (self._Kd_sw * np.array([*e_v, -omega[0], -omega[1], -omega[2]]))

    def add_hand(self, j0: int, J, e_p, v, *, scale: float, normal, tangential: float) -> None:
        """Arm on joints j0..j0+2; J (3, 3) its hand Jacobian; e_p the hand position error, v its
        velocity (target 0), ``scale`` the PD force clip factor; in contact (``normal`` given)
        the PD acts along the face normal and ``tangential`` times along the face."""
        acc, j = self.acc, slice(j0, j0 + 3)
        if normal is None:
            g = (J * J).sum(0)  # diag(J^T J)
            Fp, Fd = e_p, v
        else:  # P = n n^T + t (I - n n^T): diag(J^T P J) and P e, P v
            n = normal
            nJ = n @ J
            if tangential:
                g = (1.0 - tangential) * (nJ * nJ) + tangential * (J * J).sum(0)
                Fp = (1.0 - tangential) * float(n @ e_p) * n + tangential * e_p
                Fd = (1.0 - tangential) * float(n @ v) * n + tangential * v
            else:
                g = nJ * nJ
                Fp, Fd = float(n @ e_p) * n, float(n @ v) * n
        sp, sd = scale * self.kp_h, scale * self.kd_h
        acc[0, j] += sp * g
        acc[1, j] += sd * g
        acc[2, j] += J.T @ (sp * Fp)
        acc[3, j] -= J.T @ (sd * Fd)

    def add_joint_damping(self, cols: slice, kd: float, qd) -> None:
        """A joint damping torque ``-kd qd`` on ``cols``, as motor damping."""
        self.acc[1, cols] += kd
        self.acc[3, cols] -= kd * qd[cols]

    def command(self, tick: int, tau, q, qd) -> object:
        """JointCommand whose PD at (q, qd) reproduces ``tau`` (clipped to the motor limits)."""
        acc = self.acc
        on = acc[:2] > self.MIN_GAIN
        gains = np.where(on, acc[:2], 0.0)       # kp, kd
        pull = np.where(on, acc[2:], 0.0)        # the torques the PD gives at (q, qd)
        offset = pull / np.where(on, acc[:2], 1.0)
        kp, kd = gains
        q_t, qd_t = q + offset[0], qd + offset[1]
        # the feed-forward is what the PD does not give at (q, qd)
        tau_ff = _clip_tau(tau) - kp * (q_t - q) - kd * (qd_t - qd)
        return _JointCommand.make_owned(tick=tick, q=q_t, qd=qd_t, kp=kp, kd=kd, tau=tau_ff)

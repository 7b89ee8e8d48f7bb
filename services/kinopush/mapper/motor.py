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
    """Turns Cartesian PD terms of the swing feet and the hands into the motor command's joint
    targets and gains (``MapperConfig.command = "motor_pd"``).

    For a limb with Jacobian ``J`` (its joint columns) and a Cartesian law whose stiffness part
    is ``F_P = K_P e`` and damping part ``F_D = K_D e_dot`` (diagonal or projected gains), the
    joint gains are the diagonals of ``J^T K_P J`` and ``J^T K_D J`` (what a motor PD can
    represent of the joint-space stiffness), and the targets are where those diagonal springs
    give the same torques: ``q* = q + (J^T F_P) / kp``, ``qd* = qd + (J^T F_D) / kd``. The
    feed-forward torque is the rest. So the plant's motor PD, evaluated at the state the command
    was computed from, gives the Cartesian law's torque; evaluated later (a Jacobi tick, a late
    command in real time) it keeps pulling the limb toward the target with the limb's own
    stiffness instead of holding a stale torque.
    """

    #: N m/rad, N m s/rad: below this a joint gets no gain (its torque stays feed-forward)
    MIN_GAIN = 1e-6

    def __init__(self):
        self.reset()

    def reset(self) -> None:
        self.kp = np.zeros(NJ)
        self.kd = np.zeros(NJ)
        self.tau_p = np.zeros(NJ)  # J^T F_P per joint
        self.tau_d = np.zeros(NJ)  # J^T F_D per joint

    def add(self, cols: slice, J, F_P, F_D, K_P, K_D) -> None:
        """Limb on joints ``cols``: J (k, n) Jacobian rows of the Cartesian terms, F_P / F_D (k,)
        the law's stiffness / damping forces (N, N m), K_P / K_D (k, k) or (k,) their gains."""
        J = np.asarray(J)
        KJ_P = (K_P @ J) if np.ndim(K_P) == 2 else np.asarray(K_P)[:, None] * J
        KJ_D = (K_D @ J) if np.ndim(K_D) == 2 else np.asarray(K_D)[:, None] * J
        self.kp[cols] += (J * KJ_P).sum(0)
        self.kd[cols] += (J * KJ_D).sum(0)
        self.tau_p[cols] += J.T @ F_P
        self.tau_d[cols] += J.T @ F_D

    def add_joint_damping(self, cols: slice, kd: float, qd) -> None:
        """A joint damping torque ``-kd qd`` on ``cols``, as motor damping."""
        self.kd[cols] += kd
        self.tau_d[cols] -= kd * np.asarray(qd)[cols]

    def command(self, tick: int, tau, q, qd) -> object:
        """JointCommand whose PD at (q, qd) reproduces ``tau`` (clipped to the motor limits)."""
        tau = _clip_tau(tau)
        kp = np.where(self.kp > self.MIN_GAIN, self.kp, 0.0)
        kd = np.where(self.kd > self.MIN_GAIN, self.kd, 0.0)
        tau_p = np.where(kp > 0.0, self.tau_p, 0.0)
        tau_d = np.where(kd > 0.0, self.tau_d, 0.0)
        q = np.asarray(q, dtype=np.float64)
        qd = np.asarray(qd, dtype=np.float64)
        q_t = q + np.divide(tau_p, kp, out=np.zeros(NJ), where=kp > 0.0)
        qd_t = qd + np.divide(tau_d, kd, out=np.zeros(NJ), where=kd > 0.0)
        # the feed-forward is what the PD does not give at (q, qd)
        tau_ff = tau - kp * (q_t - q) - kd * (qd_t - qd)
        return _JointCommand.make_owned(tick=tick, q=q_t, qd=qd_t, kp=kp, kd=kd, tau=tau_ff)

    def add_swing(self, j0: int, J, e_p, e_v, e_R, omega, *, kp, kd, kp_rot: float,
                  kd_rot: float) -> None:
        """Swing leg on joints j0..j0+4, J (6, 5) its foot Jacobian (linear rows, then angular):
        the foot's position PD (kp, kd: (3,), on the position error e_p and velocity error e_v)
        and orientation PD (kp_rot on the rotation error e_R, kd_rot on the angular velocity)."""
        K_P = np.concatenate([kp, np.full(3, kp_rot)])
        K_D = np.concatenate([kd, np.full(3, kd_rot)])
        F_P = K_P * np.concatenate([e_p, e_R])
        F_D = K_D * np.concatenate([e_v, -np.asarray(omega)])
        self.add(slice(j0, j0 + 5), J, F_P, F_D, K_P, K_D)

    def add_hand(self, j0: int, J, e_p, v, *, kp: float, kd: float, scale: float, normal,
                 tangential: float) -> None:
        """Arm on joints j0..j0+2, J (3, 3) its hand Jacobian: the hand PD (kp on the position
        error e_p, kd on the velocity v), times ``scale`` (the PD force clip), projected like the
        hybrid force/position control: in contact (``normal`` given) along the face normal, and
        ``tangential`` times along the face."""
        P = np.eye(3)
        if normal is not None:
            nn = np.outer(normal, normal)
            P = nn + tangential * (P - nn)
        K_P, K_D = scale * kp * P, scale * kd * P
        self.add(slice(j0, j0 + 3), J, K_P @ e_p, -(K_D @ v), K_P, K_D)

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
        self._kp_sw, self._kd_sw = self._Kp_sw.tolist(), self._Kd_sw.tolist()  # (the same, floats)
        self.kp_h, self.kd_h = float(kp_hand), float(kd_hand)
        #: rows: kp, kd, J^T F_P, J^T F_D per joint (zeroed by reset, for each command)
        self.acc = np.zeros((4, NJ))
        self._views = {}

    def reset(self) -> None:
        self.acc.fill(0.0)

    def _rows(self, j0: int, n: int):
        """The four rows of ``acc`` on joints j0..j0+n-1 (views, made once: a view costs as much
        as the addition into it)."""
        rows = self._views.get((j0, n))
        if rows is None:
            rows = self._views[j0, n] = tuple(self.acc[i, j0:j0 + n] for i in range(4))
        return rows

    def add_swing(self, j0: int, J, e_p, e_v, e_R, omega) -> None:
        """Swing leg on joints j0..j0+4; J (6, 5) its foot Jacobian (linear rows, then angular);
        e_p, e_v: foot position and velocity errors (m, m/s, W), e_R: orientation error (rad),
        omega: the foot's angular velocity (rad/s, W; its target is 0); 3 floats each."""
        a_kp, a_kd, a_p, a_d = self._rows(j0, 5)
        JJ = J * J
        a_kp += self._Kp_sw @ JJ
        a_kd += self._Kd_sw @ JJ
        kp, kd = self._kp_sw, self._kd_sw
        a_p += J.T @ np.array([kp[0] * e_p[0], kp[1] * e_p[1], kp[2] * e_p[2],
                               kp[3] * e_R[0], kp[4] * e_R[1], kp[5] * e_R[2]])
        a_d += J.T @ np.array([kd[0] * e_v[0], kd[1] * e_v[1], kd[2] * e_v[2],
                               kd[3] * -omega[0], kd[4] * -omega[1], kd[5] * -omega[2]])

    def add_hand(self, j0: int, J, e_p, v, *, scale: float, normal, tangential: float) -> None:
        """Arm on joints j0..j0+2; J (3, 3) its hand Jacobian; e_p the hand position error (m, W),
        v its velocity (m/s, W; target 0), 3 floats each; ``scale`` the PD force clip factor; in
        contact (``normal`` given, (3,) unit, W) the PD acts along the face normal and
        ``tangential`` times along the face."""
        sp, sd = scale * self.kp_h, scale * self.kd_h
        if normal is None:
            g = (J * J).sum(0)  # diag(J^T J)
            Fp = [sp * e_p[0], sp * e_p[1], sp * e_p[2]]
            Fd = [sd * v[0], sd * v[1], sd * v[2]]
        else:  # P = n n^T + t (I - n n^T): diag(J^T P J) and P e, P v
            n = normal
            nJ = n @ J
            if tangential:
                e_p, v = np.asarray(e_p, float), np.asarray(v, float)
                g = (1.0 - tangential) * (nJ * nJ) + tangential * (J * J).sum(0)
                Fp = sp * ((1.0 - tangential) * float(n @ e_p) * n + tangential * e_p)
                Fd = sd * ((1.0 - tangential) * float(n @ v) * n + tangential * v)
            else:
                g = nJ * nJ
                n0, n1, n2 = n.tolist()
                en, vn = float(n @ e_p), float(n @ v)
                Fp = [sp * (en * n0), sp * (en * n1), sp * (en * n2)]
                Fd = [sd * (vn * n0), sd * (vn * n1), sd * (vn * n2)]
        a_kp, a_kd, a_p, a_d = self._rows(j0, 3)
        a_kp += sp * g
        a_kd += sd * g
        a_p += J.T @ np.asarray(Fp)
        a_d -= J.T @ np.asarray(Fd)

    def add_joint_damping(self, j0: int, n: int, kd: float, qd) -> None:
        """A joint damping torque ``-kd qd`` (N m s/rad; qd (NJ,), rad/s) on joints
        j0..j0+n-1, as motor damping."""
        _, a_kd, _, a_d = self._rows(j0, n)
        a_kd += kd
        a_d -= kd * qd[j0:j0 + n]

    def command(self, tick: int, tau, q, qd) -> object:
        """JointCommand whose PD at (q, qd) reproduces ``tau`` (clipped to the motor limits)."""
        acc = self.acc
        G = acc[:2]
        on = G > self.MIN_GAIN
        gains = np.where(on, G, 0.0)             # kp, kd
        x = np.array((q, qd))
        # the targets q*, qd*: offsets (J^T F) / gain (none on a joint without gain)
        x_t = x + np.divide(acc[2:], G, out=np.zeros((2, NJ)), where=on)
        # the feed-forward is what the PD does not give at (q, qd)
        pd = gains * (x_t - x)
        tau_ff = _clip_tau(tau) - pd[0] - pd[1]
        return _JointCommand.make_owned(tick=tick, q=x_t[0], qd=x_t[1], kp=gains[0], kd=gains[1],
                                        tau=tau_ff)

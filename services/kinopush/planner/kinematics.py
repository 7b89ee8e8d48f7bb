"""Symbolic (CasADi SX) forward kinematics of the HECTOR MJCF, generated from MuJoCo's model.

Pinocchio's wheel has no CasADi module, so the kinematic tree is walked here directly from
``mujoco.MjModel`` as compiled by MuJoCo (``body_parentid``, ``body_pos``, ``body_quat``,
``jnt_axis``, ``jnt_pos``, ``site_pos``, ``site_quat``, ``body_ipos``, ``body_mass``).  The
result is exactly MuJoCo's ``mj_kinematics`` for the same ``qpos`` (checked in the tests).

Configuration: base (trunk frame origin = freejoint position) ``p_base`` (3), base rotation
``R_WB`` (3x3 SX, e.g. from :func:`rpy_to_matrix`), joint angles ``q`` (16, JOINT_NAMES order).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from kinopush.models import HECTOR_XML, JOINT_NAMES


def quat_to_matrix(quat_wxyz) -> np.ndarray:
    w, x, y, z = np.asarray(quat_wxyz, dtype=float) / np.linalg.norm(quat_wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Rotation matrix -> unit quaternion (w, x, y, z), w >= 0."""
    import mujoco

    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, dtype=float).reshape(9))
    if q[0] < 0:
        q = -q
    return q


def rpy_to_matrix(rpy):
    """ZYX Euler angles (roll, pitch, yaw) -> R = Rz(yaw) Ry(pitch) Rx(roll).

    Works for numpy arrays and CasADi symbols alike.
    """
    sym = isinstance(rpy, (ca.SX, ca.MX, ca.DM))
    lib = ca if sym else np
    r, p, y = rpy[0], rpy[1], rpy[2]
    cr, sr, cp, sp, cy, sy = lib.cos(r), lib.sin(r), lib.cos(p), lib.sin(p), lib.cos(y), lib.sin(y)
    rows = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr]]
    if sym:
        return ca.vertcat(*[ca.horzcat(*row) for row in rows])
    return np.array(rows, dtype=float)


def matrix_to_rpy(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rpy_to_matrix` (pitch in (-pi/2, pi/2))."""
    pitch = -np.arcsin(np.clip(R[2, 0], -1.0, 1.0))
    roll = np.arctan2(R[2, 1], R[2, 2])
    yaw = np.arctan2(R[1, 0], R[0, 0])
    return np.array([roll, pitch, yaw])


def _axis_rotation(axis: np.ndarray, angle):
    """Rodrigues' formula for a constant unit axis and a symbolic angle (exact zeros kept)."""
    k = np.asarray(axis, dtype=float)
    k = k / np.linalg.norm(k)
    c, s = ca.cos(angle), ca.sin(angle)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    kk = np.outer(k, k)
    R = ca.SX(3, 3)
    for i in range(3):
        for j in range(3):
            e = 0
            if i == j:
                e = e + c
            if K[i, j] != 0.0:
                e = e + s * K[i, j]
            if kk[i, j] != 0.0:
                e = e + (1 - c) * kk[i, j]
            R[i, j] = e
    return R


def _const_mul(R: ca.SX, A: np.ndarray) -> ca.SX:
    """R @ A with a constant A, skipping the product when A is the identity."""
    if np.allclose(A, np.eye(3), atol=0, rtol=0):
        return R
    return ca.mtimes(R, ca.DM(A))


@dataclass
class SymbolicKinematics:
    """Symbolic frames of all bodies and sites for one configuration."""

    body_R: list
    body_p: list
    site_p: dict
    site_R: dict
    com: ca.SX
    total_mass: float


class HectorKinematics:
    """Walks a compiled ``mujoco.MjModel`` and emits CasADi SX forward kinematics."""

    def __init__(self, mjcf: str | Path = HECTOR_XML, *, model=None):
        import mujoco

        self.model = model if model is not None else mujoco.MjModel.from_xml_path(str(mjcf))
        m = self.model
        self.joint_names = JOINT_NAMES
        # map MuJoCo hinge joint -> index in our q vector
        self._jnt_to_q: dict[int, int] = {}
        for i, name in enumerate(JOINT_NAMES):
            jid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
            if jid < 0:
                raise ValueError(f"joint {name!r} not in the MJCF")
            self._jnt_to_q[jid] = i
        self.q_range = np.array([m.jnt_range[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)]
                                 for n in JOINT_NAMES])
        key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "home")
        qpos_home = m.key_qpos[key] if key >= 0 else m.qpos0
        self.q_home = np.array([qpos_home[m.jnt_qposadr[j]] for j in sorted(self._jnt_to_q,
                                                                              key=self._jnt_to_q.get)])
        self.qpos_home = np.array(qpos_home, dtype=float)
        self.total_mass = float(np.sum(m.body_mass[1:]))
        self.site_names = [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_SITE, i) for i in range(m.nsite)]

    def body_id(self, name: str) -> int:
        import mujoco

        b = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_BODY, name)
        if b < 0:
            raise KeyError(name)
        return b

    def forward(self, p_base, R_WB, q) -> SymbolicKinematics:
        import mujoco

        m = self.model
        body_R: list = [ca.SX.eye(3)] + [None] * (m.nbody - 1)
        body_p: list = [ca.SX.zeros(3)] + [None] * (m.nbody - 1)
        for b in range(1, m.nbody):
            parent = int(m.body_parentid[b])
            nj, j0 = int(m.body_jntnum[b]), int(m.body_jntadr[b])
            types = [int(m.jnt_type[j]) for j in range(j0, j0 + nj)]
            if types and types[0] == mujoco.mjtJoint.mjJNT_FREE:
                if parent != 0 or nj != 1:
                    raise NotImplementedError("free joint only supported on a root body")
                body_R[b], body_p[b] = R_WB, ca.vertcat(*[p_base[i] for i in range(3)])
                continue
            Rp, pp = body_R[parent], body_p[parent]
            R = _const_mul(Rp, quat_to_matrix(m.body_quat[b]))
            p = pp + ca.mtimes(Rp, ca.DM(m.body_pos[b]))
            for j, t in zip(range(j0, j0 + nj), types):
                if t != mujoco.mjtJoint.mjJNT_HINGE:
                    raise NotImplementedError(f"joint type {t} not supported")
                Rj = _axis_rotation(m.jnt_axis[j], q[self._jnt_to_q[j]])
                a = np.asarray(m.jnt_pos[j], dtype=float)
                Rn = ca.mtimes(R, Rj)
                if np.any(a != 0.0):
                    p = p + ca.mtimes(R, ca.DM(a)) - ca.mtimes(Rn, ca.DM(a))
                R = Rn
            body_R[b], body_p[b] = R, p
        site_p, site_R = {}, {}
        for s, name in enumerate(self.site_names):
            b = int(m.site_bodyid[s])
            site_p[name] = body_p[b] + ca.mtimes(body_R[b], ca.DM(m.site_pos[s]))
            site_R[name] = _const_mul(body_R[b], quat_to_matrix(m.site_quat[s]))
        com = ca.SX.zeros(3)
        for b in range(1, m.nbody):
            com = com + float(m.body_mass[b]) * (body_p[b] + ca.mtimes(body_R[b], ca.DM(m.body_ipos[b])))
        com = com / self.total_mass
        return SymbolicKinematics(body_R, body_p, site_p, site_R, com, self.total_mass)

    def qpos(self, p_base, quat_wxyz, q) -> np.ndarray:
        """MuJoCo qpos vector (robot model) for a base pose and joint angles."""
        m = self.model
        qpos = np.array(self.qpos_home, dtype=float)
        qpos[0:3] = p_base
        qpos[3:7] = quat_wxyz
        for jid, i in self._jnt_to_q.items():
            qpos[m.jnt_qposadr[jid]] = q[i]
        return qpos

    def function(self, sites=("left_hand", "right_hand", "left_foot", "right_foot")) -> ca.Function:
        """Numeric CasADi function (p_base, rpy, q) -> (site positions 3xN, com)."""
        pb, rpy, q = ca.SX.sym("p", 3), ca.SX.sym("rpy", 3), ca.SX.sym("q", len(JOINT_NAMES))
        kin = self.forward(pb, rpy_to_matrix(rpy), q)
        P = ca.horzcat(*[kin.site_p[s] for s in sites])
        return ca.Function("fk", [pb, rpy, q], [P, kin.com])

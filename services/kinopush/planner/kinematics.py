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
    """Symbolic frames of all bodies, sites and geoms for one configuration (world frame, m),
    and the hinge joints' world axes and anchors (``joint_axis``/``joint_p``, keyed by q index).
    ``body_com``: each body's centre of mass."""

    body_R: list
    body_p: list
    site_p: dict
    site_R: dict
    geom_p: dict
    geom_R: dict
    body_com: list
    joint_axis: dict
    joint_p: dict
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
        #: named geoms of the robot (not the world's): name -> id
        self.geom_ids = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g): g for g in range(m.ngeom)
                         if m.geom_bodyid[g] != 0 and mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)}
        #: hinge joint (q index) -> its body
        self.joint_body = {i: int(m.jnt_bodyid[j]) for j, i in self._jnt_to_q.items()}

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
        geom_p, geom_R = {}, {}
        for name, g in self.geom_ids.items():
            b = int(m.geom_bodyid[g])
            geom_p[name] = body_p[b] + ca.mtimes(body_R[b], ca.DM(m.geom_pos[g]))
            geom_R[name] = _const_mul(body_R[b], quat_to_matrix(m.geom_quat[g]))
        # a hinge rotates about its axis through its anchor, so both are fixed in the body frame
        joint_axis, joint_p = {}, {}
        for j, i in self._jnt_to_q.items():
            b = int(m.jnt_bodyid[j])
            joint_axis[i] = ca.mtimes(body_R[b], ca.DM(m.jnt_axis[j]))
            joint_p[i] = body_p[b] + ca.mtimes(body_R[b], ca.DM(m.jnt_pos[j]))
        body_com = [None] + [body_p[b] + ca.mtimes(body_R[b], ca.DM(m.body_ipos[b])) for b in range(1, m.nbody)]
        com = ca.SX.zeros(3)
        for b in range(1, m.nbody):
            com = com + float(m.body_mass[b]) * body_com[b]
        com = com / self.total_mass
        return SymbolicKinematics(body_R, body_p, site_p, site_R, geom_p, geom_R, body_com, joint_axis,
                                  joint_p, com, self.total_mass)

    def static_torques(self, k: SymbolicKinematics, forces, *, gravity: float = 9.81) -> ca.SX:
        """Joint torques (16, JOINT_NAMES order, N m) that hold configuration ``k`` at rest under
        gravity and the external ``forces`` on the robot: a list of (body id, point W (3),
        force W (3), moment W (3) or None). Per hinge j, the balance of its subtree about the
        joint axis a_j through the anchor p_j:
        tau_j = -a_j . sum_subtree [(c_b - p_j) x m_b g + sum (p - p_j) x F + M]
        (= MuJoCo's qfrc_bias - J^T F at zero velocity; checked in the tests)."""
        m = self.model
        g_vec = ca.DM([0.0, 0.0, -gravity])
        # per subtree, accumulated from the leaves: mass, sum m_b c_b, sum F, sum p x F + M
        mass = [float(m.body_mass[b]) for b in range(m.nbody)]
        mc = [None] + [mass[b] * k.body_com[b] for b in range(1, m.nbody)]
        F_sub = [ca.SX.zeros(3) for _ in range(m.nbody)]
        T_sub = [ca.SX.zeros(3) for _ in range(m.nbody)]
        for body, p, F, M in forces:
            F_sub[body] = F_sub[body] + F
            T_sub[body] = T_sub[body] + ca.cross(p, F) + (0 if M is None else M)
        for b in range(m.nbody - 1, 1, -1):   # children come after their parents in MuJoCo
            par = int(m.body_parentid[b])
            if par >= 1:
                mass[par] += mass[b]
                mc[par] = mc[par] + mc[b]
                F_sub[par] = F_sub[par] + F_sub[b]
                T_sub[par] = T_sub[par] + T_sub[b]
        tau = []
        for i in range(len(JOINT_NAMES)):
            b, a, pj = self.joint_body[i], k.joint_axis[i], k.joint_p[i]
            mom = ca.cross(mc[b] - mass[b] * pj, g_vec) + T_sub[b] - ca.cross(pj, F_sub[b])
            tau.append(-ca.dot(a, mom))
        return ca.vertcat(*tau)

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

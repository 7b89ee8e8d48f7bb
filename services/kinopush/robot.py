"""HECTOR in Pinocchio, and the conventions that map MuJoCo's state onto Pinocchio's.

Both engines load the same MJCF (:data:`kinopush.models.HECTOR_XML`). They agree on the
kinematic tree, inertias, armature and damping, but not on how the floating base is
coordinatised. This module is the one place where that difference is handled.

Frames and names
----------------
``W`` is the world frame (z up), ``B`` the trunk (base) frame, whose origin is the trunk body
origin (the free joint sits there). A name carries its frames: ``p_site_W`` is a position
expressed in W (m), ``R_WB`` rotates B coordinates into W coordinates, ``v_..._W`` is a
velocity expressed in W axes (m/s).

Configuration (nq = 23)
-----------------------
* MuJoCo ``qpos``: ``[p_WB (3), quat_WB as w-x-y-z (4), joints (16)]``.
* Pinocchio ``q``:  ``[p_WB (3), quat_WB as x-y-z-w (4), joints (16)]``.

The joint part is identical (radians, order :data:`kinopush.models.JOINT_NAMES`).

Velocity (nv = 22)
------------------
* MuJoCo ``qvel``: ``[v_B_W (3), omega_B_B (3), joints (16)]``: linear velocity of the trunk
  origin in **world** axes, angular velocity in **body** axes.
* Pinocchio ``v``: ``[v_B_B (3), omega_B_B (3), joints (16)]``: both in **body** axes.

So ``qvel = T v`` with ``T = blockdiag(R_WB, I3, I16)``. Consequences used below:

* accelerations: MuJoCo ``qacc`` is d/dt of ``qvel``, Pinocchio ``a`` is d/dt of ``v``, so
  ``a[:3] = R_WB^T qacc[:3] - omega_B_B x v[:3]``;
* generalised forces transform with ``T^T``: ``tau_pin[:3] = R_WB^T qfrc_mj[:3]`` (a force
  in body axes instead of world axes; the torque part, about the trunk origin in body axes,
  is the same);
* Jacobians: ``J_pin = J_mj T``, i.e. the first three columns are multiplied by ``R_WB``.

If the MuJoCo model also contains a box (scenes from :func:`kinopush.models.build_scene`), the
box comes after the robot: the robot part is ``qpos[:NQ]`` and ``qvel[:NV]``. The converters
here take exactly the robot part and raise on other lengths.

Dynamics
--------
Pinocchio (>= 3) reads ``armature`` and ``damping`` from the MJCF. Its ``rnea`` and ``crba``
*include* the armature (as MuJoCo's mass matrix does); neither includes joint damping, which
MuJoCo applies as the passive force ``-damping * qvel``. :meth:`PinRobot.rnea` and
:meth:`PinRobot.mass_matrix` therefore match MuJoCo's ``M`` and ``qfrc_inverse`` up to the
damping term, which :meth:`PinRobot.rnea` adds only when asked (``include_damping=True``).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin

from kinopush.models import HECTOR_XML, JOINT_NAMES, SITES

#: Robot configuration / velocity dimensions (free joint 7/6 + 16 hinges).
NQ = 23
NV = 22
#: Columns (v indices) of the 16 actuated joints in Pinocchio's and MuJoCo's velocity vectors.
JOINT_V_SLICE = slice(6, 22)
#: Indices of the 16 actuated joints in q (Pinocchio and MuJoCo alike).
JOINT_Q_SLICE = slice(7, 23)

__all__ = [
    "NQ", "NV", "JOINT_V_SLICE", "JOINT_Q_SLICE", "PinRobot",
    "quat_wxyz_to_xyzw", "quat_xyzw_to_wxyz", "R_from_quat_wxyz", "rpy_from_R", "R_from_rpy",
    "mj_to_pin_q", "pin_to_mj_q", "mj_to_pin_v", "pin_qv_from_state", "pin_to_mj_v", "mj_to_pin_a",
    "mj_to_pin_tau", "pin_to_mj_tau",
]


# --------------------------------------------------------------------------- rotations


def quat_wxyz_to_xyzw(quat_wxyz) -> np.ndarray:
    """Reorder a quaternion from MuJoCo's w-x-y-z to Pinocchio/Eigen's x-y-z-w (no normalising)."""
    q = np.asarray(quat_wxyz, dtype=float)
    return np.array([q[1], q[2], q[3], q[0]])


def quat_xyzw_to_wxyz(quat_xyzw) -> np.ndarray:
    """Reorder a quaternion from Pinocchio/Eigen's x-y-z-w to MuJoCo's w-x-y-z (no normalising)."""
    q = np.asarray(quat_xyzw, dtype=float)
    return np.array([q[3], q[0], q[1], q[2]])


def R_from_quat_wxyz(quat_wxyz) -> np.ndarray:
    """Rotation matrix (3x3) of a unit quaternion given as w-x-y-z (MuJoCo order)."""
    w, x, y, z = (float(c) for c in quat_wxyz)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def pin_qv_from_state(state) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Pinocchio ``q`` (23), ``v`` (22), ``R_WB`` (3, 3)) of a PlantState message: what
    :func:`mj_to_pin_q` and :func:`mj_to_pin_v` give for its qpos/qvel (quaternion w-x-y-z ->
    x-y-z-w, the trunk's linear velocity from W into body axes), without building them (the 1 kHz
    mapper and the controller's estimate call this)."""
    quat = state.quat_WB_wxyz
    q = np.concatenate((state.p_WB, quat[1:4], quat[0:1], state.q))
    w, x, y, z = quat.tolist()
    R_WB = np.array([   # R_from_quat_wxyz's arithmetic
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]).reshape(3, 3)
    v = np.concatenate((R_WB.T @ state.v_WB_W, state.omega_WB_B, state.qd))
    return q, v, R_WB


def rpy_from_R(R_WB) -> np.ndarray:
    """Roll, pitch, yaw (rad) of ``R_WB = Rz(yaw) Ry(pitch) Rx(roll)`` (ZYX / yaw-pitch-roll).

    Returns ``np.array([roll, pitch, yaw])`` with roll, yaw in (-pi, pi] and pitch in
    [-pi/2, pi/2]. At the singularity (|pitch| = pi/2) only roll -/+ yaw is defined; yaw is
    then returned as 0.
    """
    R = np.asarray(R_WB, dtype=float)
    c_pitch = math.hypot(R[0, 0], R[1, 0])
    pitch = math.atan2(-R[2, 0], c_pitch)
    if c_pitch > 1e-12:
        roll = math.atan2(R[2, 1], R[2, 2])
        yaw = math.atan2(R[1, 0], R[0, 0])
    else:  # gimbal lock: R = Rz(yaw) Ry(+-pi/2) Rx(roll) depends on roll -/+ yaw only
        yaw = 0.0
        roll = math.atan2(-R[1, 2], R[1, 1])
    return np.array([roll, pitch, yaw])


def Rz(psi: float) -> np.ndarray:
    """Rotation about world z by ``psi`` rad."""
    c, s_ = math.cos(psi), math.sin(psi)
    return np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1.0]])


def R_from_rpy(rpy) -> np.ndarray:
    """``R_WB = Rz(yaw) Ry(pitch) Rx(roll)`` from ``rpy = (roll, pitch, yaw)`` in rad."""
    r, p, y = (float(c) for c in rpy)
    cr, sr = math.cos(r), math.sin(r)
    cp, sp = math.cos(p), math.sin(p)
    cy, sy = math.cos(y), math.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


# --------------------------------------------------------------------------- state maps


def _check_len(x, n: int, what: str) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.shape != (n,):
        raise ValueError(f"{what}: expected shape ({n},) (the robot part only), got {x.shape}")
    return x


def mj_to_pin_q(qpos_mj) -> np.ndarray:
    """MuJoCo robot ``qpos`` (23: p_WB m, quat w-x-y-z, joints rad) -> Pinocchio ``q`` (x-y-z-w)."""
    qpos_mj = _check_len(qpos_mj, NQ, "qpos_mj")
    q = qpos_mj.copy()
    q[3:6] = qpos_mj[4:7]
    q[6] = qpos_mj[3]
    return q


def pin_to_mj_q(q_pin) -> np.ndarray:
    """Pinocchio ``q`` (23, quat x-y-z-w) -> MuJoCo robot ``qpos`` (quat w-x-y-z)."""
    q_pin = _check_len(q_pin, NQ, "q_pin")
    qpos = q_pin.copy()
    qpos[3] = q_pin[6]
    qpos[4:7] = q_pin[3:6]
    return qpos


def mj_to_pin_v(qpos_mj, qvel_mj) -> np.ndarray:
    """MuJoCo robot ``qvel`` (22) -> Pinocchio ``v`` (22).

    ``qvel_mj[:3]`` is the trunk-origin velocity in W (m/s); it becomes ``R_WB^T qvel_mj[:3]``
    (body axes). Angular velocity (body axes, rad/s) and joint rates are unchanged.
    """
    qpos_mj = _check_len(qpos_mj, NQ, "qpos_mj")
    qvel_mj = _check_len(qvel_mj, NV, "qvel_mj")
    R_WB = R_from_quat_wxyz(qpos_mj[3:7])
    v = qvel_mj.copy()
    v[:3] = R_WB.T @ qvel_mj[:3]
    return v


def pin_to_mj_v(q_pin, v_pin) -> np.ndarray:
    """Pinocchio ``v`` (22, linear part in body axes) -> MuJoCo robot ``qvel`` (linear in W)."""
    q_pin = _check_len(q_pin, NQ, "q_pin")
    v_pin = _check_len(v_pin, NV, "v_pin")
    R_WB = R_from_quat_wxyz((q_pin[6], q_pin[3], q_pin[4], q_pin[5]))
    qvel = v_pin.copy()
    qvel[:3] = R_WB @ v_pin[:3]
    return qvel


def mj_to_pin_a(qpos_mj, qvel_mj, qacc_mj) -> np.ndarray:
    """MuJoCo robot ``qacc`` (22) -> Pinocchio ``a`` (22), the time derivative of ``v``.

    ``a[:3] = R_WB^T qacc_mj[:3] - omega_B_B x v_B_B`` (m/s^2, body axes); the rest is unchanged.
    """
    qpos_mj = _check_len(qpos_mj, NQ, "qpos_mj")
    qvel_mj = _check_len(qvel_mj, NV, "qvel_mj")
    qacc_mj = _check_len(qacc_mj, NV, "qacc_mj")
    R_WB = R_from_quat_wxyz(qpos_mj[3:7])
    a = qacc_mj.copy()
    v_B_B = R_WB.T @ qvel_mj[:3]
    a[:3] = R_WB.T @ qacc_mj[:3] - np.cross(qvel_mj[3:6], v_B_B)
    return a


def mj_to_pin_tau(qpos_mj, qfrc_mj) -> np.ndarray:
    """MuJoCo generalised force (22, base force in W, N) -> Pinocchio's (base force in B axes).

    The base torque (about the trunk origin, body axes, N m) and joint torques are unchanged.
    """
    qpos_mj = _check_len(qpos_mj, NQ, "qpos_mj")
    qfrc_mj = _check_len(qfrc_mj, NV, "qfrc_mj")
    tau = qfrc_mj.copy()
    tau[:3] = R_from_quat_wxyz(qpos_mj[3:7]).T @ qfrc_mj[:3]
    return tau


def pin_to_mj_tau(q_pin, tau_pin) -> np.ndarray:
    """Pinocchio generalised force (22, base force in B axes) -> MuJoCo's (base force in W)."""
    q_pin = _check_len(q_pin, NQ, "q_pin")
    tau_pin = _check_len(tau_pin, NV, "tau_pin")
    qfrc = tau_pin.copy()
    qfrc[:3] = R_from_quat_wxyz((q_pin[6], q_pin[3], q_pin[4], q_pin[5])) @ tau_pin[:3]
    return qfrc


# --------------------------------------------------------------------------- robot


class PinRobot:
    """Pinocchio model + data of HECTOR with cached kinematics.

    Usage (1 kHz loop)::

        robot = PinRobot.load()
        robot.update(q_pin=mj_to_pin_q(qpos[:23]), v_pin=mj_to_pin_v(qpos[:23], qvel[:22]))
        p_W = robot.site_position_W("left_hand")      # (3,), m, world frame
        J_W = robot.site_jacobian_W("left_hand")      # (3, 22), LOCAL_WORLD_ALIGNED

    :meth:`update` runs forward kinematics, the joint Jacobians and the frame placements once;
    the site queries only read from them. Dynamics (:meth:`gravity_torques`,
    :meth:`mass_matrix`, :meth:`rnea`) use a second ``pin.Data`` so they never disturb the
    cached kinematics.

    Jacobian columns and ``v`` follow Pinocchio's convention (see the module docstring);
    ``joint_v_slice`` selects the 16 actuated columns (same order as ``joint_names``).
    """

    def __init__(self, *, model: pin.Model):
        names = tuple(model.names[2:])  # 0: universe, 1: floating_base
        if model.nq != NQ or model.nv != NV or model.njoints != 2 + len(JOINT_NAMES):
            raise ValueError(f"unexpected model size nq={model.nq} nv={model.nv} njoints={model.njoints}; "
                             "expected a free-flyer base and 16 hinge joints")
        if not isinstance(model.joints[1].extract(), pin.JointModelFreeFlyer):
            raise ValueError(f"joint 1 is {model.joints[1].shortname()}, expected a free flyer")
        if names != JOINT_NAMES:
            raise ValueError(f"Pinocchio joint order {names} differs from kinopush.models.JOINT_NAMES {JOINT_NAMES}")
        self.model = model
        self.data = model.createData()
        self._dyn = model.createData()
        #: Actuated joint names, in v order (== kinopush.models.JOINT_NAMES).
        self.joint_names: tuple[str, ...] = names
        #: 16 actuated columns of v / Jacobians (v indices 6..21).
        self.joint_v_slice = JOINT_V_SLICE
        #: Joint name -> index into Pinocchio v (and MuJoCo qvel).
        self.joint_v_index: dict[str, int] = {n: model.idx_vs[model.getJointId(n)] for n in names}
        #: Joint name -> index into Pinocchio q (and MuJoCo qpos).
        self.joint_q_index: dict[str, int] = {n: model.idx_qs[model.getJointId(n)] for n in names}
        #: Total mass, kg.
        self.total_mass: float = float(pin.computeTotalMass(model))
        self._frame_id: dict[str, int] = {}
        for f_id, frame in enumerate(model.frames):
            if frame.type == pin.FrameType.OP_FRAME:  # MJCF sites
                self._frame_id[frame.name] = f_id
        missing = [s for s in SITES if s not in self._frame_id]
        if missing:
            raise ValueError(f"sites missing from the Pinocchio model: {missing}")
        self._LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        self._q = pin.neutral(model)
        self._has_v = False
        self._com_valid = False
        self._gravity_valid = False
        self._M_valid = False
        self.update(q_pin=self._q)

    @classmethod
    def load(cls, *, mjcf: str | Path = HECTOR_XML) -> "PinRobot":
        """Build from an MJCF file; its ``<freejoint>`` becomes Pinocchio's free flyer."""
        return cls(model=pin.buildModelFromMJCF(str(mjcf)))

    @property
    def site_names(self) -> tuple[str, ...]:
        """Names of all MJCF sites (Pinocchio OP_FRAMEs)."""
        return tuple(self._frame_id)

    @property
    def q(self) -> np.ndarray:
        """The configuration of the last :meth:`update` (a copy)."""
        return self._q.copy()

    def update(self, *, q_pin, v_pin=None) -> None:
        """Set the state: forward kinematics, joint Jacobians, frame placements.

        q_pin: (23,) Pinocchio configuration (quaternion x-y-z-w, unit norm).
        v_pin: optional (22,) Pinocchio velocity; needed for :meth:`site_velocity_W`.
        """
        m, d = self.model, self.data
        q = np.asarray(q_pin, dtype=float)
        if q.shape != (NQ,):
            raise ValueError(f"q_pin: expected shape ({NQ},), got {q.shape}")
        self._q[:] = q
        if v_pin is None:
            pin.forwardKinematics(m, d, q)
            self._has_v = False
        else:
            pin.forwardKinematics(m, d, q, np.asarray(v_pin, dtype=float))
            self._has_v = True
        pin.computeJointJacobians(m, d)  # uses the placements just computed
        pin.updateFramePlacements(m, d)
        self._com_valid = self._gravity_valid = self._M_valid = False

    def frame_id(self, name: str) -> int:
        """Pinocchio frame index of a site."""
        return self._frame_id[name]

    def site_position_W(self, name: str) -> np.ndarray:
        """World position of a site, (3,), m (a copy)."""
        return self.data.oMf[self._frame_id[name]].translation.copy()

    def site_rotation_W(self, name: str) -> np.ndarray:
        """Orientation ``R_WS`` of a site frame, (3, 3) (a copy)."""
        return self.data.oMf[self._frame_id[name]].rotation.copy()

    def site_jacobian_W(self, name: str) -> np.ndarray:
        """Translational Jacobian of a site, (3, 22): ``v_site_W = J @ v_pin`` (m/s).

        LOCAL_WORLD_ALIGNED: velocity of the site point in world axes; columns in Pinocchio
        v order (base linear in body axes, base angular in body axes, 16 joints).
        Returns rows 0..2 of a fresh 6 x 22 array (a view, not contiguous).
        """
        return pin.getFrameJacobian(self.model, self.data, self._frame_id[name], self._LWA)[:3]

    def site_velocity_W(self, name: str) -> np.ndarray:
        """Linear velocity of a site point in world axes, (3,), m/s. Needs ``update(v_pin=...)``."""
        if not self._has_v:
            raise RuntimeError("site_velocity_W needs update(q_pin=..., v_pin=...)")
        return pin.getFrameVelocity(self.model, self.data, self._frame_id[name], self._LWA).linear

    def com_W(self) -> np.ndarray:
        """Whole-body centre of mass in the world frame, (3,), m (a copy)."""
        if not self._com_valid:
            pin.centerOfMass(self.model, self.data, pin.KinematicLevel.POSITION, False)
            self._com_valid = True
        return self.data.com[0].copy()

    def gravity_torques(self) -> np.ndarray:
        """Generalised gravity force g(q), (22,), Pinocchio convention (N, N m), at the updated q.

        ``M a + h = tau`` with ``h`` containing ``g``; joint entries are the torques that hold the
        robot still (armature and damping play no role).
        """
        if not self._gravity_valid:
            self._g = pin.computeGeneralizedGravity(self.model, self._dyn, self._q).copy()
            self._gravity_valid = True
        return self._g.copy()

    def mass_matrix(self) -> np.ndarray:
        """Joint-space inertia M(q), (22, 22), at the updated q; includes the joint armature."""
        if not self._M_valid:
            M = pin.crba(self.model, self._dyn, self._q)
            # crba computes the upper triangle; the binding usually fills the rest; make sure
            self._M = np.triu(M) + np.triu(M, 1).T
            self._M_valid = True
        return self._M.copy()

    def rnea(self, q, v, a, *, include_damping: bool = False) -> np.ndarray:
        """Inverse dynamics ``tau = M(q) a + C(q, v) v + g(q)`` (22,), Pinocchio convention.

        Includes the armature (``model.armature * a``, Pinocchio >= 3). With
        ``include_damping=True`` adds ``model.damping * v``, so the result equals MuJoCo's
        ``qfrc_inverse`` (after :func:`mj_to_pin_tau`) in free space. Does not touch the
        cached kinematics of :meth:`update`.
        """
        tau = pin.rnea(self.model, self._dyn, np.asarray(q, float), np.asarray(v, float),
                       np.asarray(a, float)).copy()
        if include_damping:
            tau += self.model.damping * np.asarray(v, float)
        return tau

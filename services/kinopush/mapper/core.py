"""Mapper service core (low-level control, 1 kHz): MPC wrench + Cartesian PD -> joint torques.

Inputs: PlantState, MpcWrench (and the PosePlan, unused here: the controller already turned it
into desired hand positions and foot offsets). Output: JointCommand every plant tick.

* Stance leg m: ``tau = -J_f^T [F_f; L_f M_f]`` with the foot site's 6-D Jacobian (LOCAL_WORLD_ALIGNED,
  5 leg columns), ``L_f = Rz(yaw_foot)[:, 1:3]`` (the MPC's line-foot wrench: its toe and heel
  forces, so a wrench the foot can hold).
* Swing leg: Raibert foothold with the pose's capture-point offset (``gait.foothold``), kept
  behind the wrench's foothold half-plane (the toes off the box, ``gait.clamp_foothold``), cubic
  swing trajectory with a 0.08 m lift; Cartesian PD force plus a foot-orientation PD moment
  (flat, heading yaw) through the same Jacobian.
* Hands: ``tau = J_h^T (F_hand + F_PD)``, the MPC hand force BY the hand ON the box plus a
  Cartesian PD toward the desired contact point; while the MPC commands a contact force the PD
  acts only along the face normal (hybrid force/position control: a tangential PD would fight
  the commanded tangential force as the soft contact creeps).
* Every joint gets its gravity torque g(q) (joint rows of the floating-base gravity vector:
  the torque that holds the links below each joint), and all torques are clipped to the limits.
"""
from __future__ import annotations

import math

import numpy as np
import pinocchio as pin

from kinopush.controller.gait import SWING_TIME, clamp_foothold, foothold, swing_point
from kinopush.mapper.motor import JointPD, torque_command
from kinopush.models import NJ
from kinopush.robot import PinRobot, Rz
from dataclasses import dataclass

SIDES = ("left", "right")


def _R_from_quat_wxyz(quat):
    """Rotation matrix of a w-x-y-z quaternion: :func:`kinopush.robot.R_from_quat_wxyz` with
    the same arithmetic (identical bits), without its per-element conversions."""
    w, x, y, z = quat.tolist()
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


@dataclass(frozen=True)
class MapperParams:
    """Gains of the low-level control (SI units; Cartesian PD per axis, W)."""
    dt: float = 0.001                         # s, plant tick (the swing trajectory advances by it)
    kp_swing: tuple = (600.0, 600.0, 600.0)   # N/m
    kd_swing: tuple = (20.0, 20.0, 20.0)      # N s/m
    kp_rot: float = 15.0                      # N m/rad, swing-foot orientation
    kd_rot: float = 0.4                       # N m s/rad
    kp_hand: float = 300.0                    # N/m
    kd_hand: float = 8.0                      # N s/m
    f_pd_max: float = 25.0                    # N, bound of the hand PD force
    swing_height: float = 0.08                # m
    #: the swing trajectory reaches its foothold at this fraction of the swing, then holds it
    #: ``touchdown_depth`` below the ground until the stance starts
    swing_touchdown: float = 0.85
    touchdown_depth: float = 0.01             # m
    arm_damping: float = 0.3                  # N m s/rad, joint damping on the arms
    #: what the mapper sends (JointCommand): "torque" (kp = kd = 0) or "motor_pd" (joint targets
    #: and gains for the swing legs and hands, protocol/README.md)
    command: str = "torque"

    def __post_init__(self):
        if self.command not in ("torque", "motor_pd"):
            raise ValueError(f"MapperParams.command: {self.command!r}; allowed: 'torque', 'motor_pd'")
        if not 0.5 <= self.swing_touchdown <= 1.0:
            raise ValueError(f"MapperParams.swing_touchdown: {self.swing_touchdown!r}; allowed: [0.5, 1] "
                             "(fraction of the swing)")
        if not 0.0 <= self.touchdown_depth <= 0.05:
            raise ValueError(f"MapperParams.touchdown_depth: {self.touchdown_depth!r}; allowed: [0, 0.05] m")

    @classmethod
    def from_scenario(cls, sc) -> "MapperParams":
        return cls(dt=float(sc.plant.dt), command=str(sc.mapper.command))


class MapperCore:
    inputs = {"state": "PlantState", "wrench": "MpcWrench"}
    outputs = {"joint_cmd": "JointCommand"}

    def __init__(self, *, params: MapperParams):
        self.params = params
        self.dt = params.dt
        self.robot = PinRobot.load()
        self.data2 = self.robot.model.createData()
        self.kp_sw = np.asarray(params.kp_swing)
        self.kd_sw = np.asarray(params.kd_swing)
        self.kp_rot, self.kd_rot = params.kp_rot, params.kd_rot
        self.kp_h, self.kd_h = params.kp_hand, params.kd_hand
        self.h_sw = params.swing_height
        self.f_pd_max = params.f_pd_max
        #: motor-level command (joint targets and gains for the swing legs and hands), or None:
        #: pure torques
        self.joint_pd = JointPD(kp_swing=self.kp_sw, kd_swing=self.kd_sw, kp_rot=self.kp_rot,
                                kd_rot=self.kd_rot, kp_hand=self.kp_h, kd_hand=self.kd_h) \
            if params.command == "motor_pd" else None
        self.fid = {f"{s}_{p}": self.robot.frame_id(f"{s}_{p}") for s in SIDES for p in ("foot", "hand")}
        self._foot_fid = [self.fid[f"{s}_foot"] for s in SIDES]
        self._hand_fid = [self.fid[f"{s}_hand"] for s in SIDES]
        self.prev_stance = [1, 1]
        self.p_lift = [None, None]
        self.LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        self.last = {}

    def step(self, *, state, wrench, plan=None):
        r = self.robot
        model, data = r.model, r.data
        # Pinocchio q, v from the MuJoCo state (as kinopush.robot.mj_to_pin_q / mj_to_pin_v):
        # quaternion w-x-y-z -> x-y-z-w, base linear velocity from world into body axes
        quat = state.quat_WB_wxyz
        q = np.concatenate((state.p_WB, quat[1:4], quat[0:1], state.q))
        R_WB = _R_from_quat_wxyz(quat)
        v = np.concatenate((R_WB.T @ state.v_WB_W, state.omega_WB_B, state.qd))
        r.update(q_pin=q, v_pin=v)
        tau = r.gravity_torques()[6:]  # (a fresh copy)
        if wrench is None:
            return torque_command(int(state.tick), tau)
        jpd = self.joint_pd
        if jpd is not None:
            jpd.reset()
        stance = [int(round(x)) for x in np.asarray(wrench.stance).tolist()]
        T = float(wrench.gait_period)
        if T > 0:
            phase0 = float(wrench.phase)
            phase = phase0 + (state.tick - wrench.tick) * self.dt / T
            if phase >= (math.floor(phase0 * 2.0) + 1) * 0.5:
                # past the end of the wrench's half gait cycle: its stance flags are stale (a
                # wrench one tick old in Jacobi coupling, a late one in real time). Hold the
                # swing at its end (the touchdown target) until a wrench with the new stance
                # comes; restarting the swing from the lift-off point kicked the leg back.
                s_sw = 1.0
            else:
                phase %= 1.0
                s_sw = (phase % 0.5) / 0.5
        else:
            phase, s_sw = 0.0, 0.0
        need_com = 0 in stance
        if need_com:
            # data already holds the kinematics of (q, v) (r.update): no second forward pass
            pin.centerOfMass(model, data, pin.KinematicLevel.VELOCITY, True)
            com, vcom = data.com[0], data.vcom[0]
        oMf = data.oMf
        LWA = self.LWA
        F_foot = np.asarray(wrench.F_foot_W).tolist()
        M_foot = np.asarray(wrench.M_foot).tolist()
        yaw_des = float(wrench.yaw_des)
        v_des = np.asarray(wrench.v_des_W)
        offs = np.asarray(wrench.p_com_offset_foot).reshape(2, 3)
        F_hand = np.asarray(wrench.F_hand_W)
        foot_lim = np.asarray(wrench.foot_limit_W)
        foot_lim = foot_lim if foot_lim[0] != 0.0 or foot_lim[1] != 0.0 else None
        for m, s in enumerate(SIDES):
            fid = self._foot_fid[m]
            J = pin.getFrameJacobian(model, data, fid, LWA)[:, 6 + 5 * m:11 + 5 * m]
            X = oMf[fid]
            Rf = X.rotation
            if stance[m]:
                yaw_f = math.atan2(Rf[1, 0], Rf[0, 0])
                c, sn = math.cos(yaw_f), math.sin(yaw_f)
                My, Mz = M_foot[2 * m], M_foot[2 * m + 1]
                w = np.array([F_foot[3 * m], F_foot[3 * m + 1], F_foot[3 * m + 2], -sn * My, c * My, Mz])
                tau[5 * m:5 * m + 5] -= J.T @ w
                self.p_lift[m] = None
            else:
                p = X.translation
                if self.p_lift[m] is None or self.prev_stance[m] == 1:
                    self.p_lift[m] = p.copy()
                t_rem = (1.0 - s_sw) * SWING_TIME
                p1 = foothold(p_c=com, v_c=vcom, v_des=v_des, offset=offs[m], t_remaining=t_rem)
                p1[2] = -self.params.touchdown_depth
                if foot_lim is not None:
                    p1[:2] = clamp_foothold(p1[:2], foot_lim)
                pd, vd = swing_point(self.p_lift[m], p1, s_sw, height=self.h_sw, duration=SWING_TIME,
                                     s_touchdown=self.params.swing_touchdown)
                vel = pin.getFrameVelocity(model, data, fid, LWA)
                F = self.kp_sw * (pd - p) + self.kd_sw * (vd - vel.linear)
                Rd = Rz(yaw_des)
                e = Rf @ pin.log3(Rf.T @ Rd)
                M = self.kp_rot * e - self.kd_rot * vel.angular
                tau[5 * m:5 * m + 5] += J.T @ np.concatenate([F, M])
                if jpd is not None:
                    jpd.add_swing(5 * m, J, pd - p, vd - vel.linear, e, vel.angular)
                self.last[f"swing_{s}"] = (pd, p.copy())
        self.prev_stance = stance
        p_hd = np.asarray(wrench.p_hand_des_W).reshape(2, 3)
        for n in (0, 1):
            fid = self._hand_fid[n]
            J = pin.getFrameJacobian(model, data, fid, LWA)[:3, 16 + 3 * n:19 + 3 * n]
            p = oMf[fid].translation
            vh = pin.getFrameVelocity(model, data, fid, LWA).linear
            Fpd = self.kp_h * (p_hd[n] - p) - self.kd_h * vh
            npd = math.sqrt(Fpd.dot(Fpd))  # == np.linalg.norm(Fpd) (its code for a vector)
            if npd > self.f_pd_max:  # unreachable targets must not yank the trunk
                Fpd *= self.f_pd_max / npd
            Ff = F_hand[3 * n:3 * n + 3]
            fn = float(np.hypot(Ff[0], Ff[1]))
            nrm = None
            if fn > 1.0:
                # in contact (the MPC commands a contact force): force control along the face,
                # the PD acts only along the face normal (hybrid force/position control)
                nrm = np.array([Ff[0] / fn, Ff[1] / fn, 0.0])
                Fpd = float(Fpd @ nrm) * nrm
            F = Ff + Fpd
            tau[10 + 3 * n:13 + 3 * n] += J.T @ F
            if jpd is not None:
                jpd.add_hand(10 + 3 * n, J, p_hd[n] - p, vh,
                             scale=min(1.0, self.f_pd_max / npd) if npd else 1.0,
                             normal=nrm, tangential=0.0)
        damp = self.params.arm_damping
        tau[10:] -= damp * np.asarray(state.qd)[10:]
        if jpd is not None:
            jpd.add_joint_damping(slice(10, NJ), damp, np.asarray(state.qd))
            return jpd.command(int(state.tick), tau, state.q, state.qd)
        return torque_command(int(state.tick), tau)

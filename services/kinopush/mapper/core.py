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

from kinopush.controller.gait import SWING_TIME, clamp_foothold_xy, foothold_xy, norm, swing_point_lists
from kinopush.mapper.motor import JointPD, torque_command
from kinopush.models import NJ
from kinopush.robot import PinRobot, Rz, pin_qv_from_state
from dataclasses import dataclass

SIDES = ("left", "right")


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
    #: ticks from a wrench's state to the first tick it is used (RunSpec wrench_latency): its
    #: gait phase and stance are the ones at that tick (the controller plans for it)
    latency_ticks: int = 0

    def __post_init__(self):
        if self.command not in ("torque", "motor_pd"):
            raise ValueError(f"MapperParams.command: {self.command!r}; allowed: 'torque', 'motor_pd'")
        if not 0.5 <= self.swing_touchdown <= 1.0:
            raise ValueError(f"MapperParams.swing_touchdown: {self.swing_touchdown!r}; allowed: [0.5, 1] "
                             "(fraction of the swing)")
        if not (isinstance(self.latency_ticks, int) and self.latency_ticks >= 0):
            raise ValueError(f"MapperParams.latency_ticks: {self.latency_ticks!r}; allowed: an integer >= 0")
        if not 0.0 <= self.touchdown_depth <= 0.05:
            raise ValueError(f"MapperParams.touchdown_depth: {self.touchdown_depth!r}; allowed: [0, 0.05] m")

    @classmethod
    def from_scenario(cls, sc) -> "MapperParams":
        return cls(dt=float(sc.plant.dt), command=str(sc.mapper.command), latency_ticks=int(sc.wrench_latency))


class MapperCore:
    inputs = {"state": "PlantState", "wrench": "MpcWrench"}
    outputs = {"joint_cmd": "JointCommand"}

    def __init__(self, *, params: MapperParams):
        self.params = params
        self.dt = params.dt
        #: the model and its frame ids (step does not update the robot's own kinematics)
        self.robot = PinRobot.load()
        #: the kinematics of the last state (step calls Pinocchio on it directly: fewer calls,
        #: checks and copies than PinRobot.update), and the dynamics (g(q))
        self.data = self.robot.model.createData()
        self.data2 = self.robot.model.createData()
        self.kp_sw = tuple(float(k) for k in params.kp_swing)
        self.kd_sw = tuple(float(k) for k in params.kd_swing)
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
        #: the joint torques being summed (N m; commands get clipped copies) and views of its
        #: legs' and arms' entries (made once: a view costs as much as the addition into it)
        self._tau = np.zeros(NJ)
        self._tau_leg = (self._tau[0:5], self._tau[5:10])
        self._tau_arm = (self._tau[10:13], self._tau[13:16])
        self._tau_arms = self._tau[10:]
        #: the terms of the last wrench (a wrench holds for its controller period, 40 ticks at
        #: 25 Hz)
        self._wt = None

    def step(self, *, state, wrench, plan=None):
        model, data = self.robot.model, self.data
        q, v, _ = pin_qv_from_state(state)
        # as PinRobot.update: kinematics and joint Jacobians (the frame placements: only the
        # four that are used, below)
        pin.forwardKinematics(model, data, q, v)
        pin.computeJointJacobians(model, data)
        # g(q) (joint rows; in our own pin.Data)
        tau = self._tau
        tau[:] = pin.computeGeneralizedGravity(model, self.data2, q)[6:]
        if wrench is None:
            return torque_command(int(state.tick), tau)
        wt = self._wt
        if wt is None or wt.wrench is not wrench:
            wt = self._wt = _WrenchTerms(wrench)
        jpd = self.joint_pd
        if jpd is not None:
            jpd.reset()
        stance = wt.stance
        T = wt.gait_period
        if T > 0:
            phase0 = wt.phase
            phase = phase0 + (state.tick - wt.tick - self.params.latency_ticks) * self.dt / T
            if phase >= wt.phase_end:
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
        LWA = self.LWA
        if 0 in stance:
            # data already holds the kinematics of (q, v): no second forward pass
            c_x, c_y, _ = pin.centerOfMass(model, data, pin.KinematicLevel.VELOCITY, True).tolist()
            vc_x, vc_y, _ = data.vcom[0].tolist()
        kp_sw, kd_sw = self.kp_sw, self.kd_sw
        kp_rot, kd_rot = self.kp_rot, self.kd_rot
        for m in (0, 1):
            fid = self._foot_fid[m]
            J = pin.getFrameJacobian(model, data, fid, LWA)[:, 6 + 5 * m:11 + 5 * m]
            X = pin.updateFramePlacement(model, data, fid)
            Rf = X.rotation
            if stance[m]:
                yaw_f = math.atan2(Rf[1, 0], Rf[0, 0])
                c, sn = math.cos(yaw_f), math.sin(yaw_f)
                fx, fy, fz, My, Mz = wt.foot[m]
                w = np.array([fx, fy, fz, -sn * My, c * My, Mz])
                tau_m = self._tau_leg[m]
                tau_m -= J.T @ w
                self.p_lift[m] = None
            else:
                px, py, pz = p = X.translation.tolist()
                if self.p_lift[m] is None or self.prev_stance[m] == 1:
                    self.p_lift[m] = p
                t_rem = (1.0 - s_sw) * SWING_TIME
                p1 = foothold_xy(c_x, c_y, vc_x, vc_y, wt.v_des_xy, wt.offs_xy[m], t_rem)
                if wt.foot_lim is not None:
                    p1 = clamp_foothold_xy(p1, wt.foot_lim)
                pd, vd = swing_point_lists(self.p_lift[m], (p1[0], p1[1], -self.params.touchdown_depth),
                                           s_sw, height=self.h_sw, duration=SWING_TIME,
                                           s_touchdown=self.params.swing_touchdown)
                vel = pin.getFrameVelocity(model, data, fid, LWA)
                vx, vy, vz = vel.linear.tolist()
                e_p = [pd[0] - px, pd[1] - py, pd[2] - pz]
                e_v = [vd[0] - vx, vd[1] - vy, vd[2] - vz]
                e = (Rf @ pin.log3(Rf.T @ wt.R_des)).tolist()
                omega = vel.angular.tolist()
                # the Cartesian PD force and the orientation PD moment
                FM = np.array([kp_sw[0] * e_p[0] + kd_sw[0] * e_v[0],
                               kp_sw[1] * e_p[1] + kd_sw[1] * e_v[1],
                               kp_sw[2] * e_p[2] + kd_sw[2] * e_v[2],
                               kp_rot * e[0] - kd_rot * omega[0],
                               kp_rot * e[1] - kd_rot * omega[1],
                               kp_rot * e[2] - kd_rot * omega[2]])
                tau_m = self._tau_leg[m]
                tau_m += J.T @ FM
                if jpd is not None:
                    jpd.add_swing(5 * m, J, e_p, e_v, e, omega)
        self.prev_stance = stance
        kp_h, kd_h, f_max = self.kp_h, self.kd_h, self.f_pd_max
        for n in (0, 1):
            fid = self._hand_fid[n]
            J = pin.getFrameJacobian(model, data, fid, LWA)[:3, 16 + 3 * n:19 + 3 * n]
            hx, hy, hz = pin.updateFramePlacement(model, data, fid).translation.tolist()
            vx, vy, vz = vh = pin.getFrameVelocity(model, data, fid, LWA).linear.tolist()
            dx, dy, dz = wt.p_hand_des[n]
            e_p = [dx - hx, dy - hy, dz - hz]
            Fpd = np.array([kp_h * e_p[0] - kd_h * vx, kp_h * e_p[1] - kd_h * vy,
                            kp_h * e_p[2] - kd_h * vz])
            npd = norm(Fpd)
            if npd > f_max:  # unreachable targets must not yank the trunk
                Fpd *= f_max / npd
            nrm = wt.hand_normal[n]
            if nrm is not None:
                # in contact (the MPC commands a contact force): force control along the face,
                # the PD acts only along the face normal (hybrid force/position control)
                Fpd = float(Fpd @ nrm) * nrm
            tau_n = self._tau_arm[n]
            tau_n += J.T @ (wt.F_hand[n] + Fpd)
            if jpd is not None:
                jpd.add_hand(10 + 3 * n, J, e_p, vh,
                             scale=min(1.0, f_max / npd) if npd else 1.0,
                             normal=nrm, tangential=0.0)
        damp = self.params.arm_damping
        qd = state.qd
        tau_arms = self._tau_arms
        tau_arms -= damp * qd[10:]
        if jpd is not None:
            jpd.add_joint_damping(10, NJ - 10, damp, qd)
            return jpd.command(int(state.tick), tau, state.q, qd)
        return torque_command(int(state.tick), tau)


class _WrenchTerms:
    """An MpcWrench's numbers as the mapper's loop uses them: Python floats for the scalar
    arithmetic, small arrays for the vector algebra (the same values, so the same bits)."""

    __slots__ = ("wrench", "stance", "gait_period", "phase", "tick", "phase_end", "foot", "R_des",
                 "v_des_xy", "offs_xy", "foot_lim", "F_hand", "hand_normal", "p_hand_des")

    def __init__(self, wrench):
        self.wrench = wrench
        self.stance = [int(round(x)) for x in np.asarray(wrench.stance).tolist()]
        self.gait_period = float(wrench.gait_period)
        self.phase = float(wrench.phase)
        self.tick = wrench.tick
        #: the phase at which the wrench's half gait cycle ends
        self.phase_end = (math.floor(self.phase * 2.0) + 1) * 0.5
        F = np.asarray(wrench.F_foot_W).tolist()
        M = np.asarray(wrench.M_foot).tolist()
        #: per foot: (F_x, F_y, F_z, M_y, M_z), the line-foot wrench
        self.foot = [(F[3 * m], F[3 * m + 1], F[3 * m + 2], M[2 * m], M[2 * m + 1]) for m in (0, 1)]
        self.R_des = Rz(float(wrench.yaw_des))
        v = np.asarray(wrench.v_des_W).tolist()
        self.v_des_xy = (v[0], v[1])
        o = np.asarray(wrench.p_com_offset_foot).tolist()
        self.offs_xy = [(o[3 * m], o[3 * m + 1]) for m in (0, 1)]
        lim = np.asarray(wrench.foot_limit_W).tolist()
        self.foot_lim = lim if lim[0] != 0.0 or lim[1] != 0.0 else None
        Fh = np.asarray(wrench.F_hand_W, dtype=float)
        self.F_hand = [Fh[0:3].copy(), Fh[3:6].copy()]
        #: per hand: the face normal (unit, horizontal) while the MPC commands a contact force
        self.hand_normal = []
        for Ff in self.F_hand:
            fn = float(np.hypot(Ff[0], Ff[1]))
            self.hand_normal.append(np.array([Ff[0] / fn, Ff[1] / fn, 0.0]) if fn > 1.0 else None)
        ph = np.asarray(wrench.p_hand_des_W, dtype=float).tolist()
        self.p_hand_des = [ph[0:3], ph[3:6]]

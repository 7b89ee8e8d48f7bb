"""Controller service core: estimation, the push state machine, references, the contact schedule
and the loco-manipulation MPC. One design for every task (stand, walk, push, turn).

Inputs: PlantState, PosePlan, Task. Output: MpcWrench at the controller rate (25 Hz, the paper's).
Parameters: :class:`~kinopush.controller.params.ControllerParams` only; the task and the plan
come over the wire.

``step`` composes, in this order:
1. estimation (:meth:`_estimate`): robot and box state from the PlantState, the hands' contact
   with the box face (measured hand sites against the measured face);
2. the command (:meth:`_command`): the heading yaw_des integrates the commanded yaw rate (or
   follows the yaw waypoints), the desired velocity is v_cmd_B rotated by it; position waypoints
   (Task.path_waypoints, [t, x, y] in W) replace the velocity: their point is the CoM (walking)
   or box (pushing) reference, their segment's velocity the desired velocity;
3. references (:meth:`_references`): without a box the CoM reference integrates v_des (kept
   within com_lead of the measured CoM; standing: over the centre of the support); pushing: the
   state machine of :mod:`kinopush.controller.push`; gait initiation sways the CoM toward the
   first stance foot before the first step (:meth:`_weight_shift`);
4. the contact schedule and footholds over the horizon (:meth:`_stage_data`): Raibert with the
   pose's offset and CoM position feedback (k_pos_foot along the heading, k_pos_foot_lat across);
5. the MPC (:mod:`kinopush.controller.mpc`, model in :mod:`kinopush.controller.model`: two-point
   line feet, box friction along its planned motion growing with the hands' downward force, the
   tipping row) with the disturbance estimate of :mod:`kinopush.controller.observer` (offset-free).

Approaches (Task.approach): 0 loco_manip+pose (box in the MPC, references from the pose plan),
1 loco_manip (box in the MPC, nominal pose: home height, hands at a fixed height on the face,
hand force reference mu_g m_o g / 2), 2 locomotion+pose (robot-only MPC, hands held by PD at the
pose's trunk-relative location), 3 locomotion (as 2 with the nominal pose).

SRBD inertia: see :func:`srbd_inertia`. Failure handling (qp_status = 1): if OSQP returns no
solution, the previous solution shifted by one stage is used when it was computed for the same
contact set, else a static force distribution (weight split over the stance feet, the plan's hand
forces on the box).
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from kinopush.models import TAU_MAX, home_qpos
from kinopush.protocol import message_types
from kinopush.robot import PinRobot, R_from_quat_wxyz, mj_to_pin_q, pin_qv_from_state, rpy_from_R
from kinopush.tasks import uses_pose_plan

from .gait import GAIT_PERIOD, clamp_foothold_xy, clip, foothold_xy, gait_start_time, phase_at, stance_of_phase
from .model import NU, NX, Q_PAPER, BoxModel, MpcParams, StageData, foot_wrench, rollout
from .mpc import LocoManipMPC
from .observer import DisturbanceObserver
from .params import ControllerParams
from .push import PushMachine, PushState

_T = message_types()
GRAVITY = 9.81
HAND_RADIUS = 0.025
#: m, a hand centre deeper than this past the near face plane is not on the face (it is on the
#: lid or beside the box); contact compliance gives a few mm
HAND_FACE_DEPTH = 0.03
MODE_STAND, MODE_WIP, MODE_WALK, MODE_PUSH = 0, 1, 2, 3
SIDES = ("left", "right")
#: MpcWrench.push_state when not pushing
NOT_PUSHING = 255
#: the hand contact point ahead of the hand site along the box's x axis (box frame)
_HAND_X = np.array([HAND_RADIUS, 0.0, 0.0])
_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def Rz(yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


#: Bodies that rotate rigidly with the trunk while both feet are planted (the legs below the
#: hip-roll joint fold instead of rotating with it).
UPPER_BODY = ("floating_base", "shoulder", "elbow", "hip_yaw", "hip_roll")


def hand_on_face(p_hand_O, box_size) -> bool:
    """Whether a hand (centre ``p_hand_O``, m, in the box frame: x the push direction, origin the
    box centre) is on the box's near face (x = -l/2): within 12 mm of it and not past it (a hand
    that slid over the top edge rests on the lid, inside the face plane), and inside the face's
    width and height."""
    l, w, h = box_size
    gap = -l / 2 - (float(p_hand_O[0]) + HAND_RADIUS)
    return bool(-HAND_FACE_DEPTH < gap < 0.012 and abs(float(p_hand_O[1])) < w / 2
                and abs(float(p_hand_O[2])) < h / 2)


def srbd_inertia(robot: PinRobot, q_pin) -> np.ndarray:
    """Rotational inertia of the SRBD model (world = trunk axes at home), about the whole-body CoM.

    The whole-body composite inertia (0.65, 0.59, 0.18 kg m^2) is what a *rigid* robot would
    have. With the feet on the ground, a stance-leg wrench turns the trunk about the hips and the
    thighs/shanks fold: the measured response of the trunk rate to the MPC moment is ~1.6x the
    rigid-body prediction, and with the rigid inertia the paper's nearly dead-beat Q, R at
    dt = 0.04 s overshoot (a period-2 oscillation at 25 Hz). The composite inertia of the trunk,
    arms and hip yaw/roll housings about the whole-body CoM (0.36, 0.33, 0.10 kg m^2) matches the
    measured response, and the 25 Hz loop is stable with it.
    """
    model = robot.model
    d = model.createData()
    pin.forwardKinematics(model, d, q_pin)
    c = pin.centerOfMass(model, d, q_pin)
    acc = pin.Inertia.Zero()
    for i in range(1, model.njoints):
        if any(n in model.names[i] for n in UPPER_BODY):
            acc += d.oMi[i].act(model.inertias[i])
    r = acc.lever - c
    return acc.inertia + acc.mass * (float(r @ r) * np.eye(3) - np.outer(r, r))


class NominalPose:
    """The pushing pose relative to the box: from the plan, or nominal (no plan, or locomotion).

    Offsets relative to the box are in W axes for the box at yaw ``yaw_box`` (the plan's: the
    controller rotates them to the box's measured yaw)."""

    def __init__(self, *, com_home, feet_home, task=None, plan=None, use_plan=False):
        self.use_plan = bool(use_plan and plan is not None and plan.ok)
        self.yaw_box = 0.0
        p_box = np.array(task.p_box0_W) if task is not None else np.zeros(3)
        if self.use_plan:
            p_box = np.array(plan.p_box_W)
            self.yaw_box = float(plan.yaw_box)
            c = np.array(plan.p_com_W)
            self.com_z = float(c[2])
            self.foot_off = np.array(plan.p_foot_W).reshape(2, 3) - c
            self.foot_off[:, 2] = 0.0
            self.pitch = float(plan.rpy_WB[1])
            self.hand_rel_box = np.array(plan.p_hand_W).reshape(2, 3) - p_box
            self.com_rel_box = c - p_box
            self.hand_rel_com = np.array(plan.p_hand_W).reshape(2, 3) - c
            self.F_hand_ref = np.array(plan.F_hand_W).reshape(2, 3)
        else:
            self.com_z = float(com_home[2])
            self.foot_off = feet_home - com_home
            self.foot_off[:, 2] = 0.0
            self.pitch = 0.0
            if task is not None and task.box_mass_kg > 0:
                l, w, h = task.box_size_m
                face = -l / 2
                zh = float(np.clip(0.8 * h, 0.25, 0.5))
                self.hand_rel_box = np.array([[face - HAND_RADIUS, 0.12, zh - h / 2],
                                              [face - HAND_RADIUS, -0.12, zh - h / 2]])
                self.com_rel_box = np.array([face - 0.27, 0.0, self.com_z - h / 2])
                self.hand_rel_com = self.hand_rel_box - self.com_rel_box
                fx = task.mu_ground * task.box_mass_kg * GRAVITY / 2
                self.F_hand_ref = np.array([[fx, 0, 0], [fx, 0, 0]])
            else:
                self.hand_rel_box = np.zeros((2, 3))
                self.com_rel_box = np.zeros(3)
                self.hand_rel_com = np.array([[0.29, 0.137, 0.16], [0.29, -0.137, 0.16]])
                self.F_hand_ref = np.zeros((2, 3))


@dataclass
class Estimate:
    """What the controller knows at an update, from the PlantState (W, m, rad)."""
    t: float
    rpy: np.ndarray
    R_WB: np.ndarray
    com: np.ndarray
    vcom: np.ndarray
    omega_W: np.ndarray
    p_o: np.ndarray
    rpy_o: np.ndarray
    v_o: np.ndarray
    w_o: np.ndarray
    hand_site: np.ndarray        # (2, 3)
    hand_on: np.ndarray          # (2,) bool: the hand is on the box face
    foot: np.ndarray             # (2, 3) foot sites
    foot_yaw: np.ndarray         # (2,)
    points: np.ndarray           # (2, 2, 3) toe, heel sites


def _ahead(est: Estimate, dt: float) -> Estimate:
    """``est`` predicted ``dt`` s ahead (the time its wrench starts to be used) at constant
    velocities: the trunk's CoM and orientation, the box's position and yaw. The hands and feet
    stay where they are (the stance feet do not move; dt is a few ms). (The MPC's initial CoM
    velocity is then the model's, see ControllerCore.step.)"""
    R = pin.exp3(est.omega_W * dt) @ est.R_WB
    rpy_o = est.rpy_o.copy()
    rpy_o[2] += est.w_o[2] * dt
    return dataclasses.replace(est, t=est.t + dt, R_WB=R, rpy=rpy_from_R(R), com=est.com + est.vcom * dt,
                               p_o=est.p_o + est.v_o * dt, rpy_o=rpy_o)


class _Refs:
    """The CoM, box and anchor references (W, m), updated in place by the update."""

    def __init__(self, com, p_o):
        self.p_c_des = com.copy()
        self.p_o_des = p_o.copy()
        self.p_anchor = None


class ControllerCore:
    inputs = {"state": "PlantState", "plan": "PosePlan", "task": "Task"}
    outputs = {"wrench": "MpcWrench"}

    def __init__(self, *, params: ControllerParams, robot_mass_kg: float | None = None):
        self.P = params
        self.robot = PinRobot.load()
        #: the kinematics of the last state and the dynamics (g(q)): step calls Pinocchio on them
        #: directly (PinRobot.update also places all 48 frames; the update reads 8 and 6 Jacobians)
        self.data = self.robot.model.createData()
        self.data_g = self.robot.model.createData()
        self.m = robot_mass_kg or self.robot.total_mass
        self.ctrl_dt = params.ctrl_dt
        self.N = params.horizon
        self.mpc_dt = params.mpc_dt
        q = mj_to_pin_q(home_qpos())
        self.robot.update(q_pin=q)
        self.I_B = srbd_inertia(self.robot, q)
        self.com_home = self.robot.com_W()
        self.feet_home = np.array([self.robot.site_position_W(f"{s}_foot") for s in SIDES])
        #: toe and heel points along the foot (m, ahead of the foot site), from the model
        R_f = self.robot.site_rotation_W("left_foot")
        self.x_pt = np.array([float(R_f[:, 0] @ (self.robot.site_position_W(f"left_{p}") - self.feet_home[0]))
                              for p in ("toe", "heel")])
        self._fid = {f"{s}_{p}": self.robot.frame_id(f"{s}_{p}") for s in SIDES
                     for p in ("foot", "hand", "toe", "heel")}
        #: the frames the estimate reads: (left, right) hand and foot; toe, heel of left, right
        self._fid_est = {k: tuple(self._fid[f"{s}_{k}"] for s in SIDES) for k in ("hand", "foot")}
        self._fid_est["points"] = tuple(self._fid[f"{s}_{p}"] for s in SIDES for p in ("toe", "heel"))
        #: the stage data's Jacobians: (foot m, point j, frame, leg columns), (hand m, frame, arm columns)
        self._jac_pt = tuple((m, j, self._fid[f"{s}_{p}"], slice(6 + 5 * m, 11 + 5 * m))
                             for m, s in enumerate(SIDES) for j, p in enumerate(("toe", "heel")))
        self._jac_arm = tuple((m, self._fid[f"{s}_hand"], slice(16 + 3 * m, 19 + 3 * m)) for m, s in enumerate(SIDES))
        self.mpc = None
        self.task = None
        self.plan = None
        self.prev_U = None
        self._u_sent = None         # the MPC inputs of the last wrench sent (NU,)
        self.prev_stance = None
        self.fails = 0
        self.refs = None
        self.push = None
        self.p_ws0 = None           # CoM reference at the start of the gait-initiation sway
        self.yaw_des = None
        #: what was wrong with the Task (ignored fields), for the node to log
        self.task_problems: list[str] = []
        #: a pose plan wanted for the box where it now is: (p_box_W (3,), yaw), or None; the
        #: wiring turns it into a request to the planner and passes the answer as ``plan``
        self.plan_request = None

    # ------------------------------------------------------------------ setup
    def _configure(self, state, plan, task):
        self.task = task
        self.mode = int(task.mode)
        self.approach = int(task.approach)
        self.has_box = float(task.box_mass_kg) > 0 and self.mode == MODE_PUSH
        self.loco_manip = self.has_box and self.approach in (0, 1)
        self.use_plan = uses_pose_plan(task)
        self.pose = NominalPose(com_home=self.com_home, feet_home=self.feet_home,
                                task=task if self.has_box else None, plan=plan, use_plan=self.use_plan)
        self.plan = plan
        l, w, h = (float(v) for v in task.box_size_m)
        self.box_size = (l, w, h)
        box = BoxModel(mass=float(task.box_mass_kg), size=(l, w, h), mu_ground=float(task.mu_ground)) \
            if self.loco_manip else None
        Q = Q_PAPER.copy()
        Q[3:5] = self.P.q_com_xy
        Q[5] = self.P.q_com_z
        p = MpcParams(horizon=self.N, dt=self.mpc_dt, mass=self.m, inertia_B=self.I_B,
                      mu_foot=float(task.mu_foot), mu_hand=float(task.mu_hand) * self.P.hand_cone_scale,
                      tau_max=TAU_MAX.copy(), Q=Q)
        self.mpc = LocoManipMPC(p, box=box)
        self.obs = DisturbanceObserver(gain=self.P.observer_gain, acc_max=self.P.observer_acc_max,
                                       ang_max=self.P.observer_ang_max, dt=self.ctrl_dt)
        self.waypoints = self._waypoints(task.waypoints, 2, "waypoints")
        #: position waypoints [(t, x, y)] (s, m, m, W): the CoM (walk) or box (push) reference
        self.path = self._waypoints(task.path_waypoints, 3, "path_waypoints")
        self.v_cmd_B = np.array(task.v_cmd_B, float)
        # the contact switches fall on controller ticks + the latency: where a wrench starts to
        # be used, so each update's wrench holds one contact set
        self.t_gait0 = gait_start_time(float(task.t_start), self.ctrl_dt) + self.P.latency
        self.yaw0 = float(rpy_from_R(R_from_quat_wxyz(state.quat_WB_wxyz))[2])
        self.yaw_des = self.yaw0
        self.box_yaw0 = float(task.yaw_box0)
        self.push = PushMachine(self.P, pose=self.pose, feet_home=self.feet_home, com_home=self.com_home) \
            if self.has_box else None
        self.foot_off_cur = self.pose.foot_off

    def _waypoints(self, text, n, field):
        """Task waypoint list (JSON) -> [tuple of n floats]; a malformed one is ignored (and
        recorded in ``task_problems`` for the node to log)."""
        try:
            raw = json.loads(text or "[]")
            wp = [tuple(map(float, w)) for w in raw] if isinstance(raw, list) else None
            if wp is not None and all(len(w) == n and all(math.isfinite(x) for x in w) for w in wp):
                return wp
        except (ValueError, TypeError):
            pass
        self.task_problems.append(f"Task.{field} ignored: not a JSON list of {n}-number lists: {text!r:.200}")
        return []

    def _new_plan(self, plan) -> None:
        """A plan that answers ``plan_request``: the pose relative to the box it was made for. An
        infeasible one keeps the pose in use (the box's size and mass did not change)."""
        self.plan = plan
        if self.use_plan and not plan.ok:
            self.task_problems.append(f"re-plan {plan.request_seq} infeasible ({plan.message}): "
                                      "keeping the pose in use")
            self.push.set_pose(self.pose)
            return
        self.pose = NominalPose(com_home=self.com_home, feet_home=self.feet_home, task=self.task,
                                plan=plan, use_plan=self.use_plan)
        self.push.set_pose(self.pose)

    # ------------------------------------------------------------------ 1. estimation
    def _estimate(self, state) -> Estimate:
        model, data = self.robot.model, self.data
        q, v, R_WB = pin_qv_from_state(state)
        pin.forwardKinematics(model, data, q, v)
        # the CoM and its velocity from these kinematics (pin.centerOfMass(q, v) would redo them)
        com = pin.centerOfMass(model, data, pin.KinematicLevel.VELOCITY, True).copy()
        vcom = data.vcom[0].copy()
        pin.computeJointJacobians(model, data)      # for the stage data's frame Jacobians
        self._q = q
        fid = self._fid_est
        place = pin.updateFramePlacement
        hand = np.array([place(model, data, i).translation for i in fid["hand"]])
        X_foot = [place(model, data, i) for i in fid["foot"]]
        foot = np.array([X.translation for X in X_foot])
        fyaw = np.array([math.atan2(R[1, 0], R[0, 0]) for R in (X.rotation for X in X_foot)])
        pts = np.array([place(model, data, i).translation for i in fid["points"]]).reshape(2, 2, 3)
        if self.has_box:
            p_o = np.array(state.p_WO)
            rpy_o = rpy_from_R(R_from_quat_wxyz(state.quat_WO_wxyz))
            v_o, w_o = np.array(state.v_WO_W), np.array(state.omega_WO_W)
        else:
            p_o, rpy_o, v_o, w_o = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)
        hand_on = np.zeros(2, bool)
        if self.has_box:
            R_o = Rz(rpy_o[2])
            for n in range(2):
                hand_on[n] = hand_on_face(R_o.T @ (hand[n] - p_o), self.box_size)
        return Estimate(t=float(state.t), rpy=rpy_from_R(R_WB), R_WB=R_WB, com=com, vcom=vcom,
                        omega_W=R_WB @ np.asarray(state.omega_WB_B), p_o=p_o, rpy_o=rpy_o, v_o=v_o,
                        w_o=w_o, hand_site=hand, hand_on=hand_on, foot=foot, foot_yaw=fyaw, points=pts)

    # ------------------------------------------------------------------ 2. command
    def _yaw_command(self, t):
        """(yaw_des, yaw_rate) at time t."""
        if t < self.t_gait0 or self.mode not in (MODE_WALK, MODE_PUSH):
            return self.yaw_des, 0.0
        if self.waypoints:
            wp = self.waypoints
            if t <= wp[0][0]:
                return self.yaw0, 0.0
            for (t0, y0), (t1, y1) in zip(wp[:-1], wp[1:]):
                if t0 <= t < t1:
                    r = (y1 - y0) / (t1 - t0)
                    return y0 + r * (t - t0), r
            return wp[-1][1], 0.0
        r = float(self.v_cmd_B[2])
        return self.yaw_des + r * self.ctrl_dt, r

    def _path_at(self, t):
        """Position waypoints at time t: (p (2,), v (2,)), W, m and m/s; linear in time between
        the points, at the first / last point (at rest) before / after them."""
        wp = self.path
        if t <= wp[0][0]:
            return np.array(wp[0][1:]), np.zeros(2)
        for (t0, x0, y0), (t1, x1, y1) in zip(wp[:-1], wp[1:]):
            if t0 <= t < t1:
                v = np.array([x1 - x0, y1 - y0]) / (t1 - t0)
                return np.array([x0, y0]) + v * (t - t0), v
        return np.array(wp[-1][1:]), np.zeros(2)

    def _command(self, est: Estimate, walking: bool):
        """(yaw_des, yaw_rate, box_yaw_des, v_des (3,), p_path or None, moving)."""
        t = est.t
        yaw_des, yaw_rate = self._yaw_command(t)
        self.yaw_des = yaw_des
        box_yaw_des = self.box_yaw0 + (yaw_des - self.yaw0)
        if self.has_box and self.push.state == PushState.PUSH:
            # the trunk heading follows the heading the box actually shows: the hands must stay
            # square to its face (the box heading reference is still the command)
            yaw_des = self.yaw0 + wrap(est.rpy_o[2] - self.box_yaw0)
        moving = self.mode in (MODE_WALK, MODE_PUSH) and walking
        vB = self.v_cmd_B if moving else np.zeros(3)
        v_des = Rz(yaw_des) @ np.array([vB[0], vB[1], 0.0])
        p_path = None
        if self.path and moving:
            p_path, v_path = self._path_at(t)
            v_des = np.array([v_path[0], v_path[1], 0.0])
        return yaw_des, yaw_rate, box_yaw_des, v_des, p_path, moving

    # ------------------------------------------------------------------ 3. references
    def _weight_shift(self, t, *, yaw, extend=False):
        """Gait initiation: lateral CoM sway (offset (2,), velocity (2,), W) before the first step.

        Single support on a line foot cannot hold the CoM laterally; from standing (CoM midway
        between the feet, at rest) the first stance lets it fall toward the swing side. In the
        steady gait the CoM crosses the midpoint moving toward the new stance foot at
        v0 = a w tanh(w T_s / 2) (LIP, a = half the stance width, w = sqrt(g / z), T_s the stance
        time). So over t_weight_shift before the gait starts (double support) the CoM reference
        sways d sin(pi s) toward the first stance foot and back, d = v0 T / pi, arriving at the
        midpoint with that velocity. None outside the window or without a gait; ``extend``: the
        MPC's preview, zero before the window and continuing at -v0 after it.
        """
        if self.mode == MODE_STAND:
            return None
        T_ws = self.P.t_weight_shift
        t0 = self.t_gait0 - T_ws
        if t0 < 0 or T_ws <= 0:
            return None
        inside = t0 - 1e-9 <= t < self.t_gait0 - 1e-9
        if not inside and not extend:
            return None
        w = math.sqrt(GRAVITY / self.pose.com_z)
        a = abs(float(self.foot_off_cur[0, 1] - self.foot_off_cur[1, 1])) / 2
        v0 = a * w * math.tanh(w * GAIT_PERIOD / 4)
        d = v0 * T_ws / math.pi
        sft = (t - t0) / T_ws
        # the first stance is the right foot (gait phase 0 = left swing): sway toward +y first
        e_y = Rz(yaw)[:2, 1]
        if sft < 0:
            return 0.0 * e_y, 0.0 * e_y
        if sft >= 1:
            return -v0 * (t - self.t_gait0) * e_y, -v0 * e_y
        return d * math.sin(math.pi * sft) * e_y, d * math.pi / T_ws * math.cos(math.pi * sft) * e_y

    def _references(self, est: Estimate, *, walking, moving, yaw_des, v_des, p_path):
        """CoM / box references, hand targets and the foothold limit for this update."""
        t, com = est.t, est.com
        R_rel = Rz(est.rpy_o[2] - self.pose.yaw_box) if self.has_box else np.eye(3)
        v_c_ref, v_o_ref = v_des.copy(), np.zeros(3)
        if self.refs is None:
            self.refs = _Refs(com, est.p_o)
        refs = self.refs
        z_ref = self.com_home[2]
        if self.has_box:
            # crouch to the pose height while standing, before the gait starts
            a = min(1.0, t / max(self.t_gait0, 1e-3))
            z_ref = (1 - a) * self.com_home[2] + a * self.pose.com_z
            foot_limit = self.push.foot_limit(p_o=est.p_o, yaw_o=est.rpy_o[2], R_rel=R_rel, com=com,
                                              box_size=self.box_size)
            out = self.push.update(t=t, dtc=self.ctrl_dt, walking=walking, com=com, vcom=est.vcom, yaw=est.rpy[2],
                                   p_o=est.p_o, yaw_o=est.rpy_o[2], v_o=est.v_o, R_rel=R_rel,
                                   v_des=v_des, hand_on=est.hand_on, p_path=p_path,
                                   foot_limit=foot_limit, loco_manip=self.loco_manip, refs=refs,
                                   mu_ground=float(self.task.mu_ground), hand_site=est.hand_site,
                                   box_size=self.box_size)
            if self.push.replan_request is not None and self.push.replan_pending and self.plan_request is None:
                p_box, yaw_box = self.push.replan_request
                # the box rests on the ground: its centre h/2 up (the measured one sinks ~0.1 mm)
                self.plan_request = (np.array([p_box[0], p_box[1], self.box_size[2] / 2]), yaw_box)
            p_hand_des, use_hands = out.p_hand_des, out.use_hands
            v_c_ref, v_o_ref = out.v_c_ref, out.v_o_ref
            self.foot_off_cur = out.foot_off
        else:
            foot_limit = np.zeros(3)
            p_hand_des = com + (Rz(est.rpy[2]) @ self.pose.hand_rel_com.T).T
            use_hands = False
            self.foot_off_cur = self.pose.foot_off
            if refs.p_anchor is None:
                refs.p_anchor = com.copy()
            if moving and p_path is not None:
                refs.p_anchor[:2] = p_path
            elif moving:
                refs.p_anchor[:2] += v_des[:2] * self.ctrl_dt
            if not walking:
                # standing: keep the CoM over the centre of the support
                refs.p_anchor[:2] = est.foot.mean(axis=0)[:2] - (self.feet_home.mean(axis=0) - self.com_home)[:2]
            (ax, ay), (cx, cy), L = refs.p_anchor[:2].tolist(), com[:2].tolist(), self.P.com_lead
            refs.p_c_des[:2] = cx + clip(ax - cx, -L, L), cy + clip(ay - cy, -L, L)
        ws = self._weight_shift(t, yaw=yaw_des)
        ws_prev = None
        if ws is not None:
            if self.p_ws0 is None:
                self.p_ws0 = (refs.p_anchor if not self.has_box else com)[:2].copy()
            refs.p_c_des[:2] = self.p_ws0 + ws[0]
            v_c_ref = v_c_ref.copy()
            v_c_ref[:2] += ws[1]
            # the MPC previews the sway itself (a straight-line extrapolation lags it)
            ws_prev = [self._weight_shift(t + (i + 1) * self.mpc_dt, yaw=yaw_des, extend=True)
                       for i in range(self.N)]
        return dict(R_rel=R_rel, z_ref=z_ref, v_c_ref=v_c_ref, v_o_ref=v_o_ref, p_hand_des=p_hand_des,
                    use_hands=use_hands, foot_limit=foot_limit, ws_prev=ws_prev)

    # ------------------------------------------------------------------ 4. schedule + stage data
    def _stage_data(self, est: Estimate, r: dict, *, walking, yaw_des, yaw_rate, box_yaw_des, v_fh,
                    p_path):
        N, dt, refs = self.N, self.mpc_dt, self.refs
        t, com, vcom = est.t, est.com, est.vcom
        Ry = Rz(yaw_des)
        offsets = (Ry @ self.foot_off_cur.T).T
        hand_on_mpc = est.hand_on & r["use_hands"]
        theta_c = np.zeros((N, 3))
        theta_o = np.zeros((N, 3))
        fric = np.zeros((N, 2))
        x_ref = np.zeros((N, NX))
        F_ref = np.zeros((N, 6))
        Fh = r["R_rel"] @ self.pose.F_hand_ref.T  # (3, 2)
        hand_c = est.hand_site + (Rz(est.rpy_o[2]) @ _HAND_X)
        path_preview = p_path is not None and (not self.has_box or self.push.state == PushState.PUSH)
        v_o_ref = r["v_o_ref"]
        v_c = r["v_c_ref"]
        t_g0 = self.t_gait0
        st_of = [stance_of_phase(phase_at(t + j * dt + 1e-6, t_g0)) for j in range(N + 1)] if walking \
            else [(1, 1)] * (N + 1)
        ws_prev = r["ws_prev"]
        x_pt = self.x_pt
        # per stage i (row i: stage i + 1 of the horizon); the same element-wise operations,
        # in the same order, as a loop over the stages would do
        s1 = np.arange(1, N + 1, dtype=float)[:, None]
        if not path_preview:
            PC = refs.p_c_des + (v_c * dt) * s1
            VC = v_c[None].repeat(N, axis=0)
        else:
            path = [self._path_at(t + (i + 1) * dt) for i in range(N)]
            d_path = np.array([p_i for p_i, _ in path]) - p_path
            VC = np.zeros((N, 3))
            VC[:, :2] = [v_i for _, v_i in path]

            def along_path(p_des):
                # the reference point moved with the path waypoints (each stage's own copy)
                P = np.tile(p_des, (N, 1))
                P[:, :2] += d_path
                return P
            PC = along_path(refs.p_c_des)
        PC[:, 2] = r["z_ref"]
        if ws_prev is not None:
            PC[:, :2] = self.p_ws0 + np.array([w[0] for w in ws_prev])
            VC = np.zeros((N, 3))
            VC[:, :2] = [w[1][:2] for w in ws_prev]
        ydt = yaw_rate * dt
        yaw = yaw_des + ydt * s1[:, 0]
        # the foot points per stage (W): where they are now while the foot swings or has been in
        # stance since now, else the touchdown foothold of the stance interval (from its start k)
        stance = np.array(st_of[:N], bool)
        P = est.points[None].repeat(N, axis=0)                 # (N, 2, 2, 3)
        # the footholds on floats (gait.foothold_xy, clamp_foothold_xy: foothold's arithmetic)
        c_x, c_y = com[:2].tolist()
        v_x, v_y = vcom[:2].tolist()
        vd_xy = tuple(v_fh[:2].tolist())
        offs_xy = offsets[:, :2].tolist()
        lim = r["foot_limit"].tolist()
        xp = x_pt.tolist()
        for m in range(2):
            planted, k = True, None
            for i in range(N):
                if not st_of[i][m]:
                    planted, k = False, None
                    continue
                if planted:
                    continue
                if k is None:
                    k = i
                    t_rem = k * dt
                    f_x, f_y = clamp_foothold_xy(foothold_xy(c_x, c_y, v_x, v_y, vd_xy, offs_xy[m], t_rem),
                                                 lim)                   # zeros: unchanged
                    fy = yaw_des + yaw_rate * t_rem
                    e_x, e_y = math.cos(fy), math.sin(fy)
                    # pf + x_pt[j] e with pf = (f_x, f_y, 0) and e = (e_x, e_y, 0)
                    pts = [[f_x + xj * e_x, f_y + xj * e_y, 0.0] for xj in xp]
                P[i, m] = pts
        r_p = P - PC[:, None, None, :]
        if path_preview and self.has_box:
            PO, VO = along_path(refs.p_o_des), VC
        else:
            PO = refs.p_o_des + (v_o_ref * dt) * s1
            VO = v_o_ref[None].repeat(N, axis=0)
        PO[:, 2] = est.p_o[2]
        HC = hand_c[None, :, :] + (PO - est.p_o)[:, None, :]
        r_h = HC - PC[:, None, :]
        r_ho = HC - PO[:, None, :]
        box_yaw = box_yaw_des + ydt * s1[:, 0]
        if hand_on_mpc.any():
            for i, (vx, vy) in enumerate(VO[:, :2].tolist()):
                sp = math.hypot(vx, vy)
                if sp > 1e-6:
                    fric[i] = vx / sp, vy / sp
        theta_c[:, 0], theta_c[:, 1], theta_c[:, 2] = est.rpy[0], est.rpy[1], yaw
        theta_o[:, 0], theta_o[:, 1], theta_o[:, 2] = est.rpy_o[0], est.rpy_o[1], box_yaw
        x_ref[:, 1], x_ref[:, 2] = self.pose.pitch, yaw
        x_ref[:, 3:6] = PC
        x_ref[:, 8] = yaw_rate
        x_ref[:, 9:11] = VC[:, :2]
        x_ref[:, 14] = box_yaw
        x_ref[:, 15:18] = PO
        x_ref[:, 20] = yaw_rate
        x_ref[:, 21:23] = VO[:, :2]
        x_ref[:, 26] = -GRAVITY
        F_ref[:, 0:3] = Fh[:, 0]
        F_ref[:, 3:6] = Fh[:, 1]
        model, data, jac = self.robot.model, self.data, pin.getFrameJacobian
        J_pt = np.zeros((2, 2, 3, 5))
        J_arm = np.zeros((2, 3, 3))
        for m, j, fid, cols in self._jac_pt:
            J_pt[m, j] = jac(model, data, fid, _LWA)[:3, cols]
        for m, fid, cols in self._jac_arm:
            J_arm[m] = jac(model, data, fid, _LWA)[:3, cols]
        theta_c[0, 2] = yaw_des + wrap(est.rpy[2] - yaw_des)
        return StageData(theta_c=theta_c, theta_o=theta_o, r_h=r_h, r_ho=r_ho, r_p=r_p, box_yaw=box_yaw,
                         fric_dir=fric, stance=stance, hand_on=hand_on_mpc[None].repeat(N, axis=0), x_ref=x_ref,
                         F_h_ref=F_ref, J_pt=J_pt, J_arm=J_arm)

    def _x0(self, est: Estimate, yaw_des, box_yaw_des):
        x0 = np.zeros(NX)
        x0[0:3] = [est.rpy[0], est.rpy[1], yaw_des + wrap(est.rpy[2] - yaw_des)]
        x0[3:6] = est.com
        x0[6:9] = est.omega_W
        x0[9:12] = est.vcom
        x0[12:15] = [est.rpy_o[0], est.rpy_o[1], box_yaw_des + wrap(est.rpy_o[2] - box_yaw_des)]
        x0[15:18] = est.p_o
        x0[18:21] = est.w_o
        x0[21:24] = est.v_o
        x0[24:27] = [0, 0, -GRAVITY]
        return x0

    # ------------------------------------------------------------------ 5. the MPC
    def _fallback(self, stance_now, sd: StageData) -> np.ndarray:
        """Inputs when the QP failed: the previous solution shifted by one stage when computed for
        the same contact set, else the weight split over the stance feet (half on each point) and
        the plan's hand forces on the box."""
        if self.prev_U is not None and self.prev_stance is not None and tuple(self.prev_stance) == tuple(stance_now):
            u0 = self.prev_U[1].copy()
            self.prev_U = np.vstack([self.prev_U[1:], self.prev_U[-1:]])
            return u0
        u0 = np.zeros(NU)
        ns = max(1, sum(stance_now))
        fh = sd.F_h_ref[0] * np.repeat(sd.hand_on[0], 3)
        f = np.array([fh[0] + fh[3], fh[1] + fh[4], self.m * GRAVITY + fh[2] + fh[5]]) / ns
        for m in range(2):
            if stance_now[m]:
                for j in range(2):
                    c = 6 + 6 * m + 3 * j
                    u0[c:c + 3] = f / 2
        u0[0:6] = fh
        return u0

    # ------------------------------------------------------------------ step
    def step(self, *, state, plan, task):
        t0 = time.perf_counter()
        if self.task is None:
            self._configure(state, plan, task)
        elif plan is not self.plan and self.has_box and plan is not None:
            self._new_plan(plan)
            self.plan_request = None
        est = est_now = self._estimate(state)
        if self.P.latency > 0.0:
            est = _ahead(est, self.P.latency)
        t = est.t
        walking = self.mode in (MODE_WIP, MODE_WALK, MODE_PUSH) and t >= self.t_gait0 - 1e-9
        phase = phase_at(t + 1e-6, self.t_gait0) if walking else 0.0
        yaw_des, yaw_rate, box_yaw_des, v_des, p_path, moving = self._command(est, walking)
        r = self._references(est, walking=walking, moving=moving, yaw_des=yaw_des, v_des=v_des,
                             p_path=p_path)
        # footholds: Raibert velocity feedback toward a velocity that also corrects the CoM
        # position error (else the CoM drifts sideways in single-support walking)
        v_fh = r["v_c_ref"].copy()
        Ry = Rz(yaw_des)
        if walking:
            e_B = Ry[:2, :2].T @ (self.refs.p_anchor[:2] - est.com[:2])
            k = np.array([self.P.k_pos_foot, self.P.k_pos_foot_lat])
            dx, dy = (Ry[:2, :2] @ (k * e_B)).tolist()
            vm = self.P.v_pos_max
            v_fh[:2] += clip(dx, -vm, vm), clip(dy, -vm, vm)
        sd = self._stage_data(est, r, walking=walking, yaw_des=yaw_des, yaw_rate=yaw_rate,
                              box_yaw_des=box_yaw_des, v_fh=v_fh, p_path=p_path)
        x0 = self._x0(est, yaw_des, box_yaw_des)
        if self.P.latency > 0.0 and self._u_sent is not None:
            # the CoM at the tick the wrench is first used: the model's step over the latency
            # from the state now, under the wrench in flight until then (the one sent last). The
            # trunk's orientation and angular velocity, and the box, stay at constant velocity:
            # there the single rigid body's step predicted worse (RESULTS-cosim.md)
            A0, Bv0 = self.mpc.stage0()
            x_now = self._x0(est_now, yaw_des, box_yaw_des)
            x_L = rollout(x_now, A0[None], Bv0[None], self._u_sent[None], self.P.latency, self.obs.c)[0]
            x0[3:6], x0[9:12] = x_L[3:6], x_L[9:12]
        box_live = bool(sd.hand_on[0].any())
        sd.c_acc = self.obs.correct(x0, box_live=box_live)
        g = pin.computeGeneralizedGravity(self.robot.model, self.data_g, self._q)[6:].copy()
        I_W = est.R_WB @ self.I_B @ est.R_WB.T
        U, status = self.mpc.solve(x0, sd, I_c_world=I_W, tau_offset=g)
        stance_now = stance_of_phase(phase) if walking else (1, 1)
        if status == 0:
            u0 = U[0].copy()
            self.prev_U = U
        else:
            self.fails += 1
            u0 = self._fallback(stance_now, sd)
        self.prev_stance = stance_now
        self._u_sent = u0
        A, Bv = self.mpc.stage0()
        self.obs.predict(x0, A, Bv, u0, box_live=box_live)
        self.last_sd = sd
        F_foot, M_foot = np.zeros(6), np.zeros(4)
        for m in range(2):
            c = 6 + 6 * m
            F, M = foot_wrench(u0[c:c + 3], u0[c + 3:c + 6], x_toe=self.x_pt[0], x_heel=self.x_pt[1],
                               yaw=float(est.foot_yaw[m]))
            F_foot[3 * m:3 * m + 3], M_foot[2 * m:2 * m + 2] = F, M
        offsets = (Ry @ self.foot_off_cur.T).T
        wall = time.perf_counter() - t0
        # make_owned: every array below is this update's own (nothing here changes them later)
        return _T["MpcWrench"].make_owned(
            tick=int(state.tick), F_hand_W=u0[0:6], F_foot_W=F_foot, M_foot=M_foot,
            stance=np.array(stance_now, float), phase=float(phase),
            gait_period=GAIT_PERIOD if walking else 0.0, v_des_W=v_fh, yaw_des=float(yaw_des),
            p_hand_des_W=np.array(r["p_hand_des"], float).ravel(), p_com_offset_foot=offsets.ravel(),
            foot_limit_W=np.array(r["foot_limit"], float), qp_status=int(status), solve_time_s=wall,
            push_state=int(self.push.state) if self.push is not None else NOT_PUSHING,
            plan_seq=int(getattr(self.plan, "request_seq", 0)) if self.plan is not None else 0)

    @property
    def push_state(self) -> str:
        """The push state's name (lower case), or 'none' when not pushing."""
        return self.push.state.name.lower() if self.push is not None else "none"

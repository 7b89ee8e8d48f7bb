"""Controller service core: gait schedule, reference trajectory and the loco-manipulation MPC.

Inputs: PlantState, PosePlan, Task. Output: MpcWrench at the controller rate (25 Hz, the paper's).

Modes (Task.mode): stand, walk_in_place, walk, push. Approaches (Task.approach):
0 loco_manip+pose   MPC with box dynamics, references from the optimal pose (PosePlan)
1 loco_manip        MPC with box dynamics, nominal pose (home height, upright, hands at a fixed
                    height on the box face, hand force reference mu_g m_o g / 2 along the face normal)
2 locomotion+pose   robot-only SRBD MPC (box unknown: hand inputs fixed to 0, box weights 0),
                    pose from the plan, hands held by PD at the pose's trunk-relative location
3 locomotion        as 2 with the nominal pose

Reference trajectory: the desired heading yaw_des integrates the commanded yaw rate (or follows
the task's yaw waypoints, linear interpolation). The desired velocity is v_cmd_B rotated by
yaw_des. Without a box the CoM reference (anchor) integrates v_des; the MPC sees it kept within
5 cm of the measured CoM. Position waypoints (Task.path_waypoints, [t, x, y] in W) replace the
velocity command: their point at t is the CoM reference (walking) or the box reference (pushing),
their segment's velocity v_des, and the MPC previews them over its horizon.

Pushing: state machine approach -> contact -> push (``_push_references``): walk up to the pose
location relative to the measured box with nominal foot offsets, put the hands on the face, then
(both hands on) blend the foot offsets to the pose's (the lean), then the box reference integrates
v_des (kept within 5 cm of the measured box) and the CoM reference is the box reference plus the
pose's CoM-box offset.

Footholds: Raibert with the pose's offset and a CoM position feedback term (K_POS_FOOT along the
heading, K_POS_FOOT_LAT across it) on the foothold velocity.

Low-hand plans (hands below LOW_HANDS: short, grippy boxes that tip unless pushed low, the robot
crouched): the gait starts with the lateral sway of walking (``_weight_shift``). Straight
loco-manipulation pushes give the MPC's box model ground friction that grows with the hands'
downward force (``MpcParams.box_normal_friction``).

SRBD inertia: see :func:`srbd_inertia` (why the paper's 25 Hz loop is stable with it).

Failure handling (qp_status = 1): if OSQP does not return a solution, the previous solution
shifted by one stage is used when it was computed for the same contact set, else a static force
distribution (weight split over the stance feet, plan's hand forces on the box).
"""
from __future__ import annotations

import json
import math
import time

import numpy as np
import pinocchio as pin

from kinopush.models import TAU_MAX, home_qpos
from kinopush.protocol import message_types
from kinopush.robot import PinRobot, R_from_quat_wxyz, mj_to_pin_q, mj_to_pin_v, rpy_from_R
from kinopush.scenario import Scenario
from kinopush.tasks import uses_pose_plan

from .gait import GAIT_PERIOD, clamp_foothold, foothold, gait_start_time, phase_at, stance_of_phase
from .mpc import NU, NX, LocoManipMPC, MpcParams, Rz, S_inv, StageData

_T = message_types()
GRAVITY = 9.81
HAND_RADIUS = 0.025
MODE_STAND, MODE_WIP, MODE_WALK, MODE_PUSH = 0, 1, 2, 3
#: pushing state machine (see ControllerCore._push_references)
V_APPROACH = 0.15   # m/s, CoM reference speed while walking up to the pose location
PRE_GAP = 0.04      # m, hands this far behind the face during the approach
T_CONTACT = 0.4     # s, hands move onto the face
T_LEAN = 0.4        # s, then (both hands on) the feet blend to the pose's offsets (the lean)
T_LEAN_WAIT = 1.0   # s, max wait for both hands on the face after T_CONTACT before leaning anyway
T_WS = 0.4          # s, gait initiation: lateral CoM sway before the first step (_weight_shift)
#: low-hand pushing pose: the plan's hands below this height (m). A short box with high friction
#: must be pushed low or it tips (push_5kg: 0.3 m box, mu_g 0.7, hands at 0.18 m, CoM crouched
#: to 0.36 m); the pushes from standing height have their hands at 0.31-0.61 m (seeded sweep).
LOW_HANDS = 0.3
PRELOAD = 0.01      # m, hand PD target inside the face while in contact
K_POS_FOOT = 4.0    # 1/s, CoM position feedback in the foothold velocity
#: 1/s, the same across the heading (not in turning pushes: push_turn fell at 14 s with 8).
#: With 4 the crouched push (push_5kg, CoM 0.36 m) drifted sideways: the MPC corrects a trunk
#: roll error with lateral foot force, which moves the CoM; the footholds followed it 1 cm per
#: step, the roll reached -5.5 deg and the robot fell at ~15 s. 6, 8, 12 keep it within 2.4 deg
#: over 16 s
K_POS_FOOT_LAT = 12.0
V_POS_MAX = 0.4     # m/s, its bound
BOX_LEAD = 0.05     # m, max lead of the box reference over the measured box
T_LOST = 0.12       # s, both hands off the face this long while pushing -> re-approach
V_REAPPROACH = 0.4  # m/s, CoM reference speed when walking back behind a displaced box
T_RECOVER = 0.5     # s, after letting go: regain balance in place before walking back
V_SLIP = 0.3        # m/s, box faster than commanded by more (along the push) -> it got away: let go
V_SLIP_LAT = 0.25   # m/s, box sliding across the push direction faster -> it got away: let go
#: pushing: the trunk heading reference is the measured box heading, led toward the commanded
#: heading by at most this (rad); the hands must stay square to the face the box actually shows
YAW_LEAD_MAX = 0.0
#: MPC stance-foot torsion bound (m) with the box model: the mapper limits the torsion about the
#: centre of pressure while pushing (see services/mapper/core.py), so the MPC does not plan on it
TORSION_PUSH = 0.0
#: m, foot site to the tip of the toe (the foot capsule ends 0.09 m ahead of the ankle axis, radius
#: 0.01 m: models/hector/hector.xml, class foot)
TOE_REACH = 0.10
#: m, least gap the footholds keep between the toe tip and the box face (MpcWrench.foot_limit_W,
#: close-stance poses only, see ControllerCore._foot_limit). Negative: no limit
FOOT_CLEARANCE = 0.03


def wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


def state_kinematics(robot: PinRobot, data2, state):
    """Update ``robot`` from a PlantState; return (q_pin, v_pin, R_WB, com, vcom)."""
    qpos = np.concatenate([state.p_WB, state.quat_WB_wxyz, state.q])
    qvel = np.concatenate([state.v_WB_W, state.omega_WB_B, state.qd])
    q = mj_to_pin_q(qpos)
    v = mj_to_pin_v(qpos, qvel)
    robot.update(q_pin=q, v_pin=v)
    pin.centerOfMass(robot.model, data2, q, v)
    return q, v, R_from_quat_wxyz(state.quat_WB_wxyz), data2.com[0].copy(), data2.vcom[0].copy()


#: Bodies that rotate rigidly with the trunk while both feet are planted (the legs below the
#: hip-roll joint fold instead of rotating with it).
UPPER_BODY = ("floating_base", "shoulder", "elbow", "hip_yaw", "hip_roll")


def srbd_inertia(robot: PinRobot, q_pin) -> np.ndarray:
    """Rotational inertia of the SRBD model (world = trunk axes at home), about the whole-body CoM.

    The whole-body composite inertia (0.65, 0.59, 0.18 kg m^2) is what a *rigid* robot would
    have. With the feet on the ground, a stance-leg wrench turns the trunk about the hips and the
    thighs/shanks fold: the measured response of the trunk rate to the MPC moment (one 40 ms
    update, standing) is ~1.6x the rigid-body prediction. With the rigid inertia the MPC's
    angular-rate feedback (designed nearly dead-beat by the paper's Q, R at dt = 0.04 s) then
    overshoots by more than 2x and the pitch rate flips sign and grows every update (period-2
    oscillation, unstable at 25 Hz, stable at 50 Hz only because the force is held half as
    long). The composite inertia of the trunk, arms and hip yaw/roll housings about the
    whole-body CoM (0.36, 0.33, 0.10 kg m^2) matches the measured response, and the 25 Hz loop
    is stable with it.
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
    """Pose used when the approach has no optimal pose (or for locomotion without a box)."""

    def __init__(self, *, com_home, feet_home, task=None, plan=None, use_plan=False):
        self.use_plan = bool(use_plan and plan is not None and plan.ok)
        if self.use_plan:
            c = np.array(plan.p_com_W)
            self.com_z = float(c[2])
            self.foot_off = np.array(plan.p_foot_W).reshape(2, 3) - c
            self.foot_off[:, 2] = 0.0
            self.pitch = float(plan.rpy_WB[1])
            self.hand_rel_box = np.array(plan.p_hand_W).reshape(2, 3) - np.array(task.p_box0_W)
            self.com_rel_box = c - np.array(task.p_box0_W)
            self.hand_rel_com = np.array(plan.p_hand_W).reshape(2, 3) - c
            self.F_hand_ref = np.array(plan.F_hand_W).reshape(2, 3)
            #: the hands' height in W, m (mean of both)
            self.hand_z = float(np.mean(np.array(plan.p_hand_W).reshape(2, 3)[:, 2]))
        else:
            self.com_z = float(com_home[2])
            self.hand_z = math.inf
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


class ControllerCore:
    inputs = {"state": "PlantState", "plan": "PosePlan", "task": "Task"}
    outputs = {"wrench": "MpcWrench"}

    def __init__(self, *, scenario: Scenario, robot_mass_kg: float | None = None):
        self.sc = scenario
        self.robot = PinRobot.load()
        self.data2 = self.robot.model.createData()
        self.m = robot_mass_kg or self.robot.total_mass
        self.ctrl_dt = scenario.decimation * scenario.plant.dt
        self.N = scenario.controller.horizon
        self.mpc_dt = 0.04  # MPC stage length (paper), independent of the update rate
        qh = home_qpos()
        q = mj_to_pin_q(qh)
        self.robot.update(q_pin=q)
        pin.ccrba(self.robot.model, self.data2, q, np.zeros(self.robot.model.nv))
        self.I_B_full = np.array(self.data2.Ig.inertia).copy()
        # SRBD inertia (see srbd_inertia): the bodies that turn with the trunk when the feet are
        # planted, about the whole-body CoM, trunk axes at home.
        self.I_B = srbd_inertia(self.robot, q)
        self.com_home = self.robot.com_W()
        self.feet_home = np.array([self.robot.site_position_W(f"{s}_foot") for s in ("left", "right")])
        self.mpc = None
        self.p_c_des = None
        self.p_o_des = None
        self.yaw_des = None
        self.yaw0 = 0.0
        self.prev_U = None
        self.prev_stance = None
        self.fails = 0
        self.push_state, self.t_contact = "approach", None
        self.t_lean = None          # contact state: when the feet began to blend to the pose
        self.t_lost = None          # first tick both hands were off the face while pushing
        self.reapproach = False     # approach after a contact loss (faster, see V_REAPPROACH)
        self.t_release = None
        self.p_anchor = None
        self.p_ws0 = None           # CoM reference at the start of the gait-initiation sway
        self.last_info = {}
        #: what was wrong with the Task (ignored fields), for the node to log
        self.task_problems: list[str] = []

    # ------------------------------------------------------------------ setup
    def _setup(self, state, plan, task):
        self.mode = int(task.mode)
        self.approach = int(task.approach)
        self.has_box = float(task.box_mass_kg) > 0 and self.mode == MODE_PUSH
        self.loco_manip = self.has_box and self.approach in (0, 1)
        use_plan = uses_pose_plan(task)
        self.pose = NominalPose(com_home=self.com_home, feet_home=self.feet_home, task=task if self.has_box else None,
                                plan=plan, use_plan=use_plan)
        l, w, h = task.box_size_m
        mo = float(task.box_mass_kg) if task.box_mass_kg > 0 else 1.0
        I_o = mo / 12 * np.diag([w * w + h * h, l * l + h * h, l * l + w * w])
        p = MpcParams(horizon=self.N, dt=self.mpc_dt, mass=self.m, inertia_B=self.I_B,
                      mu_foot=float(task.mu_foot), mu_hand=float(task.mu_hand),
                      tau_max=TAU_MAX.copy())
        self.waypoints = self._waypoints(task.waypoints, 2, "waypoints")
        #: position waypoints [(t, x, y)] (s, m, m, W): the CoM (walk) or box (push) reference
        self.path = self._waypoints(task.path_waypoints, 3, "path_waypoints")
        self.v_cmd_B = np.array(task.v_cmd_B, float)
        #: pushing through a heading change (yaw waypoints or a yaw rate)
        self.turning = bool(self.waypoints) or abs(float(self.v_cmd_B[2])) > 0
        #: a plan that pushes with low hands (LOW_HANDS; crouched): the gait-initiation sway
        #: (_weight_shift) for the crouched approach walk
        self.low_hands = self.mode == MODE_PUSH and self.pose.hand_z < LOW_HANDS
        if self.loco_manip and self.turning:
            p.torsion = TORSION_PUSH
        elif self.loco_manip:
            # the box model's ground friction grows with the hands' downward force
            # (MpcParams.box_normal_friction; without it pressing down looks free to the MPC:
            # push_5kg, 2 x 25 N down stalled the 34 N box, the robot ran into it). Not while
            # turning (push_turn fell at 9.3 s with it)
            p.box_normal_friction = True
            # the hand forces must not tip the box (mpc.tip_row). Not while turning: the MPC plans
            # no foot torsion there, so the trunk's yaw comes from unequal hand forces, and with
            # the tipping row it lost the trunk yaw at 8 s (fall); the hands do not deliver such
            # forces anyway (measured: 33 N of 80 N commanded)
            p.box_tip_l = float(l)
        self.mpc = LocoManipMPC(p, box_mass=mo, box_h=h, mu_ground=float(task.mu_ground),
                                box_inertia=I_o, use_box=self.loco_manip)
        self.t_gait0 = gait_start_time(float(task.t_start), self.ctrl_dt)
        rpy = rpy_from_R(R_from_quat_wxyz(state.quat_WB_wxyz))
        self.yaw0 = float(rpy[2])
        self.yaw_des = self.yaw0
        self.box_yaw0 = float(task.yaw_box0)

    def _waypoints(self, text, n, field):
        """Task waypoint list (JSON) -> [tuple of n floats]; a malformed one is ignored (and
        recorded in ``task_problems`` for the node to log): the scenario validated ours."""
        try:
            raw = json.loads(text or "[]")
            wp = [tuple(map(float, w)) for w in raw] if isinstance(raw, list) else None
            if wp is not None and all(len(w) == n and all(math.isfinite(x) for x in w) for w in wp):
                return wp
        except (ValueError, TypeError):
            pass
        self.task_problems.append(f"Task.{field} ignored: not a JSON list of {n}-number lists: {text!r:.200}")
        return []

    # ------------------------------------------------------------------ references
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

    def _weight_shift(self, t, *, yaw, extend=False):
        """Gait initiation: lateral CoM sway (offset (2,), velocity (2,), W) before the first step.

        Single support on a line foot cannot hold the CoM laterally; from standing (CoM midway
        between the feet, at rest) the first stance lets it fall toward the swing side (measured:
        0.5 m/s, a 0.14 m outward first step, the hip roll at its 18 deg limit, and a lateral
        lean that then persists for the whole walk, mirror-symmetric if the other foot starts).
        In the steady gait the CoM crosses the midpoint moving toward the new stance foot at
        v0 = a w tanh(w T_s / 2) (LIP, a = half the stance width, w = sqrt(g / z), T_s the
        stance time). So over T_WS before the gait starts (double support) the CoM reference
        sways d sin(pi s) toward the first swing foot and back, d = v0 T_WS / pi, arriving at
        the midpoint with that velocity. None outside the window or without a gait;
        ``extend``: the MPC's preview, zero before the window and continuing at -v0 after it.
        """
        if self.mode not in (MODE_WIP, MODE_WALK) and not self.low_hands:
            # pushes from standing height: not used (measured with it: roll max 6.1 -> 2.3 deg on
            # the 10 kg push, but the 15 kg push pitched 11.4 deg (5.9 without) and the 20 kg one
            # fell). The crouched approach to a low-hand push needs it (push_5kg, CoM 0.36 m:
            # roll -10 deg at 2 s and a fall at 3 s without it; < 2 deg with it)
            return None
        t0 = self.t_gait0 - T_WS
        if t0 < 0:
            return None
        inside = t0 - 1e-9 <= t < self.t_gait0 - 1e-9
        if not inside and not extend:
            return None
        w = math.sqrt(GRAVITY / (self.pose.com_z if self.low_hands else self.com_home[2]))
        a = abs(float(self.foot_off_cur[0, 1] - self.foot_off_cur[1, 1])) / 2
        v0 = a * w * math.tanh(w * GAIT_PERIOD / 4)
        d = v0 * T_WS / math.pi
        sft = (t - t0) / T_WS
        # the first stance is the right foot (gait phase 0 = left swing): sway toward +y first
        e_y = Rz(yaw)[:2, 1]
        if sft < 0:
            return 0.0 * e_y, 0.0 * e_y
        if sft >= 1:
            return -v0 * (t - self.t_gait0) * e_y, -v0 * e_y
        return d * math.sin(math.pi * sft) * e_y, d * math.pi / T_WS * math.cos(math.pi * sft) * e_y

    # ------------------------------------------------------------------ pushing references
    def _foot_limit(self, *, p_o, yaw_o, R_rel, com, task):
        """Foothold half-plane [n_x, n_y, d] (MpcWrench.foot_limit_W): n the box face normal, d
        keeps the toe tip FOOT_CLEARANCE behind the near face. Only for a close-stance pose: one
        whose CoM location, with the feet under the CoM as in the approach walk, would put the
        toes nearer the face than that (the short, grippy boxes pushed low: the plan's feet are
        set back and the CoM is 0.08-0.1 m from the face; measured: the approach's last steps
        kicked the box with 100-900 N before the hands touched it). Zeros (no limit) otherwise,
        or unless the CoM is behind the face and within the box's width + 0.2 m of its centre
        line."""
        Ro = Rz(yaw_o)
        n = Ro[:2, 0]
        rel = com[:2] - p_o[:2]
        l, w = float(task.box_size_m[0]), float(task.box_size_m[1])
        if FOOT_CLEARANCE < 0 or float(n @ rel) >= -l / 2 or abs(float(Ro[:2, 1] @ rel)) >= w / 2 + 0.2:
            return np.zeros(3)
        d = float(n @ p_o[:2]) - l / 2 - TOE_REACH - FOOT_CLEARANCE
        pose_c = (p_o + R_rel @ self.pose.com_rel_box)[:2]
        if float(n @ pose_c) + self._front_foot(n, yaw_o) <= d:
            return np.zeros(3)
        return np.array([n[0], n[1], d])

    def _front_foot(self, n, yaw_o) -> float:
        """How far (m) along n the foremost foot stands ahead of the CoM with the nominal (home)
        foot offsets, the robot facing the box (yaw_o)."""
        off = (self.feet_home - self.com_home)[:, :2] @ Rz(yaw_o)[:2, :2].T
        return float(np.max(off @ n))

    def _push_references(self, *, t, com, p_o, yaw_o, R_rel, v_des, walking, yaw, hand_on, v_o,
                         foot_limit, p_path=None):
        """Approach -> contact -> push state machine (mode push). Updates p_c_des, p_o_des.

        approach: the CoM reference moves toward the pose location relative to the measured box
          (box + R com_rel_box) at <= V_APPROACH; hands held PRE_GAP behind their face points.
        contact: hands move onto the face (the pose's hand points, PRELOAD into the face) over
          T_CONTACT while the CoM holds the pose location; once both hands are on (or after
          T_LEAN_WAIT) the feet blend from the nominal offsets to the pose's (the lean) over T_LEAN.
        push: the box reference integrates the commanded velocity (kept within BOX_LEAD of the
          measured box; with position waypoints it is their point ``p_path``); the CoM reference
          = box reference + the pose's CoM-box offset (kept
          within 5 cm of the measured CoM). Loco-manipulation approaches give the MPC the hand
          forces and the box model; locomotion baselines integrate the CoM reference from v_des
          only and press with the hands by PD (box unknown to the MPC).
        Returns (p_hand_des (2, 3), v_c_ref, v_o_ref, use_hands).
        """
        dtc = self.ctrl_dt
        nominal_off = self.feet_home - self.com_home
        nominal_off[:, 2] = 0.0
        self.foot_off_cur = nominal_off
        target = p_o + R_rel @ self.pose.com_rel_box
        hand_face = p_o + (R_rel @ self.pose.hand_rel_box.T).T
        n_o = Rz(yaw_o) @ np.array([1.0, 0.0, 0.0])   # box face normal (push direction)
        v_c_ref = np.zeros(3)
        v_o_ref = np.zeros(3)
        if not walking:
            self.push_state, self.t_contact = "approach", None
            self.p_c_des[:2] = com[:2]
            hands = com + (Rz(yaw) @ self.pose.hand_rel_com.T).T - PRE_GAP * n_o
            self.p_o_des = p_o.copy()
            return hands, v_c_ref, v_o_ref, False
        if self.push_state == "push":
            # contact loss (e.g. the box was knocked sideways out from under the hands): walk
            # back behind the box (approach state) and make contact again
            if hand_on.any():
                self.t_lost = None
            elif self.t_lost is None:
                self.t_lost = t
            e = v_o[:2] - v_des[:2]
            e_fwd = float(e @ n_o[:2])
            got_away = e_fwd > V_SLIP or float(np.linalg.norm(e - e_fwd * n_o[:2])) > V_SLIP_LAT
            if got_away or (self.t_lost is not None and t - self.t_lost >= T_LOST - 1e-9):
                self.push_state, self.t_contact, self.t_lost = "approach", None, None
                self.reapproach, self.t_release = True, t
                self.p_c_des[:2] = com[:2]
        if self.push_state == "approach":
            # stop where the feet (nominal offsets, under the CoM) keep the toes off the box; the
            # contact state then moves the CoM onto the pose (the footholds stay back). No limit
            # (zeros): excess 0
            n2 = foot_limit[:2]
            excess = float(n2 @ target[:2]) + self._front_foot(n2, yaw_o) - float(foot_limit[2])
            if excess > 0:
                target[:2] -= excess * n2
            d = target[:2] - self.p_c_des[:2]
            nd = float(np.linalg.norm(d))
            step = min(nd, (V_REAPPROACH if self.reapproach else V_APPROACH) * dtc)
            if self.reapproach and t - self.t_release < T_RECOVER:
                # just let go: step under the CoM first (the pose leaned it on the box)
                step = 0.0
                self.p_c_des[:2] = com[:2]
            if nd > 1e-9:
                self.p_c_des[:2] += d / nd * step
                v_c_ref[:2] = d / nd * step / dtc
            hands = hand_face - PRE_GAP * n_o
            if self.reapproach:
                # far from the face: hands at their pose location relative to the CoM
                far = float(np.linalg.norm(com[:2] - target[:2]))
                b = float(np.clip((far - 0.05) / 0.1, 0.0, 1.0))
                if float(np.linalg.norm(v_o[:2])) > 0.05:
                    b = 1.0   # the box is still sliding: keep the hands off it
                hands = (1 - b) * hands + b * (com + (Rz(yaw) @ self.pose.hand_rel_com.T).T - PRE_GAP * n_o)
            self.p_o_des = p_o.copy()
            box_still = not self.reapproach or float(np.linalg.norm(v_o[:2])) < 0.05
            if nd < 0.005 and np.linalg.norm(com[:2] - target[:2]) < 0.06 and box_still:
                self.push_state, self.t_contact = "contact", t
        elif self.push_state == "contact":
            s = min(1.0, (t - self.t_contact) / T_CONTACT)
            self.p_c_des[:2] = target[:2]
            hands = hand_face - (1 - s) * PRE_GAP * n_o + s * PRELOAD * n_o
            # the pose's lean (feet set back from the CoM) only balances with the hands pushing:
            # the feet step back once both hands are on the face, over T_LEAN
            if self.t_lean is None and s >= 1.0 and (hand_on.all() or t - self.t_contact > T_CONTACT + T_LEAN_WAIT):
                self.t_lean = t
            sl = 0.0 if self.t_lean is None else min(1.0, (t - self.t_lean) / T_LEAN)
            self.foot_off_cur = (1 - sl) * nominal_off + sl * self.pose.foot_off
            self.p_o_des = p_o.copy()
            if sl >= 1.0:
                self.push_state, self.t_lean = "push", None
        else:
            hands = hand_face + PRELOAD * n_o
            self.foot_off_cur = self.pose.foot_off
            v_c_ref = v_des.copy()
            v_o_ref = v_des.copy()
            if p_path is None:
                self.p_o_des[:2] += v_des[:2] * dtc
            else:
                self.p_o_des[:2] = p_path
            self.p_o_des[:2] = p_o[:2] + np.clip(self.p_o_des[:2] - p_o[:2], -BOX_LEAD, BOX_LEAD)
            if self.loco_manip:
                self.p_c_des[:2] = (self.p_o_des + R_rel @ self.pose.com_rel_box)[:2]
            else:
                self.p_c_des[:2] += v_des[:2] * dtc
                hands = com + (Rz(yaw) @ self.pose.hand_rel_com.T).T
            self.p_anchor = self.p_c_des.copy()
            self.p_c_des[:2] = com[:2] + np.clip(self.p_c_des[:2] - com[:2], -0.05, 0.05)
        if self.push_state != "push":
            self.p_anchor = self.p_c_des.copy()
        return hands, v_c_ref, v_o_ref, self.loco_manip and self.push_state != "approach"

    def step(self, *, state, plan, task):
        t0 = time.perf_counter()
        if self.mpc is None:
            self._setup(state, plan, task)
        t = float(state.t)
        robot = self.robot
        q, v, R_WB, com, vcom = state_kinematics(robot, self.data2, state)
        rpy = rpy_from_R(R_WB)
        walking = self.mode in (MODE_WIP, MODE_WALK, MODE_PUSH) and t >= self.t_gait0 - 1e-9
        phase = phase_at(t + 1e-6, self.t_gait0) if walking else 0.0
        yaw_des, yaw_rate = self._yaw_command(t)
        self.yaw_des = yaw_des
        box_yaw_des = self.box_yaw0 + (yaw_des - self.yaw0)
        if self.has_box and self.turning and self.push_state == "push":
            # trunk heading: the measured box heading, led toward the command by at most
            # YAW_LEAD_MAX (the hands must stay square to the face the box actually shows)
            yb = self.yaw0 + wrap(rpy_from_R(R_from_quat_wxyz(state.quat_WO_wxyz))[2] - self.box_yaw0)
            yaw_des = yb + float(np.clip(wrap(yaw_des - yb), -YAW_LEAD_MAX, YAW_LEAD_MAX))
        moving = self.mode in (MODE_WALK, MODE_PUSH) and walking
        vB = self.v_cmd_B if moving else np.zeros(3)
        Ry = Rz(yaw_des)
        v_des = Ry @ np.array([vB[0], vB[1], 0.0])
        dt, N = self.mpc_dt, self.N
        p_path = None
        if self.path and moving:
            # position waypoints: their point is the reference (CoM, or box while pushing), their
            # segment's velocity the desired velocity (the scenario makes v_cmd_B x, y zero)
            p_path, v_path = self._path_at(t)
            v_des = np.array([v_path[0], v_path[1], 0.0])

        # --- box state
        if self.has_box:
            p_o = np.array(state.p_WO)
            rpy_o = rpy_from_R(R_from_quat_wxyz(state.quat_WO_wxyz))
            w_o = np.array(state.omega_WO_W)
            v_o = np.array(state.v_WO_W)
        else:
            p_o, rpy_o, w_o, v_o = np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3)

        # --- hands: contact detection (measured hand sites against the measured box face)
        hand_site = np.array([robot.site_position_W(f"{s}_hand") for s in ("left", "right")])
        hand_on = np.zeros(2, bool)
        R_rel = Rz(rpy_o[2] - self.box_yaw0) if self.has_box else np.eye(3)
        if self.has_box:
            R_o = Rz(rpy_o[2])
            l = float(task.box_size_m[0])
            for n in range(2):
                hO = R_o.T @ (hand_site[n] - p_o)
                gap = -l / 2 - (hO[0] + HAND_RADIUS)
                hand_on[n] = gap < 0.012 and abs(hO[1]) < float(task.box_size_m[1]) / 2
        z_ref = self.com_home[2]
        v_c_ref = v_des.copy()
        v_o_ref = np.zeros(3)
        if self.p_c_des is None:
            self.p_c_des = com.copy()
            self.p_o_des = p_o.copy()
        if self.has_box:
            # crouch to the pose height while standing, before the gait starts
            a = min(1.0, t / max(self.t_gait0, 1e-3))
            z_ref = (1 - a) * self.com_home[2] + a * self.pose.com_z
            # until the push: in the push state the footholds follow the pose's offsets, and the
            # robot must be free to step forward to brake (with the limit there too push_5kg's
            # trunk ran into the box at 4.4 s)
            foot_limit = self._foot_limit(p_o=p_o, yaw_o=rpy_o[2], R_rel=R_rel, com=com, task=task) \
                if self.push_state != "push" else np.zeros(3)
            p_hand_des, v_c_ref, v_o_ref, use_hands = self._push_references(
                t=t, com=com, p_o=p_o, yaw_o=rpy_o[2], R_rel=R_rel, v_des=v_des, walking=walking,
                yaw=rpy[2], hand_on=hand_on, v_o=v_o, p_path=p_path, foot_limit=foot_limit)
        else:
            foot_limit = np.zeros(3)
            p_hand_des = com + (Rz(rpy[2]) @ self.pose.hand_rel_com.T).T
            use_hands = False
            self.foot_off_cur = self.pose.foot_off
            if self.p_anchor is None:
                self.p_anchor = com.copy()
            if moving and p_path is not None:
                self.p_anchor[:2] = p_path
            elif moving:
                self.p_anchor[:2] += v_des[:2] * self.ctrl_dt
            if not walking:
                # standing: keep the CoM over the centre of the support
                feet = np.array([robot.site_position_W(f"{s}_foot") for s in ("left", "right")])
                self.p_anchor[:2] = feet.mean(axis=0)[:2] - (self.feet_home.mean(axis=0) - self.com_home)[:2]
            self.p_c_des[:2] = com[:2] + np.clip(self.p_anchor[:2] - com[:2], -0.05, 0.05)
        ws = self._weight_shift(t, yaw=yaw_des)
        ws_prev = None
        if ws is not None:
            if self.p_ws0 is None:
                self.p_ws0 = (self.p_anchor if not self.has_box else com)[:2].copy()
            self.p_c_des[:2] = self.p_ws0 + ws[0]
            v_c_ref = v_c_ref.copy()
            v_c_ref[:2] += ws[1]
            # the MPC previews the sway itself (a straight-line extrapolation lags it)
            ws_prev = [self._weight_shift(t + (i + 1) * self.mpc_dt, yaw=yaw_des, extend=True)
                       for i in range(self.N)]
        hand_on_mpc = hand_on & use_hands
        v_des = v_c_ref
        # foot placement: Raibert velocity feedback toward a velocity that also corrects the CoM
        # position error (without it the CoM drifts sideways in single-support walking)
        v_fh = v_des.copy()
        if walking:
            # along the heading K_POS_FOOT, across it K_POS_FOOT_LAT (heading frame Ry)
            e_B = Ry[:2, :2].T @ (self.p_anchor[:2] - com[:2])
            k_lat = K_POS_FOOT if self.turning else K_POS_FOOT_LAT
            v_fh[:2] += np.clip(Ry[:2, :2] @ (np.array([K_POS_FOOT, k_lat]) * e_B), -V_POS_MAX, V_POS_MAX)

        x0 = np.zeros(NX)
        yaw_meas = yaw_des + wrap(rpy[2] - yaw_des)
        x0[0:3] = [rpy[0], rpy[1], yaw_meas]
        x0[3:6] = com
        x0[6:9] = R_WB @ np.asarray(state.omega_WB_B)
        x0[9:12] = vcom
        x0[12:15] = [rpy_o[0], rpy_o[1], box_yaw_des + wrap(rpy_o[2] - box_yaw_des)]
        x0[15:18] = p_o
        x0[18:21] = w_o
        x0[21:24] = v_o
        x0[24:27] = [0, 0, -GRAVITY]

        # --- contact schedule and footholds over the horizon
        foot_now = np.array([robot.site_position_W(f"{s}_foot") for s in ("left", "right")])
        foot_yaw_now = np.array([math.atan2(robot.site_rotation_W(f"{s}_foot")[1, 0],
                                            robot.site_rotation_W(f"{s}_foot")[0, 0]) for s in ("left", "right")])
        offsets = (Ry @ self.foot_off_cur.T).T
        stance_now = stance_of_phase(phase) if walking else (1, 1)
        stance = np.ones((N, 2), bool)
        r_f = np.zeros((N, 2, 3))
        r_h = np.zeros((N, 2, 3))
        r_ho = np.zeros((N, 2, 3))
        foot_yaw = np.zeros((N, 2))
        box_yaw = np.zeros(N)
        x_ref = np.zeros((N, NX))
        F_ref = np.zeros((N, 6))
        A_list = []
        Fh = R_rel @ self.pose.F_hand_ref.T  # (3, 2)
        hand_c = hand_site + (Rz(rpy_o[2]) @ np.array([HAND_RADIUS, 0, 0]))
        #: the waypoints drive the CoM reference (walking, or pushing: via the box reference)
        path_preview = p_path is not None and (not self.has_box or self.push_state == "push")
        for i in range(N):
            ti = t + i * dt
            ph = phase_at(ti + 1e-6, self.t_gait0) if walking else 0.0
            st = stance_of_phase(ph) if walking else (1, 1)
            if not path_preview:
                pc_i = self.p_c_des + v_des * dt * (i + 1)
                vc_i = v_des
            else:
                # preview the waypoints (a segment change inside the horizon)
                p_i, v_i = self._path_at(t + (i + 1) * dt)
                pc_i = self.p_c_des.copy()
                pc_i[:2] += p_i - p_path
                vc_i = np.array([v_i[0], v_i[1], 0.0])
            pc_i[2] = z_ref
            if ws_prev is not None:
                pc_i[:2] = self.p_ws0 + ws_prev[i][0]
                vc_i = np.array([ws_prev[i][1][0], ws_prev[i][1][1], 0.0])
            for m in range(2):
                stance[i, m] = bool(st[m])
                if not st[m]:
                    r_f[i, m] = foot_now[m] - pc_i
                    foot_yaw[i, m] = foot_yaw_now[m]
                    continue
                # continuous stance since now?
                cont = True
                if walking:
                    for j in range(i + 1):
                        if not stance_of_phase(phase_at(t + j * dt + 1e-6, self.t_gait0))[m]:
                            cont = False
                            break
                if cont:
                    pf = foot_now[m]
                    foot_yaw[i, m] = foot_yaw_now[m]
                else:
                    # touchdown time = start of this stance interval
                    k = i
                    while k > 0 and stance_of_phase(phase_at(t + (k - 1) * dt + 1e-6, self.t_gait0))[m]:
                        k -= 1
                    t_rem = k * dt
                    pf = foothold(p_c=com, v_c=vcom, v_des=v_fh, offset=offsets[m], t_remaining=t_rem)
                    pf[:2] = clamp_foothold(pf[:2], foot_limit)   # zeros: unchanged
                    foot_yaw[i, m] = yaw_des + yaw_rate * t_rem
                r_f[i, m] = pf - pc_i
            if path_preview and self.has_box:
                po_i = self.p_o_des.copy()
                po_i[:2] += p_i - p_path
                vo_i = np.array([v_i[0], v_i[1], 0.0])
            else:
                po_i = self.p_o_des + v_o_ref * dt * (i + 1)
                vo_i = v_o_ref
            po_i[2] = p_o[2]
            for n in range(2):
                hc = hand_c[n] + (po_i - p_o)
                r_h[i, n] = hc - pc_i
                r_ho[i, n] = hc - po_i
            box_yaw[i] = box_yaw_des + yaw_rate * dt * (i + 1)
            yaw_i = yaw_des + yaw_rate * dt * (i + 1)
            xr = x_ref[i]
            xr[0:3] = [0.0, self.pose.pitch, yaw_i]
            xr[3:6] = pc_i
            xr[6:9] = [0, 0, yaw_rate]
            xr[9:12] = [vc_i[0], vc_i[1], 0.0]
            xr[12:15] = [0, 0, box_yaw[i]]
            xr[15:18] = po_i
            xr[18:21] = [0, 0, yaw_rate]
            xr[21:24] = [vo_i[0], vo_i[1], 0]
            xr[24:27] = [0, 0, -GRAVITY]
            F_ref[i, 0:3] = Fh[:, 0]
            F_ref[i, 3:6] = Fh[:, 1]
            A = np.zeros((NX, NX))
            A[0:3, 6:9] = S_inv([rpy[0], rpy[1], yaw_i])
            A[3:6, 9:12] = np.eye(3)
            A[9:12, 24:27] = np.eye(3)
            A[12:15, 18:21] = S_inv([rpy_o[0], rpy_o[1], box_yaw[i]])
            A[15:18, 21:24] = np.eye(3)
            if self.loco_manip and hand_on_mpc.any():
                c, s = math.cos(box_yaw[i]), math.sin(box_yaw[i])
                mo, mu, h = self.mpc.m_o, self.mpc.mu_g, self.mpc.h_o
                A[18:21, 26] = self.mpc.I_o_inv @ (0.5 * h * mu * mo * np.array([s, -c, 0.0]))
                A[21:24, 26] = mu * np.array([c, s, 0.0])
            A_list.append(A)
        hand_on_h = np.tile(hand_on_mpc, (N, 1))
        J6 = pin.getFrameJacobian
        J_leg = np.zeros((2, 6, 5))
        J_arm = np.zeros((2, 3, 3))
        LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        for m, s in enumerate(("left", "right")):
            Jf = J6(robot.model, robot.data, robot.frame_id(f"{s}_foot"), LWA)
            J_leg[m] = Jf[:, 6 + 5 * m:11 + 5 * m]
            Jh = J6(robot.model, robot.data, robot.frame_id(f"{s}_hand"), LWA)
            J_arm[m] = Jh[:3, 16 + 3 * m:19 + 3 * m]
        sd = StageData(A=A_list, r_h=r_h, r_ho=r_ho, r_f=r_f, foot_yaw=foot_yaw, box_yaw=box_yaw,
                       stance=stance, hand_on=hand_on_h, x_ref=x_ref, F_h_ref=F_ref, J_leg=J_leg,
                       J_arm=J_arm)
        g = robot.gravity_torques()[6:]
        I_W = R_WB @ self.I_B @ R_WB.T
        U, status = self.mpc.solve(x0, sd, I_c_world=I_W, tau_offset=g)
        self.last_sd, self.last_x0, self.last_I_W, self.last_g = sd, x0, I_W, g
        if status == 0:
            u0 = U[0].copy()
            self.prev_U = U
        else:
            self.fails += 1
            if self.prev_U is not None and self.prev_stance is not None and \
                    tuple(self.prev_stance) == tuple(stance_now):
                u0 = self.prev_U[1].copy()
                self.prev_U = np.vstack([self.prev_U[1:], self.prev_U[-1:]])
            else:
                u0 = np.zeros(NU)
                ns = max(1, sum(stance_now))
                fh = F_ref[0] * np.repeat(hand_on_mpc, 3)
                for m in range(2):
                    if stance_now[m]:
                        u0[6 + 3 * m:9 + 3 * m] = [(fh[0] + fh[3]) / ns, (fh[1] + fh[4]) / ns,
                                                   (self.m * GRAVITY + fh[2] + fh[5]) / ns]
                u0[0:6] = fh
        self.prev_stance = stance_now
        wall = time.perf_counter() - t0
        return _T["MpcWrench"].make(
            tick=state.tick, F_hand_W=u0[0:6], F_foot_W=u0[6:12], M_foot=u0[12:16],
            stance=list(map(float, stance_now)), phase=phase,
            gait_period=GAIT_PERIOD if walking else 0.0, v_des_W=v_fh, yaw_des=yaw_des,
            p_hand_des_W=p_hand_des.ravel(), p_com_offset_foot=offsets.ravel(), foot_limit_W=foot_limit,
            qp_status=int(status), solve_time_s=wall)

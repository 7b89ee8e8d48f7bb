"""The pushing state machine: approach, contact, lean, push, recover (mode push).

States (:class:`PushState`) and transitions, all timed in simulation seconds:

- APPROACH: walk the CoM reference (<= v_approach, v_reapproach after a loss; <= v_approach_lat
  across the heading; slowing down at a_approach to stop at its target) to the stop point: the
  pose location relative to the measured box (box + R com_rel_box), moved back where the feet,
  at their nominal offsets under the CoM, keep the toe ``foot_clearance`` off the face and the
  front foot can still reach the capture point of a CoM arriving at v_contact; hands
  ``pre_gap`` behind their face points. -> CONTACT once the reference is there, the CoM within
  0.06 m of it and slower than v_contact, and the box at rest.
- CONTACT: the hands move onto the face (the pose's hand points, ``preload`` into it) over
  ``t_contact`` while the CoM holds the stop point. -> LEAN once both hands are on the face
  (or ``t_lean_wait`` after ``t_contact``).
- LEAN: over ``t_lean`` the CoM reference blends from the stop point to the pose location and
  the feet from the nominal offsets to the pose's (the pose leans on the box, which balances only
  with the hands pushing). -> PUSH.
- PUSH: the box reference integrates the commanded velocity (or follows the position
  waypoints; the speed ramps up at ``a_push``), at most ``box_lead`` ahead of the measured box and
  BOX_BEHIND behind it (``bound_box_reference``); the
  CoM reference = the pose's CoM-box offset from the measured box (``com_follows_box`` = 1; 0:
  from the box reference). A hand off the face (slid over the lid or past an edge) is brought
  back onto its face point (``_rejoin``). -> RECOVER when both hands have been off the face for ``t_lost``,
  or the box got away (faster than commanded by ``v_slip`` along the push or ``v_slip_lat``
  across it, with a hand off it).
- RECOVER: let go: hands back to their pose location relative to the CoM, the CoM reference
  held on the measured CoM for ``t_recover`` (step under it: the pose leaned it on the box),
  then a new pose plan is requested for the box where it will come to rest (``replan_request``:
  its position plus v |v| / (2 mu_g g), sliding on the ground) -> APPROACH (at v_reapproach)
  once the new plan is in.

Before the gait starts the machine stays in APPROACH with the CoM held. In every state the CoM
reference stays within ``com_lead`` of the measured CoM.
Before the push the footholds keep the toe ``foot_clearance`` behind the face
(MpcWrench.foot_limit_W).
"""
from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from kinopush.controller.gait import clip, norm
from kinopush.robot import Rz


class PushState(enum.IntEnum):
    APPROACH = 0
    CONTACT = 1
    LEAN = 2
    PUSH = 3
    RECOVER = 4


#: m, foot site to the tip of the toe (the foot capsule ends 0.09 m ahead of the ankle axis,
#: radius 0.01 m: models/hector/hector.xml, class foot)
TOE_REACH = 0.10
#: m, how far the box reference may fall behind the measured box along the push
BOX_BEHIND = 0.01
_E_X = np.array([1.0, 0.0, 0.0])


def bound_box_reference(p_ref, p_box, n, *, lead: float) -> np.ndarray:
    """The box position reference (2,) (W, m) kept near the measured box ``p_box``: along the push
    direction ``n`` (unit, horizontal) at most ``lead`` ahead and ``BOX_BEHIND`` behind it; across
    it within ``lead``. A box that runs ahead drags its reference along, so the MPC slows it
    instead of pulling it back: pulled back, a heavy, grippy box stopped, stuck, and the robot
    leaning on it walked into it (sweep seed 2024 #31: the trunk on the box, 131 N)."""
    e = np.asarray(p_ref, float) - p_box
    e_n = float(e @ n)
    e_t = e - e_n * n
    nt = norm(e_t)
    if nt > lead:
        e_t *= lead / nt
    return p_box + min(max(e_n, -BOX_BEHIND), lead) * n + e_t


@dataclass
class PushOutput:
    p_hand_des: np.ndarray      # (2, 3) W
    v_c_ref: np.ndarray         # (3,) CoM reference velocity, W
    v_o_ref: np.ndarray         # (3,) box reference velocity, W
    use_hands: bool             # the MPC plans hand forces
    foot_off: np.ndarray        # (2, 3) foot offsets from the CoM (heading frame of the pose)
    foot_limit: np.ndarray      # (3,) foothold half-plane [n_x, n_y, d], zeros: none


class PushMachine:
    """State and transitions of the push; ``update`` moves ``p_c_des`` / ``p_o_des`` (W, m)."""

    def __init__(self, params, *, pose, feet_home, com_home):
        self.P = params
        self.pose = pose
        self.nominal_off = feet_home - com_home
        self.nominal_off[:, 2] = 0.0
        self._front_home = (feet_home - com_home)[:, :2]
        self.state = PushState.APPROACH
        self.t_enter = 0.0
        self.t_lost = None
        self.reapproach = False
        #: box pose (p_WO (3,), yaw) a new plan is wanted for; None: none pending
        self.replan_request = None
        self.replan_pending = False

    def _go(self, state: PushState, t: float) -> None:
        self.state, self.t_enter = state, t

    def set_pose(self, pose) -> None:
        """A new plan arrived (the answer to ``replan_request``)."""
        self.pose = pose
        self.replan_pending = False

    # ------------------------------------------------------------------ geometry
    def foot_limit(self, *, p_o, yaw_o, R_rel, com, box_size) -> np.ndarray:
        """Foothold half-plane [n_x, n_y, d] before the push: n the face normal, d keeps the toe
        tip ``foot_clearance`` behind the near face; zeros (no limit) in the push, or unless the
        CoM is behind the face and within the box's width + 0.2 m of its centre line."""
        if self.state in (PushState.PUSH,) or self.P.foot_clearance < 0:
            return np.zeros(3)
        Ro = Rz(yaw_o)
        n = Ro[:2, 0]
        rel = com[:2] - p_o[:2]
        l, w = float(box_size[0]), float(box_size[1])
        if float(n @ rel) >= -l / 2 or abs(float(Ro[:2, 1] @ rel)) >= w / 2 + 0.2:
            return np.zeros(3)
        d = float(n @ p_o[:2]) - l / 2 - TOE_REACH - self.P.foot_clearance
        return np.array([n[0], n[1], d])

    def _rejoin(self, p_hand, p_face, n_o, p_o, box_size) -> np.ndarray:
        """Target (W) of a hand that is off the face while pushing, to bring it back onto its
        face point ``p_face``: past the face plane (slid over the lid or around the edge) it
        first backs out, at its own height, to ``pre_gap`` behind the face; in front of the face
        but more than 2 cm across it from its point, to ``pre_gap`` behind the point; else onto it."""
        behind = p_face - self.P.pre_gap * n_o
        if float(n_o @ (p_hand - p_o)) + box_size[0] / 2 > 0.0:
            out = behind.copy()
            out[2] = max(float(p_hand[2]), float(p_face[2]))
            return out
        d = p_hand - p_face
        if norm(d - float(d @ n_o) * n_o) > 0.02:
            return behind
        return p_face + self.P.preload * n_o

    def _front_foot(self, n, yaw_o) -> float:
        """How far (m) along n the foremost foot stands ahead of the CoM at the nominal offsets,
        the robot facing the box (yaw_o)."""
        off = self._front_home @ Rz(yaw_o)[:2, :2].T
        return float(np.max(off @ n))

    # ------------------------------------------------------------------ update
    def update(self, *, t, dtc, walking, com, vcom, yaw, p_o, yaw_o, v_o, R_rel, v_des, hand_on,
               p_path, foot_limit, loco_manip, refs, mu_ground, hand_site, box_size) -> PushOutput:
        """One controller update. ``refs`` holds p_c_des, p_o_des, p_anchor (W, m; updated)."""
        P, pose = self.P, self.pose
        target = p_o + R_rel @ pose.com_rel_box
        hand_face = p_o + (R_rel @ pose.hand_rel_box.T).T
        hands_rel_com = com + (Rz(yaw) @ pose.hand_rel_com.T).T
        n_o = Rz(yaw_o) @ _E_X   # box face normal (push direction)
        v_c_ref, v_o_ref = np.zeros(3), np.zeros(3)
        foot_off = self.nominal_off
        if not walking:
            self._go(PushState.APPROACH, t)
            refs.p_c_des[:2] = com[:2]
            refs.p_o_des = p_o.copy()
            refs.p_anchor = refs.p_c_des.copy()
            return PushOutput(hands_rel_com - P.pre_gap * n_o, v_c_ref, v_o_ref, False, foot_off, foot_limit)
        if self.state == PushState.PUSH:
            if hand_on.any():
                self.t_lost = None
            elif self.t_lost is None:
                self.t_lost = t
            e = v_o[:2] - v_des[:2]
            e_fwd = float(e @ n_o[:2])
            # a box faster than commanded that both hands still push is being pushed too hard,
            # not lost: the MPC's box model brings it back
            got_away = (e_fwd > P.v_slip or norm(e - e_fwd * n_o[:2]) > P.v_slip_lat) \
                and not hand_on.all()
            if got_away or (self.t_lost is not None and t - self.t_lost >= P.t_lost - 1e-9):
                self._go(PushState.RECOVER, t)
                self.t_lost = None
                self.reapproach = True
                refs.p_c_des[:2] = com[:2]
        if self.state == PushState.RECOVER:
            refs.p_c_des[:2] = com[:2]
            refs.p_o_des = p_o.copy()
            if t - self.t_enter >= P.t_recover - 1e-9 and not self.replan_pending:
                if self.replan_request is None:
                    # ask for a plan for the box where it will stop (sliding: deceleration
                    # mu_g g); APPROACH once the plan is in
                    v = v_o[:2]
                    p_rest = p_o.copy()
                    p_rest[:2] += v * norm(v) / (2 * max(mu_ground, 0.05) * 9.81)
                    self.replan_request = (p_rest, float(yaw_o))
                    self.replan_pending = True
                else:
                    self.replan_request = None
                    self._go(PushState.APPROACH, t)
            if self.state == PushState.RECOVER:
                refs.p_anchor = refs.p_c_des.copy()
                return PushOutput(hands_rel_com - P.pre_gap * n_o, v_c_ref, v_o_ref, False, foot_off, foot_limit)
        # where the CoM stands before the hands hold it: the feet (nominal offsets, under the
        # CoM) keep the toes off the box and the front foot can still step onto the capture point
        # of a CoM arriving at v_contact (v sqrt(z/g) ahead of it), so the CoM can be stopped there
        # (no limit, zeros: excess 0); the lean then moves it onto the pose
        stop = target.copy()
        n2 = foot_limit[:2]
        if norm(n2) > 0:
            capture = P.v_contact * math.sqrt(max(float(com[2]), 0.1) / 9.81)   # CoM height over the (flat) floor
            excess = float(n2 @ target[:2]) + self._front_foot(n2, yaw_o) + capture - float(foot_limit[2])
            if excess > 0:
                stop[:2] -= excess * n2
        if self.state == PushState.APPROACH:
            target = stop
            d = target[:2] - refs.p_c_des[:2]
            nd = norm(d)
            if nd > 1e-9:
                # the reference speed along d: v_approach, bounded across the heading
                e = d / nd
                lat = abs(float(-math.sin(yaw) * e[0] + math.cos(yaw) * e[1]))
                v = min(P.v_reapproach if self.reapproach else P.v_approach, P.v_approach_lat / max(lat, 1e-9))
                # slow down to stop at the target with deceleration a_approach
                v = min(v, math.sqrt(2 * P.a_approach * nd))
                step = min(nd, v * dtc)
                refs.p_c_des[:2] += e * step
                v_c_ref[:2] = e * step / dtc
            hands = hand_face - P.pre_gap * n_o
            if self.reapproach:
                # far from the face: hands at their pose location relative to the CoM
                far = norm(com[:2] - target[:2])
                b = float(np.clip((far - 0.05) / 0.1, 0.0, 1.0))
                if norm(v_o[:2]) > 0.05:
                    b = 1.0   # the box is still sliding: keep the hands off it
                hands = (1 - b) * hands + b * (hands_rel_com - P.pre_gap * n_o)
            refs.p_o_des = p_o.copy()
            box_still = not self.reapproach or norm(v_o[:2]) < 0.05
            slow = norm(vcom[:2]) < P.v_contact
            if nd < 0.005 and norm(com[:2] - target[:2]) < 0.06 and box_still and slow:
                self._go(PushState.CONTACT, t)
        elif self.state in (PushState.CONTACT, PushState.LEAN):
            s = min(1.0, (t - self.t_enter if self.state == PushState.CONTACT else P.t_contact) / P.t_contact)
            sl = 0.0 if self.state == PushState.CONTACT else min(1.0, (t - self.t_enter) / P.t_lean)
            refs.p_c_des[:2] = (1 - sl) * stop[:2] + sl * target[:2]
            hands = hand_face - (1 - s) * P.pre_gap * n_o + s * P.preload * n_o
            if self.state == PushState.CONTACT and s >= 1.0 and (
                    hand_on.all() or t - self.t_enter > P.t_contact + P.t_lean_wait):
                self._go(PushState.LEAN, t)
            foot_off = (1 - sl) * self.nominal_off + sl * pose.foot_off
            refs.p_o_des = p_o.copy()
            if self.state == PushState.LEAN and sl >= 1.0:
                self._go(PushState.PUSH, t)
        else:   # PUSH
            hands = hand_face + P.preload * n_o
            for n in (0, 1):
                if not hand_on[n]:
                    hands[n] = self._rejoin(hand_site[n], hand_face[n], n_o, p_o, box_size)
            foot_off = pose.foot_off
            # the commanded speed reached at a_push from the push's start: a step asks the hands
            # for an impulse while the box still sticks, and the robot pitches into it
            sp = norm(v_des[:2])
            ramp = 1.0 if sp < 1e-9 else min(1.0, (t - self.t_enter) * P.a_push / sp)
            v_c_ref = ramp * v_des
            v_o_ref = ramp * v_des
            if p_path is None:
                refs.p_o_des[:2] += v_o_ref[:2] * dtc
            else:
                refs.p_o_des[:2] = p_path
            refs.p_o_des[:2] = bound_box_reference(refs.p_o_des[:2], p_o[:2], n_o[:2], lead=P.box_lead)
            if loco_manip:
                # the pose is a relation to the box where it is: the CoM reference is the pose's
                # offset from the measured box, led by a share (1 - com_follows_box) of the box's
                # own tracking error
                p_box = P.com_follows_box * p_o + (1 - P.com_follows_box) * refs.p_o_des
                refs.p_c_des[:2] = (p_box + R_rel @ pose.com_rel_box)[:2]
            else:
                refs.p_c_des[:2] += v_des[:2] * dtc
                hands = hands_rel_com
            refs.p_anchor = refs.p_c_des.copy()
        if self.state != PushState.PUSH:
            refs.p_anchor = refs.p_c_des.copy()
        # the MPC sees at most com_lead of CoM position error in every state (the anchor keeps
        # the unclipped reference for the footholds)
        (px, py), (cx, cy), L = refs.p_c_des[:2].tolist(), com[:2].tolist(), P.com_lead
        refs.p_c_des[:2] = cx + clip(px - cx, -L, L), cy + clip(py - cy, -L, L)
        use = loco_manip and self.state in (PushState.CONTACT, PushState.LEAN, PushState.PUSH)
        return PushOutput(hands, v_c_ref, v_o_ref, use, foot_off, foot_limit)

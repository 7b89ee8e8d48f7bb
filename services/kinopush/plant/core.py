"""MuJoCo plant core: physics of HECTOR + box. No transport code here.

Inputs: JointCommand (the motor command: feed-forward torque and a joint PD, evaluated at every
physics step). Outputs: PlantState (the measured state) and PlantDiag (ground truth for
recording). Parameters: a :class:`~kinopush.scenario.Scenario`.

The robot moves only through joint torques, always clipped to the motor limits (the clip
cannot be disabled); the box only through contact (hands, ground) and, when the scenario
asks, a scheduled external force and FMU ground friction applied to the box.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import mujoco
import numpy as np

from kinopush.models import (BOX_BODY, BOX_GEOM, FLOOR_GEOM, JOINT_NAMES, NJ, TAU_MAX, BoxGeometry,
                             build_scene)
from kinopush.models import initial_qpos as models_initial_qpos
from kinopush.protocol import message_types
from kinopush.scenario import Scenario

_T = message_types()
_TAU_LO = -TAU_MAX
_count_nonzero = np.count_nonzero
# what ndarray.max(), .all(), .any() call, without their Python-level wrappers
_max, _all, _any = np.maximum.reduce, np.logical_and.reduce, np.logical_or.reduce
_isfinite = np.isfinite
_abs, _div, _maximum, _minimum = np.abs, np.divide, np.maximum, np.minimum
_perf_counter = time.perf_counter
_mj_step = mujoco.mj_step
_ZERO3 = np.zeros(3)
_ZERO3.setflags(write=False)
#: box part of the PlantState of a scene without a box: p, quat (identity), v, omega
_NO_BOX = np.array([0.0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0, 0, 0])


def _as_slice(idx):
    """``idx`` (integer array) as an equivalent slice when it is a contiguous range, else as is."""
    idx = np.asarray(idx)
    if idx.size and np.array_equal(idx, np.arange(idx[0], idx[0] + idx.size)):
        return slice(int(idx[0]), int(idx[0]) + idx.size)
    return idx


def box_geometry(sc: Scenario) -> BoxGeometry | None:
    """The scenario's box as the plant builds it (None without a box)."""
    if not sc.box.enabled:
        return None
    return BoxGeometry(size_m=sc.box.size, mass_kg=sc.box.mass, mu_ground=sc.box.mu_ground,
                       p_xy_W=sc.box.position, yaw_rad=sc.box.yaw, mu_hand=sc.box.mu_hand,
                       ground_friction=sc.plant.friction)


def _quat_to_R(q):
    R = np.empty(9)
    mujoco.mju_quat2Mat(R, np.asarray(q, float))
    return R.reshape(3, 3)


def validate_command(cmd) -> None:
    """Reject a JointCommand the motor driver would not take (ValueError naming the field):
    a negative gain would drive its joint away from the target. (The codec already rejects
    wrong lengths and NaN/inf.)"""
    if cmd.kp.min() < 0.0 or cmd.kd.min() < 0.0:
        raise ValueError(f"JointCommand.{'kp' if cmd.kp.min() < 0.0 else 'kd'} must be >= 0")


@dataclass
class StepResult:
    state: object          # PlantState message
    diag: object | None    # PlantDiag message, every DIAG_EVERY ticks (else None)


class PlantCore:
    """Declared interface: ``inputs = {"joint_cmd": JointCommand}``, ``outputs = {"state", "diag"}``."""

    inputs = {"joint_cmd": "JointCommand"}
    outputs = {"state": "PlantState", "diag": "PlantDiag"}

    #: PlantDiag is published every DIAG_EVERY ticks (100 Hz); its torque ratio is the max
    #: over those ticks, so no over-limit command is missed.
    DIAG_EVERY = 10

    def __init__(self, *, scenario: Scenario, friction_model=None, initial_qpos=None):
        """``initial_qpos``: robot qpos at tick 0 (trunk position, w-x-y-z quaternion, 16 joints;
        default :func:`kinopush.models.initial_qpos`, the state the wire's RunSpec documents)."""
        self.sc = scenario
        self.qpos0 = np.array(initial_qpos if initial_qpos is not None else models_initial_qpos(),
                              dtype=np.float64)
        if self.qpos0.shape != (7 + len(JOINT_NAMES),) or not np.isfinite(self.qpos0).all():
            raise ValueError(f"initial_qpos must be {7 + len(JOINT_NAMES)} finite values")
        self._ratio_max = 0.0
        self._body_box_max = 0.0
        self.model = build_scene(box=box_geometry(scenario))
        self.model.opt.timestep = scenario.plant.dt / scenario.plant.substeps
        # Floor friction = foot-ground coefficient of the scenario.
        self.model.geom_friction[self.model.geom(FLOOR_GEOM).id, 0] = scenario.robot.mu_foot
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.jnt_qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in JOINT_NAMES])
        self.jnt_vadr = np.array([m.jnt_dofadr[m.joint(n).id] for n in JOINT_NAMES])
        self.act_ids = np.array([m.actuator(n).id for n in JOINT_NAMES])
        # the same indices as slices when contiguous (they are: robot first): cheaper copies
        self._jq, self._jv, self._act = (_as_slice(self.jnt_qadr), _as_slice(self.jnt_vadr),
                                         _as_slice(self.act_ids))
        self.has_box = scenario.box.enabled
        if self.has_box:
            self.box_body = m.body(BOX_BODY).id
            self.box_geom = m.geom(BOX_GEOM).id
            jid = m.joint("box_free").id
            self.box_qadr, self.box_vadr = m.jnt_qposadr[jid], m.jnt_dofadr[jid]
        self.floor_geom = m.geom(FLOOR_GEOM).id
        self.hand_geoms = [m.geom(f"{s}_hand").id for s in ("left", "right")]
        # robot geoms that are not the hands (feet, legs, trunk, arms): the box must not touch them
        # (the box moves only through the hands and the ground: PlantDiag.f_body_box_max_N)
        box_root = m.body(BOX_BODY).id if self.has_box else -1
        self._body_geoms = frozenset(g for g in range(m.ngeom)
                                     if m.body_rootid[m.geom_bodyid[g]] != box_root and m.geom_bodyid[g] != 0
                                     and g not in self.hand_geoms)
        self.foot_geoms = [m.geom(f"{s}_foot").id for s in ("left", "right")]
        self.friction_model = friction_model
        if scenario.plant.friction == "fmu" and friction_model is None:
            raise ValueError("plant.friction = 'fmu' needs a friction model (see kinopush.plant.friction)")
        self.dist = [(np.array(d.force), d.start, d.start + d.duration) for d in scenario.disturbance]
        #: external forces on the box each substep (scheduled disturbances, FMU friction)
        self._box_forces = self.has_box and (bool(self.dist) or friction_model is not None)
        #: a pure torque command then only steps the physics (no per-substep force or PD)
        self._plain = not self.dist and not self._box_forces
        self._substeps = range(scenario.plant.substeps)
        self._dt = scenario.plant.dt
        self.tick = 0
        self.tau_applied = np.zeros(len(JOINT_NAMES))
        self._f_fric_W = np.zeros(3)
        self._m_fric_W = np.zeros(3)
        self._cf = np.zeros(6)
        self._R_WO = np.empty(9)
        self._state_msg = _T["PlantState"]
        self._diag_msg = _T["PlantDiag"]
        # PlantDiag's contact sums: (geom1, geom2) -> (slot, sign of the force on the slot's geom)
        fl, bx = self.floor_geom, (self.box_geom if self.has_box else None)
        slots = {}
        for side in (0, 1):
            slots[(fl, self.foot_geoms[side])] = (("foot", side), 1.0)
            slots[(self.foot_geoms[side], fl)] = (("foot", side), -1.0)
            if self.has_box:
                slots[(self.hand_geoms[side], bx)] = (("hand", side), 1.0)
                slots[(bx, self.hand_geoms[side])] = (("hand", side), -1.0)
        if self.has_box and friction_model is None:
            slots[(fl, bx)] = ("box", 1.0)
            slots[(bx, fl)] = ("box", -1.0)
        self._diag_slots = slots
        self._state_views()
        self.reset()

    def _state_views(self) -> None:
        """Views of MuJoCo's buffers that the per-tick code reads and writes (they live as long
        as ``self.data``; slicing them once saves the per-tick indexing)."""
        d = self.data
        qpos, qvel = d.qpos, d.qvel
        if not all(isinstance(i, slice) for i in (self._jq, self._jv, self._act)):
            # (a fancy index would give a copy, not a view; build_scene puts the robot first)
            raise ValueError("the robot's joints and actuators must be contiguous in the model")
        self._ctrl = d.ctrl[self._act]
        self._qj, self._vj = qpos[self._jq], qvel[self._jv]
        self._R33 = self._R_WO.reshape(3, 3)
        if self.has_box:
            qa, va = self.box_qadr, self.box_vadr
            self._box_quat, self._box_w = qpos[qa + 3:qa + 7], qvel[va + 3:va + 6]
            self._box_xfrc = d.xfrc_applied[self.box_body]
            # the PlantState's pieces around tau_applied (index 4) and the box's world-frame omega (last)
            self._pieces = [qpos[0:7], qvel[0:6], self._qj, self._vj, None,
                            qpos[qa:qa + 7], qvel[va:va + 3], None]
        else:
            self._pieces = [qpos[0:7], qvel[0:6], self._qj, self._vj, None, _NO_BOX]

    # -- life cycle -------------------------------------------------------------------------
    def reset(self) -> StepResult:
        m, d = self.model, self.data
        mujoco.mj_resetDataKeyframe(m, d, m.key("home").id)
        if self.has_box:  # keyframe stores the box at its qpos0 (scenario pose)
            d.qpos[self.box_qadr:self.box_qadr + 7] = m.qpos0[self.box_qadr:self.box_qadr + 7]
        d.qpos[:self.qpos0.size] = self.qpos0  # the robot: feet on the floor (models.initial_qpos)
        d.ctrl[:] = 0
        mujoco.mj_forward(m, d)
        self.tick = 0
        self.tau_applied[:] = 0
        self._body_box_max = 0.0
        return StepResult(self._state(), self._diag(np.zeros(3), 0.0, 0.0))

    # -- step -----------------------------------------------------------------------------------
    def step_command(self, cmd) -> StepResult:
        """Apply a JointCommand message (the motor command) for one tick and advance."""
        kp, kd = cmd.kp, cmd.kd
        # a pure torque command (the common case: fast path). count_nonzero is any() (NaN and
        # -0.0 alike) without ndarray.any's Python-level wrapper.
        if not (_count_nonzero(kp) or _count_nonzero(kd)):
            return self.step(tau=cmd.tau)
        return self.step(tau=cmd.tau, q=cmd.q, qd=cmd.qd, kp=kp, kd=kd)

    def step(self, *, tau, q=None, qd=None, kp=None, kd=None) -> StepResult:
        """Advance one tick under the motor command (manifest joint order).

        tau: feed-forward torques, N m. q (rad), qd (rad/s), kp (N m/rad), kd (N m s/rad): the
        motor PD, as HECTOR's Unitree motor driver evaluates it: at every physics step (each
        substep) the torque is ``tau + kp (q - q_meas) + kd (qd - qd_meas)`` from the state at
        the start of that step, clipped to the motor limits. Without gains (None or all zero)
        the command is a pure torque, clipped once.
        """
        m, d = self.model, self.data
        tau = np.asarray(tau, dtype=np.float64)
        if tau.shape != (NJ,):
            raise ValueError(f"tau must be {NJ} finite values")
        gains = None if kp is None and kd is None else self._gains(q, qd, kp, kd)
        if gains is None:
            # max |tau| / tau_max is NaN/inf exactly when some tau is (tau_max > 0 and finite);
            # in place in one temporary (elementwise, so the same values)
            r = _abs(tau)
            ratio = float(_max(_div(r, TAU_MAX, out=r)))
            if not math.isfinite(ratio):
                raise ValueError(f"tau must be {NJ} finite values")
            # motor limits: never disabled (== np.clip(tau, -TAU_MAX, TAU_MAX), without its overhead)
            applied = _maximum(tau, _TAU_LO)
            self.tau_applied = _minimum(applied, TAU_MAX, out=applied)
            self._ctrl[:] = applied
            if self._plain:  # nothing else to apply in the substeps
                t0 = _perf_counter()
                for _ in self._substeps:
                    _mj_step(m, d)
                return self._finish(ratio, _ZERO3, _perf_counter() - t0)
        elif not _all(_isfinite(tau)):
            raise ValueError(f"tau must be {NJ} finite values")
        else:
            ratio = 0.0
            applied_sum = np.zeros(NJ)
        f_dist = _ZERO3
        dist, qj, vj, ctrl = self.dist, self._qj, self._vj, self._ctrl
        t0 = time.perf_counter()
        for _ in self._substeps:
            if gains is not None:
                q_t, qd_t, kp_, kd_ = gains
                tau_i = tau + kp_ * (q_t - qj) + kd_ * (qd_t - vj)
                r = _abs(tau_i)
                ratio = max(ratio, float(_max(_div(r, TAU_MAX, out=r))))
                applied = _maximum(tau_i, _TAU_LO)
                _minimum(applied, TAU_MAX, out=applied)
                ctrl[:] = applied
                applied_sum += applied
            if dist:
                t = d.time
                f_dist = np.zeros(3)
                for f, t_on, t_off in dist:
                    if t_on <= t + 1e-12 < t_off:
                        f_dist = f_dist + f
            if self._box_forces:  # (nothing else writes xfrc_applied: no reset needed without)
                xf = self._box_xfrc
                xf[:] = 0.0
                if dist:
                    xf[:3] += f_dist
                if self.friction_model is not None:
                    self._apply_fmu_friction(d.time)
            _mj_step(m, d)
        wall = time.perf_counter() - t0
        if gains is not None:
            # torques applied during the tick: their mean over the substeps (the one with one)
            n_sub = len(self._substeps)
            self.tau_applied = applied_sum if n_sub == 1 else applied_sum / n_sub
        return self._finish(ratio, f_dist, wall)

    def _finish(self, ratio, f_dist, wall) -> StepResult:
        """The end of a tick: contact bookkeeping, the tick count, the outputs."""
        if self.has_box and self.data.ncon:
            self._body_box_max = max(self._body_box_max, self._body_box_force())
        self.tick += 1
        self._ratio_max = max(self._ratio_max, ratio)
        diag = None
        if self.tick % self.DIAG_EVERY == 0:
            diag = self._diag(f_dist, self._ratio_max, wall)
            self._ratio_max = 0.0
            self._body_box_max = 0.0
        return StepResult(self._state(), diag)

    @staticmethod
    def _gains(q, qd, kp, kd):
        """(q, qd, kp, kd) as float64 arrays of the joints, or None when every gain is zero.
        Raises ValueError naming the field when one is missing, of the wrong length, not
        finite, or a gain is negative (a negative gain would drive the joint away)."""
        if all(getattr(v, "shape", None) == (NJ,) for v in (q, qd, kp, kd)):
            # one pass over the four arrays (the 1 kHz path); any problem: the per-field checks
            # below name the field
            try:
                a = np.concatenate((q, qd, kp, kd), dtype=np.float64)
            except (ValueError, TypeError):
                a = None
            if a is not None and _all(_isfinite(a)):
                g = a[2 * NJ:]
                if not _any(g < 0):
                    if not _count_nonzero(g):
                        return None
                    return a[:NJ], a[NJ:2 * NJ], a[2 * NJ:3 * NJ], a[3 * NJ:]
        out = []
        for name, v in (("q", q), ("qd", qd), ("kp", kp), ("kd", kd)):
            a = np.zeros(NJ) if v is None else np.asarray(v, dtype=np.float64)
            if a.shape != (NJ,) or not np.isfinite(a).all():
                raise ValueError(f"{name} must be {NJ} finite values")
            out.append(a)
        if (out[2] < 0).any() or (out[3] < 0).any():
            raise ValueError("kp and kd must be >= 0")
        if not (out[2].any() or out[3].any()):
            return None
        return tuple(out)

    def _body_box_force(self) -> float:
        """Sum (N) of the contact force magnitudes between the box and robot geoms other than
        the hands (0 when none touches it)."""
        # every tick (a toe tap lasts ~2 ms): a plain loop over the few contacts is cheaper than
        # numpy masks on them (1.4 vs 4.8 us)
        m, d = self.model, self.data
        bx, body, cf = self.box_geom, self._body_geoms, self._cf
        total = 0.0
        for i, (a, b) in enumerate(d.contact.geom.tolist()):  # (d.contact holds the ncon contacts)
            if (a == bx and b in body) or (b == bx and a in body):
                mujoco.mj_contactForce(m, d, i, cf)
                total += math.sqrt(cf[0] * cf[0] + cf[1] * cf[1] + cf[2] * cf[2])
        return total

    def _box_normal_force(self) -> float:
        m, d = self.model, self.data
        fn = 0.0
        for i in range(d.ncon):
            c = d.contact[i]
            if {c.geom1, c.geom2} == {self.box_geom, self.floor_geom}:
                mujoco.mj_contactForce(m, d, i, self._cf)
                fn += self._cf[0]
        return fn

    def _apply_fmu_friction(self, t: float) -> None:
        d = self.data
        R_WO = _quat_to_R(d.qpos[self.box_qadr + 3:self.box_qadr + 7])
        v_W = d.qvel[self.box_vadr:self.box_vadr + 3]
        w_O = d.qvel[self.box_vadr + 3:self.box_vadr + 6]  # free joint: angular in body frame
        v_O = R_WO.T @ v_W
        fn = self._box_normal_force()  # from the previous step's contact solution
        out = self.friction_model.compute(vx=float(v_O[0]), vy=float(v_O[1]), wz=float(w_O[2]),
                                          fn=max(fn, 0.0), t=t)
        f_O = np.array([out[0], out[1], 0.0])
        m_O = np.array([out[2], out[3], out[4]])
        self._f_fric_W = R_WO @ f_O
        self._m_fric_W = R_WO @ m_O
        d.xfrc_applied[self.box_body, :3] += self._f_fric_W
        d.xfrc_applied[self.box_body, 3:] += self._m_fric_W

    # -- outputs --------------------------------------------------------------------------------
    def _state(self):
        # One fresh array holds every f64 field after ``t`` (a copy: MuJoCo's buffers change in
        # place); the message's arrays are views of it, in manifest order.
        pieces = self._pieces
        pieces[4] = self.tau_applied
        if self.has_box:
            mujoco.mju_quat2Mat(self._R_WO, self._box_quat)
            pieces[7] = self._R33 @ self._box_w
        buf = np.concatenate(pieces)
        tick = self.tick
        return self._state_msg.make_owned(
            tick=tick, t=tick * self._dt,
            p_WB=buf[0:3], quat_WB_wxyz=buf[3:7], v_WB_W=buf[7:10], omega_WB_B=buf[10:13],
            q=buf[13:29], qd=buf[29:45], tau_applied=buf[45:61],
            p_WO=buf[61:64], quat_WO_wxyz=buf[64:68], v_WO_W=buf[68:71], omega_WO_W=buf[71:74])

    def _diag(self, f_dist, ratio, wall):
        m, d = self.model, self.data
        hand = np.zeros(6)
        foot = np.zeros(6)
        f_fric = np.zeros(3)
        m_fric = np.zeros(3)
        n = d.ncon
        if n:
            con = d.contact
            frames = con.frame.reshape(n, 3, 3)
            cf = np.empty((n, 6))
            for i in range(n):
                mujoco.mj_contactForce(m, d, i, cf[i])
            # contact frame rows: normal (geom1 -> geom2), tangent1, tangent2
            f_on2 = np.einsum("nij,ni->nj", frames, cf[:, :3].copy())  # force of geom1 on geom2, world
            # The contacts of each reported pair, in contact order, and the sign that makes the
            # force the one on the foot (from the floor) or the box (from a hand, the floor)
            # (a Python pass: n is small; the sums below are the numpy reductions over exactly
            # the rows a boolean mask would select; a sign flip is exact, so it is applied to
            # every contact at once).
            rows: dict = {}
            signs = []
            slots = self._diag_slots
            for i, ab in enumerate(map(tuple, con.geom.tolist())):
                slot = slots.get(ab)
                if slot is None:
                    signs.append(0.0)
                else:
                    rows.setdefault(slot[0], []).append(i)
                    signs.append(slot[1])
            f_on = np.array(signs)[:, None] * f_on2

            def total(slot):
                idx = rows.get(slot)
                return (idx, f_on[idx]) if idx else (None, None)

            for side in (0, 1):
                idx, f = total(("foot", side))  # floor on foot
                if idx:
                    foot[3 * side:3 * side + 3] = f.sum(0)
                idx, f = total(("hand", side))  # hand on box
                if idx:
                    hand[3 * side:3 * side + 3] = f.sum(0)
            idx, f_t = total("box")  # floor on box (only with MuJoCo's friction)
            if idx:
                f_t[:, 2] = 0.0
                f_fric = f_t.sum(0)
                r = con.pos[idx] - d.xipos[self.box_body]
                # r x f_t per contact, with the arithmetic np.cross uses (without its per-call
                # setup), in the (k, 3) layout np.stack(axis=1) builds
                mf = np.empty((len(idx), 3))
                mf[:, 0] = r[:, 1] * f_t[:, 2] - r[:, 2] * f_t[:, 1]
                mf[:, 1] = r[:, 2] * f_t[:, 0] - r[:, 0] * f_t[:, 2]
                mf[:, 2] = r[:, 0] * f_t[:, 1] - r[:, 1] * f_t[:, 0]
                m_fric = mf.sum(0)
        if self.friction_model is not None:
            f_fric, m_fric = self._f_fric_W.copy(), self._m_fric_W.copy()
        # every array is fresh (f_dist may be shared: copied), the scalars Python numbers: what
        # make() would build, without its checks
        return self._diag_msg.make_owned(
            tick=self.tick, f_dist_box_W=np.array(f_dist, dtype=np.float64), f_friction_box_W=f_fric,
            m_friction_box_W=m_fric, f_hand_box_W=hand, f_foot_W=foot, tau_cmd_max_ratio=float(ratio),
            step_wall_s=float(wall), f_body_box_max_N=float(self._body_box_max))

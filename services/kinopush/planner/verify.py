"""Independent check of a pushing pose: MuJoCo kinematics, distances and bias forces, numpy
statics; no CasADi.

Uses the sign convention of :mod:`kinopush.planner.pose` (F_hand_W on the box; F_foot_W and
M_foot = (M_y, M_z) on the robot at the foot sites, M_y about the face frame's y axis; hand
forces act at the hand sphere's contact point on the face, hand site + r n_face). The box may
have a yaw (``task.yaw_rad``): the face normal n_face = (cos yaw, sin yaw, 0).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kinopush.models import BOX_GEOM, JOINT_NAMES, TAU_MAX, BoxGeometry, build_scene

HAND_RADIUS = 0.025
GRAVITY = 9.81
POS_TOL = 1e-6       # m
FORCE_TOL = 1e-6     # N and N m
ANGLE_TOL = 1e-6     # rad (joint limits, foot flatness)
SIDES = ("left", "right")


@dataclass(frozen=True)
class Check:
    name: str
    value: float   # worst-case violation (>0 means violated) or residual magnitude
    limit: float
    passed: bool

    def __str__(self):
        return f"{'PASS' if self.passed else 'FAIL'}  {self.name:<46s} {self.value: .3e}  (limit {self.limit:.0e})"


@dataclass
class VerificationReport:
    checks: list[Check] = field(default_factory=list)
    #: measured quantities (not pass/fail): min_body_gap_m (the nearest robot geom other than
    #: the hands, and its name), tau_ratio_max (max |tau| / TAU_MAX) and its joint, slide_ratio
    #: (push / (mu_g N)), tau_static (N m)
    measured: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return all(c.passed for c in self.checks)

    def __getitem__(self, name: str) -> Check:
        for c in self.checks:
            if c.name == name:
                return c
        raise KeyError(name)

    def add_residual(self, name, value, limit):
        self.checks.append(Check(name, float(value), limit, bool(value <= limit)))

    def to_dict(self):
        meas = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in self.measured.items()}
        return {"ok": self.ok, "checks": [c.__dict__ for c in self.checks], "measured": meas}

    def __str__(self):
        return "\n".join(str(c) for c in self.checks) + f"\n=> {'OK' if self.ok else 'FAILED'}"


_SCENE_CACHE: dict = {}


def _scene(task):
    """The plant's scene (kinopush.models.build_scene) with ``task``'s box: compiled once, then
    the box's size and pose are set in place (its geom size and bounding radius; its qpos)."""
    import mujoco

    if "m" not in _SCENE_CACHE:
        m = build_scene(box=BoxGeometry(size_m=(1.0, 1.0, 1.0), mass_kg=1.0, mu_ground=0.5,
                                        p_xy_W=(2.0, 0.0)))
        _SCENE_CACHE.update(m=m, d=mujoco.MjData(m))
    m, d = _SCENE_CACHE["m"], _SCENE_CACHE["d"]
    g = m.geom(BOX_GEOM).id
    half = np.asarray(task.size_m, float) / 2
    m.geom_size[g] = half
    m.geom_rbound[g] = float(np.linalg.norm(half))
    m.geom_aabb[g] = np.concatenate([np.zeros(3), half])
    return m, d


def verify_solution(*, task, solution, box_normal_cop: bool = True) -> VerificationReport:
    """Check a pose with MuJoCo (FK, mj_geomDistance between the box and every robot geom,
    visual ones included, gravity forces and contact Jacobians) and numpy statics.
    ``box_normal_cop``: the box normal force acts at a centre of pressure in the footprint (the
    planner default) instead of under the CoM."""
    import mujoco

    m, d = _scene(task)
    jid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINT_NAMES]
    free = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "floating_base")
    a = m.jnt_qposadr[free]
    yaw = float(getattr(task, "yaw_rad", 0.0))
    d.qpos[:] = m.qpos0
    d.qvel[:] = 0.0
    d.qpos[a:a + 3] = solution.p_base_W
    d.qpos[a + 3:a + 7] = solution.quat_WB_wxyz
    q = np.asarray(solution.q, dtype=float)
    for i, j in enumerate(jid):
        d.qpos[m.jnt_qposadr[j]] = q[i]
    b = m.jnt_qposadr[m.joint("box_free").id]
    d.qpos[b:b + 3] = task.p_box_W
    d.qpos[b + 3:b + 7] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    mujoco.mj_comVel(m, d)
    mujoco.mj_rne(m, d, 0, d.qfrc_bias)   # zero velocity: gravity only
    trunk = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "trunk")
    com = np.array(d.subtree_com[trunk])
    robot_bodies = [bb for bb in range(1, m.nbody) if m.body_rootid[bb] == trunk]
    m_r = float(m.body_mass[robot_bodies].sum())
    site = lambda n: np.array(d.site(n).xpos)  # noqa: E731
    ph = np.array([site(f"{s}_hand") for s in SIDES])
    ps = np.array([site(f"{s}_shoulder") for s in SIDES])
    pf = np.array([site(f"{s}_foot") for s in SIDES])
    phip = np.array([site(f"{s}_hip") for s in SIDES])
    foot_R = [np.array(d.site(f"{s}_foot").xmat).reshape(3, 3) for s in SIDES]
    Fh = np.asarray(solution.F_hand_W, dtype=float)
    Ff = np.asarray(solution.F_foot_W, dtype=float)
    Mf = np.asarray(solution.M_foot, dtype=float)

    l, w, h = task.size_m
    po = np.asarray(task.p_box_W, dtype=float)
    n_f = np.array([np.cos(yaw), np.sin(yaw), 0.0])    # the face's inward normal (push direction)
    t_f = np.array([-np.sin(yaw), np.cos(yaw), 0.0])   # along the face
    ez = np.array([0.0, 0.0, 1.0])
    face_pt = po - l / 2 * n_f
    rep = VerificationReport()
    # -- the reported kinematics is MuJoCo's
    rep.add_residual("reported sites/CoM match MuJoCo", max(
        np.abs(ph - solution.p_hand_W).max(), np.abs(pf - solution.p_foot_W).max(),
        np.abs(ps - solution.p_shoulder_W).max(), np.abs(phip - solution.p_hip_W).max(),
        np.abs(com - solution.p_com_W).max()), POS_TOL)
    # -- contact geometry
    rep.add_residual("hands on the box face (sphere touches)",
                     np.abs((ph + HAND_RADIUS * n_f - face_pt) @ n_f).max(), POS_TOL)
    rep.add_residual("hands within the box width",
                     max(0.0, (np.abs((ph - po) @ t_f) - w / 2).max()), POS_TOL)
    rep.add_residual("hands within the box height",
                     max(0.0, (-ph[:, 2]).max(), (ph[:, 2] - (po[2] + h / 2)).max()), POS_TOL)
    rep.add_residual("shoulders behind the hands", max(0.0, ((ps - ph) @ n_f).max()), POS_TOL)
    rep.add_residual("feet on the ground", np.abs(pf[:, 2]).max(), POS_TOL)
    rep.add_residual("feet flat (sole z vertical)",
                     max(np.hypot(R[0, 2], R[1, 2]) for R in foot_R), ANGLE_TOL)
    rep.add_residual("feet behind the hips", max(0.0, ((pf - phip) @ n_f).max()), POS_TOL)
    lo, hi = m.jnt_range[jid, 0], m.jnt_range[jid, 1]
    rep.add_residual("joints within range", max(0.0, (lo - q).max(), (q - hi).max()), ANGLE_TOL)
    # -- no robot geom inside the box (every geom, visual ones included): signed distances
    bg = m.geom(BOX_GEOM).id
    gaps = {}
    for g in range(m.ngeom):
        if m.body_rootid[m.geom_bodyid[g]] == trunk:
            name = m.geom(g).name or f"geom {g} of {m.body(m.geom_bodyid[g]).name}"
            gaps[name] = float(mujoco.mj_geomDistance(m, d, g, bg, 1.0, None))
    hands = {f"{s}_hand" for s in SIDES}
    body = {k: v for k, v in gaps.items() if k not in hands}
    nearest = min(body, key=body.get)
    rep.add_residual("no robot geom inside the box (mj_geomDistance)", max(0.0, -min(gaps.values())), POS_TOL)
    rep.add_residual("hands touch the box (mj_geomDistance)", max(abs(gaps[k]) for k in hands), POS_TOL)
    # -- friction cones
    Fn, Ft = Fh @ n_f, Fh @ t_f
    rep.add_residual("hand pushes (F . n_face >= 0)", max(0.0, (-Fn).max()), FORCE_TOL)
    rep.add_residual("hand friction cones", max(0.0, (np.hypot(Ft, Fh[:, 2]) - task.mu_hand * Fn).max()),
                     FORCE_TOL)
    rep.add_residual("foot unilateral (F_z >= 0)", max(0.0, (-Ff[:, 2]).max()), FORCE_TOL)
    rep.add_residual("foot friction cones", max(0.0, (np.hypot(Ff[:, 0], Ff[:, 1])
                                                      - task.mu_foot * Ff[:, 2]).max()), FORCE_TOL)
    # -- statics of the robot (about the MuJoCo CoM) and of the box
    g_vec = np.array([0.0, 0.0, -GRAVITY])
    pc = ph + HAND_RADIUS * n_f  # contact points
    M_foot_W = [Mf[n, 0] * t_f + Mf[n, 1] * ez for n in range(2)]
    f_rob = Ff.sum(0) - Fh.sum(0) + m_r * g_vec
    mom = np.zeros(3)
    for n in range(2):
        mom += np.cross(pf[n] - com, Ff[n]) + np.cross(pc[n] - com, -Fh[n]) + M_foot_W[n]
    rep.add_residual("robot force balance residual", np.linalg.norm(f_rob), FORCE_TOL)
    rep.add_residual("robot moment balance residual", np.linalg.norm(mom), FORCE_TOL)
    m_o = task.mass_kg
    N = m_o * GRAVITY - Fh[:, 2].sum()
    push = Fn.sum()
    rep.add_residual("box normal force N >= 0", max(0.0, -N), FORCE_TOL)
    # the box slides: the push beats kinetic friction on the true normal force
    rep.add_residual("box slides (push >= mu_g N)", max(0.0, task.mu_ground * N - push), FORCE_TOL)
    rep.add_residual("box side force balance residual", abs(Ft.sum()), FORCE_TOL)
    if box_normal_cop:
        # about the ground point under the CoM (friction has no lever about x, y there); N at
        # its centre of pressure (in face coordinates) balances the hands' moment
        og = po - np.array([0.0, 0.0, h / 2])
        mh = sum(np.cross(pc[n] - og, Fh[n]) for n in range(2))
        rep.add_residual("box yaw moment balance residual", abs(mh[2]), FORCE_TOL)
        m_t, m_n = mh @ t_f, mh @ n_f
        x_n, y_n = (m_t / N, -m_n / N) if N > 0 else (np.inf, np.inf)
        rep.add_residual("box does not tip (CoP of N inside the footprint)",
                         max(0.0, abs(x_n) - l / 2, abs(y_n) - w / 2), POS_TOL)
    else:
        friction = -push * n_f
        bmom = np.cross([0.0, 0.0, -h / 2], friction) + sum(np.cross(pc[n] - po, Fh[n]) for n in range(2))
        rep.add_residual("box moment balance residual", np.linalg.norm(bmom), FORCE_TOL)
    # -- static joint torques: tau = g(q) - sum J_c^T F_c (MuJoCo's bias force at rest and
    # its contact Jacobians), within the motor limits
    jac_p, jac_r = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    ext = np.zeros(m.nv)
    for n, s in enumerate(SIDES):
        for bname, p, F, M in ((f"{s}_foot", pf[n], Ff[n], M_foot_W[n]), (f"{s}_forearm", pc[n], -Fh[n], None)):
            mujoco.mj_jac(m, d, jac_p, jac_r, p, m.body(bname).id)
            ext += jac_p.T @ F + (jac_r.T @ M if M is not None else 0.0)
    dof = [m.jnt_dofadr[j] for j in jid]
    tau = (d.qfrc_bias - ext)[dof]
    ratio = np.abs(tau) / TAU_MAX
    rep.add_residual("static torques within the motor limits (N m)", max(0.0, (np.abs(tau) - TAU_MAX).max()),
                     FORCE_TOL)
    if getattr(solution, "tau_static", None) is not None:
        rep.add_residual("reported static torques match MuJoCo",
                         np.abs(np.asarray(solution.tau_static) - tau).max(), FORCE_TOL)
    rep.measured.update(min_body_gap_m=body[nearest], min_body_gap_geom=nearest,
                        tau_ratio_max=float(ratio.max()), tau_ratio_joint=JOINT_NAMES[int(ratio.argmax())],
                        tau_static=tau, slide_ratio=float(push / (task.mu_ground * N)) if N > 0 else np.inf)
    return rep

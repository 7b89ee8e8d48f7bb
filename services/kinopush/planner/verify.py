"""Independent check of a pushing pose: MuJoCo kinematics + numpy statics, no CasADi.

Uses the sign convention of :mod:`kinopush.planner.pose` (F_hand_W on the box; F_foot_W and
M_foot = (M_y, M_z) on the robot at the foot sites; hand forces act at the hand sphere's
contact point on the face, hand site + (r, 0, 0)).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kinopush.models import HECTOR_XML, JOINT_NAMES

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
        return {"ok": self.ok, "checks": [c.__dict__ for c in self.checks]}

    def __str__(self):
        return "\n".join(str(c) for c in self.checks) + f"\n=> {'OK' if self.ok else 'FAILED'}"


_MODEL_CACHE: dict = {}


def _model():
    import mujoco

    if "m" not in _MODEL_CACHE:
        _MODEL_CACHE["m"] = mujoco.MjModel.from_xml_path(str(HECTOR_XML))
    return _MODEL_CACHE["m"]


def verify_solution(*, task, solution, box_normal_cop: bool = True) -> VerificationReport:
    """Check a pose with MuJoCo FK and numpy statics. ``box_normal_cop``: the box normal force
    acts at a centre of pressure in the footprint (the planner default) instead of under the CoM."""
    import mujoco

    m = _model()
    d = mujoco.MjData(m)
    jid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINT_NAMES]
    free = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "floating_base")
    a = m.jnt_qposadr[free]
    d.qpos[a:a + 3] = solution.p_base_W
    d.qpos[a + 3:a + 7] = solution.quat_WB_wxyz
    q = np.asarray(solution.q, dtype=float)
    for i, j in enumerate(jid):
        d.qpos[m.jnt_qposadr[j]] = q[i]
    mujoco.mj_kinematics(m, d)
    mujoco.mj_comPos(m, d)
    trunk = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "trunk")
    com = np.array(d.subtree_com[trunk])
    m_r = float(m.body_mass[1:].sum())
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
    face = po[0] - l / 2
    rep = VerificationReport()
    # -- the reported kinematics is MuJoCo's
    rep.add_residual("reported sites/CoM match MuJoCo", max(
        np.abs(ph - solution.p_hand_W).max(), np.abs(pf - solution.p_foot_W).max(),
        np.abs(ps - solution.p_shoulder_W).max(), np.abs(phip - solution.p_hip_W).max(),
        np.abs(com - solution.p_com_W).max()), POS_TOL)
    # -- contact geometry
    rep.add_residual("hands on the box face (sphere touches)",
                     np.abs(ph[:, 0] + HAND_RADIUS - face).max(), POS_TOL)
    rep.add_residual("hands within the box width", max(0.0, (np.abs(ph[:, 1] - po[1]) - w / 2).max()),
                     POS_TOL)
    rep.add_residual("hands within the box height",
                     max(0.0, (-ph[:, 2]).max(), (ph[:, 2] - (po[2] + h / 2)).max()), POS_TOL)
    rep.add_residual("shoulders behind the hands", max(0.0, (ps[:, 0] - ph[:, 0]).max()), POS_TOL)
    rep.add_residual("feet on the ground", np.abs(pf[:, 2]).max(), POS_TOL)
    rep.add_residual("feet flat (sole z vertical)",
                     max(np.hypot(R[0, 2], R[1, 2]) for R in foot_R), ANGLE_TOL)
    rep.add_residual("feet behind the hips", max(0.0, (pf[:, 0] - phip[:, 0]).max()), POS_TOL)
    lo, hi = m.jnt_range[jid, 0], m.jnt_range[jid, 1]
    rep.add_residual("joints within range", max(0.0, (lo - q).max(), (q - hi).max()), ANGLE_TOL)
    # -- friction cones
    rep.add_residual("hand pushes (F_x >= 0)", max(0.0, (-Fh[:, 0]).max()), FORCE_TOL)
    rep.add_residual("hand friction cones", max(0.0, (np.hypot(Fh[:, 1], Fh[:, 2])
                                                      - task.mu_hand * Fh[:, 0]).max()), FORCE_TOL)
    rep.add_residual("foot unilateral (F_z >= 0)", max(0.0, (-Ff[:, 2]).max()), FORCE_TOL)
    rep.add_residual("foot friction cones", max(0.0, (np.hypot(Ff[:, 0], Ff[:, 1])
                                                      - task.mu_foot * Ff[:, 2]).max()), FORCE_TOL)
    # -- statics of the robot (about the MuJoCo CoM) and of the box (about its centre)
    g = np.array([0.0, 0.0, -GRAVITY])
    pc = ph + np.array([HAND_RADIUS, 0.0, 0.0])  # contact points
    f_rob = Ff.sum(0) - Fh.sum(0) + m_r * g
    mom = np.zeros(3)
    for n in range(2):
        mom += np.cross(pf[n] - com, Ff[n]) + np.cross(pc[n] - com, -Fh[n])
        mom += np.array([0.0, Mf[n, 0], Mf[n, 1]])
    rep.add_residual("robot force balance residual", np.linalg.norm(f_rob), FORCE_TOL)
    rep.add_residual("robot moment balance residual", np.linalg.norm(mom), FORCE_TOL)
    m_o = task.mass_kg
    friction = np.array([-task.mu_ground * m_o * GRAVITY, 0.0, 0.0])
    N = m_o * GRAVITY - Fh[:, 2].sum()
    f_box = Fh.sum(0) + friction + np.array([0.0, 0.0, N]) + m_o * g
    rep.add_residual("box normal force N >= 0", max(0.0, -N), FORCE_TOL)
    rep.add_residual("box force balance residual", np.linalg.norm(f_box), FORCE_TOL)
    if box_normal_cop:
        # about the ground point under the CoM; N at its centre of pressure balances M_x, M_y
        og = po - np.array([0.0, 0.0, h / 2])
        mh = sum(np.cross(pc[n] - og, Fh[n]) for n in range(2))
        rep.add_residual("box yaw moment balance residual", abs(mh[2]), FORCE_TOL)
        x_n, y_n = (mh[1] / N, -mh[0] / N) if N > 0 else (np.inf, np.inf)
        rep.add_residual("box does not tip (CoP of N inside the footprint)",
                         max(0.0, abs(x_n) - l / 2, abs(y_n) - w / 2), POS_TOL)
        rep.add_residual("box moment balance residual (with N at its CoP)",
                         np.linalg.norm(mh + np.array([y_n * N, -x_n * N, 0.0])), FORCE_TOL)
    else:
        bmom = np.cross([0.0, 0.0, -h / 2], friction) + sum(np.cross(pc[n] - po, Fh[n]) for n in range(2))
        rep.add_residual("box moment balance residual", np.linalg.norm(bmom), FORCE_TOL)
    return rep

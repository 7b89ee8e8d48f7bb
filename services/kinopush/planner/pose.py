"""Kinodynamics-based pushing-pose optimization (paper: "Kinodynamics-based Pose Optimization").

One NLP per robot, built once with CasADi SX + IPOPT; the box's numbers are parameters.

Frames and sign convention (used everywhere in kinopush.planner)
----------------------------------------------------------------
* World frame W: z up.  The box has yaw ``PoseTask.yaw_rad`` about W z and is pushed along its
  own +x axis through its -x face (the face toward the robot).
* Face frame F: W rotated by the box yaw about the W z axis through the W origin, so F x is the
  face's inward normal (the push direction).  The NLP is solved in F (gravity is along z in
  both, so the problem is the same for every yaw); :class:`PoseSolution` is reported in W
  (positions, forces, trunk orientation rotated by the yaw) and ``PoseSolution.yaw_face_rad``
  says which F it was solved in.
* ``F_hand_W[n]``: force exerted BY hand n ON the box (pushing: F . n_face > 0).  The robot
  receives ``-F_hand_W[n]``.  It acts at the point of the hand sphere (radius 0.025 m) touching
  the face: hand site + 0.025 n_face.
* ``F_foot_W[m]``: ground reaction force ON the robot at foot site m (sole point).
* ``M_foot[m] = (M_y, M_z)``: ground reaction moments on the robot at the foot site, about F's
  y axis (the foot's yaw-aligned y axis: the feet are aligned with the face) and about z (the
  paper's selection L = [0 0; 1 0; 0 1]).  M_y = -x_cop * F_z.
* Sides: index 0 = left, 1 = right.

Model (steady state, paper eq. 1-4 with accelerations zero), in F
-----------------------------------------------------------------
Robot:  sum F_foot - sum F_hand + m_r g_vec = 0,
        sum (p_f - c) x F_foot + sum (p_h - c) x (-F_hand) + sum L M_foot = 0   (about the CoM c)
Box:    the ground's normal force is N = m_o g - sum F_hand,z (the hands' downward force adds to
        it), and the box slides when the push beats kinetic friction on that N:
        sum F_hand,x >= (1 + slide_margin) mu_g N (the MPC's box model,
        ``MpcParams.box_normal_friction``, uses the same friction mu_g (m_o g - sum F_h,z));
        the ground friction balances the push (x) and the hands' side forces (y: sum F_hand,y = 0).
        Moments about the ground point under the box CoM (friction has no lever about x, y there):
        N acts at a centre of pressure in the inner (1 - box_cop_margin) of the footprint (the box
        does not tip) and the yaw moment balances (``box_normal_cop``, our default; the paper's
        single-point model, N under the CoM, is the option ``box_normal_cop=False``).
Torques: the static joint torques tau = g(q) - sum J_c^T F_c (gravity and the contact forces on
        the robot; :meth:`HectorKinematics.static_torques`) stay within the motor limits
        (x ``torque_limit_fraction``).  Not in the paper, whose pose NLP has no torque limits.
Clearance: every robot geom of the MJCF except the hands (trunk, motor housings, links, feet)
        stays ``body_clearance`` behind the box face plane (its support point along the face
        normal: box corners, capsule ends + radius, cylinder rims), the toe sites
        ``toe_clearance``; the forearm only at its elbow end (its wrist end joins the hand,
        which touches the face).  Not in the paper either.

Cost: alpha (z_ref - c_z)^2 + ||Theta||_beta^2 + ||u||_gamma^2 (alpha 50, beta diag(50,5,50),
gamma diag(1 x 12, 5 x 4)), z_ref = CoM height at keyframe "home", Theta the trunk's ZYX angles
in F, plus two documented tiny regularisers that only remove flat directions:
1e-3 ||q - q_home||^2 and 1e-3 (y_base - y_box)^2.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from kinopush.models import HECTOR_XML, JOINT_NAMES, TAU_MAX

from . import precheck as _pre
from .kinematics import HectorKinematics, matrix_to_quat, quat_to_matrix, rpy_to_matrix

HAND_RADIUS = 0.025
GRAVITY = 9.81
SIDES = ("left", "right")
#: Line foot geometry along the foot x axis (toe, heel) from the foot site, m.
FOOT_TOE, FOOT_HEEL = 0.09, 0.06
#: The hand geoms (the only robot geoms meant to touch the box), the forearms that carry them,
#: and the feet's geoms (kept off the box through the toe sites, see _build_problem).
HAND_GEOMS = tuple(f"{s}_hand" for s in SIDES)
FOREARM_GEOMS = tuple(f"{s}_forearm" for s in SIDES)
FOOT_GEOMS = tuple(f"{s}_{g}" for s in SIDES for g in ("foot", "foot_upper"))
#: The push exceeds friction by at least this much (N): a numerical floor, see _build_problem.
SLIDE_FLOOR_N = 1e-6
#: Smoothing of the geoms' support functions (one smooth row per geom, an upper bound of the
#: exact front): |v| -> sqrt(v^2 + _ABS_EPS^2) adds at most size * 1e-3 (0.28 mm for the trunk);
#: a cylinder's rim r sqrt(1 - a_x^2) -> r sqrt(1 - a_x^2 + _CYL_EPS) at most r sqrt(eps) = 0.45 mm.
_ABS_EPS = 1e-3
_CYL_EPS = 1e-4
#: Size, mass and friction ranges accepted by PoseTask.
SIZE_RANGE = (0.05, 3.0)
MASS_RANGE = (0.0, 1000.0)
MU_RANGE = (0.0, 5.0)


class TaskError(ValueError):
    """A PoseTask field is outside its allowed range."""

    def __init__(self, field: str, value, allowed: str):
        self.field, self.value, self.allowed = field, value, allowed
        super().__init__(f"{field}={value!r} is invalid; allowed: {allowed}")


class PlanInfeasible(RuntimeError):
    """The pushing pose cannot be found; ``reason`` names the requirement that fails."""

    def __init__(self, reason: str, details: dict | None = None):
        self.reason, self.details = reason, dict(details or {})
        super().__init__(reason if not details else f"{reason} ({self.details})")


def _check_range(name, value, lo, hi, *, lo_open=False):
    ok = (value > lo if lo_open else value >= lo) and value <= hi and math.isfinite(value)
    if not ok:
        raise TaskError(name, value, f"{'(' if lo_open else '['}{lo}, {hi}]")


@dataclass(frozen=True, kw_only=True)
class PoseTask:
    """A pushing task: box size (l along the box x axis = the push, w along its y, h), mass,
    friction coefficients.

    ``p_box_W``: box centre in the world frame; default: x = 0.35 + l/2 m, y = 0, resting on the
    ground (z = h/2).  ``yaw_rad``: box yaw about W z (rad, [-pi, pi]); the robot pushes the
    box's -x face along the box's +x axis.
    """

    size_m: tuple[float, float, float]
    mass_kg: float
    mu_ground: float
    mu_hand: float = 0.8
    mu_foot: float = 1.0
    p_box_W: tuple[float, float, float] | None = None
    yaw_rad: float = 0.0

    def __post_init__(self):
        size = tuple(float(s) for s in self.size_m)
        if len(size) != 3:
            raise TaskError("size_m", self.size_m, "three side lengths (l, w, h)")
        for name, s in zip(("size_m[l]", "size_m[w]", "size_m[h]"), size):
            _check_range(name, s, *SIZE_RANGE)
        object.__setattr__(self, "size_m", size)
        _check_range("mass_kg", float(self.mass_kg), *MASS_RANGE, lo_open=True)
        for name in ("mu_ground", "mu_hand", "mu_foot"):
            _check_range(name, float(getattr(self, name)), *MU_RANGE, lo_open=True)
        if self.p_box_W is None:
            object.__setattr__(self, "p_box_W", (0.35 + size[0] / 2, 0.0, size[2] / 2))
        else:
            p = tuple(float(v) for v in self.p_box_W)
            if len(p) != 3 or not all(math.isfinite(v) for v in p):
                raise TaskError("p_box_W", self.p_box_W, "three finite coordinates")
            if abs(p[2] - size[2] / 2) > 1e-9:
                raise TaskError("p_box_W", self.p_box_W, "box resting on the ground: z = h/2")
            object.__setattr__(self, "p_box_W", p)
        _check_range("yaw_rad", float(self.yaw_rad), -math.pi, math.pi)
        object.__setattr__(self, "yaw_rad", float(self.yaw_rad))

    @property
    def push_force_N(self) -> float:
        """Kinetic friction of the box under its own weight, mu_g m_o g (N); the push needed is
        mu_g (m_o g + the hands' downward force)."""
        return self.mu_ground * self.mass_kg * GRAVITY

    @property
    def R_WF(self) -> np.ndarray:
        """Rotation of the face frame F (x = the face's inward normal, z up) in W."""
        return rz(self.yaw_rad)

    def p_box_F(self) -> np.ndarray:
        """Box centre in the face frame F, m."""
        return self.R_WF.T @ np.asarray(self.p_box_W)

    def face_x(self) -> float:
        """x of the face toward the robot in F, m."""
        return float(self.p_box_F()[0]) - self.size_m[0] / 2


def rz(yaw: float) -> np.ndarray:
    """Rotation about z by ``yaw`` (rad)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True, kw_only=True)
class PoseSolution:
    p_base_W: np.ndarray
    quat_WB_wxyz: np.ndarray
    rpy_WB: np.ndarray
    p_com_W: np.ndarray
    q: np.ndarray
    p_hand_W: np.ndarray
    p_shoulder_W: np.ndarray
    p_foot_W: np.ndarray
    p_hip_W: np.ndarray
    F_hand_W: np.ndarray
    F_foot_W: np.ndarray
    M_foot: np.ndarray
    #: static joint torques of the pose (N m, JOINT_NAMES order): gravity + contact forces
    tau_static: np.ndarray
    #: box yaw = the yaw of the face frame F the NLP was solved in (rad)
    yaw_face_rad: float
    status: str
    iterations: int
    solve_time_s: float
    cost: float

    def to_dict(self) -> dict:
        out = {}
        for k, v in asdict(self).items():
            out[k] = v.tolist() if isinstance(v, np.ndarray) else v
        out["joint_names"] = list(JOINT_NAMES)
        out["convention"] = ("F_hand_W: force by the hand on the box (world); F_foot_W: ground reaction on "
                             "the robot at the foot site (world); M_foot=(My,Mz) about the face frame's y "
                             "axis and z; index 0 left, 1 right")
        return out


@dataclass(frozen=True, kw_only=True)
class PlannerOptions:
    alpha: float = 50.0
    beta: tuple[float, float, float] = (50.0, 5.0, 50.0)
    gamma: tuple[float, ...] = (1.0,) * 12 + (5.0,) * 4
    #: regulariser weights (not in the paper): joints toward home, base y toward box centre y
    w_q_home: float = 1e-3
    w_base_y: float = 1e-3
    #: minimum lateral distance between the two foot sites (prevents leg crossing), m
    foot_separation_min: float = 0.12
    #: keep the foot yaw zero in the face frame (sole x along the face normal)
    foot_yaw_zero: bool = True
    #: keep the foot centre of pressure on the line foot (-heel <= x_cop <= toe)
    foot_cop: bool = True
    #: hand margin from the box edges, m (default: hand radius)
    hand_margin: float = HAND_RADIUS
    #: hand centre below the box's top edge, m: a hand sphere at the edge (0.025) rides up and
    #: over the top as soon as the MPC's hand force has an upward component
    hand_top_margin: float = 0.06
    #: box normal force: True = acts at a centre of pressure anywhere in the inner
    #: (1 - box_cop_margin) of the footprint (the box must not tip; our default), False = under
    #: the box CoM as the paper's single-point model (forces the hands down, caps hand height)
    box_normal_cop: bool = True
    box_cop_margin: float = 0.2
    #: hand friction cone used by the NLP: mu_hand * scale (sqrt(2)/2 = the MPC's inscribed
    #: pyramid). Default 0.05: hands push nearly horizontally. A sustained tangential hand
    #: force is not held by the simulated contact (MuJoCo soft friction: the hand creeps down
    #: the face at ~3.5 cm/s under the sqrt(2)/2 reference, -14 N per hand), so a pose that
    #: relies on it loses that support within seconds (push_10kg: pitch 12 deg, trunk yaw 30
    #: deg by 12 s with sqrt(2)/2; pitch < 4 deg, box yaw < 0.5 deg with 0.05).
    hand_cone_scale: float = 0.05
    #: clearance of every robot geom but the hands and feet (trunk, motor housings, links; the
    #: forearm at its elbow end) from the box face, m. Larger than a margin alone: walking and
    #: pushing, the CoM tracks its reference to a few cm and the hips come that much nearer the
    #: face than planned (measured: RESULTS.md; 0.04 left the hip motors touching 5 kg boxes)
    body_clearance: float = 0.06
    #: clearance of the toe sites from the box face, m (the toe capsule's tip is 0.01 m ahead of
    #: the site). Walking, the footholds land a few cm off the planned
    #: ones, and a toe that touches a light box knocks it (push_5kg, measured: with 0.02 the left
    #: toe hit the box at 9.5 s and the robot fell; 0.04 and 0.06 push it 2.33 m). Only the
    #: low-hand poses have their toes this close (the others: feet >= 0.33 m behind the face)
    toe_clearance: float = 0.05
    #: the push exceeds kinetic friction on the true normal force by this fraction:
    #: sum F_hand,x >= (1 + slide_margin) mu_g (m_o g - sum F_hand,z). 0 = the MPC's steady push
    slide_margin: float = 0.0
    #: static joint torques within this fraction of the motor limits (TAU_MAX)
    torque_limit_fraction: float = 1.0
    #: joint angles this far inside their ranges, rad (each range shrinks by it at both ends,
    #: to at most half its width): a joint at its limit cannot comply. A pose with the elbows at
    #: their -10 deg stop (the low-hand pushes reach down with straight arms) leaves the hand
    #: force to the joint stop, not the motor; walking, the hands then slide up and down the face
    joint_margin: float = 0.15
    tol: float = 1e-8
    #: initial barrier parameter of the warm-started solves (IPOPT mu_init; cold: 0.1)
    warm_mu_init: float = 1e-4
    max_iter: int = 300
    jit: bool = False
    print_level: int = 0
    extra_ipopt: dict = field(default_factory=dict)


NX = 3 + 3 + 16 + 16
_I_PB, _I_TH, _I_Q, _I_U = slice(0, 3), slice(3, 6), slice(6, 22), slice(22, 38)
# Parameter vector layout (box centre in the face frame F)
_PARAMS = ("l", "w", "h", "m_o", "mu_g", "mu_h", "mu_f", "p_ox", "p_oy", "p_oz")


def _task_params(task: PoseTask) -> np.ndarray:
    l, w, h = task.size_m
    return np.array([l, w, h, task.mass_kg, task.mu_ground, task.mu_hand, task.mu_foot, *task.p_box_F()])


class _Groups:
    """Named constraint rows with bounds, so infeasibility can be reported by name."""

    def __init__(self):
        self.g, self.lb, self.ub, self.names = [], [], [], []

    def add(self, name, expr, lb, ub):
        expr = ca.vec(expr)
        n = expr.shape[0]
        self.g.append(expr)
        self.lb += [lb] * n if np.isscalar(lb) else list(lb)
        self.ub += [ub] * n if np.isscalar(ub) else list(ub)
        self.names += [name] * n if isinstance(name, str) else list(name)

    def eq(self, name, expr):
        self.add(name, expr, 0.0, 0.0)

    def geq(self, name, expr):
        self.add(name, expr, 0.0, np.inf)


def _sabs(v):
    """Smooth |v| >= |v|: sqrt(v^2 + _ABS_EPS^2)."""
    return ca.sqrt(v ** 2 + _ABS_EPS ** 2)


def _geom_front(kin: HectorKinematics, k, name: str, *, joint_end_only: bool = False):
    """x (in F: along the face normal) of the front of robot geom ``name``: its support point,
    smoothed to an upper bound (_sabs, _CYL_EPS), so one row per geom. Boxes: c + sum s_i |R_xi|;
    capsules: c + hh |a_x| + r; cylinders: c + hh |a_x| + r sqrt(1 - a_x^2); spheres: c + r.
    ``joint_end_only``: a capsule's end nearer its body's origin (+ r), exactly."""
    import mujoco

    m = kin.model
    g = kin.geom_ids[name]
    c, R = k.geom_p[name], k.geom_R[name]
    size, typ = [float(v) for v in m.geom_size[g]], int(m.geom_type[g])
    if typ == mujoco.mjtGeom.mjGEOM_BOX:
        return c[0] + sum(size[i] * _sabs(R[0, i]) for i in range(3))
    if typ == mujoco.mjtGeom.mjGEOM_SPHERE:
        return c[0] + size[0]
    r, hh, ax = size[0], size[1], R[0, 2]
    if typ == mujoco.mjtGeom.mjGEOM_CAPSULE:
        if joint_end_only:
            z_body = np.asarray(m.geom_pos[g]) @ quat_to_matrix(m.geom_quat[g])[:, 2]
            sgn = -1.0 if z_body > 0 else 1.0   # the end toward the body origin
            return c[0] + sgn * hh * ax + r
        return c[0] + hh * _sabs(ax) + r
    if typ == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return c[0] + hh * _sabs(ax) + r * ca.sqrt(1 - ax ** 2 + _CYL_EPS)
    raise NotImplementedError(f"geom {name!r}: type {typ} has no support function here")


def _build_problem(kin: HectorKinematics, opts: PlannerOptions, p_value=None):
    """Return (nlp dict, lbg, ubg, names, aux function), in the face frame F.  If ``p_value``
    is given, the box numbers are baked in as constants (the naive rebuild-every-call
    formulation)."""
    x = ca.SX.sym("x", NX)
    if p_value is None:
        p = ca.SX.sym("p", len(_PARAMS))
    else:
        p = ca.SX(ca.DM(p_value))
    l, w, h, m_o, mu_g, mu_h, mu_f, p_ox, p_oy, p_oz = [p[i] for i in range(len(_PARAMS))]
    pb, th, q, u = x[_I_PB], x[_I_TH], x[_I_Q], x[_I_U]
    Fh = [u[0:3], u[3:6]]
    Ff = [u[6:9], u[9:12]]
    Mf = [u[12:14], u[14:16]]
    R = rpy_to_matrix(th)
    k = kin.forward(pb, R, q)
    c = k.com
    m_r, g = kin.total_mass, GRAVITY
    ph = [k.site_p[f"{s}_hand"] for s in SIDES]
    pc = [v + ca.DM([HAND_RADIUS, 0.0, 0.0]) for v in ph]  # contact points on the box face
    ps = [k.site_p[f"{s}_shoulder"] for s in SIDES]
    pf = [k.site_p[f"{s}_foot"] for s in SIDES]
    phip = [k.site_p[f"{s}_hip"] for s in SIDES]
    Rf = [k.site_R[f"{s}_foot"] for s in SIDES]
    po = ca.vertcat(p_ox, p_oy, p_oz)
    push = Fh[0][0] + Fh[1][0]
    N_ = m_o * g - Fh[0][2] - Fh[1][2]   # the ground's normal force on the box

    G = _Groups()
    # --- steady-state robot dynamics (about the whole-body CoM)
    G.eq("robot force balance", Ff[0] + Ff[1] - Fh[0] - Fh[1] + ca.DM([0, 0, -m_r * g]))
    mom = ca.SX.zeros(3)
    for n in range(2):
        mom += ca.cross(pf[n] - c, Ff[n]) + ca.cross(pc[n] - c, -Fh[n])
        mom += ca.vertcat(0, Mf[n][0], Mf[n][1])
    G.eq("robot moment balance", mom)
    # --- the box: it slides (the ground friction, on the true normal force, balances the push)
    # (the bound SLIDE_FLOOR_N, not 0: IPOPT relaxes bounds by 1e-8, and the push must beat
    # friction, not just about match it)
    G.add("the box slides: push >= (1 + slide_margin) mu_g (m_o g + hands' down-force)",
          push - (1 + opts.slide_margin) * mu_g * N_, SLIDE_FLOOR_N, np.inf)
    G.eq("box force balance y", Fh[0][1] + Fh[1][1])
    if not opts.box_normal_cop:   # (with the centre of pressure rows below, N >= 0 is implied)
        G.geq("box normal force N >= 0", N_)
    if opts.box_normal_cop:
        # moments about the ground point under the box CoM: friction acts there, gravity is
        # along the lever; N at its centre of pressure (x_N, y_N) balances the rest:
        # y_N N = -M_x, x_N N = M_y, which must lie in the inner footprint (no tipping)
        og = ca.vertcat(p_ox, p_oy, p_oz - h / 2)
        mh_ = ca.SX.zeros(3)
        for n in range(2):
            mh_ += ca.cross(pc[n] - og, Fh[n])
        a_ = (1 - opts.box_cop_margin) * l / 2
        b_ = (1 - opts.box_cop_margin) * w / 2
        G.eq("box yaw moment balance", mh_[2])
        G.geq("box does not tip (normal force centre of pressure in the footprint)",
              ca.vertcat(N_ * a_ - mh_[1], N_ * a_ + mh_[1], N_ * b_ - mh_[0], N_ * b_ + mh_[0]))
    else:
        # the paper's model: friction -push at the ground under the CoM, N under the CoM
        bmom = ca.cross(ca.vertcat(0, 0, -h / 2), ca.vertcat(-push, 0, 0))
        for n in range(2):
            bmom += ca.cross(pc[n] - po, Fh[n])
        G.eq("box moment balance", bmom)
    # --- hand contact on the box face toward the robot
    mh = opts.hand_margin
    for n, s in enumerate(SIDES):
        G.eq(f"{s} hand on the box face", ph[n][0] - (p_ox - l / 2 - HAND_RADIUS))
    for n, s in enumerate(SIDES):
        G.geq(f"{s} hand within the box width", ca.vertcat(ph[n][1] - (p_oy - w / 2 + mh),
                                                           (p_oy + w / 2 - mh) - ph[n][1]))
        G.geq(f"{s} hand within the box height", ca.vertcat(ph[n][2] - (p_oz - h / 2 + mh),
                                                            (p_oz + h / 2 - opts.hand_top_margin) - ph[n][2]))
        G.geq(f"{s} shoulder behind the hand", ph[n][0] - ps[n][0])
        # friction cones, squared smooth form (F_x >= 0 as a variable bound)
        mu_hc = mu_h * opts.hand_cone_scale
        G.geq(f"{s} hand friction cone", mu_hc ** 2 * Fh[n][0] ** 2 - Fh[n][1] ** 2 - Fh[n][2] ** 2)
        G.geq(f"{s} foot friction cone", mu_f ** 2 * Ff[n][2] ** 2 - Ff[n][0] ** 2 - Ff[n][1] ** 2)
        G.eq(f"{s} foot on the ground", pf[n][2])
        G.eq(f"{s} foot flat", ca.vertcat(Rf[n][0, 2], Rf[n][1, 2]))
        if opts.foot_yaw_zero:
            G.eq(f"{s} foot yaw zero", Rf[n][1, 0])
        G.geq(f"{s} foot behind the hip", phip[n][0] - pf[n][0])
        if opts.foot_cop:
            G.geq(f"{s} foot centre of pressure on the sole",
                  ca.vertcat(Mf[n][0] + FOOT_TOE * Ff[n][2], FOOT_HEEL * Ff[n][2] - Mf[n][0]))
    G.geq("foot lateral separation", pf[0][1] - pf[1][1] - opts.foot_separation_min)
    # --- no part of the robot in the box (not in the paper): every geom's front stays behind the
    # face plane (conservative: regardless of its height and side). Not the hands (on the face),
    # not the feet: flat and aligned with the face (equality rows), their capsule's and upper
    # box's fronts are the toe capsule's tip, 0.01 m ahead of the toe site (toe_clearance)
    face = p_ox - l / 2
    for name in kin.geom_ids:
        if name in HAND_GEOMS or (name in FOOT_GEOMS and opts.foot_yaw_zero):
            continue
        # the forearm's wrist end joins the hand on the face: only its elbow end is kept clear
        front = _geom_front(kin, k, name, joint_end_only=name in FOREARM_GEOMS)
        G.geq(f"{name} clear of the box face", face - opts.body_clearance - front)
    G.geq("toes clear of the box face",
          ca.vertcat(*[face - opts.toe_clearance - k.site_p[f"{s}_toe"][0] for s in SIDES]))
    # --- static joint torques within the motor limits (not in the paper)
    forces = []
    for n, s in enumerate(SIDES):
        forces.append((kin.body_id(f"{s}_foot"), pf[n], Ff[n], ca.vertcat(0, Mf[n][0], Mf[n][1])))
        forces.append((kin.body_id(f"{s}_forearm"), pc[n], -Fh[n], None))
    tau = kin.static_torques(k, forces, gravity=g)
    lim = opts.torque_limit_fraction * TAU_MAX
    G.add([f"{j} static torque within the motor limit" for j in JOINT_NAMES], tau, list(-lim), list(lim))

    # --- cost
    z_ref = kin_home_com(kin)[2]
    beta = ca.DM(opts.beta)
    gamma = ca.DM(opts.gamma)
    J = opts.alpha * (z_ref - c[2]) ** 2 + ca.dot(beta, th ** 2) + ca.dot(gamma, u ** 2)
    J += opts.w_q_home * ca.sumsqr(q - ca.DM(kin.q_home)) + opts.w_base_y * (pb[1] - p_oy) ** 2

    nlp = {"x": x, "f": J, "g": ca.vertcat(*G.g)}
    if p_value is None:
        nlp["p"] = p
    aux_out = [c, ca.horzcat(*ph), ca.horzcat(*ps), ca.horzcat(*pf), ca.horzcat(*phip), tau]
    aux = ca.Function("aux", [x], aux_out) if p_value is not None else \
        ca.Function("aux", [x, p], aux_out)
    return nlp, np.array(G.lb), np.array(G.ub), G.names, aux


_HOME_COM_CACHE: dict[int, np.ndarray] = {}


def kin_home_com(kin: HectorKinematics) -> np.ndarray:
    """Whole-body CoM at keyframe "home" (MuJoCo), the reference CoM height p_cz_ref."""
    key = id(kin.model)
    if key not in _HOME_COM_CACHE:
        import mujoco

        d = mujoco.MjData(kin.model)
        d.qpos[:] = kin.qpos_home
        mujoco.mj_kinematics(kin.model, d)
        mujoco.mj_comPos(kin.model, d)
        _HOME_COM_CACHE[key] = np.array(d.subtree_com[1])
    return _HOME_COM_CACHE[key]


def _ipopt_options(opts: PlannerOptions, *, warm: bool = False) -> dict:
    """IPOPT options; ``warm``: for solves that start from the nominal solution and its
    multipliers (warm_start_init_point, barrier from ``warm_mu_init``)."""
    ipopt = {"print_level": opts.print_level, "sb": "yes", "linear_solver": "mumps",
             "tol": opts.tol, "constr_viol_tol": 1e-9, "max_iter": opts.max_iter,
             "hessian_approximation": "exact", "mu_strategy": "monotone"}
    if warm:
        ipopt.update(warm_start_init_point="yes", mu_init=opts.warm_mu_init)
    ipopt.update(opts.extra_ipopt)
    o = {"ipopt": ipopt, "print_time": False, "error_on_fail": False}
    if opts.jit:
        o.update({"jit": True, "compiler": "shell",
                  "jit_options": {"flags": ["-O1"], "verbose": False}})
    return o


class PosePlanner:
    """Pushing-pose NLP, built once per robot; :meth:`solve` per task."""

    def __init__(self, kin: HectorKinematics, opts: PlannerOptions):
        self.kin, self.opts = kin, opts
        nlp, self.lbg, self.ubg, self.g_names, self._aux = _build_problem(kin, opts)
        # the same NLP twice: cold starts (the nominal task from home, the fallback) and warm
        # starts from the nominal solution's primal and dual values (every task: 10-14 instead
        # of ~26 IPOPT iterations, the same optimum; see RESULTS.md)
        self.solver = ca.nlpsol("pose", "ipopt", nlp, _ipopt_options(opts))
        self.solver_warm = ca.nlpsol("pose_warm", "ipopt", nlp, _ipopt_options(opts, warm=True))
        self.lbx, self.ubx = self._var_bounds()
        self.x_home = self._home_guess()
        self._x_nominal = None
        self._nominal_face = None
        self._lam_nominal = None
        self.m_robot = kin.total_mass

    @classmethod
    def build(cls, *, mjcf: str | Path = HECTOR_XML, options: PlannerOptions | None = None,
              warm_start: bool = True) -> "PosePlanner":
        """Build the NLP once.  With ``warm_start`` a nominal task is solved from home and its
        solution (primal and dual) becomes the initial guess of every later solve
        (deterministic)."""
        planner = cls(HectorKinematics(mjcf), options or PlannerOptions())
        if warm_start:
            nominal = PoseTask(size_m=(0.5, 0.5, 0.5), mass_kg=10.0, mu_ground=0.4)
            x, raw = planner._solve_raw(nominal, planner._guess_from(planner.x_home, None, nominal))
            if x is not None:
                planner._x_nominal, planner._nominal_face = x, nominal.face_x()
                planner._lam_nominal = raw["lam"]
        return planner

    # ------------------------------------------------------------------ helpers
    def _var_bounds(self):
        lbx, ubx = -np.inf * np.ones(NX), np.inf * np.ones(NX)
        lbx[_I_TH], ubx[_I_TH] = -1.4, 1.4  # keep ZYX Euler away from its singularity
        lo, hi = self.kin.q_range[:, 0], self.kin.q_range[:, 1]
        m = np.minimum(self.opts.joint_margin, 0.5 * (hi - lo))
        lbx[_I_Q], ubx[_I_Q] = lo + m, hi - m
        u0 = _I_U.start
        for n in range(2):
            lbx[u0 + 3 * n] = 0.0  # hand pushes (F_x >= 0)
            lbx[u0 + 6 + 3 * n + 2] = 0.0  # foot F_z >= 0
        return lbx, ubx

    def _home_guess(self):
        x = np.zeros(NX)
        x[_I_PB] = self.kin.qpos_home[:3]
        x[_I_Q] = self.kin.q_home
        x[_I_U][8] = x[_I_U][11] = self.kin.total_mass * GRAVITY / 2
        return x

    def _guess_from(self, x_ref, face_ref, task: PoseTask):
        """Initial guess: ``x_ref`` shifted to the task's face (F), forces from the steady state
        with the hands pressing down at the NLP's hand cone."""
        x = np.array(x_ref, dtype=float)
        if face_ref is None:  # home: put the hands roughly at the face
            face_ref = 0.295 + HAND_RADIUS + x[0]
        x[0] += task.face_x() - face_ref
        x[1] = float(task.p_box_F()[1])
        m_g = self.kin.total_mass * GRAVITY
        k = (1 + self.opts.slide_margin) * task.mu_ground
        mu_hc = task.mu_hand * self.opts.hand_cone_scale
        # per hand: f_x = k (m_o g + 2 mu_hc f_x) / 2, f_z = -mu_hc f_x
        fx = k * task.mass_kg * GRAVITY / (2 * max(1 - 2 * k * mu_hc, 0.5))
        u = x[_I_U]
        u[:] = 0.0
        u[0] = u[3] = fx
        u[2] = u[5] = -mu_hc * fx
        u[6] = u[9] = fx
        u[8] = u[11] = max((m_g - 2 * mu_hc * fx) / 2, 1.0)
        return x

    def _solve_raw(self, task, x0, lam=None, *, bounds=None):
        """One IPOPT solve from ``x0``; with ``lam`` = (lam_g, lam_x) a warm start; ``bounds`` =
        (lbx, ubx, lbg, ubg) instead of the NLP's (the same solver: bounds are call inputs)."""
        lbx, ubx, lbg, ubg = bounds or (self.lbx, self.ubx, self.lbg, self.ubg)
        args = dict(x0=x0, p=_task_params(task), lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        solver = self.solver
        if lam is not None:
            solver = self.solver_warm
            args.update(lam_g0=lam[0], lam_x0=lam[1])
        sol = solver(**args)
        st = solver.stats()
        x = np.array(sol["x"]).ravel()
        return (x if st["success"] else None), {
            "stats": st, "x": x, "g": np.array(sol["g"]).ravel(), "f": float(sol["f"]),
            "lam": (np.array(sol["lam_g"]).ravel(), np.array(sol["lam_x"]).ravel())}

    def precheck(self, task: PoseTask) -> None:
        """Necessary conditions implied by the NLP's own constraints (:mod:`.precheck`): raise
        PlanInfeasible, naming the binding requirement with its numbers, before calling IPOPT.
        Never refuses a task the NLP can solve."""
        l, w, h = task.size_m
        o = self.opts
        if w - 2 * o.hand_margin < 0 or h - o.hand_top_margin - o.hand_margin < 0:
            raise PlanInfeasible(
                f"box face too small for the hands: needs width >= {2 * o.hand_margin:.3f} m and height >= "
                f"{o.hand_margin + o.hand_top_margin:.3f} m (hand_margin, hand_top_margin)",
                {"size_m": task.size_m})
        nums = dict(l=l, h=h, m_o=task.mass_kg, mu_g=task.mu_ground, mu_hand=task.mu_hand,
                    mu_foot=task.mu_foot, m_robot=self.kin.total_mass, g=GRAVITY, hand_margin=o.hand_margin,
                    hand_top_margin=o.hand_top_margin, hand_cone_scale=o.hand_cone_scale,
                    box_cop_margin=o.box_cop_margin, slide_margin=o.slide_margin)
        conflict = _pre.check(_pre.requirements(**nums, box_normal_cop=o.box_normal_cop),
                                       **nums)
        if conflict is not None:
            details = {"push_force_N": task.push_force_N, "robot_mass_kg": self.kin.total_mass,
                       "binding": [r.key for r in conflict.binding]}
            for key, v in conflict.numbers.items():
                details.update({f"{key}.{n}": x for n, x in v.items() if n != "text"})
            raise PlanInfeasible(f"cannot slide the box: {conflict.reason()}", details)

    #: requirement families that _explain_failure relaxes one at a time (constraint-name parts)
    _FAMILIES = (
        ("the static joint torques within the motor limits", ("static torque",)),
        ("the clearance of the robot's geoms from the box face", ("clear of the box face",)),
        ("the joint ranges", ()),
        ("the foot placement", ("foot lateral separation", "foot behind the hip", "foot centre of pressure")),
        ("the hands' reach on the face", ("hand within the box", "shoulder behind the hand")),
    )

    def _explain_failure(self, task, raw) -> PlanInfeasible:
        """Name the requirement that makes the task infeasible: the first family of constraints
        (_FAMILIES) whose removal lets IPOPT solve it (the same solver, bounds relaxed), with
        the row that pose violates most, its value and the limit. If no single family does, the
        constraint group violated most at IPOPT's last iterate."""
        st = raw["stats"]
        status = st["return_status"]
        base = {"return_status": status, "iterations": st.get("iter_count"), "push_force_N": task.push_force_N}
        names = np.array(self.g_names)
        for label, parts in self._FAMILIES:
            lbx, ubx, lbg, ubg = self.lbx.copy(), self.ubx.copy(), self.lbg.copy(), self.ubg.copy()
            if parts:
                rows = np.array([any(pt in n for pt in parts) for n in names])
                lbg[rows], ubg[rows] = -np.inf, np.inf
            else:
                rows = None
                lbx[_I_Q], ubx[_I_Q] = -np.inf, np.inf
            x, relaxed = self._solve_raw(task, self._guess_from(self.x_home, None, task),
                                         bounds=(lbx, ubx, lbg, ubg))
            if x is None:
                continue
            if rows is not None:
                g = relaxed["g"]
                viol = np.where(rows, np.maximum(self.lbg - g, 0) + np.maximum(g - self.ubg, 0), 0.0)
                i = int(np.argmax(viol))
                what, val, lo, hi = str(names[i]), g[i], self.lbg[i], self.ubg[i]
            else:
                qv = x[_I_Q]
                viol = np.maximum(self.lbx[_I_Q] - qv, 0) + np.maximum(qv - self.ubx[_I_Q], 0)
                i = int(np.argmax(viol))
                what, val = f"{JOINT_NAMES[i]} within its range (rad)", qv[i]
                lo, hi = self.lbx[_I_Q][i], self.ubx[_I_Q][i]
            bound = f"[{lo:.4g}, {hi:.4g}]" if np.isfinite(lo) and np.isfinite(hi) else (
                f">= {lo:.4g}" if np.isfinite(lo) else f"<= {hi:.4g}")
            return PlanInfeasible(
                f"IPOPT {status}: no pose meets {label}: without them the pose needs {what!r} = {val:.4g} "
                f"(allowed {bound})", {**base, "binding": label, "row": what, "value": float(val),
                                       "lower": float(lo), "upper": float(hi)})
        g = raw["g"]
        viol = np.maximum(self.lbg - g, 0) + np.maximum(g - self.ubg, 0)
        worst: dict[str, float] = {}
        for name, v in zip(self.g_names, viol):
            worst[name] = max(worst.get(name, 0.0), float(v))
        violated = sorted(((v, k) for k, v in worst.items() if v > 1e-6), reverse=True)
        reason = (f"IPOPT {status}: cannot satisfy {violated[0][1]!r} (violated by {violated[0][0]:.4g})"
                  if violated else f"IPOPT {status}: no converged pushing pose")
        return PlanInfeasible(reason, {**base, "violated": {k: v for v, k in violated[:5]}})

    # ------------------------------------------------------------------ solve
    def solve(self, task: PoseTask, *, x0: np.ndarray | None = None) -> PoseSolution:
        t0 = time.perf_counter()
        self.precheck(task)
        lam = None
        if x0 is None:
            if self._x_nominal is not None:
                x0, lam = self._guess_from(self._x_nominal, self._nominal_face, task), self._lam_nominal
            else:
                x0 = self._guess_from(self.x_home, None, task)
        x, raw = self._solve_raw(task, x0, lam)
        iters = raw["stats"]["iter_count"]
        if x is None:  # one retry from home before giving up
            x, raw2 = self._solve_raw(task, self._guess_from(self.x_home, None, task))
            iters += raw2["stats"]["iter_count"]
            if x is None:
                raise self._explain_failure(task, raw)
            raw = raw2
        dt = time.perf_counter() - t0
        return self._make_solution(task, x, raw["stats"]["return_status"], iters, dt, raw["f"])

    def _make_solution(self, task, x, status, iters, dt, cost) -> PoseSolution:
        """The NLP's solution (face frame F) expressed in W."""
        c, ph, ps, pf, phip, tau = [np.array(v) for v in self._aux(x, _task_params(task))]
        R = task.R_WF
        rpy = x[_I_TH].copy()
        rpy[2] = math.remainder(rpy[2] + task.yaw_rad, 2 * math.pi)  # Rz(yaw) Rz Ry Rx: ZYX yaw adds
        u = x[_I_U]
        W = lambda v: (np.asarray(v).reshape(-1, 3) @ R.T)  # noqa: E731 - rows of F vectors -> W
        return PoseSolution(
            p_base_W=W(x[_I_PB])[0], quat_WB_wxyz=matrix_to_quat(R @ rpy_to_matrix(x[_I_TH])), rpy_WB=rpy,
            p_com_W=W(c)[0], q=x[_I_Q].copy(), p_hand_W=W(ph.T), p_shoulder_W=W(ps.T), p_foot_W=W(pf.T),
            p_hip_W=W(phip.T), F_hand_W=W(u[0:6]), F_foot_W=W(u[6:12]),
            M_foot=u[12:16].reshape(2, 2), tau_static=tau.ravel(), yaw_face_rad=task.yaw_rad,
            status=status, iterations=int(iters), solve_time_s=float(dt), cost=float(cost))


def solve_naive(task: PoseTask, *, kin: HectorKinematics, options: PlannerOptions | None = None
                ) -> PoseSolution:
    """Baseline: rebuild the whole NLP (symbolic FK, constants baked in, nlpsol) every call,
    starting from home.  Used by the benchmark to measure the speedup of build-once."""
    t0 = time.perf_counter()
    opts = options or PlannerOptions()
    nlp, lbg, ubg, _, aux = _build_problem(kin, opts, p_value=_task_params(task))
    solver = ca.nlpsol("pose_naive", "ipopt", nlp, _ipopt_options(opts))
    planner = PosePlanner.__new__(PosePlanner)
    planner.kin, planner.opts = kin, opts
    lbx, ubx = PosePlanner._var_bounds(planner)
    x0 = PosePlanner._guess_from(planner, PosePlanner._home_guess(planner), None, task)
    sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    st = solver.stats()
    dt = time.perf_counter() - t0
    x = np.array(sol["x"]).ravel()
    if not st["success"]:
        raise PlanInfeasible(f"naive IPOPT {st['return_status']}", {})
    planner._aux = lambda xx, _p: aux(xx)
    return PosePlanner._make_solution(planner, task, x, st["return_status"], st["iter_count"], dt,
                                      float(sol["f"]))

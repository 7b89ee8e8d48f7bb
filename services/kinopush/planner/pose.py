"""Kinodynamics-based pushing-pose optimization (paper: "Kinodynamics-based Pose Optimization").

One NLP per robot, built once with CasADi SX + IPOPT; the box's numbers are parameters.

Sign convention (used everywhere in kinopush.planner)
-----------------------------------------------------
* World frame W: z up, the box sits in front of the robot along +x and is pushed along +x.
* ``F_hand_W[n]``: force exerted BY hand n ON the box, world frame (pushing: F_x > 0).
  The robot receives ``-F_hand_W[n]``.  It acts at the hand's contact point, i.e. the point
  of the hand sphere (radius 0.025 m) touching the box face: hand site + (0.025, 0, 0).
* ``F_foot_W[m]``: ground reaction force ON the robot at foot site m (sole point), world.
* ``M_foot[m] = (M_y, M_z)``: ground reaction moments on the robot about world y and z at the
  foot site (the paper's selection L = [0 0; 1 0; 0 1]).  M_y = -x_cop * F_z.
* Sides: index 0 = left, 1 = right.

Model (steady state, paper eq. 1-4 with accelerations zero)
-----------------------------------------------------------
Robot:  sum F_foot - sum F_hand + m_r g_vec = 0,
        sum (p_f - c) x F_foot + sum (p_h - c) x (-F_hand) + sum L M_foot = 0   (about the CoM c)
Box:    x: sum F_hand,x - mu_g m_o g = 0  (kinetic friction mu_g m_o g at the ground, along -x)
        y: sum F_hand,y = 0;  z: N = m_o g - sum F_hand,z >= 0
        moment about the box CoM: sum (p_h - p_o) x F_hand + r_f x f = 0, with the friction force
        f = (-mu_g m_o g, 0, 0) applied at r_f = (0, 0, -h/2) (the paper's h f_o / 2 term written as
        the cross product it stands for); N acts at the CoM's ground projection (no moment).
The box y-moment balance gives sum F_hand,z = -2 mu_g m_o g z_h / l: the hands must push down
to keep the box from tipping, and the hand friction cone bounds the hand height,
z_h <= mu_hand * l / 2.

Cost: alpha (z_ref - c_z)^2 + ||Theta||_beta^2 + ||u||_gamma^2 (alpha 50, beta diag(50,5,50),
gamma diag(1 x 12, 5 x 4)), z_ref = CoM height at keyframe "home", plus two documented tiny
regularisers that only remove flat directions: 1e-3 ||q - q_home||^2 and 1e-3 (y_base - y_box)^2.
"""
from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import casadi as ca
import numpy as np

from kinopush.models import HECTOR_XML, JOINT_NAMES

from .kinematics import HectorKinematics, matrix_to_quat, rpy_to_matrix

HAND_RADIUS = 0.025
GRAVITY = 9.81
SIDES = ("left", "right")
#: Line foot geometry along the foot x axis (toe, heel) from the foot site, m.
FOOT_TOE, FOOT_HEEL = 0.09, 0.06
#: Half sizes of the trunk box geom (x, y, z), m.
TRUNK_HALF = (0.0625, 0.095, 0.124)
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
    """A pushing task: box size (l along x, w along y, h), mass, friction coefficients.

    ``p_box_W``: box centre in the world frame; default: the face toward the robot at
    x = 0.35 m, y = 0, resting on the ground (z = h/2).  The box yaw is zero.
    """

    size_m: tuple[float, float, float]
    mass_kg: float
    mu_ground: float
    mu_hand: float = 0.8
    mu_foot: float = 1.0
    p_box_W: tuple[float, float, float] | None = None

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

    @property
    def push_force_N(self) -> float:
        """Total push needed against kinetic friction, mu_g m_o g."""
        return self.mu_ground * self.mass_kg * GRAVITY

    def face_x(self) -> float:
        return self.p_box_W[0] - self.size_m[0] / 2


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
    status: str
    iterations: int
    solve_time_s: float
    cost: float

    def to_dict(self) -> dict:
        out = {}
        for k, v in asdict(self).items():
            out[k] = v.tolist() if isinstance(v, np.ndarray) else v
        out["joint_names"] = list(JOINT_NAMES)
        out["convention"] = ("F_hand_W: force by the hand on the box (world); F_foot_W, M_foot=(My,Mz): "
                             "ground reaction on the robot at the foot site; index 0 left, 1 right")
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
    #: keep the foot yaw zero (sole x along world x)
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
    #: clearance of hips, knees, ankles and elbows from the box face, m
    body_clearance: float = 0.02
    #: clearance of the toe sites from the box face, m (the toe capsule's tip is 0.01 m ahead of
    #: the site). Larger than body_clearance: walking, the footholds land a few cm off the planned
    #: ones, and a toe that touches a light box knocks it (push_5kg, measured: with 0.02 the left
    #: toe hit the box at 9.5 s and the robot fell; 0.04 and 0.06 push it 2.33 m). Only the
    #: low-hand poses have their toes this close (the others: feet >= 0.33 m behind the face)
    toe_clearance: float = 0.05
    tol: float = 1e-8
    max_iter: int = 300
    jit: bool = False
    print_level: int = 0
    extra_ipopt: dict = field(default_factory=dict)


NX = 3 + 3 + 16 + 16
_I_PB, _I_TH, _I_Q, _I_U = slice(0, 3), slice(3, 6), slice(6, 22), slice(22, 38)
# Parameter vector layout
_PARAMS = ("l", "w", "h", "m_o", "mu_g", "mu_h", "mu_f", "p_ox", "p_oy", "p_oz")


def _task_params(task: PoseTask) -> np.ndarray:
    l, w, h = task.size_m
    return np.array([l, w, h, task.mass_kg, task.mu_ground, task.mu_hand, task.mu_foot, *task.p_box_W])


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
        self.names += [name] * n

    def eq(self, name, expr):
        self.add(name, expr, 0.0, 0.0)

    def geq(self, name, expr):
        self.add(name, expr, 0.0, np.inf)


def _build_problem(kin: HectorKinematics, opts: PlannerOptions, p_value=None):
    """Return (nlp dict, lbg, ubg, names, aux function).  If ``p_value`` is given, the box
    numbers are baked in as constants (the naive rebuild-every-call formulation)."""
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
    push = mu_g * m_o * g

    G = _Groups()
    # --- steady-state robot dynamics (about the whole-body CoM)
    G.eq("robot force balance", Ff[0] + Ff[1] - Fh[0] - Fh[1] + ca.DM([0, 0, -m_r * g]))
    mom = ca.SX.zeros(3)
    for n in range(2):
        mom += ca.cross(pf[n] - c, Ff[n]) + ca.cross(pc[n] - c, -Fh[n])
        mom += ca.vertcat(0, Mf[n][0], Mf[n][1])
    G.eq("robot moment balance", mom)
    # --- steady-state box dynamics
    G.eq("box force balance x (push = mu_g m_o g)", Fh[0][0] + Fh[1][0] - push)
    G.eq("box force balance y", Fh[0][1] + Fh[1][1])
    G.geq("box normal force N >= 0", m_o * g - Fh[0][2] - Fh[1][2])
    if opts.box_normal_cop:
        # moments about the ground point under the box CoM: friction acts there, gravity is
        # along the lever; N at its centre of pressure (x_N, y_N) balances the rest:
        # y_N N = -M_x, x_N N = M_y, which must lie in the inner footprint (no tipping)
        og = ca.vertcat(p_ox, p_oy, p_oz - h / 2)
        mh_ = ca.SX.zeros(3)
        for n in range(2):
            mh_ += ca.cross(pc[n] - og, Fh[n])
        N_ = m_o * g - Fh[0][2] - Fh[1][2]
        a_ = (1 - opts.box_cop_margin) * l / 2
        b_ = (1 - opts.box_cop_margin) * w / 2
        G.eq("box yaw moment balance", mh_[2])
        G.geq("box does not tip (normal force centre of pressure in the footprint)",
              ca.vertcat(N_ * a_ - mh_[1], N_ * a_ + mh_[1], N_ * b_ - mh_[0], N_ * b_ + mh_[0]))
    else:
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
    # --- no penetration of the box (not in the paper): trunk front edge, hips, knees, ankles,
    # toes and elbows stay behind the box face (conservative: regardless of their height)
    face = p_ox - l / 2
    pts = [pb + ca.mtimes(R, ca.DM([TRUNK_HALF[0], 0.0, zz])) for zz in (-TRUNK_HALF[2], TRUNK_HALF[2])]
    G.geq("trunk behind the box face", ca.vertcat(*[face - v[0] for v in pts]))
    for n, s in enumerate(SIDES):
        pts = [phip[n], k.body_p[kin.body_id(f"{s}_calf")], k.body_p[kin.body_id(f"{s}_foot")],
               k.site_p[f"{s}_toe"], k.body_p[kin.body_id(f"{s}_forearm")]]
        gaps = [opts.body_clearance] * 3 + [opts.toe_clearance, opts.body_clearance]
        G.geq(f"{s} leg and elbow behind the box face",
              ca.vertcat(*[face - c - v[0] for v, c in zip(pts, gaps)]))

    # --- cost
    z_ref = kin_home_com(kin)[2]
    beta = ca.DM(opts.beta)
    gamma = ca.DM(opts.gamma)
    J = opts.alpha * (z_ref - c[2]) ** 2 + ca.dot(beta, th ** 2) + ca.dot(gamma, u ** 2)
    J += opts.w_q_home * ca.sumsqr(q - ca.DM(kin.q_home)) + opts.w_base_y * (pb[1] - p_oy) ** 2

    nlp = {"x": x, "f": J, "g": ca.vertcat(*G.g)}
    if p_value is None:
        nlp["p"] = p
    aux_out = [c, ca.horzcat(*ph), ca.horzcat(*ps), ca.horzcat(*pf), ca.horzcat(*phip)]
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


def _ipopt_options(opts: PlannerOptions) -> dict:
    ipopt = {"print_level": opts.print_level, "sb": "yes", "linear_solver": "mumps",
             "tol": opts.tol, "constr_viol_tol": 1e-9, "max_iter": opts.max_iter,
             "hessian_approximation": "exact", "mu_strategy": "monotone"}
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
        self.solver = ca.nlpsol("pose", "ipopt", nlp, _ipopt_options(opts))
        self.lbx, self.ubx = self._var_bounds()
        self.x_home = self._home_guess()
        self._x_nominal = None
        self._nominal_face = None
        self.m_robot = kin.total_mass

    @classmethod
    def build(cls, *, mjcf: str | Path = HECTOR_XML, options: PlannerOptions | None = None,
              warm_start: bool = True) -> "PosePlanner":
        """Build the NLP once.  With ``warm_start`` a nominal task is solved from home and its
        solution becomes the initial guess of every later solve (deterministic)."""
        planner = cls(HectorKinematics(mjcf), options or PlannerOptions())
        if warm_start:
            nominal = PoseTask(size_m=(0.5, 0.5, 0.5), mass_kg=10.0, mu_ground=0.4)
            x, _ = planner._solve_raw(nominal, planner._guess_from(planner.x_home, None, nominal))
            if x is not None:
                planner._x_nominal, planner._nominal_face = x, nominal.face_x()
        return planner

    # ------------------------------------------------------------------ helpers
    def _var_bounds(self):
        lbx, ubx = -np.inf * np.ones(NX), np.inf * np.ones(NX)
        lbx[_I_TH], ubx[_I_TH] = -1.4, 1.4  # keep ZYX Euler away from its singularity
        lbx[_I_Q], ubx[_I_Q] = self.kin.q_range[:, 0], self.kin.q_range[:, 1]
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
        x = np.array(x_ref, dtype=float)
        if face_ref is None:  # home: put the hands roughly at the face
            face_ref = 0.295 + HAND_RADIUS + x[0]
        x[0] += task.face_x() - face_ref
        x[1] = task.p_box_W[1]
        # forces consistent with the steady-state balances for a guessed hand height
        push, m_g = task.push_force_N, self.kin.total_mass * GRAVITY
        l, _, h = task.size_m
        z_h = min(0.95 * task.mu_hand * l / 2, 0.8 * h)
        fz = -push * z_h / l  # per hand, from the box y-moment balance
        u = x[_I_U]
        u[:] = 0.0
        u[0] = u[3] = push / 2
        u[2] = u[5] = fz
        u[6] = u[9] = push / 2
        u[8] = u[11] = max((m_g + 2 * fz) / 2, 1.0)
        return x

    def _solve_raw(self, task, x0):
        sol = self.solver(x0=x0, p=_task_params(task), lbx=self.lbx, ubx=self.ubx,
                          lbg=self.lbg, ubg=self.ubg)
        st = self.solver.stats()
        x = np.array(sol["x"]).ravel()
        return (x if st["success"] else None), {"stats": st, "x": x, "g": np.array(sol["g"]).ravel(),
                                                "f": float(sol["f"])}

    def precheck(self, task: PoseTask) -> None:
        """Cheap necessary conditions; raise PlanInfeasible before calling IPOPT."""
        l, w, h = task.size_m
        m_r, g = self.kin.total_mass, GRAVITY
        push = task.push_force_N
        mh = self.opts.hand_margin
        z_lo = mh
        z_hi_tip = task.mu_hand * l / 2  # box moment balance + hand friction cone
        if z_hi_tip < z_lo:
            raise PlanInfeasible(
                "hand friction cone: the box tips for every hand height (needs mu_hand*l/2 >= "
                "hand height)", {"max_hand_height_m": z_hi_tip, "min_hand_height_m": z_lo})
        if w - 2 * mh < 0 or h - mh - self.opts.hand_top_margin < 0:
            raise PlanInfeasible("box face too small for the hands", {"size_m": task.size_m})
        # foot friction: sum |F_f,x| = push <= mu_f * (m_r g + sum F_h,z), sum F_h,z = -2 push z_h/l
        fz_feet_max = m_r * g - 2 * push * z_lo / l
        if push > task.mu_foot * fz_feet_max:
            raise PlanInfeasible(
                "foot friction: required push force mu_g*m_o*g exceeds mu_foot*(robot weight - "
                "hand down-force needed against tipping)",
                {"push_force_N": push, "max_foot_friction_N": task.mu_foot * max(fz_feet_max, 0.0),
                 "robot_mass_kg": m_r})

    def _explain_failure(self, task, raw) -> PlanInfeasible:
        st = raw["stats"]
        g, names = raw["g"], self.g_names
        viol = np.maximum(self.lbg - g, 0) + np.maximum(g - self.ubg, 0)
        worst: dict[str, float] = {}
        for name, v in zip(names, viol):
            worst[name] = max(worst.get(name, 0.0), float(v))
        x = raw["x"]
        xv = np.maximum(self.lbx - x, 0) + np.maximum(x - self.ubx, 0)
        if xv[_I_Q].max() > 1e-6:
            worst["joint limits"] = float(xv[_I_Q].max())
        violated = sorted(((v, k) for k, v in worst.items() if v > 1e-6), reverse=True)
        status = st["return_status"]
        if violated:
            reason = f"IPOPT {status}: cannot satisfy {violated[0][1]!r}"
        else:
            reason = f"IPOPT {status}: no converged pushing pose"
        return PlanInfeasible(reason, {"return_status": status, "iterations": st.get("iter_count"),
                                       "violated": {k: v for v, k in violated[:5]},
                                       "push_force_N": task.push_force_N})

    # ------------------------------------------------------------------ solve
    def solve(self, task: PoseTask, *, x0: np.ndarray | None = None) -> PoseSolution:
        t0 = time.perf_counter()
        self.precheck(task)
        if x0 is None:
            x0 = (self._guess_from(self._x_nominal, self._nominal_face, task)
                  if self._x_nominal is not None else self._guess_from(self.x_home, None, task))
        x, raw = self._solve_raw(task, x0)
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
        c, ph, ps, pf, phip = [np.array(v) for v in self._aux(x, _task_params(task))]
        rpy = x[_I_TH].copy()
        u = x[_I_U]
        return PoseSolution(
            p_base_W=x[_I_PB].copy(), quat_WB_wxyz=matrix_to_quat(rpy_to_matrix(rpy)), rpy_WB=rpy,
            p_com_W=c.ravel(), q=x[_I_Q].copy(), p_hand_W=ph.T, p_shoulder_W=ps.T, p_foot_W=pf.T,
            p_hip_W=phip.T, F_hand_W=u[0:6].reshape(2, 3), F_foot_W=u[6:12].reshape(2, 3),
            M_foot=u[12:16].reshape(2, 2), status=status, iterations=int(iters),
            solve_time_s=float(dt), cost=float(cost))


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

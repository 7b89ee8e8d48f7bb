"""The loco-manipulation MPC model, written once (paper "Humanoid Loco-manipulation MPC").

Every QP form is built from the functions here: the controller's banded QP
(:mod:`kinopush.controller.mpc`) and the condensed and sparse test oracles (tests/mpc_oracles.py).

State (27): x = [Theta_c, p_c, omega_c, v_c, Theta_o, p_o, omega_o, v_o, g]
  Theta = roll, pitch, yaw (ZYX, rad); p (m, W); omega (rad/s, world axes); v (m/s, W);
  g = (0, 0, -9.81) m/s^2, a constant state: gravity and the box's kinetic friction enter
  the linear model through A.
Input (18): u = [F_h1, F_h2, f_L,toe, f_L,heel, f_R,toe, f_R,heel] (N, W)
  ``F_h`` is the force BY the hand ON the box (the robot receives ``-F_h``). The feet are line
  feet (models/hector: a capsule from heel to toe, which MuJoCo touches the ground with at its two
  ends): each foot acts through two point contacts, toe and heel, each with its own ground
  reaction ``f`` inside its friction pyramid. That is the exact wrench set of a line foot - the
  pitch moment it can hold is bounded by where its centre of pressure can go (toe .. heel), and
  its torsion comes only from lateral friction at the two ends, so it too depends on the centre of
  pressure (all load on the toe: torsion only together with a lateral toe force). The foot's roll
  moment is zero, as on the robot (no ankle roll). The site wrench follows exactly
  (:func:`foot_wrench`).

Continuous model (forward Euler, x[i+1] = x[i] + dt (A_i x[i] + B_i u[i] + c)):
  robot: dTheta = S^-1(Theta) omega_c, dp_c = v_c,
         I_c domega_c = sum r_h x (-F_h) + sum r_p x f_p,   m dv_c = -sum F_h + sum f_p + m g
  box:   dTheta_o = S^-1(Theta_o) omega_o, dp_o = v_o,
         I_o domega_o = sum r_ho x F_h + (h/2) mu_g m_o g_z (e_y, -e_x, 0),
         m_o dv_o = D sum F_h + mu_g (m_o g_z + sum F_h,z) e,   D = diag(1, 1, 0)
  e = ``StageData.fric_dir``: the unit direction (W, horizontal) of the box's planned motion; the
  box's kinetic friction opposes it, and grows with the hands' downward force (the ground's
  normal force is m_o g - sum F_h,z; ``MpcParams.box_normal_friction``). e = 0: the box is not to
  move, the model has no friction (static friction is whatever holds it; the controller's
  disturbance estimate ``c`` carries what the model misses).
  c: constant accelerations on the velocity rows (the offset-free estimate), 0 elsewhere.

Cost (1/2 scaled): sum_i ||x_{i+1} - x_ref,i||_Q^2 + ||u_f,i||_R^2 + ||F_h,i - F_h_ref,i||_S^2.

Stage constraints (rows in this order, fixed sparsity, see :func:`constraint_pattern`):
  per hand (box frame, f = Rz(psi_o)^T F): F_min <= f_x <= F_max, f_y = 0, |f_z| <= mu_h' f_x;
    a hand off the box: f_x = f_y = 0 and f_z - mu_h' f_x = 0 (the fourth row free);
  per foot point: 0 <= f_z <= F_max, |f_x|, |f_y| <= mu_f' f_z (inscribed pyramid, mu' = mu /
    sqrt 2); a swing foot's points: f_z = 0 and one row each of the x and y pairs at 0 (the other
    free: no redundant active rows, which make the active set degenerate);
  per foot: F_min <= f_z,toe + f_z,heel <= F_max in stance;
  16 joint torques tau = J^T u within tau_margin of the motor limits (J: the toe, heel and hand
    point Jacobians at the current configuration; gravity torques moved to the bounds);
  1 box tipping row (:func:`tip_row`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

NX, NU = 27, 18
# state slices
TH_C, P_C, W_C, V_C = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)
TH_O, P_O, W_O, V_O = slice(12, 15), slice(15, 18), slice(18, 21), slice(21, 24)
G = slice(24, 27)
#: input columns: hand n -> 3 n; foot m, point j (0 toe, 1 heel) -> 6 + 6 m + 3 j
U_HAND = (0, 3)
POINTS = ("toe", "heel")


def u_point(m: int, j: int) -> int:
    return 6 + 6 * m + 3 * j


#: Paper weights (Results section), Q on the 27 states; R per foot point force component.
Q_PAPER = np.array([1000, 1000, 500, 500, 500, 500, 10, 10, 5, 1, 1, 1,
                    0, 0, 1000, 500, 500, 0, 0, 0, 10, 1, 1, 0, 0, 0, 1], float)
R_POINT = 1e-4
S_PAPER = np.array([1, 1, 1], float) * 1e-3
GRAVITY = 9.81

# stage rows
R_HAND = 0          # 2 x 4
R_PT = 8            # 2 feet x 2 points x 5
R_SUM = 28          # 2
R_TAU = 30          # 16: left leg 5, right leg 5, left arm 3, right arm 3
R_TIP = 46
NR = 47

#: velocity-type rows of the state (moved by u directly) and the integrator pairs
VEL_ROWS = np.r_[6:12, 18:24]
INTEGRATORS = ((TH_C, W_C), (P_C, V_C), (TH_O, W_O), (P_O, V_O))
# the blocks of A the model has (stage 0 multiplies the measured x0 with the same blocks)
A_MASK = np.zeros((NX, NX), bool)
for _rs, _cs in ((TH_C, W_C), (P_C, V_C), (V_C, G), (TH_O, W_O), (P_O, V_O)):
    A_MASK[_rs, _cs] = True
A_MASK[W_O, 26] = True
A_MASK[V_O, 26] = True


@dataclass
class MpcParams:
    horizon: int = 10
    dt: float = 0.04
    mass: float = 16.721
    inertia_B: np.ndarray = field(default_factory=lambda: np.diag([0.36, 0.33, 0.10]))
    mu_foot: float = 1.0
    mu_hand: float = 0.8
    f_foot_min: float = 5.0        # N, per stance foot (both points)
    f_foot_max: float = 400.0      # N, per stance foot and per point
    f_hand_min: float = 2.0
    f_hand_max: float = 150.0
    #: the box's kinetic friction grows with the hands' downward force (module docstring)
    box_normal_friction: bool = True
    tau_max: np.ndarray | None = None
    tau_margin: float = 0.85       # fraction of the motor limit left to the MPC inputs
    #: the hand forces keep the box's normal force inside the inner (1 - margin) of its footprint
    box_tip_margin: float = 0.1
    Q: np.ndarray = field(default_factory=lambda: Q_PAPER.copy())
    R_point: float = R_POINT
    S: np.ndarray = field(default_factory=lambda: S_PAPER.copy())


@dataclass(frozen=True)
class BoxModel:
    """The box as the MPC sees it (from the Task): mass (kg), size l (box x, the push direction
    at yaw 0), w, h (m), ground friction mu_g."""
    mass: float
    size: tuple
    mu_ground: float

    @property
    def inertia(self) -> np.ndarray:
        l, w, h = self.size
        return self.mass / 12 * np.diag([w * w + h * h, l * l + h * h, l * l + w * w])


@dataclass
class StageData:
    """What changes between solves, per stage i (0..N-1); positions in W (m)."""
    theta_c: np.ndarray    # (N, 3) robot Euler angles for S^-1 (stage 0: the measured ones)
    theta_o: np.ndarray    # (N, 3) box Euler angles for S^-1
    r_h: np.ndarray        # (N, 2, 3) hand contact - robot CoM
    r_ho: np.ndarray       # (N, 2, 3) hand contact - box CoM
    r_p: np.ndarray        # (N, 2, 2, 3) foot m point j (toe, heel) - robot CoM
    box_yaw: np.ndarray    # (N,) box heading (rad): the hand rows' box frame
    fric_dir: np.ndarray   # (N, 2) unit direction of the box's planned motion, or 0
    stance: np.ndarray     # (N, 2) bool
    hand_on: np.ndarray    # (N, 2) bool
    x_ref: np.ndarray      # (N, 27) references for x_1..x_N
    F_h_ref: np.ndarray    # (N, 6)
    J_pt: np.ndarray       # (2, 2, 3, 5) toe/heel point Jacobians (leg joint columns), W
    J_arm: np.ndarray      # (2, 3, 3) hand point Jacobians (arm joint columns), W
    c_acc: np.ndarray | None = None   # (27,) or (N, 27) accelerations (offset-free estimate)


def S_inv(theta):
    """Map world angular velocity to ZYX Euler rates (inverse of the paper's S)."""
    _, th, psi = theta
    c_th = max(math.cos(th), 0.2)
    cp, sp, t = math.cos(psi), math.sin(psi), math.tan(th)
    return np.array([[cp / c_th, sp / c_th, 0.0],
                     [-sp, cp, 0.0],
                     [cp * t, sp * t, 1.0]])


def _S_inv_batch(theta, out=None):
    """:func:`S_inv` per row of theta (n, 3), into ``out`` (n, 3, 3; zero where S^-1 is) if given."""
    th, psi = theta[:, 1], theta[:, 2]
    c_th = np.maximum(np.cos(th), 0.2)
    cp, sp, t = np.cos(psi), np.sin(psi), np.tan(th)
    if out is None:
        out = np.zeros((len(th), 3, 3))
    out[:, 0, 0], out[:, 0, 1] = cp / c_th, sp / c_th
    out[:, 1, 0], out[:, 1, 1] = -sp, cp
    out[:, 2, 0], out[:, 2, 1], out[:, 2, 2] = cp * t, sp * t, 1.0
    return out


def skew_batch(r):
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    r = np.asarray(r, float)
    K = np.zeros(r.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -r[..., 2], r[..., 1]
    K[..., 1, 0], K[..., 1, 2] = r[..., 2], -r[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -r[..., 1], r[..., 0]
    return K


def foot_wrench(f_toe, f_heel, *, x_toe: float, x_heel: float, yaw: float):
    """Site wrench of a line foot from its two point forces (W): (F (3,), [M_y, M_z]) with M_y
    about the foot's yaw-aligned y axis and M_z about world z, at the foot site (the points lie
    x_toe / x_heel ahead of it along the foot, at the sole: MpcWrench.F_foot_W / M_foot)."""
    f_toe, f_heel = np.asarray(f_toe, float), np.asarray(f_heel, float)
    c, s = math.cos(yaw), math.sin(yaw)
    lat = lambda f: -s * f[0] + c * f[1]          # noqa: E731  (lateral component, foot frame)
    My = -(x_toe * f_toe[2] + x_heel * f_heel[2])
    Mz = x_toe * lat(f_toe) + x_heel * lat(f_heel)
    return f_toe + f_heel, np.array([My, Mz])


class MpcModel:
    """The model's constants and its stage matrices (A, B, constraints, cost)."""

    def __init__(self, p: MpcParams, *, box: BoxModel | None):
        self.p = p
        self.N = p.horizon
        self.box = box
        self.use_box = box is not None
        self.m_o = box.mass if box else 1.0
        self.h_o = float(box.size[2]) if box else 0.0
        self.l_o = float(box.size[0]) if box else 0.0
        self.mu_g = box.mu_ground if box else 0.0
        self.I_o_inv = np.linalg.inv(box.inertia) if box else np.eye(3)
        self.tau_max = np.asarray(p.tau_max if p.tau_max is not None else np.full(16, 33.5), float)
        Q = np.asarray(p.Q, float).copy()
        if not self.use_box:
            Q[12:24] = 0.0
        self.Qd = Q
        self.Rd = np.concatenate([p.S, p.S, np.full(12, p.R_point)])   # per-stage input weights
        self.mu_f = p.mu_foot * math.sqrt(2) / 2
        self.mu_h = p.mu_hand * math.sqrt(2) / 2
        #: inputs that exist (no box: the hands are always 0 and left out)
        self.inputs = np.arange(NU) if self.use_box else np.arange(6, NU)
        pat = constraint_pattern()
        self.rows = np.flatnonzero(pat[:, self.inputs].any(axis=1))
        # constant parts of the constraint block
        C0 = np.zeros((NR, NU))
        for m in range(2):
            for j in range(2):
                r, c = R_PT + 10 * m + 5 * j, u_point(m, j)
                C0[r, c + 2] = 1.0
                C0[r + 1, [c, c + 2]] = [1, -self.mu_f]
                C0[r + 2, [c, c + 2]] = [1, self.mu_f]
                C0[r + 3, [c + 1, c + 2]] = [1, -self.mu_f]
                C0[r + 4, [c + 1, c + 2]] = [1, self.mu_f]
                C0[R_SUM + m, c + 2] = 1.0
        self._C0 = C0
        self._templates = {}
        self._btab = None
        # the torque rows' entries, in the order of [-J_pt.ravel(), J_arm.ravel()]: J_pt[m, j, b, a]
        # at (R_TAU + 5 m + a, u_point(m, j) + b), J_arm[n, b, a] at (R_TAU + 10 + 3 n + a, 3 n + b)
        m_, j_, b_, a_ = np.indices((2, 2, 3, 5)).reshape(4, -1)
        n2, b2, a2 = np.indices((2, 3, 3)).reshape(3, -1)
        self._tau_r = np.concatenate([R_TAU + 5 * m_ + a_, R_TAU + 10 + 3 * n2 + a2])
        self._tau_c = np.concatenate([6 + 6 * m_ + 3 * j_ + b_, 3 * n2 + b2])

    # ------------------------------------------------------------------ dynamics
    def _template(self, name: str, N: int) -> np.ndarray:
        """A fresh copy of the constant part of A ('A', (N, 27, 27)), B_vel ('B', (N, 12, NU)) or
        the constraint block ('C', (N, NR, NU))."""
        key = (name, N, self.p.mass)
        T = self._templates.get(key)
        if T is None:
            eye, m = np.eye(3), self.p.mass
            if name == "C":
                T = np.repeat(self._C0[None], N, axis=0)
            elif name == "A":
                T = np.zeros((N, NX, NX))
                T[:, P_C, V_C] = eye
                T[:, V_C, G] = eye
                if self.use_box:
                    T[:, P_O, V_O] = eye
            else:
                T = np.zeros((N, 12, NU))
                for n in range(2):
                    T[:, 3:6, 3 * n:3 * n + 3] = -eye / m
                for f in range(2):
                    for j in range(2):
                        c = u_point(f, j)
                        T[:, 3:6, c:c + 3] = eye / m
                if self.use_box:
                    for n in range(2):
                        T[:, 9:11, 3 * n:3 * n + 2] = eye[:2, :2] / self.m_o
                else:
                    T[:, :, :6] = 0.0
            self._templates[key] = T
        return T.copy()

    def A(self, sd: StageData) -> np.ndarray:
        """(N, 27, 27) continuous A of each stage (only A_MASK blocks are nonzero)."""
        N = len(sd.box_yaw)
        A = self._template("A", N)
        _S_inv_batch(np.asarray(sd.theta_c, float), out=A[:, TH_C, W_C])
        if self.use_box:
            _S_inv_batch(np.asarray(sd.theta_o, float), out=A[:, TH_O, W_O])
            e = np.asarray(sd.fric_dir, float)
            mo, mu, h = self.m_o, self.mu_g, self.h_o
            # friction -mu m_o g e at the ground point h/2 below the CoM (g_z = -g)
            A[:, 21, 26], A[:, 22, 26] = mu * e[:, 0], mu * e[:, 1]
            k = 0.5 * h * mu * mo
            mom = np.empty((N, 3))
            mom[:, 0], mom[:, 1], mom[:, 2] = k * e[:, 1], k * -e[:, 0], k * 0.0
            A[:, W_O, 26] = mom @ self.I_o_inv.T
        return A

    def B_vel(self, sd: StageData, I_inv) -> np.ndarray:
        """(N, 12, NU) continuous B on the rows [omega_c, v_c, omega_o, v_o] (I_inv: the robot's
        inverse rotational inertia in W)."""
        N = len(sd.box_yaw)
        B = self._template("B", N)
        # angular rows: I^-1 [r]x per contact point; the robot receives -F_h at the hands
        # (points in input order: hand 1, hand 2, then foot m point j at block 2 + 2 m + j)
        r = np.concatenate([np.asarray(sd.r_h, float), np.asarray(sd.r_p, float).reshape(N, 4, 3)], axis=1)
        IK = I_inv @ skew_batch(r)                              # (N, 6, 3, 3)
        B3 = B.reshape(N, 12, 6, 3)                             # column blocks (a view: B is fresh)
        if self.use_box:
            np.negative(IK[:, :2], out=IK[:, :2])
            B3[:, 0:3] = IK.transpose(0, 2, 1, 3)
            B3[:, 6:9, 0:2] = (self.I_o_inv @ skew_batch(sd.r_ho)).transpose(0, 2, 1, 3)
            if self.p.box_normal_friction:
                B3[:, 9:11, 0:2, 2] = (self.mu_g / self.m_o * np.asarray(sd.fric_dir, float))[:, :, None]
        else:
            B3[:, 0:3, 2:] = IK[:, 2:].transpose(0, 2, 1, 3)
        return B

    def B_vel_pattern(self) -> np.ndarray:
        """(12, NU) bool: the structural nonzeros of :meth:`B_vel`."""
        B = np.zeros((12, NU), bool)
        B[0:3] = True
        for c in range(0, NU, 3):
            B[3:6, c:c + 3] |= np.eye(3, dtype=bool)
        if self.use_box:
            B[6:9, 0:6] = True
            for n in range(2):
                B[9:11, 3 * n:3 * n + 2] |= np.eye(2, dtype=bool)
                if self.p.box_normal_friction:
                    B[9:11, 3 * n + 2] = True
        else:
            B[:, :6] = False
        return B

    # ------------------------------------------------------------------ constraints
    def _contact_bounds(self, on, st):
        """(lo, hi) (n, NR) of the hand, foot point and foot load rows for n contact sets (hands on
        the box ``on`` (n, 2), feet in stance ``st`` (n, 2), bool); the other rows unbounded."""
        p = self.p
        n_ = len(on)
        inf = np.inf
        lo = np.full((n_, NR), -inf)
        hi = np.full((n_, NR), inf)
        h_on = (np.array([p.f_hand_min, 0, -inf, 0]), np.array([p.f_hand_max, 0, 0, inf]))
        h_off = (np.array([0.0, 0, 0, -inf]), np.array([0.0, 0, 0, inf]))
        for n in range(2):
            r = R_HAND + 4 * n
            o_ = on[:, n, None]
            lo[:, r:r + 4] = np.where(o_, h_on[0], h_off[0])
            hi[:, r:r + 4] = np.where(o_, h_on[1], h_off[1])
        pt_st = (np.array([0.0, -inf, 0, -inf, 0]), np.array([p.f_foot_max, 0, inf, 0, inf]))
        pt_sw = (np.array([0.0, 0, -inf, 0, -inf]), np.array([0.0, 0, inf, 0, inf]))
        for m in range(2):
            s_ = st[:, m, None]
            for j in range(2):
                r = R_PT + 10 * m + 5 * j
                lo[:, r:r + 5] = np.where(s_, pt_st[0], pt_sw[0])
                hi[:, r:r + 5] = np.where(s_, pt_st[1], pt_sw[1])
            lo[:, R_SUM + m] = np.where(st[:, m], p.f_foot_min, -inf)
            hi[:, R_SUM + m] = np.where(st[:, m], p.f_foot_max, inf)
        return lo, hi

    def _bounds_table(self):
        """:meth:`_contact_bounds` of the 16 contact sets, indexed by on_1 + 2 on_2 + 4 st_1 + 8 st_2;
        rebuilt when the force limits in ``p`` change."""
        p = self.p
        key = (p.f_hand_min, p.f_hand_max, p.f_foot_min, p.f_foot_max)
        if self._btab is None or self._btab[0] != key:
            bits = (np.arange(16)[:, None] >> np.arange(4)) & 1 == 1
            self._btab = (key,) + self._contact_bounds(bits[:, :2], bits[:, 2:])
        return self._btab[1:]

    def constraints(self, sd: StageData, tau_offset=None):
        """(C (N, NR, NU), lo (N, NR), hi (N, NR)) of the stage constraints (module docstring)."""
        p = self.p
        N = len(sd.box_yaw)
        C = self._template("C", N)
        # hands, box frame R = Rz(psi_o): rows R^T e_x, R^T e_y, R^T (e_z -/+ mu' e_x)
        cy, sy = np.cos(sd.box_yaw), np.sin(sd.box_yaw)
        H4 = np.zeros((N, 4, 3))
        H4[:, 0, 0], H4[:, 0, 1] = cy, sy
        H4[:, 1, 0], H4[:, 1, 1] = -sy, cy
        H4[:, 2, 0], H4[:, 2, 1], H4[:, 2, 2] = -self.mu_h * cy, -self.mu_h * sy, 1.0
        H4[:, 3, 0], H4[:, 3, 1], H4[:, 3, 2] = self.mu_h * cy, self.mu_h * sy, 1.0
        for n in range(2):
            r = R_HAND + 4 * n
            C[:, r:r + 4, 3 * n:3 * n + 3] = H4
        # bounds of the contact set of each stage
        on = np.asarray(sd.hand_on, bool) & self.use_box
        st = np.asarray(sd.stance, bool)
        code = np.concatenate((on, st), axis=1) @ _CODE_BITS     # on_1 + 2 on_2 + 4 st_1 + 8 st_2
        lo_t, hi_t = self._bounds_table()
        lo, hi = lo_t[code], hi_t[code]
        # joint torques: legs -(J_toe^T f_toe + J_heel^T f_heel), arms J_hand^T F_h
        J = np.concatenate([-np.asarray(sd.J_pt, float).ravel(), np.asarray(sd.J_arm, float).ravel()])
        C[:, self._tau_r, self._tau_c] = J
        tmax = self.tau_max * p.tau_margin
        tau_off = np.zeros(16) if tau_offset is None else np.asarray(tau_offset, float)
        lo[:, R_TAU:R_TAU + 16] = -tmax - tau_off
        hi[:, R_TAU:R_TAU + 16] = tmax - tau_off
        coef, tip_hi = tip_row(sd, self)
        C[:, R_TIP, 0:6] = coef.reshape(N, 6)
        hi[:, R_TIP] = np.where(on.any(axis=1), tip_hi, np.inf)
        return C, lo, hi


#: the weights of the contact-set code (MpcModel._bounds_table)
_CODE_BITS = np.array([1, 2, 4, 8])


def constraint_pattern() -> np.ndarray:
    """(NR, NU) bool: the structural nonzeros of the stage constraint block."""
    m = np.zeros((NR, NU), bool)
    for n in range(2):
        m[R_HAND + 4 * n:R_HAND + 4 * n + 4, 3 * n:3 * n + 3] = True
        m[R_TAU + 10 + 3 * n:R_TAU + 13 + 3 * n, 3 * n:3 * n + 3] = True
        m[R_TIP, 3 * n:3 * n + 3] = True
    for f in range(2):
        for j in range(2):
            r, c = R_PT + 10 * f + 5 * j, u_point(f, j)
            m[r, c + 2] = True
            m[r + 1:r + 3, [c, c + 2]] = True
            m[r + 3:r + 5, [c + 1, c + 2]] = True
            m[R_SUM + f, c + 2] = True
            m[R_TAU + 5 * f:R_TAU + 5 * f + 5, c:c + 3] = True
    return m


def tip_row(sd: StageData, model: MpcModel):
    """Box tipping row per stage: (coefficients (N, 2, 3) on the two hand forces (W), bound a m_o g).

    Moments about the ground point under the box CoM (friction and gravity have no lever there):
    a hand force F (by the hand on the box, box-frame x component f_x = Rz(yaw_o)^T F . e_x) at
    height z_n above the ground, on the face l/2 behind the centre, gives M_y = z_n f_x + (l/2) F_z;
    the normal force N = m_o g - sum F_z must balance it from inside the footprint:
    sum_n [z_n f_x,n + (l/2 + a) F_z,n] <= a m_o g, a = (1 - box_tip_margin) l/2 (forward tipping).
    Without the box: zero coefficients and an infinite bound."""
    N = len(sd.box_yaw)
    coef = np.zeros((N, 2, 3))
    if not model.use_box:
        return coef, np.inf
    l = model.l_o
    a = (1.0 - model.p.box_tip_margin) * l / 2
    z = np.asarray(sd.r_ho, float)[:, :, 2] + model.h_o / 2      # hand contact height above ground
    c, s = np.cos(sd.box_yaw), np.sin(sd.box_yaw)
    coef[:, :, 0] = z * c[:, None]
    coef[:, :, 1] = z * s[:, None]
    coef[:, :, 2] = l / 2 + a
    return coef, a * model.m_o * GRAVITY


def stage_acc(c_acc, N: int) -> np.ndarray:
    """The offset accelerations per stage (N, 27): c given for all stages, per stage, or none."""
    if c_acc is None:
        return np.zeros((N, NX))
    c = np.asarray(c_acc, float)
    return np.broadcast_to(c, (N, NX)) if c.ndim == 1 else c


def _acc_rows(c_acc, N: int):
    """:func:`stage_acc`'s rows as a sequence: one c shared by all stages is the array itself N
    times (the same values as the broadcast rows, without building the broadcast view)."""
    if c_acc is not None:
        c = np.asarray(c_acc, float)
        if c.ndim == 1:
            return (c,) * N
    return stage_acc(c_acc, N)


def free_response(x0, A, dt: float, c_acc=None) -> np.ndarray:
    """Predicted states x_1..x_N (N, 27) with zero inputs (plus the accelerations c)."""
    xf = np.empty((len(A), NX))
    x = np.asarray(x0, float)
    c = _acc_rows(c_acc, len(A))
    for i in range(len(A)):
        x = x + dt * (A[i] @ x + c[i])
        xf[i] = x
    return xf


def rollout(x0, A, Bv, U, dt: float, c_acc=None) -> np.ndarray:
    """Predicted states x_1..x_N (N, 27) for inputs U (N, NU): the model's recursion."""
    X = np.empty((len(A), NX))
    x = np.asarray(x0, float)
    c = _acc_rows(c_acc, len(A))
    BU = (Bv @ U[:, :, None])[:, :, 0]          # Bv[i] @ U[i] of every stage in one call
    for i in range(len(A)):
        dx = A[i] @ x + c[i]
        dx[VEL_ROWS] += BU[i]
        x = x + dt * dx
        X[i] = x
    return X

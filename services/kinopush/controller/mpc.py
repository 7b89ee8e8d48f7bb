"""Loco-manipulation MPC (paper "Humanoid Loco-manipulation MPC"), banded QP on OSQP.

State (27): x = [Theta_c, p_c, omega_c, v_c, Theta_o, p_o, omega_o, v_o, g]
  Theta = roll, pitch, yaw (ZYX); omega in world axes; g = (0, 0, -9.81) (constant state, so the
  gravity and the box's kinetic friction enter the linear model through A).
Input (16): u = [F_h1, F_h2, F_f1, F_f2, M_f1, M_f2]

Sign convention (differs from the paper, matches the protocol): ``F_h`` is the force BY the
hand ON the box; the robot receives ``-F_h``. ``F_f`` is the ground reaction on the robot at
the foot site; ``M_f = (M_y, M_z)`` are moments about the foot's yaw-aligned y axis and world z
(equal to world y, z when the foot yaw is 0): the world moment is ``L_f M_f`` with
``L_f = Rz(yaw_f)[:, 1:3]`` (the paper's ``L`` for a yawed foot).

Continuous model (forward Euler, x[i+1] = (I + A_i dt) x[i] + B_i dt u[i]):
  robot: dTheta = S^-1(Theta) omega_c, dp_c = v_c,
         I_c domega_c = sum r_h x (-F_h) + sum r_f x F_f + sum L_f M_f,
         m dv_c = -sum F_h + sum F_f + m g
  box:   dTheta_o = S^-1(Theta_o) omega_o, dp_o = v_o,
         I_o domega_o = sum r_ho x F_h + (h/2) mu_g m_o g_z (sin psi_o, -cos psi_o, 0),
         m_o dv_o = D sum F_h + mu_g m_o g_z R_oz e_x,   D = diag(1, 1, 0)
  (the paper's A_o^g friction terms: kinetic friction mu_g m_o g along -x of the box, its moment
  about the box CoM from the ground contact point, h/2 below).
  Only these blocks of the stage's A are read: Theta_c<-omega_c, p_c<-v_c, v_c<-g,
  Theta_o<-omega_o, p_o<-v_o, omega_o<-g_z, v_o<-g_z (for stage 0 the whole A_0 multiplies x0).

Cost (1/2 scaled): sum_i ||x_{i+1} - x_ref,i||_Q^2 + ||u_f,i||_R^2 + ||F_h,i - F_h_ref,i||_S^2, all
diagonal.

The same QP is written in two exact forms (same model, cost and feasible set, so the same
optimum; tests/test_control.py checks it): the banded QP that the controller solves and the
condensed QP it was solving before, kept as the reference and handed to qpOASES by the benchmark.

Banded QP (:class:`LocoManipMPC`, the controller's): per stage the variables are [u_i, d_{i+1}],
d = x - X_free the deviation of the predicted state from the free response (below), so the
dynamics rows f (d_{i+1} - d_i - dt K_i d_i,vel - B_i dt u_i) = 0 (d_0 = 0, f = DYN_ROW_SCALE)
have zero bounds and g drops out. Only the deviations that matter are variables: those the cost
weights or that feed one through an integrator block, less the ones no input moves (v_o,z): 20 of
24 with the paper's Q, 12 without the box. P = diag(R, Q) is constant, so an update changes only
q, l, u and Ax, and the KKT matrix is banded: its refactorisation costs ~0.07 ms, against ~1 ms
for the dense 160x160 block that every Px update of the condensed QP refactorised. Stage rows:
the input bounds that are -inf..inf unless the input is fixed at zero (foot F_x, F_y, M; hand
forces) are left out, and a fixed-zero input is expressed by the remaining rows instead: a swing
foot by F_z = 0 and one row each of pyramid x, y, CoP and torsion at 0..0 (the other four rows
-inf..inf, so no redundant active rows), a hand off contact by its box-frame rows f_x = f_y = 0,
f_z - mu f_x = 0. Same feasible set; 43 stage rows + 20 dynamics rows per stage: 360 variables x
630 rows with the box, 220 x 400 without.

Scaling of the banded QP: OSQP's own is off (scaling=0); the class equilibrates the QP once, on
the first QP, with OSQP's modified Ruiz iteration, except that the cost scale comes from P alone.
OSQP's takes max(mean |P col|, |q|_inf), and q is Q times the tracking error (|q|_inf ~350 here,
varying with the state), so its cost scale shrinks and its dual tolerance loosens, which matters
along the nearly flat directions of the cost (see CONDENSED_OSQP_SETTINGS). Measured on the
banded QP at eps 1e-5 (push_10kg QPs, no polishing): the P-only cost scale cuts the largest u_0
error from 0.54 to 0.001 of the tolerance max(1 N, 2%) and the median iterations from 100 to 50;
most likely the same effect made the condensed QP need eps 1e-5 + polishing. At eps_rel 1e-4,
ADMM is within ~0.04 N of the tight solve and has found the active set, so polishing (an exact
solve on it) succeeds on 97-99% of the push QPs and u_0 is the QP's optimum; when it fails, ADMM
goes on to eps_rel 1e-5 and polishes again (why exact: OSQP_SETTINGS). A fixed scaling also
spares the Ruiz passes OSQP re-runs on every matrix update. Cost per update pushing (medians):
build 0.2 ms, update + refactorisation 0.1 ms, ~30 iterations 0.4 ms, polishing 0.37 ms. The
build writes the varying entries into a preallocated (stage, row, column) array and gathers Ax
with one precomputed index; the only per-stage loop is the 10-step free response.

Condensed QP (:class:`CondensedLocoManipMPC`, the previous controller's): the decision vector
is U = [u_0 .. u_{N-1}] only (160). The predicted states are X = X_free + Su U; the model's
structure gives Su in closed form (no per-stage recursion over matrices): the velocity-type rows
(omega, v of robot and box) are pure sums, Su[i, vel, j] = B_j (j <= i), and the integrator rows
(Theta, p) are Su[i, pos, j] = (C_i - C_j) B_j,vel (j < i) with C_k = dt sum_{m<=k} K_m the running
sum of the stage blocks K (S^-1(Theta_i), identity). X_free is the 10-step free response from x0 (g enters
there). With the weighted rows only (Q > 0): H = Su_w^T Q Su_w + diag(S, S, R) (dense,
positive definite), q = Su_w^T Q (X_free - X_ref) - S F_h_ref.

Constraints (per stage, on u_i only, block diagonal; rows in this order, fixed sparsity; a swing
foot or a hand that is not in contact gets l = u = 0 on its inputs, so the structure never
changes): 16 input bounds; per foot: 4 inscribed-pyramid rows, 2 CoP rows (line foot,
-toe Fz <= M_y <= heel Fz), 2 torsion rows (a swing foot's 8 rows get -inf..inf: they are implied
by its zero inputs, and redundant active rows would make the active set degenerate and the
polishing fail); per hand (box frame, f = R_oz^T F): F_min <= f_x <= F_max, f_y = 0,
|f_z| <= mu_h' f_x; 16 joint torque rows tau = J^T u (Jacobians at the current configuration,
gravity torques moved to the bounds); 1 box tipping row (:func:`tip_row`: the hand forces keep
the box's normal force inside its footprint; free unless ``MpcParams.box_tip_l`` is set). Without the box in the MPC (``use_box=False``) the hand
inputs are always zero and are left out with their rows (100 variables, 36 rows per stage).

Both classes set OSQP up ONCE (fixed sparsity: for the condensed QP the dense upper triangle of
H and the block-diagonal constraints) and then update it (banded: q, l, u, Ax; condensed: also
Px) and warm-start it from the previous solution shifted by one stage (primal and dual);
settings in :data:`OSQP_SETTINGS` and :data:`CONDENSED_OSQP_SETTINGS`.

Status semantics of ``solve``: (U (N, 16), 0) when OSQP reports solved (or solved inaccurate)
with a finite solution; (None, 1) otherwise (infeasible, max_iter, non-finite, invalid data);
the caller (ControllerCore.step) then falls back (shifted previous solution or a static
distribution). ``solve_s`` (build + solve) and ``build_s`` hold the last update's wall times.

:class:`SparseLocoManipMPC` is an older sparse formulation (z = [x_1..x_N, u_0..u_{N-1}], full
states, dynamics as equality rows, per-stage Python loops: slow to build). It is not used by the
controller; it is kept as an independent reference for both forms (tests/test_control.py).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import osqp
from scipy import sparse

from kinopush.robot import Rz  # noqa: F401  (re-exported for the controller)

NX, NU = 27, 16
# state slices
TH_C, P_C, W_C, V_C = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)
TH_O, P_O, W_O, V_O = slice(12, 15), slice(15, 18), slice(18, 21), slice(21, 24)
G = slice(24, 27)
# input offsets
U_H = (0, 3)
U_F = (6, 9)
U_M = (12, 14)

#: Paper weights (Results section).
Q_PAPER = np.array([1000, 1000, 500, 500, 500, 500, 10, 10, 5, 1, 1, 1,
                    0, 0, 1000, 500, 500, 0, 0, 0, 10, 1, 1, 0, 0, 0, 1], float)
R_PAPER = np.array([1, 1, 1, 1, 1, 1, 5, 5, 5, 5], float) * 1e-4
S_PAPER = np.array([1, 1, 1], float) * 1e-3

ROWS_PER_STAGE = 16 + 2 * 8 + 2 * 4 + 16 + 1
# row offsets inside a stage block
R_BOUND, R_FOOT, R_HAND, R_TAU, R_TIP = 0, 16, 32, 40, 56

#: OSQP settings of the condensed QP (:class:`CondensedLocoManipMPC`). The paper's cost is nearly
#: flat along "move force from stage 0 to stage 1" (curvature ~R = 1e-4 against ~300 for the stiff
#: directions, cond(H) ~3e6), so ADMM alone leaves u_0 off by tens of N at eps 1e-3..1e-4 (the old
#: sparse QP at eps 1e-3 was off by up to 65 N walking). Polishing (an exact solve on the active set
#: ADMM finds) fixes that once the active set is right: at eps 1e-5 the stage-0 forces match a
#: tight reference (eps 1e-9) to < 0.4 N walking (recorded runs; tests/test_control.py checks it).
#: (Much of the error at eps 1e-3..1e-4 likely comes from OSQP's cost scaling rather than from
#: ADMM itself: see the module docstring.) Cost per update pushing: build 0.55 ms, Px/Ax update
#: (re-equilibration + refactorisation of the dense KKT block) 1.3 ms, ~70 iterations 0.9 ms,
#: polishing 0.76 ms: median 4.4 ms.
CONDENSED_OSQP_SETTINGS = dict(verbose=False, warm_starting=True, polishing=True, eps_abs=1e-5,
                               eps_rel=1e-5, max_iter=4000, scaling=10, adaptive_rho=True,
                               check_termination=10, check_dualgap=False)

#: OSQP settings of the banded QP (:class:`LocoManipMPC`, the controller's); scaling=0 because the
#: class scales the QP itself (module docstring). ADMM to eps_rel 1e-4, then polishing: u_0 is the
#: QP's optimum (the benchmark's qpOASES solve of the condensed form agrees to ~1e-9 N). When
#: polishing fails (active set not found yet: 2-3% of the push QPs; most push_turn QPs, where it
#: fails at any eps) ADMM goes on from its iterate to eps_rel RETRY_EPS_REL and polishes again
#: (not if the previous update ended unpolished); polished or not, u_0 is then within ~0.02 N.
#: Why exact rather than close: the closed loop is chaotic. 1 mN of noise on an exact u_0 (4
#: seeds) spreads push_disturbance's final box yaw over 1.8..4.0 deg (its test allows 3), and
#: before the elliptic-cone plant it made the 20 kg push fall in 3 of 4 runs; so every inexact
#: solver gives a trajectory of its own, the exact one the tight-solve closed loop. Alternatives
#: measured on recorded closed-loop QPs (push_10kg, walk_forward, push_turn, push_disturbance;
#: error = max |u_0 - tight| / max(1 N, 2% max|u_0|)): ADMM alone at eps 1e-4: errors <= 0.14,
#: 0.11 on the random problems of tests/test_control.py, median 0.95 ms pushing (30 iterations)
#: but an arbitrary trajectory; ADMM alone at eps 1e-3: 0.98 on the random problems (no margin);
#: eps 1e-5 + polishing: every push QP polished, but 50-80 iterations (1.5-1.9 ms); alpha 1.8,
#: sigma 1e-4, rho 1e-2 / 1e-3, adaptive_rho_interval 10 / 20 / 25, check_termination 5 / 25,
#: polish_refine_iter 10: no better.
OSQP_SETTINGS = dict(verbose=False, warm_starting=True, polishing=True, eps_abs=1e-5, eps_rel=1e-4,
                     max_iter=4000, scaling=0, adaptive_rho=True, check_termination=10,
                     check_dualgap=False)
#: Scale of the banded QP's dynamics rows before the equilibration (10 Ruiz passes do not undo it):
#: it sets how hard ADMM holds the dynamics against the cost. Push iterations at eps 1e-4, median /
#: max: 1e2 60/110, 1e3 30/110, 1e4 30/90, 1e5 40/80 (1e5 also less accurate).
DYN_ROW_SCALE = 1e4
#: Ruiz passes of the banded QP's own (fixed) equilibration
RUIZ_ITER = 10
#: eps_rel of the banded QP's second ADMM pass when polishing fails on the first (None: no retry)
RETRY_EPS_REL = 1e-5

# stage rows of the banded QP, as indices into the 57-row stage block of _stage_constraints: the
# F_z bounds, the foot rows, the hand rows, the torque rows (module docstring)
_BANDED_ROWS_BOX = np.r_[8, 11, R_FOOT:ROWS_PER_STAGE]
_BANDED_ROWS_NOBOX = np.r_[8, 11, R_FOOT:R_FOOT + 16, R_TAU:R_TAU + 10]
#: gravity (m/s^2) in the box tipping row
GRAVITY = 9.81

# the blocks of A the model reads for stages 1..N-1 (see the module docstring)
_A_MASK = np.zeros((NX, NX), bool)
for _rs, _cs in ((TH_C, W_C), (P_C, V_C), (V_C, G), (TH_O, W_O), (P_O, V_O)):
    _A_MASK[_rs, _cs] = True
_A_MASK[W_O, 26] = True
_A_MASK[V_O, 26] = True
# velocity-type rows (affected by u directly) and the integrator pairs (row block, velocity block)
_VEL_ROWS = np.r_[6:12, 18:24]
_INTEGRATORS = ((TH_C, W_C), (P_C, V_C), (TH_O, W_O), (P_O, V_O))
_INT_ROWS = np.r_[0:6, 12:18]
_VEL_OF = {int(s): k for k, s in enumerate(_VEL_ROWS)}      # state -> row of B's velocity rows


def free_response(x0, A, dt: float) -> np.ndarray:
    """Predicted states x_1..x_N (N, 27) with zero inputs: stage 0 with the whole A_0 (it multiplies
    the measured x0), the later stages with the model's blocks only (_A_MASK)."""
    Am = A * _A_MASK
    xf = np.empty((len(A), NX))
    x = x0 + dt * (A[0] @ x0)
    xf[0] = x
    for i in range(1, len(A)):
        x = x + dt * (Am[i] @ x)
        xf[i] = x
    return xf


def skew(r):
    return np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])


def skew_batch(r):
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    r = np.asarray(r, float)
    K = np.zeros(r.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -r[..., 2], r[..., 1]
    K[..., 1, 0], K[..., 1, 2] = r[..., 2], -r[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -r[..., 1], r[..., 0]
    return K


def S_inv(theta):
    """Map world angular velocity to ZYX Euler rates (inverse of the paper's S)."""
    _, th, psi = theta
    c_th = max(math.cos(th), 0.2)
    cp, sp, t = math.cos(psi), math.sin(psi), math.tan(th)
    return np.array([[cp / c_th, sp / c_th, 0.0],
                     [-sp, cp, 0.0],
                     [cp * t, sp * t, 1.0]])


@dataclass
class MpcParams:
    horizon: int = 10
    dt: float = 0.04
    mass: float = 16.721
    inertia_B: np.ndarray = field(default_factory=lambda: np.diag([0.65, 0.59, 0.18]))
    mu_foot: float = 1.0
    mu_hand: float = 0.8
    f_foot_min: float = 5.0
    f_foot_max: float = 400.0
    f_hand_min: float = 2.0
    f_hand_max: float = 150.0
    toe: float = 0.08
    heel: float = 0.04
    torsion: float = 0.02          # |M_z| <= torsion * mu' * F_z  (m)
    #: the hands' vertical force loads the box's ground contact: the box model's kinetic friction
    #: is mu_g (m_o g - sum F_h,z) along the push instead of mu_g m_o g (d v_o / d F_h,z =
    #: mu_g R_oz e_x / m_o, F_h,z the force by the hand on the box, N, world z up). Without it a
    #: downward hand force looks free to the MPC
    box_normal_friction: bool = False
    tau_max: np.ndarray | None = None
    tau_margin: float = 0.85       # fraction of the motor limit left to the MPC inputs
    #: box length along the push (m) for the tipping row (None: the row is free); the hand forces
    #: must not tip the box over its front bottom edge: the normal force's centre of pressure stays
    #: in the inner (1 - box_tip_margin) of the footprint (the planner's condition, looser margin)
    box_tip_l: float | None = None
    box_tip_margin: float = 0.1
    Q: np.ndarray = field(default_factory=lambda: Q_PAPER.copy())
    R: np.ndarray = field(default_factory=lambda: R_PAPER.copy())
    S: np.ndarray = field(default_factory=lambda: S_PAPER.copy())


@dataclass
class StageData:
    """What changes between solves, per stage i (0..N-1)."""
    A: list            # N of (27, 27) continuous A (only the variable blocks are read)
    r_h: np.ndarray    # (N, 2, 3) hand contact - robot CoM
    r_ho: np.ndarray   # (N, 2, 3) hand contact - box CoM
    r_f: np.ndarray    # (N, 2, 3) foot - robot CoM
    foot_yaw: np.ndarray   # (N, 2)
    box_yaw: np.ndarray    # (N,)
    stance: np.ndarray     # (N, 2) bool
    hand_on: np.ndarray    # (N, 2) bool
    x_ref: np.ndarray      # (N, 27) references for x_1..x_N
    F_h_ref: np.ndarray    # (N, 6)
    J_leg: np.ndarray      # (2, 6, 5) foot 6-D Jacobians (leg joints)
    J_arm: np.ndarray      # (2, 3, 3) hand Jacobians (arm joints)


def _stage_pattern():
    """(ROWS_PER_STAGE, NU) bool: nonzeros of one stage's constraint block."""
    m = np.zeros((ROWS_PER_STAGE, NU), bool)
    m[R_BOUND:R_BOUND + NU] = np.eye(NU, dtype=bool)
    for f in range(2):
        r = R_FOOT + 8 * f
        m[r:r + 4, U_F[f]:U_F[f] + 3] = True          # pyramid
        m[r + 4:r + 8, U_F[f] + 2] = True              # CoP, torsion: F_z
        m[r + 4:r + 8, U_M[f]:U_M[f] + 2] = True
        m[R_TAU + 5 * f:R_TAU + 5 * f + 5, U_F[f]:U_F[f] + 3] = True
        m[R_TAU + 5 * f:R_TAU + 5 * f + 5, U_M[f]:U_M[f] + 2] = True
    for n in range(2):
        m[R_HAND + 4 * n:R_HAND + 4 * n + 4, U_H[n]:U_H[n] + 3] = True
        m[R_TAU + 10 + 3 * n:R_TAU + 13 + 3 * n, U_H[n]:U_H[n] + 3] = True
        m[R_TIP, U_H[n]:U_H[n] + 3] = True
    return m


def tip_row(sd: StageData, p: MpcParams, *, box_h: float, box_mass: float):
    """Box tipping row per stage: (coefficients (N, 2, 3) on the two hand forces (W), bound a m_o g).

    Moments about the ground point under the box CoM (friction and gravity have no lever there):
    a hand force F (by the hand on the box, box-frame x component f_x = Rz(yaw_o)^T F . e_x) at
    height z_n above the ground, on the face l/2 behind the centre, gives M_y = z_n f_x + (l/2) F_z;
    the normal force N = m_o g - sum F_z must balance it from inside the footprint:
    sum_n [z_n f_x,n + (l/2 + a) F_z,n] <= a m_o g, a = (1 - box_tip_margin) l/2 (forward tipping).
    With ``p.box_tip_l`` None: zero coefficients and an infinite bound."""
    N = len(sd.box_yaw)
    coef = np.zeros((N, 2, 3))
    if p.box_tip_l is None:
        return coef, np.inf
    l = float(p.box_tip_l)
    a = (1.0 - p.box_tip_margin) * l / 2
    z = np.asarray(sd.r_ho, float)[:, :, 2] + box_h / 2      # hand contact height above ground
    c, s = np.cos(sd.box_yaw), np.sin(sd.box_yaw)
    coef[:, :, 0] = z * c[:, None]
    coef[:, :, 1] = z * s[:, None]
    coef[:, :, 2] = l / 2 + a
    return coef, a * box_mass * GRAVITY


class _MpcBase:
    def __init__(self, p: MpcParams, *, box_mass: float, box_h: float, mu_ground: float,
                 box_inertia: np.ndarray, use_box: bool = True):
        self.p = p
        self.N = p.horizon
        self.m_o, self.h_o, self.mu_g = box_mass, box_h, mu_ground
        self.I_o_inv = np.linalg.inv(box_inertia)
        self.use_box = use_box
        self.tau_max = np.asarray(p.tau_max if p.tau_max is not None else np.full(16, 33.5), float)
        Q = p.Q.copy()
        if not use_box:
            Q[12:24] = 0.0
        self.Qd = Q
        self.Rd = np.concatenate([p.S, p.S, p.R])            # per-stage input weights
        self.solver = None
        self.prev_ok = False
        self.n_fail = 0
        self.last_status = ""
        self.last_iter = 0
        self.build_s = self.solve_s = 0.0
        # constant parts of a stage's constraint block and bounds
        mu_f = p.mu_foot * math.sqrt(2) / 2
        self._mu_h = p.mu_hand * math.sqrt(2) / 2
        kt = p.torsion * mu_f
        C0 = np.zeros((ROWS_PER_STAGE, NU))
        lo0 = np.full(ROWS_PER_STAGE, -np.inf)
        hi0 = np.full(ROWS_PER_STAGE, np.inf)
        C0[R_BOUND:R_BOUND + NU] = np.eye(NU)
        for f in range(2):
            r, cf, cm = R_FOOT + 8 * f, U_F[f], U_M[f]
            C0[r:r + 4, cf:cf + 3] = [[1, 0, -mu_f], [1, 0, mu_f], [0, 1, -mu_f], [0, 1, mu_f]]
            lo0[r:r + 4] = [-np.inf, 0, -np.inf, 0]
            hi0[r:r + 4] = [0, np.inf, 0, np.inf]
            # CoP: M_y + toe Fz >= 0, M_y - heel Fz <= 0; torsion |Mz| <= k Fz
            C0[r + 4:r + 8, cf + 2] = [p.toe, -p.heel, kt, -kt]
            C0[r + 4:r + 8, cm:cm + 2] = [[1, 0], [1, 0], [0, 1], [0, 1]]
            lo0[r + 4:r + 8] = [0, -np.inf, 0, -np.inf]
            hi0[r + 4:r + 8] = [np.inf, 0, np.inf, 0]
        self._C0, self._lo0, self._hi0 = C0, lo0, hi0
        self._mask_s = _stage_pattern()

    def _finish(self, U, t0: float, t1: float):
        """Book-keeping after a solve: (U, 0) if U is a solution, else (None, 1) (counted);
        ``build_s`` = t1 - t0 and ``solve_s`` = now - t0 (perf_counter seconds)."""
        self.prev_ok = U is not None
        if self.prev_ok:
            self.prev_U = U
        else:
            self.n_fail += 1
        self.build_s, self.solve_s = t1 - t0, time.perf_counter() - t0
        return U, 0 if self.prev_ok else 1

    def _hand_rows_box_frame(self, sd: StageData):
        """(N, 4, 3) hand rows in the box frame, R = Rz(box_yaw): R^T e_x, R^T e_y, R^T (e_z -/+ mu' e_x)."""
        c, s = np.cos(sd.box_yaw), np.sin(sd.box_yaw)
        mh = self._mu_h
        H4 = np.zeros((len(c), 4, 3))
        H4[:, 0, 0], H4[:, 0, 1] = c, s
        H4[:, 1, 0], H4[:, 1, 1] = -s, c
        H4[:, 2, 0], H4[:, 2, 1], H4[:, 2, 2] = -mh * c, -mh * s, 1.0
        H4[:, 3, 0], H4[:, 3, 1], H4[:, 3, 2] = mh * c, mh * s, 1.0
        return H4

    def _tip(self, sd: StageData):
        """(coefficients (N, 2, 3), upper bound (N,)) of the tipping row (see :func:`tip_row`): the
        bound applies at the stages with a hand on the box (and the box in the model)."""
        coef, bound = tip_row(sd, self.p, box_h=self.h_o, box_mass=self.m_o)
        on = np.asarray(sd.hand_on, bool).any(axis=1) & self.use_box
        return coef, np.where(on, bound, np.inf)

    # ------------------------------------------------------------------ vectorised model pieces
    def _vel_input_matrix(self, sd: StageData, I_inv):
        """(N, 12, NU): discrete B_i dt on the rows [omega_c, v_c, omega_o, v_o]."""
        N, dt, m = self.N, self.p.dt, self.p.mass
        B = np.zeros((N, 12, NU))
        IKh = I_inv @ skew_batch(sd.r_h)                      # (N, 2, 3, 3)
        IKf = I_inv @ skew_batch(sd.r_f)
        yf = np.asarray(sd.foot_yaw, float)
        L = np.zeros((N, 2, 3, 2))
        L[..., 0, 0], L[..., 1, 0], L[..., 2, 1] = -np.sin(yf), np.cos(yf), 1.0
        IL = I_inv @ L                                         # (N, 2, 3, 2)
        for n in range(2):
            B[:, 0:3, U_H[n]:U_H[n] + 3] = -IKh[:, n]
            B[:, 0:3, U_F[n]:U_F[n] + 3] = IKf[:, n]
            B[:, 0:3, U_M[n]:U_M[n] + 2] = IL[:, n]
            B[:, 3:6, U_H[n]:U_H[n] + 3] = -np.eye(3) / m
            B[:, 3:6, U_F[n]:U_F[n] + 3] = np.eye(3) / m
        if self.use_box:
            IKo = self.I_o_inv @ skew_batch(sd.r_ho)
            for n in range(2):
                B[:, 6:9, U_H[n]:U_H[n] + 3] = IKo[:, n]
                B[:, 9:12, U_H[n]:U_H[n] + 3] = np.diag([1.0, 1.0, 0.0]) / self.m_o
                if self.p.box_normal_friction:
                    B[:, 9:11, U_H[n] + 2] = self._friction_fz(sd)
        B *= dt
        return B

    def _friction_fz(self, sd: StageData) -> np.ndarray:
        """(N, 2): d v_o,xy / d F_h,z = mu_g R_oz e_x / m_o (MpcParams.box_normal_friction), 1/kg."""
        yo = np.asarray(sd.box_yaw, float)
        return self.mu_g / self.m_o * np.stack([np.cos(yo), np.sin(yo)], axis=1)

    def _stage_constraints(self, sd: StageData, tau_offset):
        """(C (N, 57, 16), lo (N, 57), hi (N, 57)) of the per-stage input constraints."""
        p, N = self.p, self.N
        T = self._C0.copy()
        J_leg, J_arm = np.asarray(sd.J_leg), np.asarray(sd.J_arm)
        for f in range(2):
            T[R_TAU + 5 * f:R_TAU + 5 * f + 5, U_F[f]:U_F[f] + 3] = -J_leg[f, :3].T
        for n in range(2):
            T[R_TAU + 10 + 3 * n:R_TAU + 13 + 3 * n, U_H[n]:U_H[n] + 3] = J_arm[n].T
        C = np.repeat(T[None], N, axis=0)
        H4 = self._hand_rows_box_frame(sd)
        for n in range(2):
            C[:, R_HAND + 4 * n:R_HAND + 4 * n + 4, U_H[n]:U_H[n] + 3] = H4
        # leg torque rows, moment columns: -(J_w^T L_f), L_f = Rz(yaw_f)[:, 1:3]
        yf = np.asarray(sd.foot_yaw, float)
        for f in range(2):
            r = R_TAU + 5 * f
            Jw = J_leg[f, 3:]                                  # (3, 5)
            C[:, r:r + 5, U_M[f]] = np.sin(yf[:, f])[:, None] * Jw[0] - np.cos(yf[:, f])[:, None] * Jw[1]
            C[:, r:r + 5, U_M[f] + 1] = -Jw[2]
        lo = np.repeat(self._lo0[None], N, axis=0)
        hi = np.repeat(self._hi0[None], N, axis=0)
        st = np.asarray(sd.stance, bool)
        for f in range(2):
            sw = ~st[:, f]
            o = U_F[f]
            lo[:, o + 2] = np.where(sw, 0.0, p.f_foot_min)
            hi[:, o + 2] = np.where(sw, 0.0, p.f_foot_max)
            for k in (o, o + 1, U_M[f], U_M[f] + 1):
                lo[:, k] = np.where(sw, 0.0, -np.inf)
                hi[:, k] = np.where(sw, 0.0, np.inf)
            # a swing foot's pyramid/CoP/torsion rows are implied by its zero bounds: drop them
            # (redundant active rows make the active set degenerate)
            r = R_FOOT + 8 * f
            lo[:, r:r + 8] = np.where(sw[:, None], -np.inf, lo[:, r:r + 8])
            hi[:, r:r + 8] = np.where(sw[:, None], np.inf, hi[:, r:r + 8])
        on = np.asarray(sd.hand_on, bool) & self.use_box
        h_lo_on = np.array([p.f_hand_min, 0.0, -np.inf, 0.0])
        h_hi_on = np.array([p.f_hand_max, 0.0, 0.0, np.inf])
        for n in range(2):
            off = ~on[:, n][:, None]
            lo[:, U_H[n]:U_H[n] + 3] = np.where(off, 0.0, -np.inf)
            hi[:, U_H[n]:U_H[n] + 3] = np.where(off, 0.0, np.inf)
            r = R_HAND + 4 * n
            lo[:, r:r + 4] = np.where(off, -np.inf, h_lo_on)
            hi[:, r:r + 4] = np.where(off, np.inf, h_hi_on)
        tmax = self.tau_max * p.tau_margin
        tau_off = np.zeros(16) if tau_offset is None else np.asarray(tau_offset, float)
        lo[:, R_TAU:R_TAU + 16] = -tmax - tau_off
        hi[:, R_TAU:R_TAU + 16] = tmax - tau_off
        coef, tip_hi = self._tip(sd)
        for n in range(2):
            C[:, R_TIP, U_H[n]:U_H[n] + 3] = coef[:, n]
        lo[:, R_TIP] = -np.inf
        hi[:, R_TIP] = tip_hi
        return C, lo, hi


class CondensedLocoManipMPC(_MpcBase):
    """Condensed MPC (the previous controller's; now the reference form of the same QP and the
    one the benchmark hands to qpOASES). ``solve(x0, sd, I_c_world=, tau_offset=) -> (U, status)``.

    Without the box (``use_box=False``) the hand inputs are always zero: they and their rows
    (hand bounds, box-frame rows, arm torque rows) are left out of the QP (100 variables instead
    of 160); U still has 16 columns (hands 0).
    """

    def __init__(self, p: MpcParams, *, box_mass: float, box_h: float, mu_ground: float,
                 box_inertia: np.ndarray, use_box: bool = True, osqp_settings: dict | None = None):
        super().__init__(p, box_mass=box_mass, box_h=box_h, mu_ground=mu_ground,
                         box_inertia=box_inertia, use_box=use_box)
        N = self.N
        self.settings = dict(CONDENSED_OSQP_SETTINGS, **(osqp_settings or {}))
        # inputs and stage rows in the QP
        if use_box:
            self._ic = np.arange(NU)
            self._ir = np.arange(ROWS_PER_STAGE)
        else:
            self._ic = np.arange(6, NU)
            hand_rows = np.r_[R_BOUND:R_BOUND + 6, R_HAND:R_HAND + 8, R_TAU + 10:R_TAU + 16, R_TIP]
            self._ir = np.setdiff1d(np.arange(ROWS_PER_STAGE), hand_rows)
        self.nus, self.ncs = len(self._ic), len(self._ir)
        self.nu = nu = N * self.nus
        self.nc = N * self.ncs
        # weighted predicted rows (Q > 0 among the u-dependent rows 0..23)
        self._w = np.flatnonzero(self.Qd[:24] > 0)
        self._sqQ = np.sqrt(self.Qd[self._w])
        self._Rbar = np.maximum(np.tile(self.Rd[self._ic], N), 1e-8)
        self._S6 = np.tile(self.p.S, 2)
        # lower-triangular stage masks: j <= i (velocity rows), j < i (integrator rows)
        ii, jj = np.meshgrid(np.arange(N), np.arange(N), indexing="ij")
        self._le = (jj <= ii).astype(float)
        self._lt = (jj < ii).astype(float)
        # P: full upper triangle (CSC order: column j, rows 0..j)
        cols = np.repeat(np.arange(nu), np.arange(1, nu + 1))
        rows = np.concatenate([np.arange(j + 1) for j in range(nu)])
        self._P_rows = rows
        self._P_indptr = np.concatenate([[0], np.cumsum(np.arange(1, nu + 1))])
        self._P_flat = rows * nu + cols
        # A: block diagonal, stage pattern; CSC order: stage, column, row
        mask = self._mask_s[np.ix_(self._ir, self._ic)]
        kk, rr = np.nonzero(mask.T)
        self._As_r, self._As_c = self._ir[rr], self._ic[kk]     # into the full (57, 16) block
        self._A_rows = (np.arange(N)[:, None] * self.ncs + rr[None]).ravel()
        counts = np.tile(mask.sum(axis=0), N)
        self._A_indptr = np.concatenate([[0], np.cumsum(counts)])
        self.prev_U = None
        self.prev_y = None

    # ------------------------------------------------------------------ build
    def build(self, x0, sd: StageData, *, I_c_world, tau_offset=None):
        """Condensed QP data: (H (nu, nu) upper triangle, q (nu), C (N, 57, 16) stage blocks, lo, hi (N, 57))."""
        N, dt, ic = self.N, self.p.dt, self._ic
        I_inv = np.linalg.inv(I_c_world)
        A = np.asarray(sd.A, float)                            # (N, 27, 27)
        Bv = self._vel_input_matrix(sd, I_inv)[:, :, ic]       # (N, 12, nus)
        # Su over the u-dependent rows 0..23: (N, 24, N, nus)
        Su = np.empty((N, 24, N, self.nus))
        Su[:, _VEL_ROWS] = (self._le[:, :, None, None] * Bv[None]).transpose(0, 2, 1, 3)
        # integrator rows: Su[i, int, j] = (C_i - C_j) Bv_j (j < i), C_k = dt sum_{m<=k} K_m,
        # K block diagonal over the four (integrator, velocity) pairs
        K = np.zeros((N, 12, 12))
        for k, (rs, cs) in enumerate(_INTEGRATORS):
            K[:, 3 * k:3 * k + 3, 3 * k:3 * k + 3] = A[:, rs, cs]
        Ck = np.cumsum(K, axis=0) * dt                                     # (N, 12, 12)
        Pi = (Ck.reshape(N * 12, 12) @ Bv.transpose(1, 0, 2).reshape(12, N * self.nus))
        Qj = np.matmul(Ck, Bv)                                             # (N, 12, nus)
        Su[:, _INT_ROWS] = (Pi.reshape(N, 12, N, self.nus) - Qj.transpose(1, 0, 2)[None]) \
            * self._lt[:, None, :, None]
        xf = free_response(x0, A, dt)
        w, sq = self._w, self._sqQ
        nw, nus = len(w), self.nus
        M = (Su[:, w] * sq[None, :, None, None]).reshape(N * nw, self.nu)
        e = ((xf[:, w] - sd.x_ref[:, w]) * sq).ravel()
        # H = M^T M + R, q = M^T e using the block-lower-triangular structure of M (stage j's
        # inputs only act on x_{i+1}, i >= j): upper block triangle, one small product per stage
        # (small enough that OpenBLAS stays single-threaded: its threads spin on a 2-core machine)
        H = np.zeros((self.nu, self.nu))
        q = np.empty(self.nu)
        for j in range(N):
            Mj = M[j * nw:]
            c = slice(j * nus, (j + 1) * nus)
            H[:(j + 1) * nus, c] = Mj[:, :(j + 1) * nus].T @ Mj[:, c]
            q[c] = e[j * nw:] @ Mj[:, c]
        H[np.diag_indices_from(H)] += self._Rbar               # upper triangle only (OSQP's P)
        if self.use_box:
            q.reshape(N, self.nus)[:, :6] -= self._S6 * np.asarray(sd.F_h_ref)
        C, lo, hi = self._stage_constraints(sd, tau_offset)
        self._xf, self._Su = xf, Su
        return H, q, C, lo, hi

    def _expand(self, z):
        U = np.zeros((self.N, NU))
        U[:, self._ic] = z.reshape(self.N, self.nus)
        return U

    def predict(self, U):
        """Predicted states x_1..x_N (N, 27) of the last build for inputs U (N, 16)."""
        X = self._xf.copy()
        z = np.asarray(U)[:, self._ic].ravel()
        X[:, :24] += self._Su.reshape(self.N * 24, self.nu).dot(z).reshape(self.N, 24)
        return X

    # ------------------------------------------------------------------ solve
    def solve(self, x0, sd: StageData, *, I_c_world: np.ndarray, tau_offset=None):
        """Build from the current state and solve; returns (U (N, 16) or None, status 0 ok / 1 failed)."""
        t0 = time.perf_counter()
        H, q, C, lo, hi = self.build(x0, sd, I_c_world=I_c_world, tau_offset=tau_offset)
        Px = H.ravel()[self._P_flat]
        Ax = C[:, self._As_r, self._As_c].ravel()
        lo, hi = lo[:, self._ir].ravel(), hi[:, self._ir].ravel()
        self._last = (H, q, C, lo, hi)
        t1 = time.perf_counter()
        try:
            if self.solver is None:
                P = sparse.csc_matrix((Px, self._P_rows, self._P_indptr), shape=(self.nu, self.nu))
                A = sparse.csc_matrix((Ax, self._A_rows, self._A_indptr), shape=(self.nc, self.nu))
                solver = osqp.OSQP()
                solver.setup(P=P, q=q, A=A, l=lo, u=hi, **dict(self.settings, polishing=False))
                self.solver, self._polishing = solver, False
            else:
                self.solver.update(q=q, l=lo, u=hi, Px=Px, Ax=Ax)
                # polish only when the previous solution had active constraints: OSQP prints
                # "Polishing not needed" to stdout for every solve without (standing)
                pol = bool(self.settings["polishing"]) and self.prev_ok and \
                    bool(np.any(np.abs(self.prev_y) > 1e-7))
                if pol != self._polishing:
                    self.solver.update_settings(polishing=pol)
                    self._polishing = pol
                if self.prev_ok:
                    # shift the previous solution by one stage (primal and dual)
                    x = self.prev_x.reshape(self.N, self.nus)
                    y = self.prev_y.reshape(self.N, self.ncs)
                    self.solver.warm_start(x=np.concatenate([x[1:].ravel(), x[-1]]),
                                           y=np.concatenate([y[1:].ravel(), y[-1]]))
            res = self.solver.solve(raise_error=False)
            st = res.info.status_val
            ok = st in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE) \
                and res.x is not None and np.all(np.isfinite(res.x))
            self.last_status = res.info.status
            self.last_iter = res.info.iter
        except osqp.OSQPException as exc:    # invalid data (e.g. l > u): a failed solve
            ok = False
            self.last_status, self.last_iter = f"data error {exc}", 0
        U = None
        if ok:
            self.prev_x, self.prev_y = res.x.copy(), res.y.copy()
            U = self._expand(res.x)
        return self._finish(U, t0, t1)

    def qp_matrices(self):
        """Last QP (dense H, q, dense constraint matrix (nc, nu), l, u) over the QP's variables."""
        H, q, C, lo, hi = self._last
        H = np.triu(H) + np.triu(H, 1).T
        Cd = np.zeros((self.nc, self.nu))
        blk = C[:, self._ir][:, :, self._ic]
        for i in range(self.N):
            Cd[i * self.ncs:(i + 1) * self.ncs, i * self.nus:(i + 1) * self.nus] = blk[i]
        return H, q, Cd, lo, hi

    def objective(self, U):
        """QP objective (up to a constant) of inputs U (N, 16) for the last build."""
        H, q = self.qp_matrices()[:2]
        z = np.asarray(U)[:, self._ic].ravel()
        return 0.5 * z @ H @ z + q @ z


class LocoManipMPC(_MpcBase):
    """Banded MPC (the controller's). ``solve(x0, sd, I_c_world=, tau_offset=) -> (U, status)``.

    Same QP as :class:`CondensedLocoManipMPC` (same model, cost and feasible set), written with
    the predicted state deviations as variables so that P is constant and the KKT matrix banded;
    see the module docstring. Without the box (``use_box=False``) the hand inputs, the box states
    and their rows are left out; U still has 16 columns (hands 0). ``last_iter`` counts the ADMM
    iterations of both passes; ``last_polished`` tells whether the returned solution is polished.
    """

    def __init__(self, p: MpcParams, *, box_mass: float, box_h: float, mu_ground: float,
                 box_inertia: np.ndarray, use_box: bool = True, osqp_settings: dict | None = None,
                 dyn_scale: float = DYN_ROW_SCALE, ruiz_iter: int = RUIZ_ITER,
                 retry_eps_rel: float | None = RETRY_EPS_REL):
        super().__init__(p, box_mass=box_mass, box_h=box_h, mu_ground=mu_ground,
                         box_inertia=box_inertia, use_box=use_box)
        N = self.N
        self._init_args = (p, dict(box_mass=box_mass, box_h=box_h, mu_ground=mu_ground,
                                   box_inertia=box_inertia, use_box=use_box))
        self.settings = dict(OSQP_SETTINGS, **(osqp_settings or {}))
        self.dyn_scale, self.ruiz_iter = float(dyn_scale), int(ruiz_iter)
        self.retry_eps_rel = retry_eps_rel
        self.last_polished = True             # (so that the first update may retry)
        f = self.dyn_scale
        self._ic = ic = np.arange(NU) if use_box else np.arange(6, NU)
        self._rows = rows = _BANDED_ROWS_BOX if use_box else _BANDED_ROWS_NOBOX
        nus, ncs = len(ic), len(rows)
        rpos = {r: k for k, r in enumerate(rows)}              # 57-row index -> banded stage row
        cpos = {c: k for k, c in enumerate(ic)}                # input index -> QP column
        # state deviations kept as variables: those the cost sees (Q > 0) or that feed one through
        # an integrator block, among those the inputs can move (v_o,z has no input: it stays 0)
        Bp = self._vel_input_pattern()[:, ic]                  # (12, nus) structural nonzeros
        live = np.zeros(24, bool)
        live[_VEL_ROWS] = Bp.any(axis=1)
        for rs, cs in _INTEGRATORS:
            live[rs] = live[cs].any()
        need = self.Qd[:24] > 0
        for rs, cs in _INTEGRATORS:
            if need[rs].any():
                need[cs] = True
        d = np.flatnonzero(live & need)
        nd = len(d)
        kpos = {s: k for k, s in enumerate(d)}
        nv, nrl = nus + nd, ncs + nd
        self._d = d
        self.nus, self.ncs, self.nd, self.nv, self.nrl = nus, ncs, nd, nv, nrl
        self.nu = N * nus                     # inputs (as in the condensed QP)
        self.nz, self.nc = N * nv, N * nrl    # QP variables and rows
        # local pattern of one stage: rows [stage rows (ncs), dynamics rows (nd)],
        # columns [u_i (nus), d_{i+1} (nd), d_i (nd)] (d_i: the previous stage's state columns)
        M = np.zeros((nrl, nus + 2 * nd), bool)
        M[:ncs, :nus] = self._mask_s[np.ix_(rows, ic)]
        V = np.zeros((N, nrl, nus + 2 * nd))                   # values, same layout
        V[:, :ncs, :nus] = self._C0[np.ix_(rows, ic)]          # constant stage-row entries
        m, dt = p.mass, p.dt
        ir_, ic_, i_s, i_c = [], [], [], []
        for k, s in enumerate(d):
            r = ncs + k
            M[r, nus + k] = M[r, nv + k] = True
            V[:, r, nus + k], V[:, r, nv + k] = f, -f
            if s in _VEL_OF:
                M[r, :nus] = Bp[_VEL_OF[s]]
            for rs, cs in _INTEGRATORS:
                if rs.start <= s < rs.stop:
                    for c in range(cs.start, cs.stop):
                        if c in kpos:      # a dropped velocity state is 0: so is its entry
                            M[r, nv + kpos[c]] = True
                            ir_ += [r]
                            ic_ += [nv + kpos[c]]
                            i_s += [s]
                            i_c += [c]
        # constant input entries of the dynamics rows: v_c <- forces (1/m), v_o <- hands (D/m_o)
        for a in range(3):
            if a + 9 in kpos:
                for k in range(4):
                    if 3 * k + a in cpos:
                        V[:, ncs + kpos[a + 9], cpos[3 * k + a]] = -f * dt * (-1.0 if k < 2 else 1.0) / m
            if use_box and a < 2 and a + 21 in kpos:
                for n in range(2):
                    V[:, ncs + kpos[a + 21], cpos[3 * n + a]] = -f * dt / self.m_o
        self._int = (np.array(ir_, int), np.array(ic_, int), np.array(i_s, int), np.array(i_c, int))
        self._wc = ncs + np.array([kpos[s] for s in range(6, 9)])          # omega_c rows
        self._wo = ncs + np.array([kpos[s] for s in range(18, 21) if s in kpos], int)
        self._wo_s = np.array([s - 18 for s in range(18, 21) if s in kpos], int)
        self._vo_rows = [ncs + kpos[s] if s in kpos else None for s in (21, 22)]   # v_o,x, v_o,y
        # varying stage-row entries: leg torque rows (forces: -J^T, moments: -(J_w^T L_f)),
        # hand box-frame rows (Rz(yaw_o)^T), arm torque rows (J^T)
        self._leg = [(rpos[R_TAU + 5 * k], cpos[U_F[k]], cpos[U_M[k]]) for k in range(2)]
        if use_box:
            self._hand = [(rpos[R_HAND + 4 * n], cpos[U_H[n]], rpos[R_TAU + 10 + 3 * n]) for n in range(2)]
        # global CSC pattern; each nonzero is read from V[stage, local row, local column]
        lr, lc = np.nonzero(M)
        st = np.repeat(np.arange(N), len(lr))
        lr, lc = np.tile(lr, N), np.tile(lc, N)
        keep = ~((st == 0) & (lc >= nv))                       # stage 0: x_0 is data, not a variable
        st, lr, lc = st[keep], lr[keep], lc[keep]
        grow = st * nrl + lr
        gcol = np.where(lc < nv, st * nv + lc, (st - 1) * nv + nus + (lc - nv))
        o = np.lexsort((grow, gcol))
        self._A_flat = np.ravel_multi_index((st[o], lr[o], lc[o]), V.shape)
        self._A_rows = grow[o]
        self._A_cols = gcol[o]
        self._A_indptr = np.concatenate([[0], np.cumsum(np.bincount(gcol[o], minlength=self.nz))])
        self._V = V
        # bounds: per foot, the rows [F_z bound, 8 foot rows] in stance and in swing (a swing foot's
        # inputs fixed at 0 through F_z = 0 and one row each of pyramid x, y, CoP, torsion; the
        # other four left free, so no redundant active rows); per hand [4 box-frame rows] on / off
        # (f_x = f_y = 0 and f_z - mu f_x = 0: the hand force is 0)
        self._foot_rows = [np.array([rpos[U_F[k] + 2]] + [rpos[R_FOOT + 8 * k + j] for j in range(8)])
                           for k in range(2)]
        if use_box:
            self._hand_rows = [np.array([rpos[R_HAND + 4 * n + j] for j in range(4)]) for n in range(2)]
        is_tau = (rows >= R_TAU) & (rows < R_TAU + 16)
        self._tau_rows = np.array([rpos[r] for r in rows[is_tau]])
        self._tau_idx = rows[is_tau] - R_TAU
        self._tip_row = rpos[R_TIP] if use_box else None
        self._lo = np.zeros((N, nrl))
        self._hi = np.zeros((N, nrl))
        self._q = np.zeros((N, nv))
        # P = diag(R per input, Q per kept state), constant: never updated
        self._Pdiag = np.tile(np.concatenate([np.maximum(self.Rd[ic], 1e-8), self.Qd[d]]), N)
        self._S6 = np.tile(self.p.S, 2)
        self._scale = None
        self._cond = None
        self.prev_U = None
        self.prev_y = None

    def _vel_input_pattern(self):
        """(12, NU) bool: structural nonzeros of the velocity rows of B (see _vel_input_matrix)."""
        B = np.zeros((12, NU), bool)
        B[0:3] = True                                          # omega_c: every input
        for k in range(4):
            B[3:6, 3 * k:3 * k + 3] |= np.eye(3, dtype=bool)   # v_c: the four forces
        if self.use_box:
            B[6:9, 0:6] = True                                 # omega_o: hand forces
            for n in range(2):
                B[9:11, 3 * n:3 * n + 2] |= np.eye(2, dtype=bool)   # v_o: D = diag(1, 1, 0)
                if self.p.box_normal_friction:
                    B[9:11, 3 * n + 2] = True                        # v_o <- F_z (friction)
        return B

    # ------------------------------------------------------------------ build
    def build(self, x0, sd: StageData, *, I_c_world, tau_offset=None):
        """Banded QP data, unscaled: (Ax in the fixed CSC pattern, q, l, u); P is the constant diagonal."""
        p, dt, f = self.p, self.p.dt, self.dyn_scale
        V = self._V
        I_inv = np.linalg.inv(I_c_world)
        A = np.asarray(sd.A, float)                            # (N, 27, 27)
        # dynamics rows: omega_c <- all inputs, omega_o <- hands (the constant ones are preset)
        fd = -f * dt
        IKh = I_inv @ skew_batch(sd.r_h)                       # (N, 2, 3, 3)
        IKf = I_inv @ skew_batch(sd.r_f)
        yf = np.asarray(sd.foot_yaw, float)
        sy, cy = np.sin(yf), np.cos(yf)
        wc = V[:, self._wc]                                    # (N, 3, cols) copy
        for k in range(2):
            _, cf, cm = self._leg[k]
            wc[:, :, cf:cf + 3] = IKf[:, k] * fd
            # I^-1 L_f, L_f = [[-sin, 0], [cos, 0], [0, 1]]
            wc[:, :, cm] = (I_inv[:, 1][None] * cy[:, k, None] - I_inv[:, 0][None] * sy[:, k, None]) * fd
            wc[:, :, cm + 1] = I_inv[:, 2][None] * fd
        if self.use_box:
            IKo = self.I_o_inv @ skew_batch(sd.r_ho)
            for n in range(2):
                _, ch, _ = self._hand[n]
                wc[:, :, ch:ch + 3] = IKh[:, n] * -fd
                V[:, self._wo, ch:ch + 3] = IKo[:, n][:, self._wo_s] * fd
            if p.box_normal_friction:
                ff = self._friction_fz(sd) * fd                # (N, 2)
                for n in range(2):
                    for a, r in enumerate(self._vo_rows):
                        if r is not None:
                            V[:, r, self._hand[n][1] + 2] = ff[:, a]
        V[:, self._wc] = wc
        ir_, ic_, i_s, i_c = self._int
        V[:, ir_, ic_] = A[:, i_s, i_c] * fd                   # integrator blocks (S^-1, identity)
        # stage rows: leg torque rows -(J^T [F; L_f M]), hand box-frame rows, arm torque rows
        J_leg, J_arm = np.asarray(sd.J_leg, float), np.asarray(sd.J_arm, float)
        for k in range(2):
            r, cf, cm = self._leg[k]
            Jw = J_leg[k, 3:]
            V[:, r:r + 5, cf:cf + 3] = -J_leg[k, :3].T
            V[:, r:r + 5, cm] = sy[:, k, None] * Jw[0] - cy[:, k, None] * Jw[1]
            V[:, r:r + 5, cm + 1] = -Jw[2]
        if self.use_box:
            H4 = self._hand_rows_box_frame(sd)
            coef, tip_hi = self._tip(sd)
            for n in range(2):
                rh, ch, rt = self._hand[n]
                V[:, rh:rh + 4, ch:ch + 3] = H4
                V[:, rt:rt + 3, ch:ch + 3] = J_arm[n].T
                V[:, self._tip_row, ch:ch + 3] = coef[:, n]
        Ax = V.ravel()[self._A_flat]
        # bounds (dynamics rows 0)
        L, Hh = self._lo, self._hi
        inf = np.inf
        st = np.asarray(sd.stance, bool)
        f_st_lo = np.array([p.f_foot_min, -inf, 0, -inf, 0, 0, -inf, 0, -inf])
        f_st_hi = np.array([p.f_foot_max, 0, inf, 0, inf, inf, 0, inf, 0])
        f_sw_lo = np.array([0.0, 0, -inf, 0, -inf, 0, -inf, 0, -inf])
        f_sw_hi = np.array([0.0, 0, inf, 0, inf, 0, inf, 0, inf])
        for k in range(2):
            s_ = st[:, k, None]
            L[:, self._foot_rows[k]] = np.where(s_, f_st_lo, f_sw_lo)
            Hh[:, self._foot_rows[k]] = np.where(s_, f_st_hi, f_sw_hi)
        if self.use_box:
            on = np.asarray(sd.hand_on, bool)
            h_on_lo, h_on_hi = np.array([p.f_hand_min, 0, -inf, 0]), np.array([p.f_hand_max, 0, 0, inf])
            h_off_lo, h_off_hi = np.array([0.0, 0, 0, -inf]), np.array([0.0, 0, 0, inf])
            for n in range(2):
                o_ = on[:, n, None]
                L[:, self._hand_rows[n]] = np.where(o_, h_on_lo, h_off_lo)
                Hh[:, self._hand_rows[n]] = np.where(o_, h_on_hi, h_off_hi)
        tmax = (self.tau_max * p.tau_margin)[self._tau_idx]
        tau_off = 0.0 if tau_offset is None else np.asarray(tau_offset, float)[self._tau_idx]
        L[:, self._tau_rows] = -tmax - tau_off
        Hh[:, self._tau_rows] = tmax - tau_off
        if self.use_box:
            L[:, self._tip_row] = -inf
            Hh[:, self._tip_row] = tip_hi
        xf = free_response(x0, A, dt)
        d, q = self._d, self._q
        q[:, self.nus:] = self.Qd[d] * (xf[:, d] - sd.x_ref[:, d])
        if self.use_box:
            q[:, :6] = -self._S6 * np.asarray(sd.F_h_ref)
        self._xf, self._Ad, self._I_inv = xf, A, I_inv
        return Ax, q.ravel(), L.ravel(), Hh.ravel()

    def _equilibrate(self, Ax):
        """Fixed scaling (D variables, E rows, c cost) from the first QP: modified Ruiz on the KKT
        matrix [P A^T; A 0] as OSQP's own, but the cost scale from P alone (see OSQP_SETTINGS)."""
        P = self._Pdiag.copy()
        # (a non-finite entry counts as 0 here: the scaling stays finite, the solve itself fails)
        A = sparse.csc_matrix((np.nan_to_num(np.abs(Ax), nan=0.0, posinf=0.0), self._A_rows,
                               self._A_indptr), shape=(self.nc, self.nz))
        D, E, c = np.ones(self.nz), np.ones(self.nc), 1.0

        def lim(v):
            v = np.where(v < 1e-4, 1.0, v)
            return np.clip(v, 1e-4, 1e4)
        for _ in range(self.ruiz_iter):
            Dt = 1.0 / np.sqrt(lim(np.maximum(P, A.max(axis=0).toarray().ravel())))
            Et = 1.0 / np.sqrt(lim(A.max(axis=1).toarray().ravel()))
            P *= Dt * Dt
            A = sparse.diags(Et) @ A @ sparse.diags(Dt)
            D *= Dt
            E *= Et
            ct = 1.0 / float(lim(np.array([P.mean()]))[0])
            P *= ct
            c *= ct
        self._scale = (D, E, c, E[self._A_rows] * D[self._A_cols])

    def _expand(self, z):
        U = np.zeros((self.N, NU))
        U[:, self._ic] = z.reshape(self.N, self.nus)
        return U

    def predict(self, U):
        """Predicted states x_1..x_N (N, 27) of the last build for inputs U (N, 16) (the model's
        recursion on the deviations from the free response, all 24 u-dependent rows)."""
        U = np.asarray(U, float)
        Bv = self._vel_input_matrix(self._last_args[1], self._I_inv)
        X = self._xf.copy()
        dx = np.zeros(24)
        for i in range(self.N):
            if i > 0:
                inc = [self.p.dt * self._Ad[i][rs, cs] @ dx[cs] for rs, cs in _INTEGRATORS]
                for (rs, _), v in zip(_INTEGRATORS, inc):
                    dx[rs] += v
            dx[_VEL_ROWS] += Bv[i] @ U[i]
            X[i, :24] += dx
        return X

    # ------------------------------------------------------------------ solve
    def solve(self, x0, sd: StageData, *, I_c_world: np.ndarray, tau_offset=None):
        """Build from the current state and solve; returns (U (N, 16) or None, status 0 ok / 1 failed)."""
        t0 = time.perf_counter()
        Ax, q, lo, hi = self.build(x0, sd, I_c_world=I_c_world, tau_offset=tau_offset)
        self._last_args = (x0, sd, I_c_world, tau_offset)
        if self._scale is None:
            self._equilibrate(Ax)
        D, E, c, fA = self._scale
        Ax, q, lo, hi = Ax * fA, (c * D) * q, E * lo, E * hi
        t1 = time.perf_counter()
        try:
            if self.solver is None:
                P = sparse.diags(c * D * D * self._Pdiag, format="csc")
                A = sparse.csc_matrix((Ax, self._A_rows, self._A_indptr), shape=(self.nc, self.nz))
                solver = osqp.OSQP()
                solver.setup(P=P, q=q, A=A, l=lo, u=hi, **self.settings)
                self.solver = solver
            else:
                self.solver.update(q=q, l=lo, u=hi, Ax=Ax)
                if self.prev_ok:
                    # shift the previous solution by one stage (primal and dual), scaled
                    x = self.prev_x.reshape(self.N, self.nv)
                    y = self.prev_y.reshape(self.N, self.nrl)
                    self.solver.warm_start(x=np.concatenate([x[1:].ravel(), x[-1]]) / D,
                                           y=np.concatenate([y[1:].ravel(), y[-1]]) * (c / E))
            res = self.solver.solve(raise_error=False)
            n_iter = res.info.iter
            prev_polished, self.last_polished = self.last_polished, res.info.status_polish == 1
            if self.retry_eps_rel and self.settings["polishing"] and not self.last_polished \
                    and prev_polished and res.info.status_val == osqp.SolverStatus.OSQP_SOLVED:
                # polishing failed (active set not found yet): go on from the current iterate
                # (OSQP warm-starts from it) at the tighter tolerance, and polish again; not
                # after an update that ended unpolished (push_turn: polishing fails at any eps,
                # the second pass would cost ~1 ms for nothing)
                self.solver.update_settings(eps_rel=self.retry_eps_rel)
                res = self.solver.solve(raise_error=False)
                self.solver.update_settings(eps_rel=self.settings["eps_rel"])
                n_iter += res.info.iter
                self.last_polished = res.info.status_polish == 1
            st = res.info.status_val
            ok = st in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE) \
                and res.x is not None and np.all(np.isfinite(res.x))
            self.last_status = res.info.status
            self.last_iter = n_iter
        except osqp.OSQPException as exc:    # invalid data (e.g. l > u): a failed solve
            ok = False
            self.last_status, self.last_iter = f"data error {exc}", 0
        U = None
        if ok:
            self.prev_x, self.prev_y = res.x * D, res.y * (E / c)
            U = self._expand(self.prev_x.reshape(self.N, self.nv)[:, :self.nus].ravel())
        return self._finish(U, t0, t1)

    # ------------------------------------------------------------------ the same QP, condensed
    def condensed(self):
        """The last QP in condensed form (a :class:`CondensedLocoManipMPC` built from the same
        inputs, not solved): for the qpOASES comparison (bench) and the tests."""
        if self._cond is None:
            p, kw = self._init_args
            self._cond = CondensedLocoManipMPC(p, **kw)
        x0, sd, I_c, tau = self._last_args
        c = self._cond
        H, q, C, lo, hi = c.build(x0, sd, I_c_world=I_c, tau_offset=tau)
        c._last = (H, q, C, lo[:, c._ir].ravel(), hi[:, c._ir].ravel())
        return c

    def qp_matrices(self):
        """Last QP, condensed (dense H, q, dense constraint matrix (N*57, nu), l, u) over the inputs."""
        return self.condensed().qp_matrices()

    def objective(self, U):
        """QP objective (up to a constant) of inputs U (N, 16) for the last build."""
        return self.condensed().objective(U)


class SparseLocoManipMPC(_MpcBase):
    """Previous sparse formulation (reference only): z = [x_1..x_N, u_0..u_{N-1}], per-stage loops.

    Same model, cost and stage constraints, written independently of the condensed builder
    (explicit dynamics rows), so the condensation can be checked against it.
    """

    def __init__(self, p: MpcParams, *, box_mass: float, box_h: float, mu_ground: float,
                 box_inertia: np.ndarray, use_box: bool = True, osqp_settings: dict | None = None):
        super().__init__(p, box_mass=box_mass, box_h=box_h, mu_ground=mu_ground,
                         box_inertia=box_inertia, use_box=use_box)
        N = self.N
        self.settings = dict(verbose=False, warm_starting=True, polishing=False, eps_abs=1e-3,
                             eps_rel=1e-3, max_iter=4000, scaling=25, adaptive_rho=True,
                             check_termination=10)
        self.settings.update(osqp_settings or {})
        self.nz = N * (NX + NU)
        self.n_dyn = N * NX
        self.nc = self.n_dyn + N * ROWS_PER_STAGE
        self.W = np.zeros((self.nc, self.nz))
        self.mask = np.zeros((self.nc, self.nz), bool)
        self.l = np.zeros(self.nc)
        self.u = np.zeros(self.nc)
        pd = np.concatenate([np.tile(self.Qd, N), np.tile(self.Rd, N)])
        self.Pdiag = np.maximum(pd, 1e-8)  # tiny regulariser: keeps P positive definite
        self._build_pattern()
        cols, rows = np.nonzero(self.mask.T)
        self._rows, self._cols = rows, cols
        counts = np.bincount(cols, minlength=self.nz)
        self._indptr = np.concatenate([[0], np.cumsum(counts)])
        self._A_shape = (self.nc, self.nz)
        self.prev_z = None

    def xi(self, i):  # x_{i+1} columns, i = 0..N-1
        return slice(i * NX, (i + 1) * NX)

    def ui(self, i):
        o = self.n_dyn + i * NU
        return slice(o, o + NU)

    def _blk(self, r, c, M, const):
        M = np.atleast_2d(M)
        if const:
            self.W[r:r + M.shape[0], c:c + M.shape[1]] = M
        self.mask[r:r + M.shape[0], c:c + M.shape[1]] = True

    def _build_pattern(self):
        N = self.N
        ones3 = np.ones((3, 3))
        for i in range(N):
            r = i * NX
            self._blk(r, self.xi(i).start, np.eye(NX), True)
            if i > 0:
                c = self.xi(i - 1).start
                self._blk(r, c, -np.eye(NX), True)
                for (rs, cs) in ((TH_C, W_C), (TH_O, W_O)):
                    self._blk(r + rs.start, c + cs.start, ones3, False)
                for (rs, cs) in ((P_C, V_C), (P_O, V_O), (V_C, G)):
                    self._blk(r + rs.start, c + cs.start, np.eye(3), False)
                self._blk(r + W_O.start, c + G.start + 2, np.ones((3, 1)), False)
                self._blk(r + V_O.start, c + G.start + 2, np.ones((3, 1)), False)
            cu = self.ui(i).start
            self._blk(r + W_C.start, cu, np.ones((3, NU)), False)
            for k in range(4):
                self._blk(r + V_C.start, cu + 3 * k, np.eye(3), False)
            self._blk(r + W_O.start, cu, np.ones((3, 6)), False)
            for k in range(2):
                self._blk(r + V_O.start, cu + 3 * k, np.ones((3, 3)), False)
        # stage constraint rows: the same pattern as the condensed blocks
        for i in range(N):
            r = self.n_dyn + i * ROWS_PER_STAGE
            self.mask[r:r + ROWS_PER_STAGE, self.ui(i)] = self._mask_s

    def _fill(self, x0, sd: StageData):
        p, N, W, dt = self.p, self.N, self.W, self.p.dt
        l, u = self.l, self.u
        m = p.mass
        mu_f = p.mu_foot * math.sqrt(2) / 2
        mu_h = self._mu_h
        I_inv = self.I_c_inv
        for i in range(N):
            r = i * NX
            Ai = sd.A[i]
            if i == 0:
                b = (np.eye(NX) + Ai * dt) @ x0
                l[r:r + NX] = b
                u[r:r + NX] = b
            else:
                c = self.xi(i - 1).start
                W[r + 0:r + 3, c + 6:c + 9] = -Ai[TH_C, W_C] * dt
                W[r + 12:r + 15, c + 18:c + 21] = -Ai[TH_O, W_O] * dt
                for (rs, cs) in ((P_C, V_C), (P_O, V_O), (V_C, G)):
                    W[r + rs.start:r + rs.stop, c + cs.start:c + cs.stop] = -Ai[rs, cs] * dt
                W[r + 18:r + 21, c + 26] = -Ai[W_O, 26] * dt
                W[r + 21:r + 24, c + 26] = -Ai[V_O, 26] * dt
                l[r:r + NX] = 0.0
                u[r:r + NX] = 0.0
            cu = self.ui(i).start
            Bw = np.zeros((3, NU))
            for n in range(2):
                Bw[:, 3 * n:3 * n + 3] = -I_inv @ skew(sd.r_h[i, n])
                Bw[:, 6 + 3 * n:9 + 3 * n] = I_inv @ skew(sd.r_f[i, n])
                Bw[:, 12 + 2 * n:14 + 2 * n] = I_inv @ Rz(sd.foot_yaw[i, n])[:, 1:3]
            W[r + 6:r + 9, cu:cu + NU] = -Bw * dt
            for k in range(4):
                W[r + 9:r + 12, cu + 3 * k:cu + 3 * k + 3] = -np.eye(3) * ((-1.0 if k < 2 else 1.0) * dt / m)
            if self.use_box:
                for n in range(2):
                    W[r + 18:r + 21, cu + 3 * n:cu + 3 * n + 3] = -self.I_o_inv @ skew(sd.r_ho[i, n]) * dt
                    W[r + 21:r + 24, cu + 3 * n:cu + 3 * n + 3] = -np.diag([1.0, 1.0, 0.0]) * dt / self.m_o
                    if p.box_normal_friction:
                        W[r + 21:r + 23, cu + 3 * n + 2] = -self._friction_fz(sd)[i] * dt
            r = self.n_dyn + i * ROWS_PER_STAGE
            lo = np.full(NU, -np.inf)
            hi = np.full(NU, np.inf)
            for mm in range(2):
                o = U_F[mm]
                if sd.stance[i, mm]:
                    lo[o + 2], hi[o + 2] = p.f_foot_min, p.f_foot_max
                else:
                    lo[o:o + 3] = hi[o:o + 3] = 0.0
                    lo[U_M[mm]:U_M[mm] + 2] = hi[U_M[mm]:U_M[mm] + 2] = 0.0
            for n in range(2):
                if not (self.use_box and sd.hand_on[i, n]):
                    lo[3 * n:3 * n + 3] = hi[3 * n:3 * n + 3] = 0.0
            W[r:r + NU, cu:cu + NU] = np.eye(NU)
            l[r:r + NU], u[r:r + NU] = lo, hi
            r += NU
            for mm in range(2):
                cf, cm = cu + U_F[mm], cu + U_M[mm]
                W[r:r + 4, cf:cf + 3] = [[1, 0, -mu_f], [1, 0, mu_f], [0, 1, -mu_f], [0, 1, mu_f]]
                l[r:r + 4] = [-np.inf, 0, -np.inf, 0]
                u[r:r + 4] = [0, np.inf, 0, np.inf]
                kt = p.torsion * mu_f
                W[r + 4:r + 8, cf + 2] = [p.toe, -p.heel, kt, -kt]
                W[r + 4:r + 8, cm:cm + 2] = [[1, 0], [1, 0], [0, 1], [0, 1]]
                l[r + 4:r + 8] = [0, -np.inf, 0, -np.inf]
                u[r + 4:r + 8] = [np.inf, 0, np.inf, 0]
                r += 8
            Rt = Rz(sd.box_yaw[i]).T
            for n in range(2):
                ch = cu + U_H[n]
                on = self.use_box and sd.hand_on[i, n]
                W[r:r + 4, ch:ch + 3] = np.array([Rt[0], Rt[1], Rt[2] - mu_h * Rt[0], Rt[2] + mu_h * Rt[0]])
                if on:
                    l[r:r + 4] = [p.f_hand_min, 0, -np.inf, 0]
                    u[r:r + 4] = [p.f_hand_max, 0, 0, np.inf]
                else:
                    l[r:r + 4] = -np.inf
                    u[r:r + 4] = np.inf
                r += 4
            tmax = self.tau_max * p.tau_margin
            for mm in range(2):
                J6 = sd.J_leg[mm]
                L = Rz(sd.foot_yaw[i, mm])[:, 1:3]
                W[r + 5 * mm:r + 5 * mm + 5, cu + U_F[mm]:cu + U_F[mm] + 3] = -J6[:3].T
                W[r + 5 * mm:r + 5 * mm + 5, cu + U_M[mm]:cu + U_M[mm] + 2] = -(J6[3:].T @ L)
            for n in range(2):
                W[r + 10 + 3 * n:r + 13 + 3 * n, cu + U_H[n]:cu + U_H[n] + 3] = sd.J_arm[n].T
            l[r:r + 16] = -tmax - self.tau_offset
            u[r:r + 16] = tmax - self.tau_offset
            r += 16
            # box tipping: sum_n z_n f_x,n + (l/2 + a) F_z,n <= a m_o g (written out per hand)
            l[r], u[r] = -np.inf, np.inf
            if p.box_tip_l is not None and self.use_box and any(sd.hand_on[i]):
                bl = float(p.box_tip_l)
                a = (1.0 - p.box_tip_margin) * bl / 2
                for n in range(2):
                    zn = sd.r_ho[i, n, 2] + self.h_o / 2
                    W[r, cu + U_H[n]:cu + U_H[n] + 3] = [zn * Rt[0, 0], zn * Rt[0, 1], bl / 2 + a]
                u[r] = a * self.m_o * 9.81
        q = np.zeros(self.nz)
        for i in range(N):
            q[self.xi(i)] = -self.Qd * sd.x_ref[i]
            cu = self.ui(i).start
            q[cu:cu + 6] = -np.tile(self.p.S, 2) * sd.F_h_ref[i]
        return q

    def solve(self, x0, sd: StageData, *, I_c_world: np.ndarray, tau_offset=None):
        t0 = time.perf_counter()
        self.I_c_inv = np.linalg.inv(I_c_world)
        self.tau_offset = np.zeros(16) if tau_offset is None else np.asarray(tau_offset)
        q = self._fill(x0, sd)
        self._last_q = q
        Ax = self.W[self._rows, self._cols]
        if self.solver is None:
            P = sparse.diags(self.Pdiag, format="csc")
            A = sparse.csc_matrix((Ax.copy(), self._rows.copy(), self._indptr.copy()), shape=self._A_shape)
            self.solver = osqp.OSQP()
            self.solver.setup(P=P, q=q, A=A, l=self.l, u=self.u, **self.settings)
        else:
            self.solver.update(q=q, l=self.l, u=self.u, Ax=Ax)
        res = self.solver.solve(raise_error=False)
        st = res.info.status_val
        ok = st in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE) and \
            res.x is not None and np.all(np.isfinite(res.x))
        self.last_status = res.info.status
        self.last_iter = res.info.iter
        self.solve_s = time.perf_counter() - t0
        if not ok:
            self.n_fail += 1
            return None, 1
        self.prev_z = res.x.copy()
        return res.x[self.n_dyn:].reshape(self.N, NU).copy(), 0

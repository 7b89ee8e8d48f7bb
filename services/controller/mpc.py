"""Loco-manipulation MPC (paper "Humanoid Loco-manipulation MPC") as one sparse OSQP problem.

State (27): x = [Theta_c, p_c, omega_c, v_c, Theta_o, p_o, omega_o, v_o, g]
  Theta = roll, pitch, yaw (ZYX); omega in world axes; g = (0, 0, -9.81) (constant state, so the
  gravity and the box's kinetic friction enter the linear model through A).
Input (16): u = [F_h1, F_h2, F_f1, F_f2, M_f1, M_f2]

Sign convention (differs from the paper, matches the protocol): ``F_h`` is the force BY the
hand ON the box; the robot receives ``-F_h``. ``F_f`` is the ground reaction on the robot at
the foot site; ``M_f = (M_y, M_z)`` are moments about the foot's yaw-aligned y axis and world z
(equal to world y, z when the foot yaw is 0): the world moment is ``L_f M_f`` with
``L_f = Rz(yaw_f)[:, 1:3]`` (the paper's ``L`` for a yawed foot).

Continuous model (forward Euler, x[i+1] = (I + A dt) x[i] + B dt u[i]):
  robot: dTheta = S^-1(Theta) omega_c, dp_c = v_c,
         I_c domega_c = sum r_h x (-F_h) + sum r_f x F_f + sum L_f M_f,
         m dv_c = -sum F_h + sum F_f + m g
  box:   dTheta_o = S^-1(Theta_o) omega_o, dp_o = v_o,
         I_o domega_o = sum r_ho x F_h + (h/2) mu_g m_o g_z (sin psi_o, -cos psi_o, 0),
         m_o dv_o = D sum F_h + mu_g m_o g_z R_oz e_x,   D = diag(1, 1, 0)
  (the paper's A_o^g friction terms: kinetic friction mu_g m_o g along -x of the box, its moment
  about the box CoM from the ground contact point, h/2 below).

Decision vector z = [x_1 .. x_N, u_0 .. u_{N-1}]. Cost (1/2 scaled): sum ||x_{i+1} - x_ref||_Q^2
+ ||u_f||_R^2 + ||F_h - F_h_ref||_S^2, all diagonal, so P is constant.

Constraints per stage (rows in this order, fixed sparsity; a swing foot or a hand that is not
in contact gets l = u = 0 on its inputs, so the structure never changes):
  16 input bounds; per foot: 4 inscribed-pyramid rows, 2 CoP rows (line foot,
  -toe Fz <= M_y <= heel Fz), 2 torsion rows; per hand (box frame, f = R_oz^T F):
  F_min <= f_x <= F_max, f_y = 0, |f_z| <= mu_h' f_x; 16 joint torque rows tau = J^T u
  (Jacobians at the current configuration).

The QP is set up once; every solve only updates q, l, u and Ax (values gathered from a dense
work matrix at the fixed nonzero positions), warm-started from the previous solution.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import osqp
from scipy import sparse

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

ROWS_PER_STAGE = 16 + 2 * 8 + 2 * 4 + 16


def skew(r):
    return np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])


def Rz(psi):
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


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
    tau_max: np.ndarray | None = None
    tau_margin: float = 0.85       # fraction of the motor limit left to the MPC inputs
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


class LocoManipMPC:
    def __init__(self, p: MpcParams, *, box_mass: float, box_h: float, mu_ground: float,
                 box_inertia: np.ndarray, use_box: bool = True):
        self.p = p
        N = p.horizon
        self.N = N
        self.m_o, self.h_o, self.mu_g = box_mass, box_h, mu_ground
        self.I_o_inv = np.linalg.inv(box_inertia)
        self.use_box = use_box
        self.nz = N * (NX + NU)
        self.n_dyn = N * NX
        self.nc = self.n_dyn + N * ROWS_PER_STAGE
        self.tau_max = np.asarray(p.tau_max if p.tau_max is not None else np.full(16, 33.5))
        self.W = np.zeros((self.nc, self.nz))
        self.mask = np.zeros((self.nc, self.nz), bool)
        self.l = np.zeros(self.nc)
        self.u = np.zeros(self.nc)
        Q = p.Q.copy()
        if not use_box:
            Q[12:24] = 0.0
        self.Qd = Q
        pd = np.concatenate([np.tile(Q, N), np.tile(np.concatenate([p.S, p.S, p.R]), N)])
        pd = np.maximum(pd, 1e-8)  # tiny regulariser: keeps P positive definite
        self.Pdiag = pd
        self._build_pattern()
        cols, rows = np.nonzero(self.mask.T)
        self._rows, self._cols = rows, cols
        counts = np.bincount(cols, minlength=self.nz)
        indptr = np.concatenate([[0], np.cumsum(counts)])
        self._A_shape = (self.nc, self.nz)
        self._indptr = indptr
        self.solver = None
        self.prev_z = None
        self.prev_ok = False
        self.n_fail = 0
        self.last_status = ""

    # -- helpers to address z
    def xi(self, i):  # x_{i+1} columns, i = 0..N-1
        return slice(i * NX, (i + 1) * NX)

    def ui(self, i):
        o = self.n_dyn + i * NU
        return slice(o, o + NU)

    def _blk(self, r, c, M, const):
        """Mark a block of nonzeros; ``const``: also store its (never changing) values."""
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
            # B blocks: omega_c and v_c rows from all inputs; box omega/v from hand forces
            self._blk(r + W_C.start, cu, np.ones((3, NU)), False)
            for k in range(4):
                self._blk(r + V_C.start, cu + 3 * k, np.eye(3), False)
            self._blk(r + W_O.start, cu, np.ones((3, 6)), False)
            for k in range(2):
                self._blk(r + V_O.start, cu + 3 * k, np.ones((3, 3)), False)
        # stage constraint rows
        for i in range(N):
            r = self.n_dyn + i * ROWS_PER_STAGE
            cu = self.ui(i).start
            self._blk(r, cu, np.eye(NU), False)
            r += NU
            for m in range(2):
                cf = cu + U_F[m]
                cm = cu + U_M[m]
                self._blk(r, cf, np.ones((4, 3)), False)   # friction pyramid (4 rows)
                self._blk(r + 4, cf + 2, np.ones((4, 1)), False)  # CoP, torsion: Fz column
                self._blk(r + 4, cm, np.ones((4, 2)), False)
                r += 8
            for n in range(2):
                ch = cu + U_H[n]
                self._blk(r, ch, np.ones((4, 3)), False)
                r += 4
            # torque rows: legs (5 each) from F_f (3) + M_f (2); arms (3 each) from F_h
            for m in range(2):
                self._blk(r + 5 * m, cu + U_F[m], np.ones((5, 3)), False)
                self._blk(r + 5 * m, cu + U_M[m], np.ones((5, 2)), False)
            for n in range(2):
                self._blk(r + 10 + 3 * n, cu + U_H[n], np.ones((3, 3)), False)

    # -- update the numbers
    def _fill(self, x0, sd: StageData):
        p, N, W, dt = self.p, self.N, self.W, self.p.dt
        l, u = self.l, self.u
        m = p.mass
        mu_f = p.mu_foot * math.sqrt(2) / 2
        mu_h = p.mu_hand * math.sqrt(2) / 2
        I_inv = self.I_c_inv
        for i in range(N):
            r = i * NX
            Ai = sd.A[i]
            if i == 0:
                Ad0 = np.eye(NX) + Ai * dt
                b = Ad0 @ x0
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
            # stage rows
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
                # CoP: M_y + toe Fz >= 0, M_y - heel Fz <= 0; torsion |Mz| <= k Fz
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
                    l[r:r + 4] = [-np.inf, -np.inf, -np.inf, -np.inf]
                    u[r:r + 4] = [np.inf, np.inf, np.inf, np.inf]
                r += 4
            # torques: legs tau = -J5^T [F; L_f M]; arms tau = J_h^T F_h
            tmax = self.tau_max * p.tau_margin
            for mm in range(2):
                J6 = sd.J_leg[mm]                      # (6, 5)
                L = Rz(sd.foot_yaw[i, mm])[:, 1:3]     # (3, 2)
                W[r + 5 * mm:r + 5 * mm + 5, cu + U_F[mm]:cu + U_F[mm] + 3] = -J6[:3].T
                W[r + 5 * mm:r + 5 * mm + 5, cu + U_M[mm]:cu + U_M[mm] + 2] = -(J6[3:].T @ L)
            for n in range(2):
                W[r + 10 + 3 * n:r + 13 + 3 * n, cu + U_H[n]:cu + U_H[n] + 3] = sd.J_arm[n].T
            l[r:r + 16] = -tmax - self.tau_offset
            u[r:r + 16] = tmax - self.tau_offset
        # linear cost
        q = np.zeros(self.nz)
        for i in range(N):
            q[self.xi(i)] = -self.Qd * sd.x_ref[i]
            cu = self.ui(i).start
            q[cu:cu + 6] = -np.tile(self.p.S, 2) * sd.F_h_ref[i]
        return q

    def solve(self, x0, sd: StageData, *, I_c_world: np.ndarray, tau_offset=None):
        """Solve; returns (u0 (16,), status int (0 ok, 1 fallback), message, U (N,16))."""
        t0 = time.perf_counter()
        self.I_c_inv = np.linalg.inv(I_c_world)
        self.tau_offset = np.zeros(16) if tau_offset is None else np.asarray(tau_offset)
        q = self._fill(x0, sd)
        self._last_q = q
        Ax = self.W[self._rows, self._cols]
        l, u = self.l, self.u
        if self.solver is None:
            P = sparse.diags(self.Pdiag, format="csc")
            A = sparse.csc_matrix((Ax.copy(), self._rows.copy(), self._indptr.copy()), shape=self._A_shape)
            self.solver = osqp.OSQP()
            self.solver.setup(P=P, q=q, A=A, l=l, u=u, verbose=False, warm_starting=True,
                              polishing=False, eps_abs=1e-3, eps_rel=1e-3, max_iter=4000, scaling=25,
                              adaptive_rho=True, check_termination=10)
        else:
            self.solver.update(q=q, l=l, u=u, Ax=Ax)
        res = self.solver.solve(raise_error=False)
        st = res.info.status_val
        ok = st in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE) and \
            res.x is not None and np.all(np.isfinite(res.x))
        self.last_status = res.info.status
        self.last_iter = res.info.iter
        self.last_build_s = 0.0
        if ok:
            z = res.x
            self.prev_z = z.copy()
            self.prev_ok = True
            U = z[self.n_dyn:].reshape(self.N, NU)
            status = 0
        else:
            self.n_fail += 1
            U = None
            status = 1
        self.solve_s = time.perf_counter() - t0
        return U, status

    def qp_matrices(self):
        """Current QP data (P, q-less): for the qpOASES comparison in bench.py."""
        Ax = self.W[self._rows, self._cols]
        A = sparse.csc_matrix((Ax, self._rows, self._indptr), shape=self._A_shape)
        P = sparse.diags(self.Pdiag, format="csc")
        return P, A, self.l.copy(), self.u.copy()

"""The controller's MPC QP: the model of :mod:`kinopush.controller.model` as a banded QP on OSQP.

Variables per stage i: [u_i, d_{i+1}], d = x - X_free the deviation of the predicted state from
the free response (model.free_response: zero inputs, with gravity, the box friction and the
constant accelerations c). So the dynamics rows
    f (d_{i+1} - d_i - dt K_i d_i,vel - dt B_i u_i) = 0      (d_0 = 0, f = DYN_ROW_SCALE)
have zero bounds and the affine terms drop out. Only the deviations that matter are variables:
those the cost weights or that feed one through an integrator block (K: S^-1 or identity), among
those the inputs can move. P = diag(R, Q) is constant, so an update changes only q, l, u and Ax,
and the KKT matrix is banded (refactorisation ~0.07 ms against ~1 ms for the dense block of the
condensed form). All entries come from the model's A, B and stage constraints, gathered into a
fixed CSC pattern with precomputed flat indices (the build loops only over the 10-step free
response). The condensed and sparse forms of the same QP are test oracles (tests/mpc_oracles.py).

Scaling: OSQP's own is off (scaling=0); the class equilibrates the QP once, on the first QP, with
OSQP's modified Ruiz iteration, except that the cost scale comes from P alone (OSQP's also uses
|q|_inf, which is Q times the tracking error and varies with the state: it loosened the dual
tolerance along the nearly flat directions of the paper's cost). Measurements and the solver
settings' history: services/kinopush/controller/RESULTS.md.

Status semantics of ``solve``: (U (N, NU), 0) when OSQP reports solved (or solved inaccurate)
with a finite solution; (None, 1) otherwise (infeasible, max_iter, non-finite, invalid data);
the caller (ControllerCore) then falls back (shifted previous solution or a static force
distribution). ``solve_s`` (build + solve) and ``build_s`` hold the last update's wall times.
"""
from __future__ import annotations

import time

import numpy as np
import osqp
from scipy import sparse

from .model import INTEGRATORS, NR, NU, NX, VEL_ROWS, BoxModel, MpcModel, MpcParams, StageData, free_response, rollout

#: OSQP settings: ADMM to eps_rel 1e-4, then polishing (an exact solve on the active set ADMM
#: found), so u_0 is the QP's optimum; when polishing fails ADMM goes on from its iterate to
#: eps_rel RETRY_EPS_REL and polishes again (not if the previous update ended unpolished). Exact
#: rather than close because the closed loop is chaotic: an inexact solver gives every run a
#: trajectory of its own (RESULTS.md).
OSQP_SETTINGS = dict(verbose=False, warm_starting=True, polishing=True, eps_abs=1e-5, eps_rel=1e-4,
                     max_iter=4000, scaling=0, adaptive_rho=True, check_termination=10,
                     check_dualgap=False)
#: scale of the dynamics rows before the equilibration: how hard ADMM holds the dynamics
DYN_ROW_SCALE = 1e4
RUIZ_ITER = 10
RETRY_EPS_REL = 1e-5

_VEL_OF = {int(s): k for k, s in enumerate(VEL_ROWS)}      # state -> row of B_vel


class LocoManipMPC:
    """Banded MPC. ``solve(x0, sd, I_c_world=, tau_offset=) -> (U (N, NU) or None, status)``."""

    def __init__(self, p: MpcParams, *, box: BoxModel | None, osqp_settings: dict | None = None,
                 dyn_scale: float = DYN_ROW_SCALE, ruiz_iter: int = RUIZ_ITER,
                 retry_eps_rel: float | None = RETRY_EPS_REL):
        self.model = mdl = MpcModel(p, box=box)
        self.p, self.N = p, p.horizon
        N = self.N
        self.settings = dict(OSQP_SETTINGS, **(osqp_settings or {}))
        self.dyn_scale, self.ruiz_iter, self.retry_eps_rel = float(dyn_scale), int(ruiz_iter), retry_eps_rel
        self.solver = None
        self.prev_ok = False
        self.prev_U = None
        self.n_fail = 0
        self.last_status, self.last_iter, self.last_polished = "", 0, True
        self.build_s = self.solve_s = 0.0
        f = self.dyn_scale
        ic, rows = mdl.inputs, mdl.rows
        self._ic, self._rows = ic, rows
        #: the input columns as a slice when they are contiguous (all, or the feet only)
        self._ic_cols = slice(int(ic[0]), int(ic[-1]) + 1) if np.array_equal(ic, np.arange(ic[0], ic[-1] + 1)) else ic
        nus, ncs = len(ic), len(rows)
        Bp = mdl.B_vel_pattern()[:, ic]                        # (12, nus)
        live = np.zeros(24, bool)
        live[VEL_ROWS] = Bp.any(axis=1)
        for rs, cs in INTEGRATORS:
            live[rs] = live[cs].any()
        need = mdl.Qd[:24] > 0
        for rs, cs in INTEGRATORS:
            if need[rs].any():
                need[cs] = True
        d = np.flatnonzero(live & need)
        nd = len(d)
        kpos = {int(s): k for k, s in enumerate(d)}
        nv, nrl = nus + nd, ncs + nd
        self._d, self.nus, self.ncs, self.nd, self.nv, self.nrl = d, nus, ncs, nd, nv, nrl
        self.nz, self.nc = N * nv, N * nrl
        # local stage pattern: rows [stage rows, dynamics rows]; columns [u_i, d_{i+1}, d_i]
        from .model import constraint_pattern
        M = np.zeros((nrl, nus + 2 * nd), bool)
        M[:ncs, :nus] = constraint_pattern()[np.ix_(rows, ic)]
        V = np.zeros((N, nrl, nus + 2 * nd))
        dyn_vel_r, dyn_vel_s = [], []
        ir_, ic_, i_s, i_c = [], [], [], []
        for k, s in enumerate(d):
            r = ncs + k
            M[r, nus + k] = M[r, nv + k] = True
            V[:, r, nus + k], V[:, r, nv + k] = f, -f
            if int(s) in _VEL_OF:
                M[r, :nus] = Bp[_VEL_OF[int(s)]]
                dyn_vel_r.append(r)
                dyn_vel_s.append(_VEL_OF[int(s)])
            for rs, cs in INTEGRATORS:
                if rs.start <= s < rs.stop:
                    for c in range(cs.start, cs.stop):
                        if c in kpos:      # a velocity deviation that is not a variable is 0
                            M[r, nv + kpos[c]] = True
                            ir_.append(r)
                            ic_.append(nv + kpos[c])
                            i_s.append(int(s))
                            i_c.append(c)
        r_v, s_v = np.array(dyn_vel_r, int), np.array(dyn_vel_s, int)
        ir_, ic_, i_s, i_c = np.array(ir_, int), np.array(ic_, int), np.array(i_s, int), np.array(i_c, int)
        lr, lc = np.nonzero(M)
        st = np.repeat(np.arange(N), len(lr))
        lr, lc = np.tile(lr, N), np.tile(lc, N)
        keep = ~((st == 0) & (lc >= nv))                       # stage 0: x_0 is data
        st, lr, lc = st[keep], lr[keep], lc[keep]
        grow = st * nrl + lr
        gcol = np.where(lc < nv, st * nv + lc, (st - 1) * nv + nus + (lc - nv))
        o = np.lexsort((grow, gcol))
        A_flat = np.ravel_multi_index((st[o], lr[o], lc[o]), V.shape)
        self._A_rows, self._A_cols = grow[o], gcol[o]
        self._A_indptr = np.concatenate([[0], np.cumsum(np.bincount(gcol[o], minlength=self.nz))])
        # the source of each Ax entry in V's layout: a constant (+-f), C[:, rows][:, :, ic], a Bv
        # row or an integrator entry of A; the build gathers straight from C, Bv and A
        src = np.full(V.shape, -1)
        kind = np.zeros(V.shape, np.int8)                      # 0 constant, 1 C, 2 Bv, 3 A
        n_ = np.arange(N)[:, None, None]
        src[:, :ncs, :nus] = n_ * (NR * NU) + (rows[:, None] * NU + ic[None, :])[None]
        kind[:, :ncs, :nus] = 1
        src[:, r_v, :nus] = n_ * (12 * NU) + (s_v[:, None] * NU + ic[None, :])[None]
        kind[:, r_v, :nus] = 2
        src[:, ir_, ic_] = np.arange(N)[:, None] * (NX * NX) + (i_s * NX + i_c)[None]
        kind[:, ir_, ic_] = 3
        src, kind = src.ravel()[A_flat], kind.ravel()[A_flat]
        self._Ax0 = V.ravel()[A_flat]                           # the constants, 0 elsewhere
        self._Ax0[kind != 0] = 0.0
        self._Ax_take = tuple((np.flatnonzero(kind == k), src[kind == k]) for k in (1, 2, 3))
        self._lo = np.zeros((N, nrl))
        self._hi = np.zeros((N, nrl))
        self._q = np.zeros((N, nv))
        self._Pdiag = np.tile(np.concatenate([np.maximum(mdl.Rd[ic], 1e-8), mdl.Qd[d]]), N)
        self._S6 = np.tile(p.S, 2)
        self._scale = None
        self._last = None

    # ------------------------------------------------------------------ build
    def build(self, x0, sd: StageData, *, I_c_world, tau_offset=None):
        """QP data, unscaled: (Ax in the fixed CSC pattern, q, l, u); P is the constant diagonal."""
        mdl, dt, f = self.model, self.p.dt, self.dyn_scale
        rows = self._rows
        I_inv = np.linalg.inv(I_c_world)
        A = mdl.A(sd)
        Bv = mdl.B_vel(sd, I_inv)
        C, lo, hi = mdl.constraints(sd, tau_offset)
        (pC, sC), (pB, sB), (pA, sA) = self._Ax_take
        Ax = self._Ax0.copy()
        Ax[pC] = C.ravel()[sC]
        Ax[pB] = -f * dt * Bv.ravel()[sB]
        Ax[pA] = -f * dt * A.ravel()[sA]
        self._lo[:, :self.ncs] = lo[:, rows]
        self._hi[:, :self.ncs] = hi[:, rows]
        xf = free_response(x0, A, dt, sd.c_acc)
        d, q = self._d, self._q
        q[:, self.nus:] = mdl.Qd[d] * (xf[:, d] - sd.x_ref[:, d])
        if mdl.use_box:
            q[:, :6] = -self._S6 * np.asarray(sd.F_h_ref)
        self._last = (x0, sd, A, Bv, C, lo, hi)
        return Ax, q.ravel(), self._lo.ravel(), self._hi.ravel()

    def _equilibrate(self, Ax):
        """Fixed scaling (D variables, E rows, c cost) from the first QP: modified Ruiz on the KKT
        matrix [P A^T; A 0] as OSQP's own, but the cost scale from P alone."""
        P = self._Pdiag.copy()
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
        # with the products the updates apply: Ax, q, the dual (scaled -> unscaled)
        self._scale = (D, E, c, E[self._A_rows] * D[self._A_cols], c * D, c / E, E / c)

    def _expand(self, z):
        U = np.zeros((self.N, NU))
        U[:, self._ic_cols] = z.reshape(self.N, self.nus)
        return U

    def stage0(self):
        """(A_0 (27, 27), B_0 (12, NU)) of the last build: the model's first stage."""
        return self._last[2][0], self._last[3][0]

    def predict(self, U):
        """Predicted states x_1..x_N (N, 27) of the last build for inputs U (N, NU)."""
        x0, sd, A, Bv = self._last[:4]
        return rollout(x0, A, Bv, np.asarray(U, float), self.p.dt, sd.c_acc)

    def qp(self):
        """The last QP, unscaled: (P (sparse), q, A (sparse), l, u) over [u_i, d_{i+1}]."""
        x0, sd = self._last[:2]
        Ax, q, lo, hi = self.build(x0, sd, I_c_world=self._I_c, tau_offset=self._tau_off)
        P = sparse.diags(self._Pdiag, format="csc")
        A = sparse.csc_matrix((Ax, self._A_rows, self._A_indptr), shape=(self.nc, self.nz))
        return P, q, A, lo, hi

    # ------------------------------------------------------------------ solve
    def solve(self, x0, sd: StageData, *, I_c_world: np.ndarray, tau_offset=None):
        """Build from the current state and solve; (U (N, NU) or None, status 0 ok / 1 failed)."""
        t0 = time.perf_counter()
        self._I_c, self._tau_off = I_c_world, tau_offset
        Ax, q, lo, hi = self.build(x0, sd, I_c_world=I_c_world, tau_offset=tau_offset)
        if self._scale is None:
            self._equilibrate(Ax)
        D, E, c, fA, cD, c_E, E_c = self._scale
        Ax, q, lo, hi = Ax * fA, cD * q, E * lo, E * hi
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
                    # the previous solution shifted by one stage (primal and dual), scaled
                    x = self.prev_x.reshape(self.N, self.nv)
                    y = self.prev_y.reshape(self.N, self.nrl)
                    self.solver.warm_start(x=np.concatenate([x[1:].ravel(), x[-1]]) / D,
                                           y=np.concatenate([y[1:].ravel(), y[-1]]) * c_E)
            res = self.solver.solve(raise_error=False)
            n_iter = res.info.iter
            prev_polished, self.last_polished = self.last_polished, res.info.status_polish == 1
            if self.retry_eps_rel and self.settings["polishing"] and not self.last_polished \
                    and prev_polished and res.info.status_val == osqp.SolverStatus.OSQP_SOLVED:
                # polishing failed (active set not found yet): go on from the iterate at the
                # tighter tolerance and polish again
                self.solver.update_settings(eps_rel=self.retry_eps_rel)
                res = self.solver.solve(raise_error=False)
                self.solver.update_settings(eps_rel=self.settings["eps_rel"])
                n_iter += res.info.iter
                self.last_polished = res.info.status_polish == 1
            st = res.info.status_val
            ok = st in (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE) \
                and res.x is not None and bool(np.isfinite(res.x).all())
            self.last_status, self.last_iter = res.info.status, n_iter
        except osqp.OSQPException as exc:    # invalid data (e.g. l > u): a failed solve
            ok = False
            self.last_status, self.last_iter = f"data error {exc}", 0
        U = None
        if ok:
            self.prev_x, self.prev_y = res.x * D, res.y * E_c
            U = self._expand(self.prev_x.reshape(self.N, self.nv)[:, :self.nus].ravel())
        self.prev_ok = U is not None
        if self.prev_ok:
            self.prev_U = U
        else:
            self.n_fail += 1
        self.build_s, self.solve_s = t1 - t0, time.perf_counter() - t0
        return U, 0 if self.prev_ok else 1


__all__ = ["LocoManipMPC", "MpcParams", "StageData", "BoxModel", "NX", "NU", "OSQP_SETTINGS"]

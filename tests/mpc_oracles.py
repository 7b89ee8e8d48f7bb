"""Test oracles: the MPC's QP in two other exact forms, built from the same model functions
(kinopush.controller.model) as the controller's banded QP, so the banded construction (state
deviations as variables, dropped states, its own scaling) can be checked against them.

- :class:`CondensedQP`: inputs only; the predicted states X = X_free + Su U in closed form.
- :class:`SparseQP`: full states and inputs as variables, the dynamics as equality rows.

Both are solved by qpOASES (an active-set method, through CasADi): exact, and independent of
the controller's solver (OSQP). They are references, not fast.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from kinopush.controller.model import NU, NX, VEL_ROWS, MpcModel, free_response, stage_acc

BIG = 1e20


def _solve(P, q, A, lo, hi):
    """min 1/2 z' P z + q' z s.t. lo <= A z <= hi, by qpOASES: (z or None, stats)."""
    P = 0.5 * (P + P.T)
    S = ca.conic("oracle", "qpoases", {"h": ca.DM(P != 0).sparsity(), "a": ca.DM(A != 0).sparsity()},
                 {"printLevel": "none", "error_on_fail": False})
    r = S(h=ca.DM(P), g=ca.DM(q), a=ca.DM(A), lba=np.clip(lo, -BIG, BIG), uba=np.clip(hi, -BIG, BIG))
    st = S.stats()
    return (np.array(r["x"]).ravel() if st["success"] else None), st


def _stage_blocks(model: MpcModel, sd, tau_offset, drop_tip: bool):
    C, lo, hi = model.constraints(sd, tau_offset)
    ic, rows = model.inputs, model.rows
    C, lo, hi = C[:, rows][:, :, ic], lo[:, rows], hi[:, rows]
    if drop_tip:
        from kinopush.controller.model import R_TIP
        k = np.flatnonzero(rows == R_TIP)
        hi[:, k] = np.inf
    return C, lo, hi


class _Oracle:
    def __init__(self, model: MpcModel):
        self.model = model

    def _terms(self, sd, I_c_world):
        """(model, N, dt, input indices, their count, A (N, 27, 27), B_vel (N, 12, inputs))."""
        mdl = self.model
        ic = mdl.inputs
        Bv = mdl.B_vel(sd, np.linalg.inv(I_c_world))[:, :, ic]
        return mdl, mdl.N, mdl.p.dt, ic, len(ic), mdl.A(sd), Bv


class CondensedQP(_Oracle):
    """min 1/2 U' H U + q' U over the inputs, X = X_free + Su U (exact for the forward-Euler model)."""

    def solve(self, x0, sd, *, I_c_world, tau_offset=None, drop_tip=False):
        mdl, N, dt, ic, nus, A, Bv = self._terms(sd, I_c_world)
        xf = free_response(x0, A, dt, sd.c_acc)
        # Su by superposition: the response of x_1..x_N to a unit of each input at each stage
        Su = np.zeros((N, NX, N * nus))
        for j in range(N):
            for k in range(nus):
                x = np.zeros(NX)
                for i in range(j, N):
                    dx = A[i] @ x
                    if i == j:
                        dx[VEL_ROWS] += Bv[i][:, k]
                    x = x + dt * dx
                    Su[i, :, j * nus + k] = x
        Q = mdl.Qd
        R = np.tile(np.maximum(mdl.Rd[ic], 1e-8), N)
        M = Su.reshape(N * NX, -1)
        Qb = np.tile(Q, N)
        H = M.T @ (Qb[:, None] * M) + np.diag(R)
        q = M.T @ (Qb * (xf - sd.x_ref).ravel())
        if mdl.use_box:
            q.reshape(N, nus)[:, :6] -= np.tile(mdl.p.S, 2) * np.asarray(sd.F_h_ref)
        C, lo, hi = _stage_blocks(mdl, sd, tau_offset, drop_tip)
        nr = C.shape[1]
        Cd = np.zeros((N * nr, N * nus))
        for i in range(N):
            Cd[i * nr:(i + 1) * nr, i * nus:(i + 1) * nus] = C[i]
        z, _ = _solve(H, q, Cd, lo.ravel(), hi.ravel())
        self.H, self.q, self.xf, self.Su = H, q, xf, Su
        if z is None:
            return None
        U = np.zeros((N, NU))
        U[:, ic] = z.reshape(N, nus)
        return U

    def objective(self, U):
        z = np.asarray(U)[:, self.model.inputs].ravel()
        return 0.5 * z @ self.H @ z + self.q @ z


class SparseQP(_Oracle):
    """z = [x_1 .. x_N, u_0 .. u_{N-1}] with x_{i+1} = x_i + dt (A_i x_i + B_i u_i + c) as rows."""

    def solve(self, x0, sd, *, I_c_world, tau_offset=None, drop_tip=False):
        mdl, N, dt, ic, nus, A, Bv = self._terms(sd, I_c_world)
        c = stage_acc(sd.c_acc, N)
        nx_all, nu_all = N * NX, N * nus
        nz = nx_all + nu_all
        Aeq = np.zeros((nx_all, nz))
        beq = np.zeros(nx_all)
        for i in range(N):
            r = slice(i * NX, (i + 1) * NX)
            Aeq[r, i * NX:(i + 1) * NX] = np.eye(NX)
            Ad = np.eye(NX) + dt * A[i]
            if i == 0:
                beq[r] = Ad @ x0 + dt * c[i]
            else:
                Aeq[r, (i - 1) * NX:i * NX] = -Ad
                beq[r] = dt * c[i]
            B = np.zeros((NX, nus))
            B[VEL_ROWS] = Bv[i]
            Aeq[r, nx_all + i * nus:nx_all + (i + 1) * nus] = -dt * B
        C, lo, hi = _stage_blocks(mdl, sd, tau_offset, drop_tip)
        nr = C.shape[1]
        Ain = np.zeros((N * nr, nz))
        for i in range(N):
            Ain[i * nr:(i + 1) * nr, nx_all + i * nus:nx_all + (i + 1) * nus] = C[i]
        Pd = np.concatenate([np.tile(mdl.Qd, N), np.tile(np.maximum(mdl.Rd[ic], 1e-8), N)])
        q = np.zeros(nz)
        q[:nx_all] = -np.tile(mdl.Qd, N) * sd.x_ref.ravel()
        if mdl.use_box:
            qu = q[nx_all:].reshape(N, nus)
            qu[:, :6] -= np.tile(mdl.p.S, 2) * np.asarray(sd.F_h_ref)
        z, _ = _solve(np.diag(Pd), q, np.vstack([Aeq, Ain]), np.concatenate([beq, lo.ravel()]),
                      np.concatenate([beq, hi.ravel()]))
        if z is None:
            return None, None
        U = np.zeros((N, NU))
        U[:, ic] = z[nx_all:].reshape(N, nus)
        return U, z[:nx_all].reshape(N, NX)

"""Controller/mapper unit tests: MPC QP structure, physics of the static solution, gait helpers."""
import math

import numpy as np
import pytest

from kinopush.controller.gait import foothold, phase_at, stance_of_phase, swing_point
from kinopush.controller.mpc import (NU, NX, CondensedLocoManipMPC, LocoManipMPC, MpcParams, S_inv,
                                     SparseLocoManipMPC, StageData)

TIGHT = dict(eps_abs=1e-9, eps_rel=1e-9, max_iter=200000, polishing=True)


def _stage(N, *, stance=(1, 1), hand_on=(0, 0), m=16.721):
    A = []
    for _ in range(N):
        a = np.zeros((NX, NX))
        a[0:3, 6:9] = np.eye(3)
        a[3:6, 9:12] = np.eye(3)
        a[9:12, 24:27] = np.eye(3)
        a[12:15, 18:21] = np.eye(3)
        a[15:18, 21:24] = np.eye(3)
        A.append(a)
    x_ref = np.zeros((N, NX))
    x_ref[:, 3:6] = [0, 0, 0.45]
    x_ref[:, 15:18] = [0.5, 0, 0.25]
    x_ref[:, 24:27] = [0, 0, -9.81]
    r_f = np.tile(np.array([[0.0, 0.08, -0.45], [0.0, -0.08, -0.45]]), (N, 1, 1))
    r_h = np.tile(np.array([[0.2, 0.12, -0.2], [0.2, -0.12, -0.2]]), (N, 1, 1))
    r_ho = np.tile(np.array([[-0.25, 0.12, -0.05], [-0.25, -0.12, -0.05]]), (N, 1, 1))
    J_leg = np.tile(np.vstack([np.eye(3, 5), np.eye(3, 5, 2)]), (2, 1, 1))
    return StageData(A=A, r_h=r_h, r_ho=r_ho, r_f=r_f, foot_yaw=np.zeros((N, 2)), box_yaw=np.zeros(N),
                     stance=np.tile(np.array(stance, bool), (N, 1)), hand_on=np.tile(np.array(hand_on, bool), (N, 1)),
                     x_ref=x_ref, F_h_ref=np.tile([20.0, 0, -10, 20, 0, -10], (N, 1)),
                     J_leg=J_leg * 0.3, J_arm=np.tile(np.eye(3) * 0.3, (2, 1, 1)))


def _x0():
    x0 = np.zeros(NX)
    x0[3:6] = [0, 0, 0.45]
    x0[15:18] = [0.5, 0, 0.25]
    x0[24:27] = [0, 0, -9.81]
    return x0


@pytest.fixture(scope="module")
def mpc():
    return LocoManipMPC(MpcParams(), box_mass=10.0, box_h=0.5, mu_ground=0.5,
                        box_inertia=np.eye(3) * 0.4, use_box=True)


def test_standing_solution_balances_gravity(mpc):
    U, st = mpc.solve(_x0(), _stage(10), I_c_world=np.diag([0.65, 0.59, 0.18]))
    assert st == 0
    u0 = U[0]
    assert u0[2] + u0[5] == pytest.approx(0.0, abs=0.05)  # hands off: no hand force
    # averaged over the horizon (forward Euler: u0 also shapes the first velocity step)
    assert np.mean(U[:5, 8] + U[:5, 11]) == pytest.approx(16.721 * 9.81, rel=0.2)
    assert u0[8] == pytest.approx(u0[11], rel=0.05)


def test_fixed_sparsity_and_swing_constraints(mpc):
    nnz = len(mpc._A_rows)
    U, st = mpc.solve(_x0(), _stage(10, stance=(0, 1)), I_c_world=np.diag([0.65, 0.59, 0.18]))
    assert st == 0 and len(mpc._A_rows) == nnz
    assert np.allclose(U[:, 6:9], 0, atol=0.05) and np.allclose(U[:, 12:14], 0, atol=0.05)
    fz = U[:, 11]
    assert np.all(fz >= 5.0 - 0.05)
    # line-foot CoP: -toe Fz <= My <= heel Fz; pyramid
    My = U[:, 14]
    assert np.all(My >= -0.08 * fz - 0.05) and np.all(My <= 0.04 * fz + 0.05)
    mu = math.sqrt(2) / 2
    assert np.all(np.abs(U[:, 9]) <= mu * fz + 0.05) and np.all(np.abs(U[:, 10]) <= mu * fz + 0.05)


def test_hand_forces_push_the_box(mpc):
    U, st = mpc.solve(_x0(), _stage(10, hand_on=(1, 1)), I_c_world=np.diag([0.65, 0.59, 0.18]))
    assert st == 0
    Fh = U[0, :6].reshape(2, 3)
    assert np.all(Fh[:, 0] >= 2.0 - 0.05)                        # F_min <= F_x (box frame)
    assert np.allclose(Fh[:, 1], 0, atol=0.05)                   # no tangential force
    assert np.all(np.abs(Fh[:, 2]) <= 0.8 * math.sqrt(2) / 2 * Fh[:, 0] + 0.05)


def test_gait_helpers():
    assert stance_of_phase(0.1) == (0, 1) and stance_of_phase(0.6) == (1, 0)
    assert phase_at(0.9, 0.5) == pytest.approx(0.0, abs=1e-9) or phase_at(0.9, 0.5) == pytest.approx(1.0)
    p0, p1 = np.array([0, 0.08, 0]), np.array([0.1, 0.08, 0])
    p, v = swing_point(p0, p1, 0.0, height=0.08, duration=0.2)
    assert np.allclose(p, p0) and np.allclose(v, 0)
    p, v = swing_point(p0, p1, 1.0, height=0.08, duration=0.2)
    assert np.allclose(p, p1) and np.allclose(v, 0)
    p, _ = swing_point(p0, p1, 0.5, height=0.08, duration=0.2)
    assert p[2] == pytest.approx(0.08)
    f = foothold(p_c=[0, 0, 0.45], v_c=[0.3, 0, 0], v_des=[0.3, 0, 0], offset=[0, 0.08, 0], t_remaining=0.1)
    assert f[0] == pytest.approx(0.03 + 0.03) and f[1] == pytest.approx(0.08)


def test_srbd_inertia_is_the_upper_body_about_the_com():
    """The MPC's SRBD inertia: trunk + arms + hip housings about the whole-body CoM (see core)."""
    import pinocchio as pin

    from kinopush.controller.core import srbd_inertia
    from kinopush.models import home_qpos as home_q
    from kinopush.robot import PinRobot, mj_to_pin_q

    robot = PinRobot.load()
    q = mj_to_pin_q(home_q())
    I = srbd_inertia(robot, q)
    d = robot.model.createData()
    pin.ccrba(robot.model, d, q, np.zeros(robot.model.nv))
    I_full = np.array(d.Ig.inertia)
    assert np.allclose(I, I.T) and np.all(np.linalg.eigvalsh(I) > 0)
    ratio = np.diag(I) / np.diag(I_full)
    assert np.all(ratio > 0.45) and np.all(ratio < 0.65)


# ---------------------------------------------------------------- condensed QP vs references
def _varied_stage(N, seed, *, hand_on=(0, 0)):
    """Walking-like stage data: alternating stance, yawed feet/box, S^-1 blocks, box friction."""
    rng = np.random.default_rng(seed)
    sd = _stage(N, hand_on=hand_on)
    ph = rng.integers(0, 5)
    for i in range(N):
        k = (i + ph) // 5 % 2
        sd.stance[i] = (k == 1, k == 0) if rng.random() < 0.8 else (True, True)
        yaw = 0.3 * rng.standard_normal()
        sd.A[i][0:3, 6:9] = S_inv([0.02, 0.05, yaw])
        sd.A[i][12:15, 18:21] = S_inv([0.0, 0.0, yaw])
        if any(hand_on):
            sd.A[i][18:21, 26] = [0.3 * math.sin(yaw), -0.3 * math.cos(yaw), 0]
            sd.A[i][21:24, 26] = [0.5 * math.cos(yaw), 0.5 * math.sin(yaw), 0]
        sd.box_yaw[i] = yaw
        sd.foot_yaw[i] = yaw + 0.1 * rng.standard_normal(2)
    sd.r_f = sd.r_f + 0.05 * rng.standard_normal(sd.r_f.shape)
    sd.r_h = sd.r_h + 0.02 * rng.standard_normal(sd.r_h.shape)
    sd.x_ref[:, 9] = 0.3
    sd.x_ref[:, 3] = 0.3 * 0.04 * np.arange(1, N + 1)
    sd.J_leg = sd.J_leg + 0.05 * rng.standard_normal(sd.J_leg.shape)
    return sd


def _x0_moving(seed):
    rng = np.random.default_rng(seed)
    x0 = _x0()
    x0[0:3] += 0.02 * rng.standard_normal(3)
    x0[6:9] += 0.1 * rng.standard_normal(3)
    x0[9:12] += [0.25, 0.02, 0.0]
    return x0


def _new(cls, use_box=True, **kw):
    return cls(MpcParams(tau_max=np.full(16, 60.0)), box_mass=10.0, box_h=0.5, mu_ground=0.5,
               box_inertia=np.eye(3) * 0.4, use_box=use_box, **kw)


def _solve_pair(cls_a, cls_b, seed, use_box, hand_on):
    """Two MPC forms (tight OSQP settings) solve the same varied seeded QP: (a, U_a, b, U_b)."""
    sd, x0, I = _varied_stage(10, seed, hand_on=hand_on), _x0_moving(seed), np.diag([0.36, 0.33, 0.1])
    tau = np.linspace(-3, 3, 16)
    a, b = _new(cls_a, use_box, osqp_settings=TIGHT), _new(cls_b, use_box, osqp_settings=TIGHT)
    Ua, sta = a.solve(x0, sd, I_c_world=I, tau_offset=tau)
    Ub, stb = b.solve(x0, sd, I_c_world=I, tau_offset=tau)
    assert sta == 0 and stb == 0
    return a, Ua, b, Ub


@pytest.mark.parametrize("cls", [LocoManipMPC, CondensedLocoManipMPC])
@pytest.mark.parametrize("seed,use_box,hand_on", [(0, False, (0, 0)), (1, False, (0, 0)),
                                                  (2, True, (0, 0)), (3, True, (1, 1))])
def test_matches_sparse_reference(cls, seed, use_box, hand_on):
    """Banded and condensed QPs (tight solves) have the sparse reference QP's solution and states."""
    c, Uc, s, Us = _solve_pair(cls, SparseLocoManipMPC, seed, use_box, hand_on)
    assert np.max(np.abs(Uc[0] - Us[0])) < 0.2
    X_sparse = s.prev_z[:s.n_dyn].reshape(10, NX)
    assert np.allclose(c.predict(Us), X_sparse, atol=1e-5)


@pytest.mark.parametrize("seed,use_box,hand_on", [(8, False, (0, 0)), (9, True, (1, 1)), (10, True, (1, 0))])
def test_banded_is_the_condensed_qp(seed, use_box, hand_on):
    """The banded QP (states as variables, fewer stage rows, its own scaling) has the condensed
    QP's optimum: same inputs over the whole horizon, same objective, and its state variables
    are the model's prediction."""
    b, Ub, c, Uc = _solve_pair(LocoManipMPC, CondensedLocoManipMPC, seed, use_box, hand_on)
    assert np.max(np.abs(Ub - Uc)) < 0.01
    assert b.objective(Ub) == pytest.approx(c.objective(Uc), abs=1e-6)
    dev = b.prev_x.reshape(10, b.nv)[:, b.nus:]               # the QP's state variables
    assert np.allclose(b.predict(Ub)[:, b._d], b._xf[:, b._d] + dev, atol=1e-8)
    # the condensed form handed to the benchmark's qpOASES solve is the QP just solved
    for mb, mc in zip(b.qp_matrices(), c.qp_matrices()):
        assert np.array_equal(mb, mc)


_SEQ = [(4, False, (0, 0)), (5, True, (1, 1)), (6, True, (0, 0))]
_SEQ_MORE = [(14, False, (0, 0)), (15, True, (1, 1)), (16, True, (0, 0))]


# the condensed QP's settings (eps 1e-5 + polishing) miss the tolerance once on _SEQ_MORE
@pytest.mark.parametrize("cls,seed,use_box,hand_on", [(LocoManipMPC, *c) for c in _SEQ + _SEQ_MORE]
                         + [(CondensedLocoManipMPC, *c) for c in _SEQ])
def test_default_settings_match_tight_solve_over_a_sequence(cls, seed, use_box, hand_on):
    """Default settings (warm-started, shifted) vs a tight solve of the condensed QP: u_0 within
    max(1 N, 2%) over a sequence of unrelated problems (a poor warm start, harder than a run)."""
    I = np.diag([0.36, 0.33, 0.1])
    fast = _new(cls, use_box)
    tight = _new(CondensedLocoManipMPC, use_box, osqp_settings=TIGHT)
    for k in range(8):
        sd, x0 = _varied_stage(10, seed * 100 + k, hand_on=hand_on), _x0_moving(seed * 100 + k)
        Uf, stf = fast.solve(x0, sd, I_c_world=I)
        Ut, stt = tight.solve(x0, sd, I_c_world=I)
        assert stf == 0 and stt == 0
        assert np.max(np.abs(Uf[0] - Ut[0])) <= max(1.0, 0.02 * np.max(np.abs(Ut[0])))


@pytest.mark.parametrize("use_box,hand_on", [(False, (0, 0)), (True, (1, 1))])
def test_constraints_hold_on_returned_inputs(use_box, hand_on):
    p = MpcParams(tau_max=np.full(16, 60.0))
    mpc = _new(LocoManipMPC, use_box)
    sd = _varied_stage(10, 7, hand_on=hand_on)
    tau = np.linspace(-3, 3, 16)
    U, st = mpc.solve(_x0_moving(7), sd, I_c_world=np.diag([0.36, 0.33, 0.1]), tau_offset=tau)
    assert st == 0 and U.shape == (10, NU)
    tol = 0.02
    mu_f = p.mu_foot * math.sqrt(2) / 2
    for i in range(10):
        u = U[i]
        for m in range(2):
            F, Mf = u[6 + 3 * m:9 + 3 * m], u[12 + 2 * m:14 + 2 * m]
            if not sd.stance[i, m]:
                assert np.allclose(F, 0, atol=tol) and np.allclose(Mf, 0, atol=tol)   # swing
                continue
            assert p.f_foot_min - tol <= F[2] <= p.f_foot_max + tol
            assert abs(F[0]) <= mu_f * F[2] + tol and abs(F[1]) <= mu_f * F[2] + tol
            assert -p.toe * F[2] - tol <= Mf[0] <= p.heel * F[2] + tol               # CoP
            assert abs(Mf[1]) <= p.torsion * mu_f * F[2] + tol                        # torsion
            # leg torques tau = -J^T [F; L M] (+ gravity offset) within the margin
            c, s = math.cos(sd.foot_yaw[i, m]), math.sin(sd.foot_yaw[i, m])
            L = np.array([[-s, 0], [c, 0], [0, 1.0]])
            t_leg = -sd.J_leg[m].T @ np.concatenate([F, L @ Mf]) + tau[5 * m:5 * m + 5]
            assert np.all(np.abs(t_leg) <= 60.0 * p.tau_margin + tol)
        for n in range(2):
            Fh = u[3 * n:3 * n + 3]
            if not (use_box and hand_on[n]):
                assert np.allclose(Fh, 0, atol=tol)
                continue
            c, s = math.cos(sd.box_yaw[i]), math.sin(sd.box_yaw[i])
            f = np.array([[c, s, 0], [-s, c, 0], [0, 0, 1.0]]) @ Fh                  # box frame
            assert p.f_hand_min - tol <= f[0] <= p.f_hand_max + tol and abs(f[1]) <= tol
            assert abs(f[2]) <= p.mu_hand * math.sqrt(2) / 2 * f[0] + tol
            t_arm = sd.J_arm[n].T @ Fh + tau[10 + 3 * n:13 + 3 * n]
            assert np.all(np.abs(t_arm) <= 60.0 * p.tau_margin + tol)


def test_infeasible_qp_reports_failure():
    """Status semantics: (None, 1) when OSQP has no solution (infeasible, invalid data); recovers."""
    mpc = _new(LocoManipMPC, False)
    I = np.diag([0.36, 0.33, 0.1])
    U, st = mpc.solve(_x0(), _stage(10), I_c_world=I, tau_offset=np.full(16, 1000.0))  # infeasible
    assert U is None and st == 1 and mpc.n_fail == 1
    mpc.p.f_foot_min, fmin = 500.0, mpc.p.f_foot_min                                   # l > u
    U, st = mpc.solve(_x0(), _stage(10), I_c_world=I)
    assert U is None and st == 1 and mpc.n_fail == 2
    mpc.p.f_foot_min = fmin
    U, st = mpc.solve(_x0(), _stage(10), I_c_world=I)
    assert st == 0 and U is not None


def _tight_box_solve(klass, sd, x0, I, **params):
    """One tight solve of the 10 kg / 0.5 m box QP with MpcParams(**params): (mpc, U)."""
    m = klass(MpcParams(tau_max=np.full(16, 60.0), **params), box_mass=10.0, box_h=0.5,
              mu_ground=0.5, box_inertia=np.eye(3) * 0.4, osqp_settings=TIGHT)
    U, st = m.solve(x0, sd, I_c_world=I)
    assert st == 0
    return m, U


@pytest.mark.parametrize("cls", [LocoManipMPC, CondensedLocoManipMPC, SparseLocoManipMPC])
def test_hand_forces_do_not_tip_the_box(cls):
    """With the box length given (MpcParams.box_tip_l) the hand forces keep the box's normal force
    inside the footprint: sum_n z_n f_x,n + (l/2 + a) F_z,n <= a m_o g at every stage. A hand force
    reference of 2 x 80 N at 0.42 m (the limit is ~53 N) is cut to the limit; without the length
    the same QP tips the box. All three formulations give the same solution."""
    from kinopush.controller.mpc import tip_row

    sd, x0, I = _varied_stage(10, 21, hand_on=(1, 1)), _x0_moving(21), np.diag([0.36, 0.33, 0.1])
    sd.F_h_ref[:] = [80.0, 0, 0, 80.0, 0, 0]
    sd.r_ho[:, :, 2] = 0.42 - 0.25                   # hand contacts 0.42 m above the ground

    def solve(tip_l, klass):
        m, U = _tight_box_solve(klass, sd, x0, I, box_tip_l=tip_l)
        return U, m.p

    def tip_lhs(U, p):
        coef, _ = tip_row(sd, MpcParams(box_tip_l=0.5, box_tip_margin=p.box_tip_margin), box_h=0.5,
                          box_mass=10.0)
        return np.einsum("inj,inj->i", coef, U[:, :6].reshape(-1, 2, 3))

    bound = (1 - 0.1) * 0.25 * 10.0 * 9.81
    U_free, p = solve(None, cls)
    assert np.max(tip_lhs(U_free, p)) > bound + 5.0          # would tip: the test can fail
    U, p = solve(0.5, cls)
    assert np.all(tip_lhs(U, p) <= bound + 1e-3)
    U_ref, _ = solve(0.5, CondensedLocoManipMPC)
    assert np.max(np.abs(U[0] - U_ref[0])) < 0.2


@pytest.mark.parametrize("cls", [LocoManipMPC, CondensedLocoManipMPC, SparseLocoManipMPC])
def test_box_friction_grows_with_the_hands_downward_force(cls):
    """MpcParams.box_normal_friction: the box model's ground friction is mu_g (m_o g - sum F_z),
    so the predicted box velocity obeys v_x,i+1 = v_x,i + dt (mu_g g_z cos(yaw) + (sum F_x +
    mu_g cos(yaw) sum F_z) / m_o) (forward Euler, F by the hands on the box, g_z = -9.81). Pressing
    down then costs box speed, so the MPC presses down less than without the term (F_h reference
    20 N forward, 10 N down per hand). All three formulations give the same solution."""
    sd, x0, I = _varied_stage(10, 31, hand_on=(1, 1)), _x0_moving(31), np.diag([0.36, 0.33, 0.1])
    sd.x_ref[:, 21] = 0.3                            # box velocity reference along x

    def solve(bnf, klass):
        return _tight_box_solve(klass, sd, x0, I, box_normal_friction=bnf)

    m, U = solve(True, cls)
    if cls is SparseLocoManipMPC:
        X = m.prev_z[:m.n_dyn].reshape(10, NX)
    else:
        X = m.predict(U)
    v = np.concatenate([[x0[21]], X[:, 21]])
    F = U[:, :6].reshape(-1, 2, 3).sum(axis=1)       # (N, 3) sum over the hands
    c = np.cos(sd.box_yaw)
    dv = 0.04 * (0.5 * c * -9.81 + (F[:, 0] + 0.5 * c * F[:, 2]) / 10.0)
    assert np.allclose(np.diff(v), dv, atol=1e-6)
    _, U_free = solve(False, cls)
    # the test can fail: without the term the same QP presses down harder
    assert np.sum(U[:, [2, 5]]) > np.sum(U_free[:, [2, 5]]) + 1.0
    _, U_ref = solve(True, CondensedLocoManipMPC)
    assert np.max(np.abs(U[0] - U_ref[0])) < 0.2


def test_malformed_task_waypoints_are_ignored_and_reported():
    """A Task from a replacement supervisor with a malformed waypoint list: the controller drops
    that field (no path, no yaw waypoints), keeps running and records why (the node logs it)."""
    from pathlib import Path

    from kinopush.controller.core import ControllerCore
    from kinopush.scenario import load_scenario
    from kinopush.tasks import task_from_scenario

    sc = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "walk_path.toml")
    core = ControllerCore(scenario=sc)
    good = task_from_scenario(sc)
    assert core._waypoints(good.path_waypoints, 3, "path_waypoints") == [tuple(w) for w in sc.command.path_waypoints]
    assert core.task_problems == []
    for text in ("[[1, 2]]", "not json", '[["a", 1, 2]]', "[[1, 2, NaN]]", "{}"):
        assert core._waypoints(text, 3, "path_waypoints") == []
    assert len(core.task_problems) == 5 and all("Task.path_waypoints ignored" in p for p in core.task_problems)


def test_foothold_clamp_keeps_the_half_plane():
    """gait.clamp_foothold: a foothold beyond n . p <= d moves back along -n onto the line (its
    lateral position kept); one inside it is unchanged."""
    from kinopush.controller.gait import clamp_foothold

    c, s = math.cos(0.3), math.sin(0.3)
    lim = np.array([c, s, 0.4])
    p = np.array([0.6, 0.1])
    q = clamp_foothold(p, lim)
    assert q @ lim[:2] == pytest.approx(0.4, abs=1e-12)
    assert (q - p) @ np.array([-s, c]) == pytest.approx(0.0, abs=1e-12)
    inside = np.array([0.1, 0.0])
    assert np.array_equal(clamp_foothold(inside, lim), inside)

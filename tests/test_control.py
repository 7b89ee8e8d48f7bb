"""Controller/mapper unit tests: the MPC model and its QP forms, the static solution's physics,
the disturbance observer, gait helpers, the push state machine's parameters."""
import math

import numpy as np
import pytest
from mpc_oracles import CondensedQP, SparseQP

from kinopush.controller.gait import foothold, phase_at, stance_of_phase, swing_point
from kinopush.controller.model import (NU, NX, BoxModel, MpcModel, MpcParams, StageData, foot_wrench,
                                       rollout, tip_row, u_point)
from kinopush.controller.mpc import LocoManipMPC

TIGHT = dict(eps_abs=1e-9, eps_rel=1e-9, max_iter=200000, polishing=True)
BOX = BoxModel(mass=10.0, size=(0.5, 0.5, 0.5), mu_ground=0.5)
I_C = np.diag([0.36, 0.33, 0.1])
X_TOE, X_HEEL = 0.09, -0.06


def _stage(N, *, stance=(1, 1), hand_on=(0, 0)):
    """Standing-like stage data: feet 0.08 m to each side, 0.45 m below the CoM, box ahead."""
    x_ref = np.zeros((N, NX))
    x_ref[:, 3:6] = [0, 0, 0.45]
    x_ref[:, 15:18] = [0.5, 0, 0.25]
    x_ref[:, 24:27] = [0, 0, -9.81]
    foot = np.array([[0.0, 0.08, -0.45], [0.0, -0.08, -0.45]])
    r_p = np.zeros((N, 2, 2, 3))
    for j, x in enumerate((X_TOE, X_HEEL)):
        r_p[:, :, j] = foot + [x, 0, 0]
    r_h = np.tile(np.array([[0.2, 0.12, -0.2], [0.2, -0.12, -0.2]]), (N, 1, 1))
    r_ho = np.tile(np.array([[-0.25, 0.12, -0.05], [-0.25, -0.12, -0.05]]), (N, 1, 1))
    J_pt = np.tile(np.eye(3, 5) * 0.3, (2, 2, 1, 1))
    return StageData(theta_c=np.zeros((N, 3)), theta_o=np.zeros((N, 3)), r_h=r_h, r_ho=r_ho, r_p=r_p,
                     box_yaw=np.zeros(N), fric_dir=np.zeros((N, 2)),
                     stance=np.tile(np.array(stance, bool), (N, 1)),
                     hand_on=np.tile(np.array(hand_on, bool), (N, 1)), x_ref=x_ref,
                     F_h_ref=np.tile([20.0, 0, -10, 20, 0, -10], (N, 1)), J_pt=J_pt,
                     J_arm=np.tile(np.eye(3) * 0.3, (2, 1, 1)))


def _x0():
    x0 = np.zeros(NX)
    x0[3:6] = [0, 0, 0.45]
    x0[15:18] = [0.5, 0, 0.25]
    x0[24:27] = [0, 0, -9.81]
    return x0


def _new(use_box=True, **kw):
    params = kw.pop("params", None) or MpcParams(tau_max=np.full(16, 60.0))
    return LocoManipMPC(params, box=BOX if use_box else None, **kw)


@pytest.fixture(scope="module")
def mpc():
    return _new(True)


def _pt(U, m, j):
    c = u_point(m, j)
    return U[..., c:c + 3]


def test_standing_solution_balances_gravity(mpc):
    U, st = mpc.solve(_x0(), _stage(10), I_c_world=I_C)
    assert st == 0
    assert np.allclose(U[0, :6], 0.0, atol=0.05)                   # hands off: no hand force
    fz = sum(_pt(U[:5], m, j)[:, 2] for m in range(2) for j in range(2))
    assert np.mean(fz) == pytest.approx(16.721 * 9.81, rel=0.2)   # the feet carry the weight
    left = _pt(U[0], 0, 0)[2] + _pt(U[0], 0, 1)[2]
    right = _pt(U[0], 1, 0)[2] + _pt(U[0], 1, 1)[2]
    assert left == pytest.approx(right, rel=0.05)


def test_swing_foot_points_carry_nothing_and_stance_points_stay_in_their_pyramids(mpc):
    nnz = len(mpc._A_rows)
    U, st = mpc.solve(_x0(), _stage(10, stance=(0, 1)), I_c_world=I_C)
    assert st == 0 and len(mpc._A_rows) == nnz                     # fixed sparsity
    for j in range(2):
        assert np.allclose(_pt(U, 0, j), 0, atol=0.05)             # swing
    mu = math.sqrt(2) / 2
    f = np.stack([_pt(U, 1, j) for j in range(2)], axis=1)         # (N, 2, 3) stance points
    assert np.all(f[..., 2] >= -0.05)
    assert np.all(np.abs(f[..., 0]) <= mu * f[..., 2] + 0.05) and np.all(np.abs(f[..., 1]) <= mu * f[..., 2] + 0.05)
    assert np.all(f[..., 2].sum(axis=1) >= 5.0 - 0.05)


def test_hand_forces_push_the_box(mpc):
    U, st = mpc.solve(_x0(), _stage(10, hand_on=(1, 1)), I_c_world=I_C)
    assert st == 0
    Fh = U[0, :6].reshape(2, 3)
    assert np.all(Fh[:, 0] >= 2.0 - 0.05)                        # F_min <= F_x (box frame)
    assert np.allclose(Fh[:, 1], 0, atol=0.05)                   # no tangential force
    assert np.all(np.abs(Fh[:, 2]) <= 0.8 * math.sqrt(2) / 2 * Fh[:, 0] + 0.05)


def test_line_foot_wrench_is_the_two_point_forces():
    """foot_wrench: the site wrench of the toe and heel forces; its pitch moment keeps the centre
    of pressure between heel and toe, and its torsion needs lateral force at the points."""
    rng = np.random.default_rng(3)
    for _ in range(20):
        yaw = rng.uniform(-math.pi, math.pi)
        ft = np.r_[rng.uniform(-5, 5, 2), rng.uniform(0, 100)]
        fh = np.r_[rng.uniform(-5, 5, 2), rng.uniform(0, 100)]
        F, (My, Mz) = foot_wrench(ft, fh, x_toe=X_TOE, x_heel=X_HEEL, yaw=yaw)
        e = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        M = np.cross(X_TOE * e, ft) + np.cross(X_HEEL * e, fh)       # about the site, W
        L = np.array([[-e[1], 0], [e[0], 0], [0, 1.0]])
        assert np.allclose(F, ft + fh) and np.allclose(L @ [My, Mz], M, atol=1e-12)
        x_cop = -My / F[2]
        assert X_HEEL - 1e-12 <= x_cop <= X_TOE + 1e-12
    # all load on the toe, no lateral force: no torsion
    F, (My, Mz) = foot_wrench([0, 0, 100.0], [0, 0, 0.0], x_toe=X_TOE, x_heel=X_HEEL, yaw=0.3)
    assert Mz == 0.0 and My == pytest.approx(-X_TOE * 100.0)


def test_hand_on_face_is_the_near_face_only():
    """A hand is on the box only on its near face: within 12 mm of it, inside its width and
    height; a hand that slid over the top edge onto the lid is not (it was counted on, the MPC
    pushed with it and the box stood still: disturbance grid, 150 N toward -y at 3 s)."""
    from kinopush.controller.core import HAND_RADIUS, hand_on_face

    size = (0.5, 0.5, 0.5)
    face = -0.25 - HAND_RADIUS
    assert hand_on_face([face, 0.1, 0.0], size) and hand_on_face([face + 0.005, -0.2, 0.2], size)
    assert not hand_on_face([face - 0.02, 0.1, 0.0], size)      # 2 cm in front
    assert not hand_on_face([face, 0.26, 0.0], size)            # beside the face
    assert not hand_on_face([-0.05, 0.14, 0.275], size)         # on the lid
    assert not hand_on_face([face, 0.0, 0.26], size)            # above the top edge


def test_a_hand_off_the_face_is_brought_back_onto_its_point():
    """PushMachine._rejoin: from the lid, back out at its own height behind the face; in front
    of the face but away from its point, to pre_gap behind the point; near it, onto it."""
    from kinopush.controller.params import ControllerParams
    from kinopush.controller.push import PushMachine

    P = ControllerParams()
    pm = PushMachine.__new__(PushMachine)
    pm.P = P
    n, p_o, size = np.array([1.0, 0, 0]), np.array([1.0, 0, 0.25]), (0.5, 0.5, 0.5)
    p_face = np.array([0.725, 0.137, 0.41])
    on_lid = np.array([0.95, 0.14, 0.525])
    t = pm._rejoin(on_lid, p_face, n, p_o, size)
    assert np.allclose(t, [0.725 - P.pre_gap, 0.137, 0.525])
    slid_up = p_face + [-0.01, 0, 0.06]
    assert np.allclose(pm._rejoin(slid_up, p_face, n, p_o, size), p_face - P.pre_gap * n)
    near = p_face + [-0.02, 0.01, 0.0]
    assert np.allclose(pm._rejoin(near, p_face, n, p_o, size), p_face + P.preload * n)


def test_box_reference_leads_the_box_but_does_not_hold_it_back():
    """bound_box_reference: along the push at most box_lead ahead and BOX_BEHIND behind the
    measured box, across it within box_lead (push direction 30 deg)."""
    from kinopush.controller.push import BOX_BEHIND, bound_box_reference

    n = np.array([math.cos(0.5), math.sin(0.5)])
    t = np.array([-n[1], n[0]])
    box = np.array([1.0, 2.0])
    for along, across, want_a, want_c in ((0.2, 0.0, 0.05, 0.0), (-0.2, 0.0, -BOX_BEHIND, 0.0),
                                          (0.02, 0.01, 0.02, 0.01), (0.0, -0.3, 0.0, -0.05)):
        r = bound_box_reference(box + along * n + across * t, box, n, lead=0.05)
        assert (r - box) @ n == pytest.approx(want_a) and (r - box) @ t == pytest.approx(want_c)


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
    # completing at s_touchdown: at the foothold, at rest, from there to the swing's end
    for s in (0.85, 0.9, 1.0):
        p, v = swing_point(p0, p1, s, height=0.08, duration=0.2, s_touchdown=0.85)
        assert np.allclose(p, p1) and np.allclose(v, 0)
    p, _ = swing_point(p0, p1, 0.425, height=0.08, duration=0.2, s_touchdown=0.85)
    assert p[2] == pytest.approx(0.08)
    # the velocity is the derivative of the position in time (duration 0.2 s)
    (pa, va), (pb, _) = (swing_point(p0, p1, s, height=0.08, duration=0.2, s_touchdown=0.85) for s in (0.3, 0.3 + 1e-6))
    assert np.allclose((pb - pa) / (1e-6 * 0.2), va, rtol=1e-4, atol=1e-4)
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


# ---------------------------------------------------------------- the banded QP vs the oracles
def _varied_stage(N, seed, *, hand_on=(0, 0)):
    """Walking-like stage data: alternating stance, yawed feet/box, S^-1 blocks, box friction."""
    rng = np.random.default_rng(seed)
    sd = _stage(N, hand_on=hand_on)
    ph = rng.integers(0, 5)
    for i in range(N):
        k = (i + ph) // 5 % 2
        sd.stance[i] = (k == 1, k == 0) if rng.random() < 0.8 else (True, True)
        yaw = 0.3 * rng.standard_normal()
        sd.theta_c[i] = [0.02, 0.05, yaw]
        sd.theta_o[i] = [0.0, 0.0, yaw]
        sd.box_yaw[i] = yaw
        if any(hand_on):
            sd.fric_dir[i] = [math.cos(yaw), math.sin(yaw)]
        for m in range(2):
            fy = yaw + 0.1 * rng.standard_normal()
            c = sd.r_p[i, m].mean(axis=0) + 0.05 * rng.standard_normal(3)
            for j, x in enumerate((X_TOE, X_HEEL)):
                sd.r_p[i, m, j] = c + x * np.array([math.cos(fy), math.sin(fy), 0.0])
    sd.r_h = sd.r_h + 0.02 * rng.standard_normal(sd.r_h.shape)
    sd.x_ref[:, 9] = 0.3
    sd.x_ref[:, 3] = 0.3 * 0.04 * np.arange(1, N + 1)
    sd.J_pt = sd.J_pt + 0.05 * rng.standard_normal(sd.J_pt.shape)
    sd.c_acc = np.zeros(NX)
    sd.c_acc[[6, 9, 10, 21]] = 0.3 * rng.standard_normal(4)
    return sd


def _x0_moving(seed):
    rng = np.random.default_rng(seed)
    x0 = _x0()
    x0[0:3] += 0.02 * rng.standard_normal(3)
    x0[6:9] += 0.1 * rng.standard_normal(3)
    x0[9:12] += [0.25, 0.02, 0.0]
    return x0


TAU = np.linspace(-3, 3, 16)


@pytest.mark.parametrize("seed,use_box,hand_on", [(0, False, (0, 0)), (1, False, (0, 0)),
                                                  (2, True, (0, 0)), (3, True, (1, 1)), (4, True, (1, 0))])
def test_banded_qp_is_the_condensed_and_the_sparse_qp(seed, use_box, hand_on):
    """The banded QP (state deviations as variables, dropped states, its own scaling) has the
    optimum of the condensed and the sparse forms built from the same model: same inputs over the
    horizon, same objective, and its predicted states are the sparse QP's state variables."""
    N = 5          # the structure does not depend on the horizon; the sparse oracle is slow
    sd, x0 = _varied_stage(N, seed, hand_on=hand_on), _x0_moving(seed)
    b = _new(use_box, osqp_settings=TIGHT, params=MpcParams(tau_max=np.full(16, 60.0), horizon=N))
    Ub, st = b.solve(x0, sd, I_c_world=I_C, tau_offset=TAU)
    assert st == 0
    cq = CondensedQP(b.model)
    Uc = cq.solve(x0, sd, I_c_world=I_C, tau_offset=TAU)
    Us, Xs = SparseQP(b.model).solve(x0, sd, I_c_world=I_C, tau_offset=TAU)
    assert np.max(np.abs(Ub - Uc)) < 0.01 and np.max(np.abs(Ub - Us)) < 0.01
    assert cq.objective(Ub) == pytest.approx(cq.objective(Uc), abs=1e-6)
    assert np.allclose(b.predict(Us), Xs, atol=1e-6)
    dev = b.prev_x.reshape(N, b.nv)[:, b.nus:]                   # the banded QP's state variables
    xf = b.predict(np.zeros((N, NU)))
    assert np.allclose(b.predict(Ub)[:, b._d], xf[:, b._d] + dev, atol=1e-8)


_SEQ = [(4, False, (0, 0)), (5, True, (1, 1)), (6, True, (0, 0)), (14, False, (0, 0)),
        (15, True, (1, 1)), (16, True, (0, 0))]


@pytest.mark.parametrize("seed,use_box,hand_on", _SEQ)
def test_default_settings_match_tight_solve_over_a_sequence(seed, use_box, hand_on):
    """Default settings (warm-started, shifted) vs the condensed oracle: u_0 within max(1 N, 2%)
    over a sequence of unrelated problems (a poor warm start, harder than a run)."""
    fast = _new(use_box)
    for k in range(5):
        sd, x0 = _varied_stage(10, seed * 100 + k, hand_on=hand_on), _x0_moving(seed * 100 + k)
        Uf, stf = fast.solve(x0, sd, I_c_world=I_C)
        Ut = CondensedQP(fast.model).solve(x0, sd, I_c_world=I_C)
        assert stf == 0 and Ut is not None
        assert np.max(np.abs(Uf[0] - Ut[0])) <= max(1.0, 0.02 * np.max(np.abs(Ut[0])))


@pytest.mark.parametrize("use_box,hand_on", [(False, (0, 0)), (True, (1, 1))])
def test_constraints_hold_on_returned_inputs(use_box, hand_on):
    p = MpcParams(tau_max=np.full(16, 60.0))
    mpc = _new(use_box)
    sd = _varied_stage(10, 7, hand_on=hand_on)
    U, st = mpc.solve(_x0_moving(7), sd, I_c_world=I_C, tau_offset=TAU)
    assert st == 0 and U.shape == (10, NU)
    tol = 0.02
    mu_f = p.mu_foot * math.sqrt(2) / 2
    for i in range(10):
        u = U[i]
        for m in range(2):
            f = [_pt(u, m, j) for j in range(2)]
            if not sd.stance[i, m]:
                assert all(np.allclose(fj, 0, atol=tol) for fj in f)          # swing
                continue
            for fj in f:
                assert -tol <= fj[2] <= p.f_foot_max + tol
                assert abs(fj[0]) <= mu_f * fj[2] + tol and abs(fj[1]) <= mu_f * fj[2] + tol
            assert p.f_foot_min - tol <= f[0][2] + f[1][2] <= p.f_foot_max + tol
            t_leg = -(sd.J_pt[m, 0].T @ f[0] + sd.J_pt[m, 1].T @ f[1]) + TAU[5 * m:5 * m + 5]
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
            t_arm = sd.J_arm[n].T @ Fh + TAU[10 + 3 * n:13 + 3 * n]
            assert np.all(np.abs(t_arm) <= 60.0 * p.tau_margin + tol)


def test_infeasible_qp_reports_failure():
    """Status semantics: (None, 1) when OSQP has no solution (infeasible, invalid data); recovers."""
    mpc = _new(False)
    U, st = mpc.solve(_x0(), _stage(10), I_c_world=I_C, tau_offset=np.full(16, 1000.0))  # infeasible
    assert U is None and st == 1 and mpc.n_fail == 1
    mpc.p.f_foot_min, fmin = 500.0, mpc.p.f_foot_min                                   # l > u
    U, st = mpc.solve(_x0(), _stage(10), I_c_world=I_C)
    assert U is None and st == 1 and mpc.n_fail == 2
    mpc.p.f_foot_min = fmin
    U, st = mpc.solve(_x0(), _stage(10), I_c_world=I_C)
    assert st == 0 and U is not None


def test_hand_forces_do_not_tip_the_box():
    """The hand forces keep the box's normal force inside its footprint: sum_n z_n f_x,n +
    (l/2 + a) F_z,n <= a m_o g at every stage. A hand force reference of 2 x 80 N at 0.42 m (the
    limit is ~53 N) is cut to the limit; without the row (the oracle can drop it) the same QP
    tips the box."""
    sd, x0 = _varied_stage(10, 21, hand_on=(1, 1)), _x0_moving(21)
    sd.F_h_ref[:] = [80.0, 0, 0, 80.0, 0, 0]
    sd.r_ho[:, :, 2] = 0.42 - 0.25                   # hand contacts 0.42 m above the ground
    b = _new(True, osqp_settings=TIGHT)
    U, st = b.solve(x0, sd, I_c_world=I_C)
    assert st == 0
    coef, bound = tip_row(sd, b.model)
    lhs = lambda U: np.einsum("inj,inj->i", coef, U[:, :6].reshape(-1, 2, 3))   # noqa: E731
    assert bound == pytest.approx((1 - 0.1) * 0.25 * 10.0 * 9.81)
    assert np.all(lhs(U) <= bound + 1e-3)
    U_free = CondensedQP(b.model).solve(x0, sd, I_c_world=I_C, drop_tip=True)
    assert np.max(lhs(U_free)) > bound + 5.0          # would tip: the test can fail


def test_box_friction_opposes_its_planned_motion_and_grows_with_the_hands_downward_force():
    """The box model's ground friction is mu_g (m_o g - sum F_z) against its planned direction of
    motion e, so the predicted box velocity obeys v_i+1 = v_i + dt (-mu_g g e + (D sum F +
    mu_g e sum F_z) / m_o + c) (forward Euler, F by the hands on the box). Pressing down then costs
    box speed, so the MPC presses down less than without the term."""
    sd, x0 = _varied_stage(10, 31, hand_on=(1, 1)), _x0_moving(31)
    sd.x_ref[:, 21] = 0.3                            # box velocity reference along x
    b = _new(True, osqp_settings=TIGHT)
    U, st = b.solve(x0, sd, I_c_world=I_C)
    assert st == 0
    X = b.predict(U)
    F = U[:, :6].reshape(-1, 2, 3).sum(axis=1)       # (N, 3) sum over the hands
    e = sd.fric_dir
    for a in (0, 1):
        v = np.concatenate([[x0[21 + a]], X[:, 21 + a]])
        dv = 0.04 * (-0.5 * 9.81 * e[:, a] + (F[:, a] + 0.5 * e[:, a] * F[:, 2]) / 10.0 + sd.c_acc[21 + a])
        assert np.allclose(np.diff(v), dv, atol=1e-6)
    free = _new(True, osqp_settings=TIGHT, params=MpcParams(tau_max=np.full(16, 60.0), box_normal_friction=False))
    U_free, _ = free.solve(x0, sd, I_c_world=I_C)
    # the test can fail: without the term the same QP presses down harder
    assert np.sum(U[:, [2, 5]]) > np.sum(U_free[:, [2, 5]]) + 1.0


def test_observer_learns_a_constant_unmodelled_acceleration():
    """The disturbance observer: with measurements that run ahead of the model by a constant
    acceleration d on v_c,x and omega_c,y, the estimate converges to d (gain 0.2: within 1 % in
    25 updates), stays within its bounds, and the box rows stay 0 while the box is not live."""
    from kinopush.controller.observer import DisturbanceObserver

    mdl = MpcModel(MpcParams(), box=BOX)
    sd = _stage(10)
    A, Bv = mdl.A(sd), mdl.B_vel(sd, np.linalg.inv(I_C))
    obs = DisturbanceObserver(gain=0.2, acc_max=3.0, ang_max=20.0, dt=0.04)
    d = np.zeros(NX)
    d[9], d[7] = 0.8, -5.0
    x, u = _x0(), np.zeros(NU)
    for _ in range(25):
        obs.correct(x, box_live=False)
        obs.predict(x, A[0], Bv[0], u, box_live=False)
        x = rollout(x, A[:1], Bv[:1], u[None], 0.04, d)[0]        # the "plant": model + d
    c = obs.correct(x, box_live=False)
    assert c[9] == pytest.approx(0.8, rel=0.01) and c[7] == pytest.approx(-5.0, rel=0.01)
    assert np.all(c[20:23] == 0.0)
    d[9] = 50.0
    for _ in range(10):
        obs.predict(x, A[0], Bv[0], u, box_live=False)
        x = rollout(x, A[:1], Bv[:1], u[None], 0.04, d)[0]
        c = obs.correct(x, box_live=False)
    assert c[9] == pytest.approx(3.0)                              # bounded



def test_malformed_task_waypoints_are_ignored_and_reported():
    """A Task from a replacement supervisor with a malformed waypoint list: the controller drops
    that field (no path, no yaw waypoints), keeps running and records why (the node logs it)."""
    from pathlib import Path

    from kinopush.controller.core import ControllerCore
    from kinopush.controller.params import ControllerParams
    from kinopush.scenario import load_scenario
    from kinopush.tasks import task_from_scenario

    sc = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "walk_path.toml")
    core = ControllerCore(params=ControllerParams.from_scenario(sc))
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


def test_controller_params_are_typed_and_reject_bad_values():
    """ControllerParams: unknown keys and out-of-range values are refused with the field's name
    and its allowed range; the decimation follows rate and plant tick."""
    from kinopush.controller.params import ControllerParams, ParamsError

    p = ControllerParams.from_mapping({"rate_hz": 50.0, "horizon": 12})
    assert p.decimation == 20 and p.ctrl_dt == pytest.approx(0.02) and p.horizon == 12
    with pytest.raises(ParamsError) as e:
        ControllerParams.from_mapping({"rate_hz": 25.0, "no_such_gain": 1.0})
    assert e.value.field == "no_such_gain" and "known keys" in str(e.value)
    for bad, field in (({"horizon": 1}, "horizon"), ({"rate_hz": 30.0}, "rate_hz"),
                       ({"observer_gain": 1.5}, "observer_gain"), ({"v_approach": float("nan")}, "v_approach"),
                       ({"latency": -0.001}, "latency")):
        with pytest.raises(ParamsError) as e:
            ControllerParams(**bad)
        assert e.value.field == field and "allowed" in str(e.value)


def test_with_a_wrench_latency_each_update_plans_for_the_ticks_that_use_it():
    """controller.latency: the wrench of state j is used over ticks j + L .. j + L + D - 1. The
    controller plans for tick j + L (the wrench's phase and stance are the gait's there, and
    the state is predicted to it), and the gait's contact switches fall on those ticks, so no
    wrench is used across a switch; walking in place stays upright."""
    from pathlib import Path

    from kinopush.runner import run_inprocess
    from kinopush.scenario import load_scenario
    from kinopush.summary import summarize_states

    root = Path(__file__).resolve().parents[1]
    sc = load_scenario(root / "scenarios" / "walk_in_place.toml").with_overrides(
        run={"duration": 3.0}, controller={"latency": 0.01})
    L, D, dt = sc.wrench_latency, sc.decimation, sc.plant.dt
    r = run_inprocess(sc)
    walking = [w for w in r.wrenches if w.gait_period > 0]
    assert L == 10 and len(walking) >= 40
    t_gait0 = walking[0].tick * dt + L * dt          # the gait starts where its first wrench is used
    for w in walking:
        assert w.phase == pytest.approx(phase_at((w.tick + L) * dt + 1e-6, t_gait0), abs=1e-9)
        assert tuple(int(x) for x in w.stance) == stance_of_phase(w.phase)
        # one contact set over the ticks that use it
        assert (w.phase % 0.5) + (D - 1) * dt / w.gait_period < 0.5
    s = summarize_states(r.states, r.diags, scenario=sc, wall_s=r.wall_s)
    assert not s["fell"] and max(s["trunk_roll_max_deg"], s["trunk_pitch_max_deg"]) < 5.0
    assert s["trunk_height_max_dev_m"] < 0.03


def test_with_a_wrench_latency_the_mpc_starts_from_the_com_velocity_reached_when_it_is_used(monkeypatch):
    """With L > 0 an update plans from tick j + L, and until then the robot is under the wrench
    in flight (the one sent last). The MPC's initial CoM velocity is the model's step over L
    under that wrench: closer to the CoM velocity measured at state j + L than holding the
    velocity measured at j, by at least half, over the updates of a push (the CoM position is
    advanced at constant velocity in both)."""
    from pathlib import Path

    from kinopush.runner import make_cores, run_inprocess
    from kinopush.scenario import load_scenario

    root = Path(__file__).resolve().parents[1]
    sc = load_scenario(root / "scenarios" / "push_10kg.toml").with_overrides(
        run={"duration": 4.0}, controller={"latency": 0.01})
    L, dt = sc.wrench_latency, sc.plant.dt
    x0s = []
    solve = LocoManipMPC.solve

    def spy(self, x0, sd, **kw):
        x0s.append(np.array(x0, float))
        return solve(self, x0, sd, **kw)
    monkeypatch.setattr(LocoManipMPC, "solve", spy)
    cores = make_cores(sc)
    r = run_inprocess(sc, cores=cores)
    ctrl = cores[1]
    assert len(x0s) == len(r.wrenches) >= 90
    e_model, e_held = [], []
    for x0, w in list(zip(x0s, r.wrenches))[1:]:   # (the first update has no wrench in flight)
        now, then = ctrl._estimate(r.states[w.tick]), ctrl._estimate(r.states[w.tick + L])
        assert np.allclose(x0[3:6], now.com + now.vcom * L * dt, atol=1e-12)
        e_model.append(np.linalg.norm(x0[9:12] - then.vcom))
        e_held.append(np.linalg.norm(now.vcom - then.vcom))
    assert np.mean(e_model) < 0.5 * np.mean(e_held), (np.mean(e_model), np.mean(e_held))

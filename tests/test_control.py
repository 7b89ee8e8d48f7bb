"""Controller/mapper unit tests: MPC QP structure, physics of the static solution, gait helpers."""
import math

import numpy as np
import pytest

from kinopush.controller.gait import foothold, phase_at, stance_of_phase, swing_point
from kinopush.controller.mpc import NU, NX, LocoManipMPC, MpcParams, StageData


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
    nnz = len(mpc._rows)
    U, st = mpc.solve(_x0(), _stage(10, stance=(0, 1)), I_c_world=np.diag([0.65, 0.59, 0.18]))
    assert st == 0 and len(mpc._rows) == nnz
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

    from kinopush.controller.core import home_q, srbd_inertia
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

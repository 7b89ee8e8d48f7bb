"""Planner fidelity (issue 15): no part of the robot inside the box, static torques within the
motor limits, a push that slides the box on its true normal force, a pre-check that refuses
no feasible task, the box yaw, infeasibility messages with the model's numbers.

The main test checks every pose of the benchmark's 50 setups and the paper's three with code
that shares nothing with the planner or its verifier: the plant's own scene
(``build_scene`` with the task's box), MuJoCo forward kinematics, ``mj_geomDistance`` between the
box and every robot geom (visual ones included), numpy statics, and the static joint torques
from MuJoCo's inverse dynamics (``mj_inverse`` at rest, the contact forces through
``mj_applyFT``).
"""
from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from kinopush.models import HECTOR_XML, JOINT_NAMES, TAU_MAX, BoxGeometry, build_scene
from kinopush.planner.cli import bench_tasks
from kinopush.planner.kinematics import HectorKinematics, matrix_to_quat, rpy_to_matrix
from kinopush.planner.pose import (GRAVITY, PlanInfeasible, PlannerOptions, PosePlanner, PoseTask,
                                   _geom_front)
from kinopush.planner.verify import verify_solution

PAPER = [PoseTask(size_m=(0.3, 0.3, 0.3), mass_kg=5.0, mu_ground=0.7),
         PoseTask(size_m=(0.5, 0.5, 0.5), mass_kg=10.0, mu_ground=0.4),
         PoseTask(size_m=(0.7, 0.7, 0.7), mass_kg=15.0, mu_ground=0.5)]
R_HAND = 0.025


@pytest.fixture(scope="module")
def planner():
    return PosePlanner.build()


def _independent_check(task, sol) -> dict:
    """Distances, statics, torques and sliding of one pose, computed from MuJoCo alone."""
    yaw = task.yaw_rad
    box = BoxGeometry(size_m=task.size_m, mass_kg=task.mass_kg, mu_ground=task.mu_ground,
                      p_xy_W=task.p_box_W[:2], yaw_rad=yaw, mu_hand=task.mu_hand)
    m = build_scene(box=box)
    d = mujoco.MjData(m)
    d.qpos[:3], d.qpos[3:7] = sol.p_base_W, sol.quat_WB_wxyz
    for n, qi in zip(JOINT_NAMES, sol.q):
        d.qpos[m.jnt_qposadr[m.joint(n).id]] = qi
    mujoco.mj_forward(m, d)
    robot = [g for g in range(m.ngeom) if m.body_rootid[m.geom_bodyid[g]] == m.body("trunk").id]
    dist = {m.geom(g).name: mujoco.mj_geomDistance(m, d, g, m.geom("box").id, 1.0, None) for g in robot}
    floor = {m.geom(g).name: mujoco.mj_geomDistance(m, d, g, m.geom("floor").id, 1.0, None) for g in robot}
    n_f = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    t_f = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    # robot statics about the world origin, forces from the solution, points from MuJoCo
    com = d.subtree_com[m.body("trunk").id]
    m_r = sum(m.body_mass[b] for b in range(m.nbody) if m.body_rootid[b] == m.body("trunk").id)
    wrenches = []   # (body, point, force on the robot, moment on the robot)
    for k, s in enumerate(("left", "right")):
        wrenches.append((f"{s}_foot", d.site(f"{s}_foot").xpos.copy(), sol.F_foot_W[k],
                         sol.M_foot[k, 0] * t_f + sol.M_foot[k, 1] * np.array([0, 0, 1.0])))
        wrenches.append((f"{s}_forearm", d.site(f"{s}_hand").xpos + R_HAND * n_f, -sol.F_hand_W[k], np.zeros(3)))
    F = sum(w[2] for w in wrenches) + m_r * np.array([0, 0, -GRAVITY])
    M = sum(np.cross(w[1], w[2]) + w[3] for w in wrenches) + np.cross(com, m_r * np.array([0, 0, -GRAVITY]))
    # torques: inverse dynamics at rest of the robot alone, minus the contact forces' share
    mr = mujoco.MjModel.from_xml_path(str(HECTOR_XML))
    dr = mujoco.MjData(mr)
    dr.qpos[:] = d.qpos[:mr.nq]
    mujoco.mj_forward(mr, dr)
    ext = np.zeros(mr.nv)
    for body, p, f, mo in wrenches:
        mujoco.mj_applyFT(mr, dr, np.asarray(f, float), np.asarray(mo, float), np.asarray(p, float),
                          mr.body(body).id, ext)
    dr.qacc[:] = 0.0
    mujoco.mj_inverse(mr, dr)
    net = dr.qfrc_inverse - ext   # = the actuators' share; its base rows are the robot statics
    tau = np.array([net[mr.jnt_dofadr[mr.joint(n).id]] for n in JOINT_NAMES])
    # the box: it slides on its true normal force, and does not tip
    Fh = np.asarray(sol.F_hand_W)
    N = task.mass_kg * GRAVITY - Fh[:, 2].sum()
    push = float((Fh @ n_f).sum())
    hand_pts = np.array([d.site(f"{s}_hand").xpos + R_HAND * n_f for s in ("left", "right")])
    og = np.array([*task.p_box_W[:2], 0.0])
    M_box = sum(np.cross(hand_pts[k] - og, Fh[k]) for k in range(2))
    return dict(
        gap_body=min(v for k, v in dist.items() if not k.endswith("_hand")),
        gap_body_geom=min((v, k) for k, v in dist.items() if not k.endswith("_hand"))[1],
        gap_hands=[dist["left_hand"], dist["right_hand"]],
        floor_min=min(v for k, v in floor.items() if not k.endswith(("_foot", "_hand"))),
        floor_hands=min(floor["left_hand"], floor["right_hand"]),
        feet_on_floor=[floor["left_foot"], floor["right_foot"]],
        statics=max(np.abs(F).max(), np.abs(M).max(), np.abs(net[:6]).max()),
        tau=tau, tau_ratio=float((np.abs(tau) / TAU_MAX).max()),
        slide_margin_N=push - task.mu_ground * N, N=N,
        cop_x=float((M_box @ t_f) / N), side_force=float((Fh @ t_f).sum()),
    )


def test_every_pose_verified_independently(planner):
    """The 50 seeded setups and the paper's three: all solve; no robot geom (visual ones
    included) inside the box, the hands on its face, statics to 1e-6, torques within the motor
    limits, the push >= mu_g N on the true normal force, the box not tipping."""
    tasks = bench_tasks(50, 2024) + PAPER
    found = []
    for i, task in enumerate(tasks):
        sol = planner.solve(task)
        r = _independent_check(task, sol)
        found.append(r)
        where = f"setup {i}: {task}"
        assert r["gap_body"] > 0.0, f"{where}: {r['gap_body_geom']} {r['gap_body']:.4f} m inside the box"
        assert np.all(np.abs(r["gap_hands"]) < 1e-6), where
        assert r["floor_min"] > 0.0 and r["floor_hands"] > -1e-6, where
        assert np.all(np.abs(r["feet_on_floor"]) < 1e-6), where
        assert r["statics"] < 1e-6, where
        assert r["tau_ratio"] <= 1.0 + 1e-7, where   # IPOPT's bound relaxation: 1e-8
        np.testing.assert_allclose(sol.tau_static, r["tau"], atol=1e-6, err_msg=where)
        assert r["slide_margin_N"] >= 0.0, f"{where}: push short of friction by {-r['slide_margin_N']} N"
        assert abs(r["cop_x"]) <= 0.8 * task.size_m[0] / 2 + 1e-6 and abs(r["side_force"]) < 1e-6, where
        # the planner's own verifier agrees
        rep = verify_solution(task=task, solution=sol)
        assert rep.ok, f"{where}\n{rep}"
        assert rep.measured["min_body_gap_m"] == pytest.approx(r["gap_body"], abs=1e-6)
    gaps = [r["gap_body"] for r in found]
    # the clearance the planner keeps (body_clearance 0.04 m; the forearm's wrist end, which joins
    # the hand, has none of its own) is what MuJoCo measures
    assert min(gaps) > 0.015


def test_symbolic_geoms_joints_and_static_torques_match_mujoco():
    """The NLP's geom frames are MuJoCo's; its static torques are MuJoCo's qfrc_bias - J^T F at
    rest, for random configurations and random contact wrenches."""
    import casadi as ca

    kin = HectorKinematics(HECTOR_XML)
    m = kin.model
    d = mujoco.MjData(m)
    pb, rpy, q = ca.SX.sym("p", 3), ca.SX.sym("r", 3), ca.SX.sym("q", 16)
    F = ca.SX.sym("F", 4, 3)
    Mm = ca.SX.sym("M", 2, 3)
    k = kin.forward(pb, rpy_to_matrix(rpy), q)
    bodies = ["left_foot", "right_foot", "left_forearm", "right_forearm"]
    pts = [k.site_p[f"{b.split('_')[0]}_{'foot' if 'foot' in b else 'hand'}"] for b in bodies]
    forces = [(kin.body_id(b), pts[i], F[i, :].T, Mm[i, :].T if i < 2 else None) for i, b in enumerate(bodies)]
    names = sorted(kin.geom_ids)
    f = ca.Function("f", [pb, rpy, q, F, Mm], [kin.static_torques(k, forces),
                                                ca.horzcat(*[k.geom_p[n] for n in names]),
                                                ca.horzcat(*[ca.vec(k.geom_R[n]) for n in names])])
    rng = np.random.default_rng(3)
    err_tau = err_geom = 0.0
    jac_p, jac_r = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(30):
        p0, r0 = rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3)
        q0 = rng.uniform(kin.q_range[:, 0], kin.q_range[:, 1])
        F0, M0 = rng.normal(0, 50, (4, 3)), rng.normal(0, 5, (2, 3))
        tau, gp, gR = (np.array(v) for v in f(p0, r0, q0, F0, M0))
        d.qpos[:] = kin.qpos(p0, matrix_to_quat(rpy_to_matrix(r0)), q0)
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        ext = np.zeros(m.nv)
        for i, b in enumerate(bodies):
            site = f"{b.split('_')[0]}_{'foot' if 'foot' in b else 'hand'}"
            mujoco.mj_jac(m, d, jac_p, jac_r, d.site(site).xpos, m.body(b).id)
            ext += jac_p.T @ F0[i] + (jac_r.T @ M0[i] if i < 2 else 0.0)
        ref = (d.qfrc_bias - ext)[[m.jnt_dofadr[m.joint(n).id] for n in JOINT_NAMES]]
        err_tau = max(err_tau, np.abs(tau.ravel() - ref).max())
        ids = [kin.geom_ids[n] for n in names]
        err_geom = max(err_geom, np.abs(gp - d.geom_xpos[ids].T).max(),
                       np.abs(gR.reshape(3, 3, -1, order="F") - d.geom_xmat[ids].reshape(-1, 3, 3).transpose(1, 2, 0)).max())
    assert err_tau < 1e-9 and err_geom < 1e-12


def test_the_smooth_geom_fronts_bound_mujoco_from_above_by_at_most_a_millimetre():
    """One NLP row per geom: its smoothed front (support point along the face normal) is never
    behind the geom's true front (MuJoCo's distance to a plane in front of it) and at most
    1 mm ahead."""
    import casadi as ca

    kin = HectorKinematics(HECTOR_XML)
    pb, rpy, q = ca.SX.sym("p", 3), ca.SX.sym("r", 3), ca.SX.sym("q", 16)
    k = kin.forward(pb, rpy_to_matrix(rpy), q)
    names = [n for n in sorted(kin.geom_ids) if not n.endswith("_hand")]
    f = ca.Function("f", [pb, rpy, q], [ca.vertcat(*[_geom_front(kin, k, n) for n in names])])
    # a plane ahead of the robot (a thin, wide box), to measure each geom's true front
    spec = mujoco.MjSpec.from_file(str(HECTOR_XML))
    wall = spec.worldbody.add_body(name="wall", pos=[2.0, 0, 0])
    wall.add_geom(name="wall", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.001, 5, 5])
    m = spec.compile()
    d = mujoco.MjData(m)
    rng = np.random.default_rng(5)
    over = []
    for _ in range(40):
        p0, r0 = rng.uniform(-0.2, 0.2, 3), rng.uniform([-0.6, -0.6, -1.2], [0.6, 0.6, 1.2])
        q0 = rng.uniform(kin.q_range[:, 0], kin.q_range[:, 1])
        fronts = np.array(f(p0, r0, q0)).ravel()
        d.qpos[:] = kin.qpos(p0, matrix_to_quat(rpy_to_matrix(r0)), q0)
        mujoco.mj_kinematics(m, d)
        for n, x in zip(names, fronts):
            true = 2.0 - 0.001 - mujoco.mj_geomDistance(m, d, m.geom(n).id, m.geom("wall").id, 5.0, None)
            over.append(x - true)
    assert min(over) >= -1e-6 and max(over) <= 1e-3


def test_the_two_refused_tasks_of_the_issue_are_solved(planner):
    """Both were refused by the old pre-check (N under the box CoM): 20 kg 0.3 m cube mu_g 0.74,
    and 5 kg 0.3 m cube mu_g 0.3 with mu_hand 0.1."""
    for task in (PoseTask(size_m=(0.3, 0.3, 0.3), mass_kg=20.0, mu_ground=0.74),
                 PoseTask(size_m=(0.3, 0.3, 0.3), mass_kg=5.0, mu_ground=0.3, mu_hand=0.1)):
        planner.precheck(task)
        sol = planner.solve(task)
        r = _independent_check(task, sol)
        assert r["gap_body"] > 0 and r["tau_ratio"] <= 1.0 + 1e-7 and r["slide_margin_N"] >= 0, task
        assert verify_solution(task=task, solution=sol).ok


@pytest.mark.parametrize("task", [
    PoseTask(size_m=(0.5, 0.5, 0.5), mass_kg=26.0, mu_ground=0.7),    # foot friction (from 25.6 kg)
    PoseTask(size_m=(0.06, 0.5, 1.0), mass_kg=10.0, mu_ground=1.2),   # tips over its front edge
    PoseTask(size_m=(0.3, 0.3, 0.3), mass_kg=34.0, mu_ground=0.55),
], ids=["foot", "tip", "heavy-short"])
def test_a_task_the_precheck_refuses_has_no_pose(planner, task):
    """The pre-check's conditions are implied by the NLP's constraints: the tasks it refuses,
    IPOPT (without the pre-check) cannot solve either."""
    with pytest.raises(PlanInfeasible) as ei:
        planner.precheck(task)
    assert ei.value.reason.startswith("cannot slide the box")
    x, _ = planner._solve_raw(task, planner._guess_from(planner.x_home, None, task))
    assert x is None


def test_infeasibility_names_the_binding_requirement_with_the_models_numbers(planner):
    o = planner.opts
    mu_hc = 0.8 * o.hand_cone_scale
    # foot friction: the least push is with the hands lifting at their cone: P = mu_g m_o g / (1 + mu_g mu_hc)
    task = PoseTask(size_m=(0.5, 0.5, 0.5), mass_kg=200.0, mu_ground=0.7)
    with pytest.raises(PlanInfeasible) as ei:
        planner.solve(task)
    e = ei.value
    assert "foot friction" in e.reason and e.details["binding"] == ["foot"]
    P = 0.7 * 200 * GRAVITY / (1 + 0.7 * mu_hc)
    assert e.details["foot.push_N"] == pytest.approx(P, rel=1e-9)
    assert e.details["foot.foot_friction_N"] == pytest.approx(planner.kin.total_mass * GRAVITY + mu_hc * P, rel=1e-9)
    assert f"{P:.1f} N" in e.reason and "16.721 kg" in e.reason
    # tipping: a thin, tall, grippy box; the needed down-force exceeds the hand cone
    task = PoseTask(size_m=(0.06, 0.5, 1.0), mass_kg=10.0, mu_ground=1.2)
    with pytest.raises(PlanInfeasible) as ei:
        planner.solve(task)
    e = ei.value
    assert "tips forward" in e.reason and e.details["binding"] == ["tip_forward"]
    a = (1 - o.box_cop_margin) * 0.06 / 2
    P, d = e.details["tip_forward.push_N"], e.details["tip_forward.hand_down_force_N"]
    assert d == pytest.approx(mu_hc * P, rel=1e-9) and P == pytest.approx(1.2 * (10 * GRAVITY + d), rel=1e-9)
    assert e.details["tip_forward.restoring_moment_Nm"] == pytest.approx(a * (10 * GRAVITY + d), rel=1e-9)
    # IPOPT: with motors of a tenth of the strength no pose exists; relaxing the torque rows
    # (and nothing else) gives one, which needs more than that at a shoulder
    weak = PosePlanner.build(options=PlannerOptions(torque_limit_fraction=0.1))
    with pytest.raises(PlanInfeasible) as ei:
        weak.solve(PoseTask(size_m=(0.5, 0.5, 0.5), mass_kg=20.0, mu_ground=0.8))
    e = ei.value
    assert "no pose meets the static joint torques within the motor limits" in e.reason
    assert e.details["row"].endswith("static torque within the motor limit")
    assert abs(e.details["value"]) > e.details["upper"] == pytest.approx(3.35)
    assert "(allowed [-3.35, 3.35])" in e.reason


def test_box_yaw_gives_the_rotated_pose(planner):
    """The NLP is solved in the face frame: a yawed box gives the zero-yaw pose rotated about
    the world z axis, and it verifies."""
    yaw = 0.6
    R = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
    t0 = PoseTask(size_m=(0.5, 0.6, 0.5), mass_kg=10.0, mu_ground=0.4, p_box_W=(0.7, 0.1, 0.25))
    t1 = PoseTask(size_m=(0.5, 0.6, 0.5), mass_kg=10.0, mu_ground=0.4, p_box_W=tuple(R @ [0.7, 0.1, 0.25]),
                  yaw_rad=yaw)
    s0, s1 = planner.solve(t0), planner.solve(t1)
    for f in ("p_base_W", "p_com_W", "p_hand_W", "p_foot_W", "F_hand_W", "F_foot_W"):
        np.testing.assert_allclose(np.atleast_2d(getattr(s1, f)), np.atleast_2d(getattr(s0, f)) @ R.T, atol=1e-5,
                                   err_msg=f)
    np.testing.assert_allclose(s1.q, s0.q, atol=1e-5)
    assert s1.rpy_WB[2] == pytest.approx(s0.rpy_WB[2] + yaw, abs=1e-6) and s1.yaw_face_rad == yaw
    r = _independent_check(t1, s1)
    assert r["gap_body"] > 0 and r["slide_margin_N"] >= 0 and r["statics"] < 1e-6
    assert verify_solution(task=t1, solution=s1).ok


def test_the_push_is_the_mpcs_steady_state_on_the_true_normal_force(planner):
    """The MPC's box model (MpcParams.box_normal_friction): m_o dv/dt = sum F_x - mu_g (m_o g -
    sum F_z). With slide_margin 0 the plan is its steady state (the push exceeds friction by
    the NLP's 1e-6 N floor), and the hands' downward force is in it (the old plan pushed with
    mu_g m_o g only: 0.973-0.992 of the friction)."""
    for task in PAPER:
        s = planner.solve(task)
        Fh = s.F_hand_W
        friction = task.mu_ground * (task.mass_kg * GRAVITY - Fh[:, 2].sum())
        assert 0.0 <= Fh[:, 0].sum() - friction < 1e-5
        assert Fh[:, 2].sum() < 0 and Fh[:, 0].sum() > task.mu_ground * task.mass_kg * GRAVITY
    p = PosePlanner.build(options=PlannerOptions(slide_margin=0.05))
    s = p.solve(PAPER[1])
    Fh = s.F_hand_W
    assert Fh[:, 0].sum() == pytest.approx(1.05 * 0.4 * (10 * GRAVITY - Fh[:, 2].sum()), rel=1e-7)


def test_the_planner_service_plans_for_the_tasks_box_yaw():
    """PlannerCore passes Task.yaw_box0: the plan faces the yawed box (trunk yaw = box yaw, the
    hands on its face, the push along its x axis) and is verified (ok = 1)."""
    from kinopush.planner.core import PlannerCore
    from kinopush.scenario import from_dict
    from kinopush.tasks import task_from_scenario

    yaw = -0.4
    sc = from_dict({"run": {"duration": 1.0}, "box": {"size": [0.5, 0.5, 0.5], "mass": 10.0, "mu_ground": 0.4,
                                                      "position": [0.7, -0.2], "yaw": yaw}})
    plan = PlannerCore().solve(task=task_from_scenario(sc))
    assert plan.ok, plan.message
    n = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    face = np.array([0.7, -0.2, 0.25]) - 0.25 * n
    hands = np.array(plan.p_hand_W).reshape(2, 3)
    np.testing.assert_allclose((hands + R_HAND * n - face) @ n, 0.0, atol=1e-6)
    assert plan.rpy_WB[2] == pytest.approx(yaw, abs=1e-6)
    Fh = np.array(plan.F_hand_W).reshape(2, 3)
    assert np.all(Fh @ n > 0) and abs(Fh.sum(0) @ np.array([-math.sin(yaw), math.cos(yaw), 0.0])) < 1e-6

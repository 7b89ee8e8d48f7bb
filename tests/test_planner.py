"""Tests of kinopush.planner: symbolic FK, pose optimization, verification, CLI."""
from __future__ import annotations

import numpy as np
import pytest

from kinopush.models import HECTOR_XML, JOINT_NAMES
from kinopush.planner.cli import bench_tasks, main_plan
from kinopush.planner.kinematics import HectorKinematics, matrix_to_quat, rpy_to_matrix
from kinopush.planner.pose import (GRAVITY, PlanInfeasible, PlannerOptions, PosePlanner, PoseTask,
                                   TaskError)
from kinopush.planner.verify import verify_solution

PAPER_SETUPS = {
    "5kg_0.3m_mu0.7": PoseTask(size_m=(0.3, 0.3, 0.3), mass_kg=5.0, mu_ground=0.7),
    "10kg_0.5m_mu0.4": PoseTask(size_m=(0.5, 0.5, 0.5), mass_kg=10.0, mu_ground=0.4),
    "15kg_0.7m_mu0.5": PoseTask(size_m=(0.7, 0.7, 0.7), mass_kg=15.0, mu_ground=0.5),
}
SITES = ("left_hand", "right_hand", "left_shoulder", "right_shoulder", "left_foot", "right_foot",
         "left_hip", "right_hip", "left_toe", "right_heel")


@pytest.fixture(scope="module")
def planner():
    return PosePlanner.build()


@pytest.fixture(scope="module")
def paper_solutions(planner):
    return {k: planner.solve(t) for k, t in PAPER_SETUPS.items()}


# ---------------------------------------------------------------- forward kinematics
def _random_configs(kin, n=60, seed=7):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield (rng.uniform(-1, 1, 3), rng.uniform([-1.0, -1.2, -3.0], [1.0, 1.2, 3.0]),
               rng.uniform(kin.q_range[:, 0], kin.q_range[:, 1]))


def test_symbolic_fk_matches_mujoco():
    import mujoco

    kin = HectorKinematics(HECTOR_XML)
    f = kin.function(SITES)
    m = kin.model
    d = mujoco.MjData(m)
    err = 0.0
    for pb, rpy, q in _random_configs(kin):
        d.qpos[:] = kin.qpos(pb, matrix_to_quat(rpy_to_matrix(rpy)), q)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        P, com = (np.array(v) for v in f(pb, rpy, q))
        ref = np.array([d.site(s).xpos for s in SITES]).T
        err = max(err, np.abs(P - ref).max(), np.abs(com.ravel() - d.subtree_com[1]).max())
    assert err < 1e-9
    assert kin.total_mass == pytest.approx(16.721)


def test_symbolic_fk_matches_pinocchio():
    pin = pytest.importorskip("pinocchio")
    kin = HectorKinematics(HECTOR_XML)
    f = kin.function(SITES)
    model = pin.buildModelFromMJCF(str(HECTOR_XML))
    data = model.createData()
    assert [model.names[i] for i in range(2, model.njoints)] == list(JOINT_NAMES)
    fids = [model.getFrameId(s, pin.FrameType.OP_FRAME) for s in SITES]
    err = 0.0
    for pb, rpy, q in _random_configs(kin, seed=11):
        wxyz = matrix_to_quat(rpy_to_matrix(rpy))
        qp = np.concatenate([pb, wxyz[1:], wxyz[:1], q])  # pinocchio: x y z w
        pin.framesForwardKinematics(model, data, qp)
        com_ref = pin.centerOfMass(model, data, qp)
        P, com = (np.array(v) for v in f(pb, rpy, q))
        ref = np.array([data.oMf[i].translation for i in fids]).T
        err = max(err, np.abs(P - ref).max(), np.abs(com.ravel() - com_ref).max())
    assert err < 1e-9


# ---------------------------------------------------------------- paper setups
@pytest.mark.parametrize("name", list(PAPER_SETUPS))
def test_paper_setups_solve_and_verify(paper_solutions, name):
    task, sol = PAPER_SETUPS[name], paper_solutions[name]
    assert sol.status == "Solve_Succeeded"
    rep = verify_solution(task=task, solution=sol)
    for check in rep.checks:
        assert check.value <= check.limit, str(check)
    for res in ("robot force balance residual", "robot moment balance residual",
                "box side force balance residual", "box yaw moment balance residual",
                "box slides (push >= mu_g N)", "no robot geom inside the box (mj_geomDistance)",
                "reported static torques match MuJoCo"):
        assert rep[res].value < 1e-6
    assert rep["static torques within the motor limits (N m)"].value == 0.0
    assert rep["box does not tip (CoP of N inside the footprint)"].value == 0.0
    assert rep["hands on the box face (sphere touches)"].value < 1e-6
    assert rep["feet on the ground"].value < 1e-6
    assert rep.ok
    assert sol.q.shape == (16,) and sol.p_hand_W.shape == (2, 3) and sol.M_foot.shape == (2, 2)
    d = sol.to_dict()
    assert len(d["q"]) == 16 and d["status"] == sol.status


def test_poses_differ_physically(planner, paper_solutions):
    m_r = planner.kin.total_mass
    mu_hc = planner.opts.hand_cone_scale
    rows = {}
    for name, task in PAPER_SETUPS.items():
        s = paper_solutions[name]
        l, w, h = task.size_m
        # the box slides: the push equals kinetic friction on the true normal force (the box's
        # weight plus the hands' downward force; MpcParams.box_normal_friction's model)
        push = task.mu_ground * (task.mass_kg * GRAVITY - s.F_hand_W[:, 2].sum())
        assert s.F_hand_W[:, 0].sum() == pytest.approx(push, rel=1e-7)
        # robot vertical balance: feet carry the weight minus the box's reaction on the hands
        assert s.F_foot_W[:, 2].sum() == pytest.approx(m_r * GRAVITY + s.F_hand_W[:, 2].sum(), rel=1e-7)
        # the force cost pushes down into the box (unloads the feet) up to the hand cone used
        # by the NLP (mu_hand * sqrt(2)/2, the MPC's inscribed pyramid)
        np.testing.assert_allclose(s.F_hand_W[:, 2], -mu_hc * task.mu_hand * s.F_hand_W[:, 0], rtol=1e-5)
        # the box does not tip: N's centre of pressure stays in the inner 80 % of the footprint
        og = np.asarray(task.p_box_W) - [0, 0, h / 2]
        M = sum(np.cross(s.p_hand_W[n] + [0.025, 0, 0] - og, s.F_hand_W[n]) for n in range(2))
        N = task.mass_kg * GRAVITY - s.F_hand_W[:, 2].sum()
        assert abs(M[1] / N) <= 0.8 * l / 2 + 1e-6 and abs(M[2]) < 1e-6
        # symmetric task -> symmetric pose
        assert s.p_hand_W[0, 1] == pytest.approx(-s.p_hand_W[1, 1], abs=1e-5)
        assert s.F_hand_W[0, 0] == pytest.approx(s.F_hand_W[1, 0], rel=1e-5)
        # hands on the face, inside its height
        assert 0.0 < s.p_hand_W[0, 2] < h
        rows[name] = dict(push=push, com_ahead_of_feet=s.p_com_W[0] - s.p_foot_W[:, 0].mean(),
                          z_h=s.p_hand_W[:, 2].mean(), fz_feet=s.F_foot_W[:, 2].sum(),
                          com_z=s.p_com_W[2], elbow=s.q[12])
    a, b, c = (rows[k] for k in PAPER_SETUPS)
    assert a["push"] < b["push"] < c["push"]  # 35.3 N < 39.9 N < 75.1 N
    # larger push -> CoM further ahead of the feet (the lean that balances the push moment)
    assert a["com_ahead_of_feet"] < b["com_ahead_of_feet"] < c["com_ahead_of_feet"]
    assert c["com_ahead_of_feet"] > 0.15 and a["com_ahead_of_feet"] > 0.03
    # more push -> more down-push -> the feet carry less than the robot's weight
    assert c["fz_feet"] < b["fz_feet"] < a["fz_feet"] < m_r * GRAVITY
    # the hands sit lower on the small box (0.3 m) than on the 0.5 m one; arms bend for the
    # larger boxes instead of hanging straight (elbow at its -10 deg limit on the small box)
    assert a["z_h"] < b["z_h"] and a["z_h"] < 0.3
    assert a["elbow"] > b["elbow"] and a["elbow"] > c["elbow"]
    # the larger boxes are pushed from near standing height (home CoM 0.452 m); the light,
    # grippy 0.3 m box would tip if pushed high (F z_h <= N * 0.8 l/2), so the hands go low
    # and the robot crouches for it
    for r in (b, c):
        assert r["com_z"] > 0.43
    assert a["com_z"] < b["com_z"] - 0.05


def test_random_setups_converge_and_verify(planner):
    for task in bench_tasks(10, seed=99):
        s = planner.solve(task)
        rep = verify_solution(task=task, solution=s)
        assert rep.ok, f"{task}\n{rep}"
        assert s.iterations <= 100  # well inside max_iter; solve times: kinopush bench plan


# ---------------------------------------------------------------- infeasible & errors
def test_infeasible_heavy_box(planner):
    task = PoseTask(size_m=(0.5, 0.5, 0.5), mass_kg=200.0, mu_ground=0.7)
    with pytest.raises(PlanInfeasible) as ei:
        planner.solve(task)
    assert "foot friction" in ei.value.reason
    assert ei.value.details["push_force_N"] == pytest.approx(0.7 * 200 * GRAVITY)


def test_infeasible_detected_by_ipopt():
    p = PosePlanner.build(options=PlannerOptions(foot_separation_min=1.0), warm_start=False)
    with pytest.raises(PlanInfeasible) as ei:
        p.solve(PoseTask(size_m=(0.5, 0.5, 0.5), mass_kg=5.0, mu_ground=0.4))
    assert "foot lateral separation" in ei.value.reason
    assert "IPOPT" in ei.value.reason


def test_task_validation():
    with pytest.raises(TaskError) as ei:
        PoseTask(size_m=(0.5, 0.5, 4.0), mass_kg=5.0, mu_ground=0.4)
    assert ei.value.field == "size_m[h]"
    with pytest.raises(TaskError):
        PoseTask(size_m=(0.5, 0.5, 0.5), mass_kg=-1.0, mu_ground=0.4)
    with pytest.raises(TaskError):
        PoseTask(size_m=(0.5, 0.5, 0.5), mass_kg=1.0, mu_ground=0.0)


def test_cli_plan_ok_json(capsys):
    import json

    rc = main_plan(["--mass", "10", "--size", "0.5", "0.5", "0.5", "--mu-ground", "0.4", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["verification"]["ok"] and len(out["q"]) == 16
    fz = sum(f[2] for f in out["F_hand_W"])
    assert fz < 0 and sum(f[0] for f in out["F_hand_W"]) == pytest.approx(0.4 * (10 * GRAVITY - fz))


def test_cli_infeasible_exit_3(capsys):
    rc = main_plan(["--mass", "200", "--size", "0.5", "0.5", "0.5", "--mu-ground", "0.7"])
    assert rc == 3
    assert "foot friction" in capsys.readouterr().err


@pytest.mark.parametrize("argv,name", [
    (["--mass", "-1", "--size", "0.5", "0.5", "0.5", "--mu-ground", "0.4"], "--mass"),
    (["--mass", "5", "--size", "0.5", "5", "0.5", "--mu-ground", "0.4"], "--size W"),
    (["--mass", "5", "--size", "0.01", "0.5", "0.5", "--mu-ground", "0.4"], "--size L"),
    (["--mass", "5", "--size", "0.5", "0.5", "0.5", "--mu-ground", "0"], "--mu-ground"),
    (["--mass", "5", "--size", "0.5", "0.5", "0.5", "--mu-ground", "0.4", "--mu-hand", "-2"], "--mu-hand"),
])
def test_cli_bad_args_exit_2(capsys, argv, name):
    assert main_plan(argv) == 2
    err = capsys.readouterr().err
    assert name in err and "allowed range" in err


def test_cli_missing_arg_exit_2(capsys):
    with pytest.raises(SystemExit) as ei:
        main_plan(["--mass", "5"])
    assert ei.value.code == 2
    assert "--size" in capsys.readouterr().err


def test_render(tmp_path, planner, paper_solutions):
    from kinopush.planner.render import render_pose

    name = "10kg_0.5m_mu0.4"
    try:
        path = render_pose(task=PAPER_SETUPS[name], solution=paper_solutions[name],
                           path=tmp_path / "p.png", width=320, height=240)
    except Exception as exc:  # pragma: no cover - no GL on this machine
        pytest.skip(f"offscreen rendering unavailable: {exc}")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000


@pytest.mark.parametrize("name", list(PAPER_SETUPS))
def test_toes_keep_their_clearance_from_the_box_face(paper_solutions, name):
    """MuJoCo FK of the pose: the toe sites stay toe_clearance (0.05 m) behind the face. In the
    crouched 5 kg pose the hip-roll motor housings (collision geoms since issue 15) are the
    nearest parts with a clearance of their own: exactly body_clearance (0.04 m) off the face
    (to the 0.45 mm the smooth cylinder bound may add)."""
    import mujoco

    from kinopush.models import HECTOR_XML, JOINT_NAMES, BoxGeometry, build_scene

    sol, task, opts = paper_solutions[name], PAPER_SETUPS[name], PlannerOptions()
    m = mujoco.MjModel.from_xml_path(str(HECTOR_XML))
    d = mujoco.MjData(m)
    d.qpos[:3], d.qpos[3:7] = sol.p_base_W, sol.quat_WB_wxyz
    for n, qi in zip(JOINT_NAMES, sol.q):
        d.qpos[m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n)]] = qi
    mujoco.mj_kinematics(m, d)
    face = task.p_box_W[0] - task.size_m[0] / 2
    gap = [face - d.site(f"{s}_toe").xpos[0] for s in ("left", "right")]
    assert min(gap) >= opts.toe_clearance - 1e-6
    if name.startswith("5kg"):
        box = BoxGeometry(size_m=task.size_m, mass_kg=task.mass_kg, mu_ground=task.mu_ground,
                          p_xy_W=task.p_box_W[:2])
        ms = build_scene(box=box)
        ds = mujoco.MjData(ms)
        ds.qpos[:ms.nq - 7] = d.qpos
        ds.qpos[ms.nq - 7:ms.nq - 4] = task.p_box_W
        mujoco.mj_kinematics(ms, ds)
        for s in ("left", "right"):
            g = mujoco.mj_geomDistance(ms, ds, ms.geom(f"{s}_hip_roll_motor").id, ms.geom("box").id, 1.0, None)
            assert opts.body_clearance - 1e-6 <= g <= opts.body_clearance + 5e-4   # active

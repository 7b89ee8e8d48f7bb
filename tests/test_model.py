"""HECTOR model: MuJoCo and Pinocchio load models/hector/hector.xml and must agree.

Conventions under test (see kinopush.robot): MuJoCo qpos quaternion is w-x-y-z, Pinocchio's
x-y-z-w; MuJoCo qvel[:3] is the trunk-origin velocity in world axes, Pinocchio v[:3] in trunk
axes (angular velocity in trunk axes for both). Hence ``J_pin = J_mj T`` and
``tau_pin = T^T qfrc_mj`` with ``T = blockdiag(R_WB, I)``.

Inverse dynamics: MuJoCo's ``qfrc_inverse = M qacc + qfrc_bias - qfrc_passive`` (in free space,
no constraints), where ``M`` contains the armature and ``qfrc_passive = -damping * qvel`` (no
springs, no friction loss, no fluid). Pinocchio's ``rnea`` contains the armature but not the
damping. We compare (a) MuJoCo against a Pinocchio model with its armature zeroed plus
``armature * a`` and ``damping * v`` added by hand from MuJoCo's ``dof_armature``/``dof_damping``,
and (b) MuJoCo against ``PinRobot.rnea(..., include_damping=True)``.
"""
from __future__ import annotations

import math

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from kinopush.models import (HECTOR_XML, JOINT_NAMES, SCENE_XML, SITES, TAU_MAX, BoxGeometry,
                             build_scene)
from kinopush.robot import (JOINT_V_SLICE, NQ, NV, PinRobot, R_from_quat_wxyz, R_from_rpy,
                            mj_to_pin_a, mj_to_pin_q, mj_to_pin_tau, mj_to_pin_v, pin_to_mj_q,
                            pin_qv_from_state, pin_to_mj_tau, pin_to_mj_v, quat_wxyz_to_xyzw, quat_xyzw_to_wxyz,
                            rpy_from_R)

N_SAMPLES = 120
DEG = math.pi / 180.0


@pytest.fixture(scope="module")
def mj():
    model = mujoco.MjModel.from_xml_path(str(HECTOR_XML))
    return model, mujoco.MjData(model)


@pytest.fixture(scope="module")
def robot():
    return PinRobot.load()


def random_states(model, n=N_SAMPLES, seed=1234):
    """Seeded random robot states: (qpos, qvel, qacc) in MuJoCo's convention."""
    rng = np.random.default_rng(seed)
    lo, hi = model.jnt_range[1:].T
    for _ in range(n):
        qpos = np.empty(NQ)
        qpos[:3] = rng.uniform(-2.0, 2.0, 3)
        quat = rng.normal(size=4)
        qpos[3:7] = quat / np.linalg.norm(quat)
        qpos[7:] = rng.uniform(lo, hi)
        qvel = np.concatenate([rng.normal(0, 1.0, 3), rng.normal(0, 2.0, 3), rng.normal(0, 5.0, 16)])
        qacc = np.concatenate([rng.normal(0, 5.0, 3), rng.normal(0, 10.0, 3), rng.normal(0, 50.0, 16)])
        yield qpos, qvel, qacc


def mj_forward(model, data, qpos, qvel=None):
    data.qpos[:] = qpos
    data.qvel[:] = 0.0 if qvel is None else qvel
    mujoco.mj_forward(model, data)


# ----------------------------------------------------------------------------- structure


def test_joint_order_and_indices(mj, robot):
    model, _ = mj
    assert robot.joint_names == JOINT_NAMES
    assert tuple(model.joint(i).name for i in range(1, model.njnt)) == JOINT_NAMES
    assert model.joint(0).name == "floating_base" and model.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE
    assert (robot.model.nq, robot.model.nv) == (NQ, NV) == (model.nq, model.nv)
    assert JOINT_V_SLICE == slice(6, 22) and robot.joint_v_slice == JOINT_V_SLICE
    for i, name in enumerate(JOINT_NAMES):
        assert robot.joint_v_index[name] == 6 + i == model.jnt_dofadr[model.joint(name).id]
        assert robot.joint_q_index[name] == 7 + i == model.jnt_qposadr[model.joint(name).id]
    for s in SITES:
        assert s in robot.site_names


def test_wrong_joint_order_raises(tmp_path):
    path = tmp_path / "two.xml"
    path.write_text('<mujoco><worldbody><body name="b"><freejoint name="floating_base"/>'
                    '<geom size="0.1" mass="1"/><body><joint name="left_knee" axis="0 1 0"/>'
                    '<geom size="0.1" mass="1"/></body></body></worldbody></mujoco>')
    with pytest.raises(ValueError):
        PinRobot.load(mjcf=path)


def test_total_mass(mj, robot):
    model, _ = mj
    m_mj = model.body_subtreemass[model.body("trunk").id]
    assert abs(m_mj - robot.total_mass) < 1e-9
    assert abs(m_mj - model.body_mass.sum()) < 1e-9  # nothing outside the trunk subtree
    assert 16.4 <= robot.total_mass <= 17.0


def test_pinocchio_reads_armature_and_damping(mj, robot):
    model, _ = mj
    np.testing.assert_array_equal(robot.model.armature, model.dof_armature)
    np.testing.assert_array_equal(robot.model.damping, model.dof_damping)
    np.testing.assert_array_equal(model.dof_armature[JOINT_V_SLICE], 0.01)
    np.testing.assert_array_equal(model.dof_damping[JOINT_V_SLICE], 0.1)
    np.testing.assert_array_equal(model.dof_armature[:6], 0.0)
    np.testing.assert_array_equal(model.dof_frictionloss, 0.0)
    np.testing.assert_array_equal(model.jnt_stiffness, 0.0)


def test_collision_geoms_do_not_change_the_dynamics(mj):
    """The body shells (issue 15) have no mass: without any geom but the feet and hands the
    model has the same body masses, centres of mass and inertias, to the bit."""
    model, _ = mj
    spec = mujoco.MjSpec.from_file(str(HECTOR_XML))
    for g in list(spec.geoms):
        if g.name not in ("left_foot", "right_foot", "left_hand", "right_hand"):
            spec.delete(g)
    bare = spec.compile()
    assert bare.ngeom == 4 and model.ngeom > 20
    for f in ("body_mass", "body_ipos", "body_iquat", "body_inertia", "body_pos", "body_quat"):
        np.testing.assert_array_equal(getattr(bare, f), getattr(model, f), err_msg=f)


def _collides(m, a, b):
    return bool((m.geom_contype[a] & m.geom_conaffinity[b]) | (m.geom_contype[b] & m.geom_conaffinity[a]))


def test_what_collides_with_what():
    """Every robot geom (a collision geom for each part, motor housings included) touches the
    box; only the feet, hands and trunk touch the floor; no robot geom touches another."""
    m = build_scene(box=BoxGeometry(size_m=(0.5, 0.5, 0.5), mass_kg=10.0, mu_ground=0.5, p_xy_W=(0.6, 0.0)))
    trunk = m.body("trunk").id
    robot = [g for g in range(m.ngeom) if m.body_rootid[m.geom_bodyid[g]] == trunk]
    names = {m.geom(g).name for g in robot}
    for part in ("hip_roll_motor", "hip_pitch_motor", "thigh", "thigh_motor1", "thigh_motor2", "calf",
                 "foot", "foot_upper", "shoulder_motor", "upper_arm", "forearm", "hand"):
        assert {f"left_{part}", f"right_{part}"} <= names, part
    box, floor = m.geom("box").id, m.geom("floor").id
    assert all(_collides(m, g, box) for g in robot)
    assert {m.geom(g).name for g in robot if _collides(m, g, floor)} == {
        "trunk", "left_foot", "right_foot", "left_hand", "right_hand"}
    assert not any(_collides(m, a, b) for a in robot for b in robot)
    assert all(m.geom_group[g] <= 2 for g in robot)   # drawn by default


def test_a_motor_housing_touching_the_box_makes_a_contact_the_plant_reports():
    """The hip-roll motor housings stick out 0.036 m ahead of the trunk: a box there gets a
    contact with them (before issue 15 they were visual only and passed through it), and the
    plant counts it as body contact (PlantDiag.f_body_box_max_N), not as a hand's."""
    from kinopush.plant.core import PlantCore
    from kinopush.scenario import from_dict

    sc = from_dict({"run": {"duration": 0.2}, "box": {"size": [0.3, 0.6, 0.1], "mass": 5.0, "mu_ground": 0.5,
                                                      "position": [1.5, 0.0]}})
    p = PlantCore(scenario=sc)
    m, d = p.model, p.data
    g = m.geom("left_hip_roll_motor").id
    front = d.geom_xpos[g][0] + m.geom_size[g][1]   # the cylinder's axis is along x at home
    assert front > 0.0625 + 0.03 and np.all(p.tau_applied == 0)   # well ahead of the trunk box
    # the box at the housings' height (0.30-0.40 m; the hands are at 0.6 m, the feet on the
    # floor, the knees behind the hips), its face 5 mm behind their front: placed by hand
    d.qpos[p.box_qadr:p.box_qadr + 3] = [front - 0.005 + 0.15, 0.0, d.geom_xpos[g][2]]
    mujoco.mj_forward(m, d)
    hits = {m.geom(b if a == p.box_geom else a).name for a, b in d.contact.geom[:d.ncon].tolist()
            if p.box_geom in (a, b)}
    assert hits == {"left_hip_roll_motor", "right_hip_roll_motor"}
    f = [r.diag.f_body_box_max_N for r in (p.step(tau=np.zeros(16)) for _ in range(10)) if r.diag is not None]
    assert f and f[-1] > 1.0


# ----------------------------------------------------------------------------- conventions


def test_quaternion_convention_90deg_yaw():
    c = s = math.sqrt(0.5)
    quat_mj = np.array([c, 0.0, 0.0, s])  # MuJoCo w-x-y-z: +90 deg about z
    quat_pin = np.array([0.0, 0.0, s, c])  # Pinocchio x-y-z-w
    np.testing.assert_allclose(quat_wxyz_to_xyzw(quat_mj), quat_pin, atol=0)
    np.testing.assert_allclose(quat_xyzw_to_wxyz(quat_pin), quat_mj, atol=0)
    Rz90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    R_mj = np.empty(9)
    mujoco.mju_quat2Mat(R_mj, quat_mj)
    np.testing.assert_allclose(R_mj.reshape(3, 3), Rz90, atol=1e-15)
    np.testing.assert_allclose(pin.Quaternion(quat_pin).toRotationMatrix(), Rz90, atol=1e-15)
    np.testing.assert_allclose(R_from_quat_wxyz(quat_mj), Rz90, atol=1e-15)
    np.testing.assert_allclose(rpy_from_R(Rz90), [0.0, 0.0, math.pi / 2], atol=1e-15)
    # the full configuration: quaternion moves, everything else stays
    qpos = np.arange(NQ, dtype=float)
    qpos[3:7] = quat_mj
    q = mj_to_pin_q(qpos)
    np.testing.assert_array_equal(q[3:7], quat_pin)
    np.testing.assert_array_equal(np.delete(q, range(3, 7)), np.delete(qpos, range(3, 7)))
    # the base velocity: 1 m/s along world x is -1 m/s along trunk y when the trunk is yawed +90
    qvel = np.zeros(NV)
    qvel[0] = 1.0
    np.testing.assert_allclose(mj_to_pin_v(qpos, qvel)[:3], [0.0, -1.0, 0.0], atol=1e-15)


def test_converter_round_trips(mj):
    model, _ = mj
    for qpos, qvel, qacc in random_states(model, n=50, seed=7):
        q = mj_to_pin_q(qpos)
        np.testing.assert_array_equal(pin_to_mj_q(q), qpos)
        np.testing.assert_allclose(pin.Quaternion(q[3:7]).toRotationMatrix(),
                                   R_from_quat_wxyz(qpos[3:7]), atol=1e-14)
        np.testing.assert_array_equal(quat_xyzw_to_wxyz(quat_wxyz_to_xyzw(qpos[3:7])), qpos[3:7])
        v = mj_to_pin_v(qpos, qvel)
        np.testing.assert_allclose(pin_to_mj_v(q, v), qvel, atol=1e-14)
        np.testing.assert_allclose(np.linalg.norm(v[:3]), np.linalg.norm(qvel[:3]), rtol=1e-14)
        tau = mj_to_pin_tau(qpos, qacc)
        np.testing.assert_allclose(pin_to_mj_tau(q, tau), qacc, atol=1e-13)
        # power is convention independent: qfrc_mj . qvel_mj == tau_pin . v_pin
        assert abs(qacc @ qvel - tau @ v) < 1e-10 * (1 + abs(qacc @ qvel))
    with pytest.raises(ValueError):
        mj_to_pin_q(np.zeros(NQ + 7))  # a box scene's full qpos must be sliced first


def test_pin_qv_from_state_is_the_converters_to_the_bit(mj):
    """The PlantState shortcut the mapper and the controller use gives exactly mj_to_pin_q,
    mj_to_pin_v and R_from_quat_wxyz of the state's qpos/qvel."""
    from kinopush.protocol import message_types

    model, _ = mj
    make = message_types()["PlantState"].make
    for qpos, qvel, _qacc in random_states(model, n=50, seed=11):
        st = make(tick=0, t=0.0, p_WB=qpos[0:3], quat_WB_wxyz=qpos[3:7], v_WB_W=qvel[0:3],
                  omega_WB_B=qvel[3:6], q=qpos[7:23], qd=qvel[6:22], tau_applied=np.zeros(16),
                  p_WO=np.zeros(3), quat_WO_wxyz=np.array([1.0, 0, 0, 0]), v_WO_W=np.zeros(3),
                  omega_WO_W=np.zeros(3))
        q, v, R = pin_qv_from_state(st)
        assert q.tobytes() == mj_to_pin_q(qpos).tobytes()
        assert v.tobytes() == mj_to_pin_v(qpos, qvel).tobytes()
        assert R.tobytes() == R_from_quat_wxyz(qpos[3:7]).tobytes()


def test_rpy_round_trip():
    rng = np.random.default_rng(3)
    for _ in range(200):
        rpy = rng.uniform([-math.pi, -math.pi / 2 + 1e-3, -math.pi], [math.pi, math.pi / 2 - 1e-3, math.pi])
        R = R_from_rpy(rpy)
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-14)
        np.testing.assert_allclose(rpy_from_R(R), rpy, atol=1e-9)
        np.testing.assert_allclose(R, pin.rpy.rpyToMatrix(*rpy), atol=1e-14)  # same ZYX convention
    # elementary rotations
    np.testing.assert_allclose(R_from_rpy([0.3, 0, 0]), pin.utils.rotate("x", 0.3), atol=1e-15)
    np.testing.assert_allclose(R_from_rpy([0, 0.3, 0]), pin.utils.rotate("y", 0.3), atol=1e-15)
    np.testing.assert_allclose(R_from_rpy([0, 0, 0.3]), pin.utils.rotate("z", 0.3), atol=1e-15)
    # gimbal lock still reproduces the rotation
    R = R_from_rpy([0.4, math.pi / 2, -0.2])
    np.testing.assert_allclose(R_from_rpy(rpy_from_R(R)), R, atol=1e-12)


# ----------------------------------------------------------------------------- kinematics


def test_site_positions_jacobians_velocities(mj, robot):
    model, data = mj
    jacp = np.zeros((3, NV))
    site_ids = {s: model.site(s).id for s in SITES}
    for qpos, qvel, _ in random_states(model):
        mj_forward(model, data, qpos, qvel)
        q, v = mj_to_pin_q(qpos), mj_to_pin_v(qpos, qvel)
        robot.update(q_pin=q, v_pin=v)
        R_WB = data.xmat[model.body("trunk").id].reshape(3, 3)
        for s, sid in site_ids.items():
            np.testing.assert_allclose(robot.site_position_W(s), data.site_xpos[sid], rtol=0, atol=1e-9)
            mujoco.mj_jacSite(model, data, jacp, None, sid)
            J_pin = jacp.copy()
            J_pin[:, :3] = jacp[:, :3] @ R_WB  # qvel = T v  =>  J_pin = J_mj T
            J = robot.site_jacobian_W(s)
            assert J.shape == (3, NV)
            np.testing.assert_allclose(J, J_pin, rtol=0, atol=1e-9)
            # the velocity map: same site velocity from either state
            np.testing.assert_allclose(J @ v, jacp @ qvel, rtol=0, atol=1e-9)
            np.testing.assert_allclose(robot.site_velocity_W(s), jacp @ qvel, rtol=0, atol=1e-9)
        np.testing.assert_allclose(robot.com_W(), data.subtree_com[model.body("trunk").id], rtol=0, atol=1e-9)


# ----------------------------------------------------------------------------- dynamics


def test_inverse_dynamics(mj, robot):
    model, data = mj
    assert model.opt.enableflags & mujoco.mjtEnableBit.mjENBL_INVDISCRETE == 0  # continuous time
    bare = robot.model.copy()
    bare.armature[:] = 0.0
    bare_data = bare.createData()
    armature, damping = model.dof_armature.copy(), model.dof_damping.copy()
    worst = 0.0
    for qpos, qvel, qacc in random_states(model):
        data.qpos[:], data.qvel[:], data.qacc[:] = qpos, qvel, qacc
        mujoco.mj_inverse(model, data)
        assert data.ncon == 0 and data.nefc == 0  # free space, joints strictly inside their limits
        np.testing.assert_allclose(data.qfrc_passive, -damping * qvel, rtol=0, atol=1e-12)
        tau_mj = mj_to_pin_tau(qpos, data.qfrc_inverse)
        q, v, a = mj_to_pin_q(qpos), mj_to_pin_v(qpos, qvel), mj_to_pin_a(qpos, qvel, qacc)
        scale = np.abs(tau_mj).max()
        assert scale > 1.0
        # (a) rigid body without armature, armature and damping added explicitly
        tau_a = pin.rnea(bare, bare_data, q, v, a) + armature * a + damping * v
        err_a = np.abs(tau_a - tau_mj).max() / scale
        # (b) PinRobot.rnea: Pinocchio's own armature term, damping on request
        tau_b = robot.rnea(q, v, a, include_damping=True)
        err_b = np.abs(tau_b - tau_mj).max() / scale
        worst = max(worst, err_a, err_b)
        assert err_a < 1e-8 and err_b < 1e-8
        # damping is what MuJoCo adds beyond Pinocchio's rnea
        assert np.abs(robot.rnea(q, v, a) + damping * v - tau_b).max() < 1e-12 * scale
    assert worst < 1e-8


def test_mass_matrix_and_gravity(mj, robot):
    model, data = mj
    M_mj = np.zeros((NV, NV))
    for qpos, _, _ in random_states(model, n=30, seed=99):
        mj_forward(model, data, qpos)
        robot.update(q_pin=mj_to_pin_q(qpos))
        mujoco.mj_fullM(model, data, M_mj)
        T = np.eye(NV)
        T[:3, :3] = data.xmat[model.body("trunk").id].reshape(3, 3)
        M = robot.mass_matrix()
        np.testing.assert_allclose(M, M.T, rtol=0, atol=0)
        np.testing.assert_allclose(M, T.T @ M_mj @ T, rtol=0, atol=1e-10)
        np.testing.assert_allclose(M[:3, :3], robot.total_mass * np.eye(3), rtol=0, atol=1e-10)
        # qfrc_bias at zero velocity is gravity only
        np.testing.assert_allclose(robot.gravity_torques(), mj_to_pin_tau(qpos, data.qfrc_bias), rtol=0, atol=1e-9)
        np.testing.assert_allclose(robot.gravity_torques()[:3],
                                   -T[:3, :3].T @ (robot.total_mass * np.array([0, 0, -9.81])), atol=1e-9)


# ----------------------------------------------------------------------------- MJCF properties


RANGES_DEG = {
    "hip_yaw": (-30, 30), "hip_roll": (-18, 18), "hip_pitch": (-120, 120), "knee": (-160, -15),
    "ankle": (-75, 75), "shoulder_pitch": (-90, 90), "elbow": (-150, -10),
    "left_shoulder_roll": (-15, 90), "right_shoulder_roll": (-90, 15),
}


def test_joint_ranges(mj, robot):
    model, _ = mj
    for name in JOINT_NAMES:
        key = name if "shoulder_roll" in name else name.split("_", 1)[1]
        lo, hi = RANGES_DEG[key]
        j = model.joint(name)
        assert model.jnt_limited[j.id] == 1, name
        np.testing.assert_allclose(model.jnt_range[j.id], [lo * DEG, hi * DEG], rtol=0, atol=1e-12, err_msg=name)
        i = robot.joint_q_index[name]
        np.testing.assert_allclose([robot.model.lowerPositionLimit[i], robot.model.upperPositionLimit[i]],
                                   [lo * DEG, hi * DEG], rtol=0, atol=1e-12, err_msg=name)


def test_actuators(mj):
    model, _ = mj
    assert model.nu == len(JOINT_NAMES)
    for i, name in enumerate(JOINT_NAMES):
        act = model.actuator(i)
        assert act.name == name
        assert model.actuator_trntype[i] == mujoco.mjtTrn.mjTRN_JOINT
        assert model.joint(model.actuator_trnid[i, 0]).name == name
        assert model.actuator_gear[i, 0] == 1.0
        assert model.actuator_ctrllimited[i] == 1
        limit = 67.0 if name.endswith("knee") else 33.5
        np.testing.assert_array_equal(model.actuator_ctrlrange[i], [-limit, limit])
        assert TAU_MAX[i] == limit


def test_home_keyframe(mj):
    model, _ = mj
    data = mujoco.MjData(model)
    key = model.keyframe("home").id
    mujoco.mj_resetDataKeyframe(model, data, key)
    mujoco.mj_forward(model, data)
    assert abs(data.qpos[2] - 0.55) <= 0.01
    np.testing.assert_array_equal(data.qpos[3:7], [1, 0, 0, 0])
    for side in ("left", "right"):
        z = data.site_xpos[model.site(f"{side}_foot").id][2]
        assert abs(z) <= 0.002, (side, z)
        # the line foot is level: toe and heel at the same height as the foot site
        for p in ("toe", "heel"):
            assert abs(data.site_xpos[model.site(f"{side}_{p}").id][2] - z) < 1e-9
    np.testing.assert_allclose(data.qpos[7:17].reshape(2, 5)[:, 2:], [[45 * DEG, -90 * DEG, 45 * DEG]] * 2,
                               atol=1e-12)
    # every joint of home is inside its range
    assert np.all(data.qpos[7:] > model.jnt_range[1:, 0]) and np.all(data.qpos[7:] < model.jnt_range[1:, 1])


# ----------------------------------------------------------------------------- stepping


def _scenes():
    yield "scene.xml", lambda: mujoco.MjModel.from_xml_path(str(SCENE_XML))
    for size in (0.3, 1.0):
        for mass in (1.0, 20.0):
            for mu in (0.2, 0.7):
                box = BoxGeometry(size_m=(size, size, size), mass_kg=mass, mu_ground=mu,
                                  p_xy_W=(0.3 + size / 2, 0.0))
                yield f"box{size}m_{mass}kg_mu{mu}", (lambda box=box: build_scene(box=box))


@pytest.mark.parametrize("name,make", list(_scenes()), ids=[n for n, _ in _scenes()])
def test_random_controls_no_warnings(name, make):
    model = make()
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.keyframe("home").id)
    assert model.nq == NQ + (0 if name == "scene.xml" else 7)  # the box's free joint after the robot
    rng = np.random.default_rng(2024)
    lo, hi = model.actuator_ctrlrange.T
    steps = round(1.0 / model.opt.timestep)
    hold = round(0.010 / model.opt.timestep)
    max_ncon = 0
    for k in range(steps):
        if k % hold == 0:
            data.ctrl[:] = rng.uniform(lo, hi)
        mujoco.mj_step(model, data)
        max_ncon = max(max_ncon, data.ncon)
    warnings = {mujoco.mjtWarning(i).name: data.warning[i].number
                for i in range(mujoco.mjtWarning.mjNWARNING) if data.warning[i].number}
    assert not warnings, f"{name}: MuJoCo warnings {warnings}"
    assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))
    assert data.time == pytest.approx(1.0)
    assert max_ncon > 0  # the robot did touch the floor
    assert data.qpos[2] > -0.1  # the trunk did not fall through the floor

"""Plant core: motor-limit clip, disturbances, determinism, friction backends."""
import re

import numpy as np
import pytest

from kinopush.models import TAU_MAX
from kinopush.plant.core import PlantCore
from kinopush.plant.friction import friction_model_for
from kinopush.protocol import message_types
from kinopush.scenario import from_dict


def _sc(**sections):
    base = {"run": {"duration": 1.0}, "box": {"size": [0.5, 0.5, 0.5], "mass": 10.0, "mu_ground": 0.5,
                                              "position": [1.5, 0.0]}}
    for k, v in sections.items():
        base.setdefault(k, {}) if isinstance(v, dict) else None
        if isinstance(v, dict):
            base[k].update(v)
        else:
            base[k] = v
    return from_dict(base)


def test_torques_are_clipped_to_motor_limits():
    p = PlantCore(scenario=_sc())
    p.reset()
    big = np.where(np.arange(16) % 2 == 0, 1e4, -1e4)
    ratios = []
    for _ in range(20):
        r = p.step(tau=big)
        np.testing.assert_array_equal(np.abs(r.state.tau_applied), TAU_MAX)
        if r.diag is not None:
            ratios.append(r.diag.tau_cmd_max_ratio)
    assert min(ratios) > 100  # the command's excess is reported, not applied
    np.testing.assert_array_equal(np.abs(p.data.ctrl), TAU_MAX)


def test_non_finite_torque_rejected():
    p = PlantCore(scenario=_sc())
    with pytest.raises(ValueError):
        p.step(tau=np.full(16, np.nan))


def test_disturbance_pushes_only_during_its_window():
    sc = _sc(disturbance=[{"force": [0.0, 150.0, 0.0], "start": 0.2, "duration": 0.3}])
    p = PlantCore(scenario=sc)
    p.reset()
    y, f = [], []
    for _ in range(1000):
        r = p.step(tau=np.zeros(16))
        y.append(r.state.p_WO[1])
        if r.diag is not None:
            f.append((r.diag.tick, r.diag.f_dist_box_W[1]))
    f = dict(f)
    assert f[100] == 0.0 and f[300] == 150.0 and f[600] == 0.0
    assert abs(y[190]) < 1e-6  # 150 N > mu m g = 49 N: slides only once pushed
    assert y[-1] > 0.05


def test_plant_is_deterministic_to_the_bit():
    rng = np.random.default_rng(3)
    taus = rng.uniform(-5, 5, size=(300, 16))
    out = []
    for _ in range(2):
        p = PlantCore(scenario=_sc())
        p.reset()
        out.append(np.array([np.concatenate([p.step(tau=t).state.p_WB, p.data.qpos]) for t in taus]))
    assert np.array_equal(out[0], out[1])


def _slide(sc, force=120.0, n=1500):
    """Push the box with a scheduled force (no robot contact); return box x and diags."""
    p = PlantCore(scenario=sc, friction_model=friction_model_for(sc))
    # diagnostics every tick: the cube's four soft corner contacts chatter (elliptic cones:
    # friction std ~120 N about its -49 N mean), so 100 Hz samples alias the mean
    p.DIAG_EVERY = 1
    p.reset()
    xs, diags = [], []
    for _ in range(n):
        r = p.step(tau=np.zeros(16))
        xs.append(r.state.p_WO[0])
        if r.diag is not None:
            diags.append(r.diag)
    return np.array(xs), diags, p


@pytest.mark.parametrize("friction", ["mujoco", "fmu"])
def test_box_slides_against_coulomb_friction(friction):
    # F at the CoM must stay below m g (else the cube tips over its front edge) and above mu m g
    mu, m, F = 0.5, 10.0, 80.0
    sc = _sc(plant={"friction": friction, "v_stribeck": 0.02},
             disturbance=[{"force": [F, 0.0, 0.0], "start": 0.1, "duration": 1.0}])
    xs, diags, _ = _slide(sc)
    # expected mean acceleration (F - mu m g)/m while sliding (least-squares fit of x(t);
    # the cube rocks a few mm on its soft contacts, so instantaneous values are impulsive)
    a_exp = (F - mu * m * 9.81) / m
    t = np.arange(1, len(xs) + 1) * 0.001
    s = slice(300, 1100)
    tt = t[s] - 0.1
    coef = np.linalg.lstsq(np.vstack([np.ones_like(tt), tt, 0.5 * tt**2]).T, xs[s], rcond=None)[0]
    assert coef[2] == pytest.approx(a_exp, rel=0.05)
    fr = np.array([d.f_friction_box_W[0] for d in diags if 0.3 < d.tick * 0.001 < 1.1])
    assert np.mean(fr) == pytest.approx(-mu * m * 9.81, rel=0.05)
    assert np.all(fr <= 1e-9)  # friction never pushes the box forward


def test_fmu_friction_recorded_equals_fmu_output():
    sc = _sc(plant={"friction": "fmu"}, disturbance=[{"force": [70.0, 20.0, 0.0], "start": 0.1, "duration": 0.8}])
    p = PlantCore(scenario=sc, friction_model=friction_model_for(sc))
    p.reset()
    from kinopush.fmu.friction import FrictionParams, reference_friction

    prm = FrictionParams(mu_s=1.2 * 0.5, mu_k=0.5, v_stribeck=0.05, v_eps=1e-3, c_visc=0.0,
                         length=0.5, width=0.5, height=0.5)
    checked = 0
    for k in range(900):
        # inputs the plant will hand to the FMU during this step
        import mujoco
        R = np.zeros(9)
        mujoco.mju_quat2Mat(R, p.data.qpos[p.box_qadr + 3:p.box_qadr + 7])
        R = R.reshape(3, 3)
        vO = R.T @ p.data.qvel[p.box_vadr:p.box_vadr + 3]
        wz = p.data.qvel[p.box_vadr + 5]
        fn = p._box_normal_force()
        r = p.step(tau=np.zeros(16))
        if r.diag is not None and k > 150:
            ref = reference_friction(vx=vO[0], vy=vO[1], wz=wz, fn=max(fn, 0.0), params=prm)
            np.testing.assert_allclose(R.T @ r.diag.f_friction_box_W, [ref[0], ref[1], 0.0], atol=1e-6)
            np.testing.assert_allclose(R.T @ r.diag.m_friction_box_W, ref[2:5], atol=1e-6)
            checked += 1
    assert checked > 50
    assert p.data.qpos[p.box_qadr] > 1.55  # and the box did slide


def test_box_contact_with_the_robot_body_is_reported_not_the_hands():
    """PlantDiag.f_body_box_max_N: a box touching the toes (its face 6 mm behind the toe tips,
    placed past the scenario check on purpose) reports the contact force; the standard box far
    ahead reports 0. The box must move only through the hands and the ground."""
    import dataclasses

    def diags(sc, n=30):
        p = PlantCore(scenario=sc)
        out = []
        for _ in range(n):
            d = p.step(tau=np.zeros(16)).diag
            if d is not None:
                out.append(d.f_body_box_max_N)
        return np.array(out)

    far = _sc(box={"size": [0.3, 0.3, 0.3], "mass": 5.0})
    assert np.all(diags(far) == 0.0)
    near = dataclasses.replace(far, box=dataclasses.replace(far.box, position=(0.08 + 0.15, 0.0)))
    f = diags(near)
    assert f.max() > 1.0


# --------------------------------------------------------------------------- motor command
def _motor_cmd(rng, p):
    from kinopush.robot import JOINT_Q_SLICE, JOINT_V_SLICE

    q_t = p.data.qpos[JOINT_Q_SLICE] + rng.uniform(-0.2, 0.2, 16)
    qd_t = rng.uniform(-1.0, 1.0, 16)
    kp = np.where(rng.random(16) < 0.6, rng.uniform(5.0, 80.0, 16), 0.0)
    kd = np.where(rng.random(16) < 0.6, rng.uniform(0.1, 3.0, 16), 0.0)
    tau = rng.uniform(-5.0, 5.0, 16)
    assert JOINT_V_SLICE.start == 6
    return tau, q_t, qd_t, kp, kd


def test_motor_pd_is_evaluated_and_clipped_at_every_physics_step():
    """The motor PD (JointCommand v2) as the motor driver runs it: from the state at the start of
    each physics step, clipped to the limits. A tick of 2 substeps equals two 1-step ticks whose
    pure torques are computed from the state before each of them (same physics timestep)."""
    rng = np.random.default_rng(11)
    a = PlantCore(scenario=_sc(plant={"dt": 0.002, "substeps": 2}))
    b = PlantCore(scenario=_sc(plant={"dt": 0.001, "substeps": 1}))
    a.reset(), b.reset()
    for _ in range(50):
        tau, q_t, qd_t, kp, kd = _motor_cmd(rng, a)
        kp[3] = 1e4  # one joint far beyond its limit: clipped, every substep
        ra = a.step(tau=tau, q=q_t, qd=qd_t, kp=kp, kd=kd)
        applied = []
        for _ in range(2):
            qm, qdm = b.data.qpos[7:23].copy(), b.data.qvel[6:22].copy()
            t = np.clip(tau + kp * (q_t - qm) + kd * (qd_t - qdm), -TAU_MAX, TAU_MAX)
            applied.append(t)
            b.step(tau=t)
        assert np.array_equal(a.data.qpos, b.data.qpos) and np.array_equal(a.data.qvel, b.data.qvel)
        np.testing.assert_allclose(ra.state.tau_applied, np.mean(applied, axis=0), rtol=0, atol=1e-12)
        assert np.all(np.abs(ra.state.tau_applied) <= TAU_MAX)
    assert ra.diag is not None and ra.diag.tau_cmd_max_ratio > 1.0  # the excess is reported


def test_zero_gains_are_a_pure_torque_command_bit_for_bit():
    rng = np.random.default_rng(5)
    a, b = PlantCore(scenario=_sc()), PlantCore(scenario=_sc())
    a.reset(), b.reset()
    T = message_types()["JointCommand"]
    for _ in range(100):
        tau, q_t, qd_t, _, _ = _motor_cmd(rng, a)
        ra = a.step_command(T.make(tick=0, q=q_t, qd=qd_t, tau=tau))  # kp = kd = 0
        rb = b.step(tau=tau)
        assert ra.state.encode() == rb.state.encode()


def test_negative_gains_are_rejected_naming_the_field():
    from kinopush.plant.core import validate_command

    p = PlantCore(scenario=_sc())
    kp = np.zeros(16)
    kp[2] = -1.0
    with pytest.raises(ValueError, match="kp"):
        p.step(tau=np.zeros(16), kp=kp, kd=np.zeros(16))
    T = message_types()["JointCommand"]
    with pytest.raises(ValueError, match="JointCommand.kd"):
        validate_command(T.make(tick=1, kd=kp))
    validate_command(T.make(tick=1, kp=np.ones(16)))  # (no error)


def test_a_bad_motor_command_field_is_named_with_every_field_given():
    p = PlantCore(scenario=_sc())
    p.reset()
    z, one = np.zeros(16), np.ones(16)
    bad_qd = one.copy()
    bad_qd[3] = np.nan
    neg_kd = one.copy()
    neg_kd[0] = -0.5
    for kw, want in (({"q": np.zeros(15)}, "q must be 16 finite values"),
                     ({"qd": bad_qd}, "qd must be 16 finite values"),
                     ({"kp": [[1.0] * 16]}, "kp must be 16 finite values"),
                     ({"kd": neg_kd}, "kp and kd must be >= 0"),
                     ({"kp": np.ones(8), "kd": np.ones(24)}, "kp must be 16 finite values")):
        args = {"q": z, "qd": z, "kp": one, "kd": one, **kw}
        with pytest.raises(ValueError, match=re.escape(want)):
            p.step(tau=z, **args)
    assert p.tick == 0  # nothing was stepped

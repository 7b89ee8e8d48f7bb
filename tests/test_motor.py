"""The motor-level command (JointCommand v2: q, qd, kp, kd, tau per joint) and the couplings."""
import re
from pathlib import Path

import numpy as np
import pytest

from kinopush.mapper.core import MapperCore, MapperParams
from kinopush.models import TAU_MAX
from kinopush.runner import run_inprocess
from kinopush.scenario import load_scenario
from kinopush.summary import trajectory_arrays

ROOT = Path(__file__).resolve().parents[1]


def test_motor_command_gives_the_torque_at_its_state_with_swing_and_hand_gains():
    """mapper.command = motor_pd: at the state the command was computed from, the plant's motor
    PD gives the pure-torque mapper's torque; the stance legs get no gains, the swing leg and
    the arms get positive ones."""
    sc = load_scenario(ROOT / "scenarios" / "push_10kg.toml").with_overrides(run={"duration": 3.5})
    r = run_inprocess(sc)
    # both commands named: under conftest's --mapper-command the loaded scenario may be either
    torque = MapperCore(params=MapperParams.from_scenario(sc.with_overrides(mapper={"command": "torque"})))
    motor = MapperCore(params=MapperParams.from_scenario(sc.with_overrides(mapper={"command": "motor_pd"})))
    dec = sc.decimation
    swing_seen = 0
    for k, st in enumerate(r.states[:-1]):
        w = r.wrenches[k // dec]
        ct, cm = torque.step(state=st, wrench=w), motor.step(state=st, wrench=w)
        assert not (ct.kp.any() or ct.kd.any())
        pd = np.clip(cm.tau + cm.kp * (cm.q - st.q) + cm.kd * (cm.qd - st.qd), -TAU_MAX, TAU_MAX)
        np.testing.assert_allclose(pd, ct.tau, rtol=0, atol=1e-9)
        assert np.all(cm.kp >= 0) and np.all(cm.kd >= 0)
        for leg in (0, 1):
            j = slice(5 * leg, 5 * leg + 5)
            if w.stance[leg] > 0.5:
                assert not (cm.kp[j].any() or cm.kd[j].any())
            else:
                assert np.all(cm.kp[j] > 0) and np.any(cm.kd[j] > 0)
                swing_seen += 1
        assert np.all(cm.kd[10:] > 0)  # the arms: hand PD and joint damping
    assert swing_seen > 500


def _pushes_2m_straight_upright(r):
    """The box >= 2 m ahead, < 0.1 m sideways, yaw < 5 deg; the trunk within 0.05 m of its start
    height and roll/pitch < 10 deg; torques within the limits; only the hands touch the box."""
    from kinopush.sweep import BODY_TOUCH_N

    a = trajectory_arrays(r.states, r.diags)
    d = a["p_WO"][-1, :2] - a["p_WO"][0, :2]
    assert d[0] >= 2.0 and abs(d[1]) < 0.1
    assert np.degrees(np.max(np.abs(a["yaw_WO"]))) < 5.0
    z = a["p_WB"][:, 2]
    assert np.max(np.abs(z - z[0])) < 0.05 and np.degrees(np.max(np.abs(a["rpy_WB"][:, :2]))) < 10.0
    assert np.max(np.abs(a["tau"]) / TAU_MAX) <= 1.0 + 1e-9
    assert np.max(a["f_body_box_N"]) < BODY_TOUCH_N


@pytest.mark.slow
def test_push_10kg_with_the_motor_command_in_jacobi_coupling():
    """Both new settings together (one tick of delay, joint gains on the swing legs and hands):
    the 10 kg push still moves the box >= 2 m straight, upright, torques within the limits,
    only the hands touch the box."""

    sc = load_scenario(ROOT / "scenarios" / "push_10kg.toml").with_overrides(
        run={"coupling": "jacobi"}, mapper={"command": "motor_pd"})
    _pushes_2m_straight_upright(run_inprocess(sc))


@pytest.mark.slow
def test_push_10kg_with_a_4ms_communication_step():
    """A communication step of 4 ms over the 1 ms physics step (kinopush.scenario.with_comm_step):
    the mapper's motor command holds for 4 physics steps, its PD evaluated at each. The 10 kg
    push still moves the box >= 2 m straight, upright, torques within the limits, only the hands
    touch the box (measured: 2.05 m, roll/pitch 2.6 deg)."""
    from kinopush.scenario import with_comm_step

    sc = with_comm_step(load_scenario(ROOT / "scenarios" / "push_10kg.toml").with_overrides(
        mapper={"command": "motor_pd"}), 0.004)
    r = run_inprocess(sc)
    assert len(r.states) == sc.n_ticks + 1 and r.states[-1].t == pytest.approx(sc.run.duration)
    _pushes_2m_straight_upright(r)


def test_mapper_params_reject_a_touchdown_outside_its_range():
    """MapperParams.swing_touchdown in [0.5, 1] (fraction of the swing), touchdown_depth in
    [0, 0.05] m, latency_ticks an integer >= 0: anything else is refused, naming the field and
    the range."""
    for kw, want in (({"swing_touchdown": 0.3}, "swing_touchdown: 0.3; allowed: [0.5, 1]"),
                     ({"swing_touchdown": 1.2}, "swing_touchdown: 1.2; allowed: [0.5, 1]"),
                     ({"touchdown_depth": -0.01}, "touchdown_depth: -0.01; allowed: [0, 0.05] m"),
                     ({"latency_ticks": -1}, "latency_ticks: -1; allowed: an integer >= 0"),
                     ({"latency_ticks": 2.5}, "latency_ticks: 2.5; allowed: an integer >= 0")):
        with pytest.raises(ValueError, match=re.escape(want)):
            MapperParams(**kw)
    assert MapperParams().swing_touchdown == 0.85 and MapperParams().touchdown_depth == 0.01

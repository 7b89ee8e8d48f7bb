"""Scenario outcome tests: physics read from the recorded trajectory (in-process runner)."""
import math
from pathlib import Path

import numpy as np
import pytest

from kinopush.models import TAU_MAX
from kinopush.runner import run_inprocess
from kinopush.scenario import load_scenario
from kinopush.summary import trajectory_arrays

pytestmark = pytest.mark.slow  # whole scenario runs (pytest -m 'not slow' skips them)

ROOT = Path(__file__).resolve().parents[1]


def _run(name):
    sc = load_scenario(ROOT / "scenarios" / name)
    r = run_inprocess(sc)
    return sc, r, trajectory_arrays(r.states, r.diags)


@pytest.fixture(scope="module")
def stand():
    return _run("stand.toml")


@pytest.fixture(scope="module")
def walk_in_place():
    return _run("walk_in_place.toml")


@pytest.fixture(scope="module")
def walk_forward():
    return _run("walk_forward.toml")


def _only_hands_touch(a):
    """The box moved only through the hands and the ground: no foot, leg, trunk or arm contact
    with it above the sweep's threshold (PlantDiag.f_body_box_max_N, max over every tick)."""
    from kinopush.sweep import BODY_TOUCH_N

    assert np.max(a["f_body_box_N"]) < BODY_TOUCH_N


def _upright(a, z0, tol=0.05, deg=10.0):
    z = a["p_WB"][:, 2]
    assert np.max(np.abs(z - z0)) < tol
    assert np.degrees(np.max(np.abs(a["rpy_WB"][:, :2]))) < deg


def test_walk_in_place_stays_upright_and_in_place(walk_in_place):
    sc, r, a = walk_in_place
    assert a["t"][-1] >= 10.0 - 1e-6
    _upright(a, a["p_WB"][0, 2])
    assert np.linalg.norm(a["p_WB"][-1, :2] - a["p_WB"][0, :2]) < 0.15
    assert np.max(np.abs(a["tau"]) / TAU_MAX) <= 1.0 + 1e-9
    # it really steps: each foot is unloaded (swing) for part of every gait cycle
    assert sum(w.stance[0] < 0.5 for w in r.wrenches) > 0.3 * len(r.wrenches)
    assert all(w.qp_status == 0 for w in r.wrenches)


@pytest.mark.parametrize("fixture", ["walk_in_place", "walk_forward"])
def test_walking_has_no_lateral_lean(fixture, request):
    """Gait initiation (ControllerCore._weight_shift): without the sway before the first step
    the first single support let the CoM fall toward the swing side and the robot walked with a
    persistent lean (walk in place: roll mean -3.7 deg, max 6.4 deg; walk forward max 6.6 deg).
    Measured with it: max 2.0 / 2.6 deg, mean after 2 s -0.44 / -1.08 deg."""
    sc, r, a = request.getfixturevalue(fixture)
    roll = np.degrees(a["rpy_WB"][:, 0])
    assert np.max(np.abs(roll)) < 4.0
    assert abs(np.mean(roll[a["t"] >= 2.0])) < 1.5


def _touchdown_peaks(r, dt, window=0.06):
    """Peak vertical ground force (N) on each foot that starts a stance, within ``window`` s of
    the stance's start (the MpcWrench whose stance flags switch it on), from the PlantDiags."""
    ticks = np.array([d.tick for d in r.diags])
    fz = np.array([d.f_foot_W for d in r.diags]).reshape(-1, 2, 3)[:, :, 2]
    peaks = []
    for prev, w in zip(r.wrenches, r.wrenches[1:]):
        for m in range(2):
            if w.stance[m] > 0.5 and prev.stance[m] < 0.5:
                sel = (ticks >= w.tick) & (ticks <= w.tick + round(window / dt))
                peaks.append(float(np.max(fz[sel, m])))
    return np.array(peaks)


@pytest.mark.parametrize("fixture", ["walk_in_place", "walk_forward"])
def test_swing_foot_lands_before_its_stance_without_impact(fixture, request):
    """The swing trajectory reaches the foothold at 85 % of the swing and is held 1 cm below the
    ground (MapperParams.swing_touchdown, touchdown_depth). A foot still in the air when its
    stance starts is driven into the ground by the stance torques: that impact (median peak
    2.8-2.9 m g, 470 / 456 N, the foot landing 10-20 ms late) pitched crouched pushes by up to 12
    deg and was the unmodelled ~15-19 rad/s^2 pitch acceleration of crouched walking. Measured
    now: median peak 224 / 234 N (1.4 m g), p90 237 / 255 N."""
    from kinopush.robot import PinRobot

    sc, r, a = request.getfixturevalue(fixture)
    mg = PinRobot.load().total_mass * 9.81
    peaks = _touchdown_peaks(r, sc.plant.dt)
    assert len(peaks) > 40
    assert np.median(peaks) < 1.7 * mg and np.percentile(peaks, 90) < 2.0 * mg


def test_walk_forward_tracks_speed(walk_forward):
    sc, r, a = walk_forward
    _upright(a, a["p_WB"][0, 2])
    m = a["t"] >= 2.0
    v = a["v_WB_W"][m, 0]
    assert np.sqrt(np.mean((v - 0.3) ** 2)) < 0.05
    assert a["p_WB"][-1, 0] > 2.5
    assert abs(a["p_WB"][-1, 1]) < 0.2
    assert np.max(a["tau_cmd_ratio"]) <= 1.0 + 1e-9


def _path_reference(sc, t):
    """The scenario's position waypoints at times t: (len(t), 2), W, m (linear, held at the ends)."""
    wp = np.array(sc.command.path_waypoints)
    return np.stack([np.interp(t, wp[:, 0], wp[:, 1]), np.interp(t, wp[:, 0], wp[:, 2])], axis=1)


def _com_W(r, every=50):
    """(t, CoM (n, 3)) from the recorded plant states (every ``every``-th), Pinocchio on the same
    MJCF (the CoM is not a protocol field)."""
    from kinopush.robot import PinRobot, mj_to_pin_q

    robot = PinRobot.load()
    ts, cs = [], []
    for s in r.states[::every]:
        robot.update(q_pin=mj_to_pin_q(np.concatenate([s.p_WB, s.quat_WB_wxyz, s.q])))
        ts.append(s.t)
        cs.append(robot.com_W())
    return np.array(ts), np.array(cs)


def test_walk_follows_position_waypoints():
    """walk_path.toml: 1 m forward in 4 s, 0.6 m sideways in 3 s, then hold (the waypoints are the
    CoM reference). Measured: CoM within 0.052 m of the waypoint reference after 1.5 s (RMS
    0.023 m; the sideways walk lags most), 0.002 m at the end; roll/pitch <= 6.5 deg, heading
    within 1.2 deg, trunk height within 0.03 m."""
    sc, r, a = _run("walk_path.toml")
    assert len(sc.command.path_waypoints) == 3 and sc.command.velocity[0] == 0.0
    t, com = _com_W(r)
    err = np.linalg.norm(com[:, :2] - _path_reference(sc, t), axis=1)
    assert np.max(err[t >= 1.5]) < 0.08
    assert err[-1] < 0.03
    assert np.linalg.norm(com[-1, :2] - np.array(sc.command.path_waypoints[-1][1:])) < 0.03
    _upright(a, a["p_WB"][0, 2])
    assert np.degrees(np.max(np.abs(a["rpy_WB"][:, 2]))) < 5.0
    assert np.max(np.abs(a["tau"]) / TAU_MAX) <= 1.0 + 1e-9


@pytest.mark.parametrize("name", ["stand.toml", "walk_in_place.toml", "walk_forward.toml"])
def test_locomotion_scenarios_run_the_mpc_at_the_paper_rate(name):
    assert load_scenario(ROOT / "scenarios" / name).controller.rate_hz == 25.0


def test_stand_25hz_is_still(stand):
    sc, r, a = stand
    assert sc.controller.rate_hz == 25.0 and a["t"][-1] >= 10.0 - 1e-6
    z = a["p_WB"][:, 2]
    assert np.max(np.abs(z - z[0])) < 0.03
    assert np.degrees(np.max(np.abs(a["rpy_WB"]))) < 3.0
    assert np.linalg.norm(a["p_WB"][-1, :2] - a["p_WB"][0, :2]) < 0.03
    # no bang-bang: both feet carry a share of the weight at every MPC update
    fz = np.array([w.F_foot_W[[2, 5]] for w in r.wrenches])
    assert fz.min() > 30.0 and fz.max() < 150.0
    assert all(w.qp_status == 0 for w in r.wrenches)


@pytest.fixture(scope="module")
def push_10kg():
    return _run("push_10kg.toml")


def test_push_10kg_moves_the_box_2m_straight_and_stays_upright(push_10kg):
    """Issue 4: proposed approach, 10 kg / 0.5 m cube, mu_g 0.5, push along +x at 0.2 m/s, 25 Hz."""
    sc, r, a = push_10kg
    assert sc.controller.rate_hz == 25.0 and sc.command.approach == "loco_manip+pose"
    assert r.plan.ok
    # the box moves >= 2 m along +x (only through the hand contacts), stays on its line
    d = a["p_WO"][-1, :2] - a["p_WO"][0, :2]
    assert d[0] >= 2.0 and abs(d[1]) < 0.1
    assert np.degrees(np.max(np.abs(a["yaw_WO"]))) < 5.0
    # robot upright throughout: trunk height within 0.05 m of the start (= pose) height,
    # roll/pitch < 10 deg; heading kept
    _upright(a, a["p_WB"][0, 2])
    assert np.degrees(np.max(np.abs(a["rpy_WB"][:, 2]))) < 15.0
    # it pushes with both hands: true hand-box contact force along +x while the box moves
    f = a["f_hand_box_W"].reshape(-1, 2, 3)
    ticks = np.array([dg.tick for dg in r.diags])
    moving = a["v_WO_W"][ticks, 0] > 0.1
    assert moving.sum() > 300
    assert np.median(f[moving, :, 0].sum(axis=1)) > 0.8 * sc.box.mu_ground * sc.box.mass * 9.81
    # torques within the limits (applied and commanded)
    assert np.max(np.abs(a["tau"]) / TAU_MAX) <= 1.0 + 1e-9
    assert np.max(a["tau_cmd_ratio"]) <= 1.0 + 1e-9
    _only_hands_touch(a)


def test_hands_do_not_creep_down_the_box_face(push_10kg):
    """Hand contact holds its height while pushing (elliptic friction cones, impratio 10, in
    hector.xml). With MuJoCo's default pyramidal cones the hands crept down the face 0.42 ->
    0.28 m between 3 and 12 s and the trunk pitched 9 deg; measured now: 0.425 -> 0.423 m."""
    from kinopush.robot import PinRobot, mj_to_pin_q

    sc, r, a = push_10kg
    robot = PinRobot.load()
    z = {}
    for t in (3.0, sc.run.duration):
        s = r.states[int(round(t / sc.plant.dt))]
        robot.update(q_pin=mj_to_pin_q(np.concatenate([s.p_WB, s.quat_WB_wxyz, s.q])))
        z[t] = [robot.site_position_W(f"{n}_hand")[2] for n in ("left", "right")]
    assert np.max(np.abs(np.subtract(z[sc.run.duration], z[3.0]))) < 0.02


@pytest.mark.parametrize("over", [{"box": {"position": [0.58, 0.0]}}, {"box": {"position": [0.62, 0.0]}},
                                  {"box": {"mass": 9.0}}, {"box": {"mass": 11.0}},
                                  {"box": {"position": [0.6, 0.02]}}],
                         ids=["box_2cm_nearer", "box_2cm_farther", "9kg", "11kg", "box_2cm_left"])
def test_push_does_not_pass_by_luck(over):
    """The closed loop is sensitive to tiny changes (1 mN on the MPC's forces moves the
    disturbance run's box yaw by degrees): the 10 kg push must succeed for nearby tasks too, not
    only for the one in the file (the run seed is not used by the lockstep physics, so nearby
    tasks are the perturbation). Measured: 2.11 / 2.08 m (box 2 cm nearer / farther), 2.09 /
    2.09 m (9 / 11 kg), 2.09 m (box 2 cm to the left), pitch <= 4.4 deg, trunk height within
    0.028 m."""
    sc = load_scenario(ROOT / "scenarios" / "push_10kg.toml").with_overrides(**over)
    r = run_inprocess(sc)
    a = trajectory_arrays(r.states, r.diags)
    assert a["p_WO"][-1, 0] - a["p_WO"][0, 0] >= 2.0
    _upright(a, a["p_WB"][0, 2])
    assert np.degrees(np.max(np.abs(a["yaw_WO"]))) < 5.0
    _only_hands_touch(a)


def test_long_push_stays_upright():
    """30 s of the 10 kg push (27 s of pushing at 0.2 m/s): no slow degradation. Before the
    elliptic friction cones the hands crept down the face and the trunk pitched ~9 deg by 11 s
    (falls followed at ~14 s in some runs). Measured now: box 5.57 m, roll/pitch 6.3 / 4.0 deg,
    trunk height within 0.026 m, box yaw < 0.4 deg."""
    sc = load_scenario(ROOT / "scenarios" / "push_10kg.toml").with_overrides(run={"duration": 30.0})
    r = run_inprocess(sc)
    a = trajectory_arrays(r.states, r.diags)
    assert a["p_WO"][-1, 0] - a["p_WO"][0, 0] > 5.0
    _upright(a, a["p_WB"][0, 2])
    assert np.degrees(np.max(np.abs(a["yaw_WO"]))) < 5.0
    assert np.max(a["tau_cmd_ratio"]) <= 1.0 + 1e-9
    _only_hands_touch(a)


# --------------------------------------------------------------------------- approach comparison
@pytest.fixture(scope="module")
def comparison(push_10kg):
    """The paper's 2-D comparison: one run per approach, same task (push_10kg.toml)."""
    from kinopush.controller.report import COMPARISON, outcome

    rows = {}
    for a, fn in COMPARISON.items():
        sc, r, _ = push_10kg if fn == "push_10kg.toml" else _run(fn)
        assert sc.command.approach == a
        rows[a] = outcome(a, r)
    return rows


def test_proposed_approach_beats_the_three_baselines(comparison):
    """Issue 4: loco-manip MPC + pose is the only approach that pushes the box 2 m straight with
    only its hands, and it tracks the commanded box speed best.

    Measured (13 s each; issue 11's controller): proposed dx 2.09 m, yaw 0.1 deg, no body
    contact, box speed RMS error 0.052 m/s; loco_manip only (nominal pose: feet under the CoM, the
    push moment needs the CoM ahead of them) 0.22 m (0.181); locomotion + pose 1.96 m but box yaw
    4.5 deg and its legs hit the box (119 N; 0.075); locomotion only falls (0.24 m, 0.187).
    """
    p = comparison["loco_manip+pose"]
    assert not p["fell"] and p["T"] >= 13.0 - 1e-6
    assert p["box_yaw"] < 1.0 and p["box_dx"] >= 2.0
    assert p["tau"] <= 1.0 + 1e-9 and p["tau_app"] <= 1.0 + 1e-9
    assert p["body_n"] < 5.0   # only the hands touch the box
    for a, row in comparison.items():
        assert row["T"] >= 13.0 - 1e-6  # every run ends cleanly at its duration, fallen or not
        if a == "loco_manip+pose":
            continue
        # each baseline misses the task: short of 2 m, the box turned, or its body on the box
        assert row["fell"] or row["box_dx"] < 2.0 or row["box_yaw"] >= 1.0 or row["body_n"] >= 5.0, a
        assert p["v_rms"] < row["v_rms"], a
        if not a.endswith("+pose"):
            assert p["box_dx"] > row["box_dx"] + 0.5, a


# --------------------------------------------------------------------------- heavier boxes, 0.3 m/s
@pytest.fixture(scope="module")
def push_20kg_1m():
    return _run("push_20kg_1m.toml")


@pytest.fixture(scope="module", params=["push_10kg_mu04.toml", "push_15kg.toml"])
def paper_box(request):
    return _run(request.param)


def _pushes_2m_upright(sc, a, deg):
    d = a["p_WO"][-1, :2] - a["p_WO"][0, :2]
    assert d[0] >= 2.0
    _upright(a, a["p_WB"][0, 2], tol=0.05, deg=deg)
    assert np.max(np.abs(a["tau"]) / TAU_MAX) <= 1.0 + 1e-9
    assert np.max(a["tau_cmd_ratio"]) <= 1.0 + 1e-9
    _only_hands_touch(a)


def test_paper_box_setups_are_pushed_2m_at_0p3(paper_box):
    """10 kg / 0.5 m / mu_g 0.4 and 15 kg / 0.7 m / mu_g 0.5 at 0.3 m/s (11 s): box >= 2 m
    (measured 2.56 / 2.50 m), |box yaw| < 1 deg (0.3 / 0.4), roll/pitch < 10 deg (6.4 / 6.5),
    torque ratio <= 1 (0.64 / 0.65)."""
    sc, r, a = paper_box
    assert (sc.box.mass, sc.box.mu_ground) in ((10.0, 0.4), (15.0, 0.5)) and sc.command.velocity[0] == 0.3
    _pushes_2m_upright(sc, a, deg=10.0)
    assert np.degrees(np.max(np.abs(a["yaw_WO"]))) < 2.0


@pytest.mark.parametrize("over", [{}, {"mass": 4.5}, {"mu_ground": 0.65}])
def test_5kg_short_grippy_box_is_pushed_2m_crouched(over):
    """Paper: 5 kg, 0.3 m cube, mu_g 0.7 (a short, grippy box: the plan pushes it low, hands at
    0.18 m, the robot crouched close to the face), 0.3 m/s, 11 s; with 4.5 kg and mu_g 0.65 so
    that it does not pass by luck. Measured (`kinopush robustness neighbours`): box 2.27 / 2.27 /
    2.27 m, roll/pitch 7.0 / 7.1 / 6.5 deg, box yaw <= 0.6 / 0.9 / 0.6 deg, only the hands touch
    the box. Needed: the CoM position weight in the MPC (with the paper's 500 the CoM stood 4 cm
    ahead of its reference and the hips hit the box), the planner's 0.06 m body clearance, the
    foothold limit of close-stance poses, and swing feet that land before their stance starts
    (they landed 10-20 ms late and were slammed down: 11.9 / 11.6 / 7.3 deg)."""
    sc = load_scenario(ROOT / "scenarios" / "push_5kg.toml").with_overrides(box=over) if over else \
        load_scenario(ROOT / "scenarios" / "push_5kg.toml")
    r = run_inprocess(sc)
    a = trajectory_arrays(r.states, r.diags)
    assert r.plan.ok and np.mean(np.array(r.plan.p_hand_W).reshape(2, 3)[:, 2]) < 0.25
    assert a["p_WO"][-1, 0] - a["p_WO"][0, 0] >= 2.0
    assert np.degrees(np.max(np.abs(a["rpy_WB"][:, :2]))) < 10.0
    assert np.degrees(np.max(np.abs(a["yaw_WO"]))) < 3.0
    # crouched at the plan's trunk height (not the standing height) once the gait runs
    late = a["t"] >= 3.0
    assert np.max(np.abs(a["p_WB"][late, 2] - r.plan.p_WB[2])) < 0.05
    assert np.max(np.abs(a["tau"]) / TAU_MAX) <= 1.0 + 1e-9
    assert np.max(a["tau_cmd_ratio"]) <= 1.0 + 1e-9
    _only_hands_touch(a)


@pytest.mark.parametrize("x", [0.84, 0.86])
def test_20kg_push_does_not_pass_by_luck(x):
    """The 20 kg push with the box 1 cm nearer / farther. Measured: 2.37 / 2.33 m, roll/pitch
    <= 7.8 / 8.4 deg (before the lean waited for the hands and the tipping row: 0.86 m pitched
    14.5 deg and rose 0.145 m)."""
    sc = load_scenario(ROOT / "scenarios" / "push_20kg_1m.toml").with_overrides(box={"position": [x, 0.0]})
    r = run_inprocess(sc)
    a = trajectory_arrays(r.states, r.diags)
    _pushes_2m_upright(sc, a, deg=10.0)
    assert np.degrees(np.max(np.abs(a["yaw_WO"]))) < 3.0


def test_22kg_1m_box_is_pushed_2m():
    """The largest box (issue 4's question): 22.5 kg (135 % of the robot's mass), 1 m cube, mu_g
    0.5, 0.3 m/s. Measured (11 s): box 2.06 m, roll/pitch <= 8.7 / 6.1 deg, trunk height within
    0.065 m, box yaw <= 1.3 deg, torque ratio 0.92. 25 kg pitches 10.0 deg (push_20kg_1m.toml)."""
    sc, r, a = _run("push_22kg_1m.toml")
    assert sc.box.mass == 22.5 and tuple(sc.box.size) == (1.0, 1.0, 1.0) and sc.command.velocity[0] == 0.3
    assert a["p_WO"][-1, 0] - a["p_WO"][0, 0] >= 2.0
    _upright(a, a["p_WB"][0, 2], tol=0.08, deg=10.0)
    assert np.degrees(np.max(np.abs(a["yaw_WO"]))) < 3.0
    assert np.max(np.abs(a["tau"]) / TAU_MAX) <= 1.0 + 1e-9
    assert np.max(a["tau_cmd_ratio"]) <= 1.0 + 1e-9
    _only_hands_touch(a)


def test_20kg_1m_box_is_pushed_2m_within_torque_limits(push_20kg_1m):
    """Paper: 20 kg (118 % of the robot), 1 m cube, mu_g 0.5, 0.3 m/s. Measured (11 s): box 2.31 m,
    trunk height within 0.027 m, roll/pitch <= 6.4 / 8.2 deg, box yaw <= 0.4 deg, max torque
    ratio 0.89 (commanded = applied). (With MuJoCo's pyramidal cones, before the elliptic ones:
    2.25 m, 14.3 deg, box yaw 8 deg: the hands crept down the face.)"""
    sc, r, a = push_20kg_1m
    assert sc.box.mass == 20.0 and tuple(sc.box.size) == (1.0, 1.0, 1.0)
    _pushes_2m_upright(sc, a, deg=10.0)
    assert np.degrees(np.max(np.abs(a["yaw_WO"]))) < 3.0


def test_box_follows_position_waypoints_and_stops():
    """push_path.toml: the 10 kg box held until 4 s, pushed 1 m in 5 s, then held (the waypoints are
    the box centre's reference). Measured: box within 0.022 m of the reference after 4 s, it stops
    0.015 m past the last point and stays (speed < 1e-3 m/s at the end), box yaw <= 0.3 deg,
    roll/pitch <= 5.6 deg."""
    sc, r, a = _run("push_path.toml")
    t = a["t"]
    err = np.linalg.norm(a["p_WO"][:, :2] - _path_reference(sc, t), axis=1)
    assert np.max(err[t >= 4.5]) < 0.05
    end = np.array(sc.command.path_waypoints[-1][1:])
    assert np.linalg.norm(a["p_WO"][-1, :2] - end) < 0.04
    assert np.max(np.linalg.norm(a["v_WO_W"][t >= 11.0, :2], axis=1)) < 0.02   # it stopped
    assert np.degrees(np.max(np.abs(a["yaw_WO"]))) < 3.0
    _upright(a, a["p_WB"][0, 2], tol=0.05, deg=10.0)
    assert np.max(np.abs(a["tau"]) / TAU_MAX) <= 1.0 + 1e-9
    _only_hands_touch(a)


# --------------------------------------------------------------------------- disturbance
@pytest.fixture(scope="module")
def push_disturbance():
    return _run("push_disturbance.toml")


def test_disturbance_box_let_go_re_approached_and_pushed_on(push_disturbance):
    """Paper: 120 N for 0.3 s on the 10 kg box while pushing (here lateral, at the box CoM, 6 s).
    The box slides ~0.78 m sideways out from under the hands; the robot lets go, regains balance,
    asks the planner for a pose at the box's new place (a re-plan request), walks back behind it
    (at v_reapproach, 0.4 m/s) and keeps pushing. Measured (14 s): box slides 0.78 m sideways and
    turns 5.7 deg; let go at 6.28 s, contact again at 8.6 s, both hands held on it 1 s at 10.65 s;
    box yaw <= 1.23 deg from 10 s on, <= 0.20 deg from 12 s; box pushed 0.40 m in the last 2 s;
    roll/pitch <= 7.2 / 5.5 deg, trunk height within 0.035 m; torque ratio 0.88."""
    sc, r, a = push_disturbance
    assert len(sc.disturbance) == 1
    d = sc.disturbance[0]
    assert tuple(d.force) == (0.0, 120.0, 0.0) and d.duration == 0.3 and d.start == 6.0
    t = a["t"]
    assert t[-1] >= 14.0 - 1e-6
    # the disturbance really displaced the box (it is not simply held by the hands)
    i6, i9 = np.searchsorted(t, 6.0), np.searchsorted(t, 9.3)
    assert a["p_WO"][i9, 1] - a["p_WO"][i6, 1] > 0.5
    # box yaw back within 3 deg of the reference (0) within 3.7 s of the disturbance's end (the
    # re-plan and the re-approach take ~2.3 s)
    i_back = np.searchsorted(t, 10.0)
    assert np.degrees(np.max(np.abs(a["yaw_WO"][i_back:]))) < 3.0
    # robot upright throughout (no fall): roll/pitch < 10 deg, trunk height within 0.1 m (it
    # rises while it lets go and steps back under its CoM)
    _upright(a, a["p_WB"][0, 2], tol=0.1, deg=10.0)
    # pushing continues: both hands push along +x again and the box moves at the commanded speed
    f = a["f_hand_box_W"].reshape(-1, 2, 3)
    ticks = np.array([dg.tick for dg in r.diags])
    late = t[ticks] >= 12.0
    assert np.median(f[late, :, 0].sum(axis=1)) > 0.8 * sc.box.mu_ground * sc.box.mass * 9.81
    assert np.median(np.min(f[late, :, 0], axis=1)) > 5.0
    i12 = np.searchsorted(t, 12.0)
    dx = a["p_WO"][-1, 0] - a["p_WO"][i12, 0]
    assert dx > 0.8 * 0.2 * (t[-1] - t[i12])
    assert np.degrees(np.max(np.abs(a["yaw_WO"][i12:]))) < 1.0
    assert np.max(np.abs(a["tau"]) / TAU_MAX) <= 1.0 + 1e-9
    assert np.max(a["tau_cmd_ratio"]) <= 1.0 + 1e-9
    _only_hands_touch(a)


# --------------------------------------------------------------------------- 3-D: turn
@pytest.fixture(scope="module")
def push_turn():
    return _run("push_turn.toml")


def test_push_turn_box_follows_the_90deg_yaw_command_upright(push_turn):
    """Paper (3-D loco-manipulation): 10 kg / 0.5 m cube, mu_g 0.4, pushed at 0.2 m/s through a
    90-degree turn (yaw waypoints: 0 at 4 s -> 90 deg at 19 s, held to 24 s). Measured: box yaw
    within 4.2 deg of the command during the ramp and 89.0..89.8 deg after it (89.6 at the
    end); roll/pitch <= 6.3 / 12.3 deg, trunk height within 0.071 m; torque ratio 0.87."""
    sc, r, a = push_turn
    assert sc.box.mass == 10.0 and sc.box.mu_ground == 0.4 and sc.command.approach == "loco_manip+pose"
    assert r.plan.ok and a["t"][-1] >= sc.run.duration - 1e-6
    t = a["t"]
    (t0, y0), (t1, y1) = sc.command.yaw_waypoints
    assert abs(y1 - math.pi / 2) < 1e-6
    # the box yaw follows the command (linear ramp, then held) ...
    cmd = np.interp(t, [t0, t1], [y0, y1])
    err = np.degrees(np.abs(a["yaw_WO"] - cmd))
    assert np.max(err[t >= t0]) < 10.0
    # ... and ends within 10 deg of 90 deg, after turning at least 80 deg
    assert abs(np.degrees(a["yaw_WO"][-1]) - 90.0) < 10.0
    assert np.degrees(np.min(a["yaw_WO"][t >= t1 + 1.0])) > 80.0
    # the box was pushed along the arc (not just spun in place): ~2.4 m in x, 2.7 m in y
    d = a["p_WO"][-1, :2] - a["p_WO"][0, :2]
    assert d[0] > 2.0 and d[1] > 2.0
    # robot upright throughout (no fall): roll/pitch < 15 deg, trunk height within 0.1 m
    # (measured 12.9 deg, 0.081 m: the pitch peaks in the turn's last steps. The loop is chaotic:
    # the planner's toe clearance, inactive in this pose, moved the plan by ~1e-9 through
    # IPOPT's barrier and the height peak from 0.071 to 0.081 m)
    _upright(a, a["p_WB"][0, 2], tol=0.1, deg=15.0)
    assert np.max(np.abs(a["tau"]) / TAU_MAX) <= 1.0 + 1e-9
    assert np.max(a["tau_cmd_ratio"]) <= 1.0 + 1e-9
    _only_hands_touch(a)

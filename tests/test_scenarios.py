"""Scenario outcome tests: physics read from the recorded trajectory (in-process runner)."""
from pathlib import Path

import numpy as np
import pytest

from kinopush.models import TAU_MAX
from kinopush.runner import run_inprocess
from kinopush.scenario import load_scenario
from kinopush.summary import trajectory_arrays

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


def test_walk_forward_tracks_speed(walk_forward):
    sc, r, a = walk_forward
    _upright(a, a["p_WB"][0, 2])
    m = a["t"] >= 2.0
    v = a["v_WB_W"][m, 0]
    assert np.sqrt(np.mean((v - 0.3) ** 2)) < 0.05
    assert a["p_WB"][-1, 0] > 2.5
    assert abs(a["p_WB"][-1, 1]) < 0.2
    assert np.max(a["tau_cmd_ratio"]) <= 1.0 + 1e-9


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

"""Issue 5 acceptance: the 10 kg push succeeds with both box-ground friction backends."""
from pathlib import Path

import numpy as np
import pytest

from kinopush.runner import run_inprocess
from kinopush.scenario import load_scenario
from kinopush.summary import trajectory_arrays

pytestmark = pytest.mark.slow  # whole scenario runs (pytest -m 'not slow' skips them)

PUSH = Path(__file__).resolve().parents[1] / "scenarios" / "push_10kg.toml"


@pytest.fixture(scope="module", params=["mujoco", "fmu"])
def push_run(request):
    sc = load_scenario(PUSH).with_overrides(plant={"friction": request.param})
    r = run_inprocess(sc)
    return request.param, sc, r, trajectory_arrays(r.states, r.diags)


def test_push_succeeds_with_each_friction_backend(push_run):
    backend, sc, r, a = push_run
    z = a["p_WB"][:, 2]
    assert a["p_WO"][-1, 0] - a["p_WO"][0, 0] >= 2.0
    assert np.degrees(np.abs(a["yaw_WO"] - a["yaw_WO"][0])).max() < 5.0
    assert np.abs(z - z[0]).max() < 0.05
    assert np.degrees(np.abs(a["rpy_WB"][:, :2])).max() < 10.0
    assert np.all(np.abs(a["tau"]) <= np.array([67.0 if i in (3, 8) else 33.5 for i in range(16)]) + 1e-9)


def test_ground_friction_opposes_sliding_at_the_kinetic_level(push_run):
    backend, sc, r, a = push_run
    t = np.array([d.tick for d in r.diags]) * sc.plant.dt
    v = np.array([r.states[d.tick].v_WO_W[0] for d in r.diags])
    sliding = (t > 5.0) & (v > 0.05)
    assert sliding.sum() > 100
    f = a["f_friction_box_W"][sliding]
    fz_hands = a["f_hand_box_W"][sliding][:, [2, 5]].sum(1)
    normal = sc.box.mass * 9.81 - fz_hands  # N = m g - F_hand,z (hands pushing down load the box)
    # time-averaged (MuJoCo's soft box contact rocks a little, so single samples are impulsive):
    # MuJoCo's contact friction (mu 0.5) and the FMU's Coulomb-Stribeck law (mu_k 0.5)
    mu_eff = -f[:, 0].mean() / normal.mean()
    assert mu_eff == pytest.approx(sc.box.mu_ground, rel=0.15)
    assert np.all(f[:, 0] <= 1e-9)  # friction never pushes the box forward

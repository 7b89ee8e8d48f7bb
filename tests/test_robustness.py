"""The robustness grids' judge (kinopush.controller.robustness): fall and torque checks."""
import numpy as np

from kinopush.controller.robustness import FALL_DZ, trajectory_checks
from kinopush.models import TAU_MAX


def _traj(z, pitch_deg=0.0, tau_ratio=0.5):
    n = len(z)
    p = np.zeros((n, 3))
    p[:, 2] = z
    rpy = np.zeros((n, 3))
    rpy[:, 1] = np.radians(pitch_deg)
    return {"p_WB": p, "rpy_WB": rpy, "tau": np.tile(tau_ratio * TAU_MAX, (n, 1))}


def test_height_is_judged_against_the_band_between_start_and_plan():
    """Crouching to the plan's height is no fall, nor is standing back up to the start height;
    0.1 m below the lower of the two, or above the higher, is one."""
    z0, zp = 0.55, 0.42
    zr = np.full(5, zp)
    zr[:2] = np.nan                      # crouching: not judged
    ok = trajectory_checks(_traj([z0, 0.30, zp, z0, zp - 0.05]), z_ref=zr)
    assert not ok["fell"] and abs(ok["dz_max_m"] - 0.05) < 1e-12
    low = trajectory_checks(_traj([z0, z0, zp, zp - FALL_DZ - 0.01, zp]), z_ref=zr)
    assert low["fell"] and abs(low["dz_max_m"] - (FALL_DZ + 0.01)) < 1e-12
    high = trajectory_checks(_traj([z0, z0, z0 + FALL_DZ + 0.02, zp, zp]), z_ref=zr)
    assert high["fell"]
    # without a plan height: the start height alone
    assert trajectory_checks(_traj([z0, z0 - FALL_DZ - 0.01]))["fell"]


def test_tilt_and_torque_at_limit_are_counted():
    a = _traj([0.5, 0.5, 0.5], pitch_deg=16.0)
    assert trajectory_checks(a)["fell"]
    a = _traj([0.5, 0.5, 0.5], tau_ratio=1.0)
    c = trajectory_checks(a)
    assert c["tau_at_limit_ticks"] == 3 and not c["fell"]
    assert trajectory_checks(_traj([0.5] * 3, tau_ratio=0.9))["tau_at_limit_ticks"] == 0


def test_disturbance_grid_options_are_validated(capsys):
    """--forces / --starts: a bad value exits 2 naming the option and its range; good values
    change the grid's cases (no run: --only matches none)."""
    import pytest

    from kinopush.controller.robustness import cases, main_robustness

    for argv, want in ((["--forces", "80,400"], "--forces '80,400': 400 is outside the allowed range [1, 300] N"),
                       (["--starts", "1"], "--starts '1': 1 is outside the allowed range [2, 12] s"),
                       (["--forces", "a"], "--forces 'a': a comma-separated list of numbers")):
        with pytest.raises(SystemExit) as e:
            main_robustness(["disturbance", *argv])
        assert e.value.code == 2 and want in capsys.readouterr().err
    names = [c[1] for c in cases("disturbance", rate_deg_s=6.0, forces=(100.0,), starts=(4.5, 7.5))]
    assert names == ["100N +y at 4.5s", "100N +y at 7.5s", "100N -y at 4.5s", "100N -y at 7.5s"]
    assert len(cases("disturbance", rate_deg_s=6.0)) == 18

"""The seeded push sweep (`kinopush sweep`): its setups, its scoring, its CLI, one real setup."""
import numpy as np
import pytest

from kinopush.cli import main
from kinopush.planner.cli import bench_tasks
from kinopush.sweep import FACE_X, SweepRow, run_setup, sweep_scenarios


def test_setups_are_the_pose_benchmarks_boxes_in_the_papers_ranges():
    scs = sweep_scenarios(n=50, seed=2024, speed=0.3, duration=13.0)
    again = sweep_scenarios(n=50, seed=2024, speed=0.3, duration=13.0)
    assert scs == again                                         # seeded: the same setups
    assert sweep_scenarios(n=5, seed=7, speed=0.3, duration=13.0) != scs[:5]
    for sc, t in zip(scs, bench_tasks(50, 2024)):
        size = np.array(sc.box.size)
        np.testing.assert_allclose(size, t.size_m)
        assert np.all((0.3 <= size) & (size <= 1.0))
        assert 1.0 <= sc.box.mass <= 20.0 and 0.2 <= sc.box.mu_ground <= 0.7
        assert sc.box.position[0] - size[0] / 2 == pytest.approx(FACE_X)   # same start gap
        assert sc.command.mode == "push" and sc.command.approach == "loco_manip+pose"
        assert tuple(sc.command.velocity) == (0.3, 0.0, 0.0)
    assert len({sc.run.name for sc in scs}) == 50


def _row(**kw):
    base = dict(index=0, size_m=(0.5, 0.5, 0.5), mass_kg=10.0, mu_ground=0.5, plan_ok=True,
                plan_message="Solve_Succeeded", plan_com_z_m=0.5, plan_hand_z_m=0.4, box_dx_m=2.1, box_yaw_max_deg=1.0, rp_max_deg=5.0, fell=False,
                tau_cmd_max_ratio=0.6, tau_applied_max_ratio=0.6)
    base.update(kw)
    return SweepRow(**base)


@pytest.mark.parametrize("kw,failed", [
    ({}, []),
    ({"box_dx_m": 1.99}, ["dx"]),
    ({"box_yaw_max_deg": 5.0}, ["yaw"]),
    ({"rp_max_deg": 10.5}, ["tilt"]),
    ({"fell": True, "rp_max_deg": 90.0, "box_dx_m": 0.3}, ["fell", "dx"]),
    ({"tau_at_limit_ticks": 1}, ["torque"]),
    ({"tau_applied_max_ratio": 0.99}, []),
    ({"plan_ok": False}, ["plan"]),
    ({"body_box_max_n": 5.0}, ["touch"]),
    ({"body_box_max_n": 4.9}, []),
])
def test_scoring(kw, failed):
    r = _row(**kw)
    assert r.failed_checks == failed
    assert r.success is (not failed)


@pytest.mark.parametrize("argv,needle", [
    (["--n", "0"], "--n"), (["--speed", "0.9"], "--speed"), (["--jobs", "x"], "--jobs"),
    (["--duration", "-1"], "--duration"),
])
def test_cli_bad_args_exit_2(capsys, argv, needle):
    with pytest.raises(SystemExit) as ei:
        main(["sweep", *argv])
    assert ei.value.code == 2
    err = capsys.readouterr().err
    assert needle in err and ("allowed" in err or "not an integer" in err)


@pytest.mark.slow
def test_a_non_cubic_low_friction_setup_is_pushed():
    """Setup 1 of seed 2024: a 0.40 x 0.36 x 0.43 m, 7.8 kg box on mu_g 0.28 (none of the
    scenario files' cubes): pushed >= 2 m, yaw < 5 deg, upright, torques within limits."""
    sc = sweep_scenarios(n=2, seed=2024, speed=0.3, duration=13.0)[1]
    r = run_setup(1, sc)
    assert r.success, r
    assert r.box_dx_m >= 2.0 and r.box_yaw_max_deg < 5.0 and r.rp_max_deg < 10.0


@pytest.mark.slow
@pytest.mark.parametrize("seed,index", [(2024, 22), (2024, 28), (7, 7)])
def test_low_hand_setups_are_pushed(seed, index):
    """Short, grippy or short, heavy boxes the plan pushes low (hands < 0.3 m), with the robot
    close to the face. Seed 2024 #22: 0.39 x 0.57 x 0.85 m, 5.5 kg, mu_g 0.62, hands at 0.26 m;
    #28: 0.39 x 0.35 x 0.41 m, 5.2 kg, mu_g 0.67, hands at 0.25 m; seed 7 #7: 0.44 x 0.56 x 0.30 m,
    16.8 kg, mu_g 0.28, hands at 0.24 m. Pushed >= 2 m, upright, and only the hands touch the box
    (the sweep's "touch" check). Before the foothold limit of close-stance poses
    (ControllerCore._foot_limit) the approach's last steps kicked the box: #22 / #28 with 177 /
    293 N (they "passed" by kicking), seed 7 #7 with 2.7 kN, and it fell."""
    sc = sweep_scenarios(n=index + 1, seed=seed, speed=0.3, duration=13.0)[index]
    r = run_setup(index, sc)
    assert r.plan_hand_z_m < 0.3
    assert r.success, r
    assert r.body_box_max_n < 5.0


@pytest.mark.slow
def test_ray_backend_equals_local(tmp_path, capsys):
    """kinopush sweep --backend ray on a local Ray of 2 workers: the same rows as the local
    backend for the same seed (the runs are deterministic), streamed as they finish, and the
    success map."""
    import json

    pytest.importorskip("ray")
    args = ["sweep", "--n", "3", "--seed", "11", "--duration", "2"]
    assert main([*args, "--jobs", "1", "--json", str(tmp_path / "local.json")]) == 0
    assert main([*args, "--jobs", "2", "--backend", "ray", "--json", str(tmp_path / "ray.json"),
                 "--plot", str(tmp_path / "map.png")]) == 0
    out = capsys.readouterr().out
    assert sum(line.startswith("[") and "/3] " in line for line in out.splitlines()) == 6   # streamed rows
    local, ray_rows = (json.loads((tmp_path / f).read_text()) for f in ("local.json", "ray.json"))
    assert [r["index"] for r in ray_rows] == [0, 1, 2]
    assert ray_rows == local
    assert (tmp_path / "map.png").stat().st_size > 10_000


def test_address_needs_the_ray_backend(capsys):
    with pytest.raises(SystemExit) as ei:
        main(["sweep", "--address", "auto"])
    assert ei.value.code == 2 and "--backend ray" in capsys.readouterr().err

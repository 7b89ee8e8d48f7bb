"""Scenario files: validation at the boundary, exit code 2 with a message naming the field."""
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from kinopush.cli import main
from kinopush.scenario import ScenarioError, from_dict, load_scenario, to_toml

ROOT = Path(__file__).resolve().parents[1]


def test_every_shipped_scenario_loads_and_round_trips():
    files = sorted((ROOT / "scenarios").glob("*.toml"))
    assert files
    for f in files:
        sc = load_scenario(f)
        assert from_dict(tomllib.loads(to_toml(sc))) == sc


@pytest.mark.parametrize("data,field,allowed", [
    ({"box": {"mass": -1.0}}, "box.mass", "(0.0, 200.0]"),
    ({"box": {"size": [0.0, 0.5, 0.5]}}, "box.size[0]", "[0.05, 3.0]"),
    ({"box": {"mu_ground": 0.0}}, "box.mu_ground", "(0.0, 2.0]"),
    ({"box": {"mu_ground": -0.3}}, "box.mu_ground", "(0.0, 2.0]"),
    ({"box": {"colour": "red"}}, "box.colour", "unknown key"),
    ({"boxes": {}}, "boxes", "unknown key"),
    ({"box": {"mass": "heavy"}}, "box.mass", "a number"),
    ({"box": {"size": [0.5, 0.5]}}, "box.size", "a list of 3 numbers"),
    ({"run": {"timing": "fast"}}, "run.timing", "lockstep"),
    ({"run": {"coupling": "gauss"}}, "run.coupling", "['gauss-seidel', 'jacobi']"),
    ({"mapper": {"command": "pd"}}, "mapper.command", "['torque', 'motor_pd']"),
    ({"mapper": {"gain": 1.0}}, "mapper.gain", "unknown key"),
    ({"run": {"seed": 1.5}}, "run.seed", "an integer"),
    ({"run": {"duration": 5, "name": 3}}, "run.name", "a string"),
    ({"box": {"enabled": 1}}, "box.enabled", "true or false"),
    ({"disturbance": [{"force": [0, 1, 0], "start": 99.0}]}, "disturbance[0].start", "run.duration"),
    ({"plant": {"dt": 0.005}, "controller": {"rate_hz": 400.0}}, "controller.rate_hz", "1/plant.dt"),
    ({"controller": {"latency": -0.001}}, "controller.latency", "0.2"),
    ({"controller": {"latency": 0.5}}, "controller.latency", "0.2"),
    ({"box": {"size": [0.5, 0.5, 0.5], "position": [0.44, 0.0]}}, "box.position", "0.2 m from the robot"),
    ({"box": {"size": [0.5, 0.5, 0.5], "position": [0.3, 0.3], "yaw": 0.785}}, "box.position", "0.2 m"),
    ({"command": {"mode": "walk", "path_waypoints": [[1.0, 0.0]]}}, "command.path_waypoints",
     "[t_s, x_m, y_m] triples"),
    ({"command": {"mode": "walk", "path_waypoints": [[1.0, 0.0, 0.0], [1.0, 1.0, 0.0]]}},
     "command.path_waypoints", "strictly increasing"),
    ({"command": {"mode": "walk", "path_waypoints": [[-1.0, 0.0, 0.0]]}}, "command.path_waypoints",
     "times >= 0"),
    ({"command": {"mode": "stand", "path_waypoints": [[1.0, 0.0, 0.0]]}}, "command.path_waypoints",
     "walk or push"),
    ({"command": {"mode": "walk", "velocity": [0.3, 0.0, 0.0], "path_waypoints": [[1.0, 0.0, 0.0]]}},
     "command.velocity", "[0, 0, yaw_rate]"),
    ({"command": {"mode": "walk", "yaw_waypoints": [[1.0, 0.0, 2.0]]}}, "command.yaw_waypoints",
     "[t_s, yaw_rad] pairs"),
])
def test_bad_values_name_the_field_and_range(data, field, allowed):
    with pytest.raises(ScenarioError) as ei:
        from_dict(data)
    assert ei.value.field == field
    assert allowed in str(ei.value)


def test_box_clearance_is_the_footprints_distance():
    # a short, wide box with its face 0.35 m ahead is allowed (its centre is only 0.53 m away,
    # less than 0.2 m + half its width); the same box turned 90 deg is not (face 0.08 m away)
    from_dict({"box": {"size": [0.36, 0.9, 0.5], "position": [0.53, 0.0]}})
    with pytest.raises(ScenarioError):
        from_dict({"box": {"size": [0.36, 0.9, 0.5], "position": [0.53, 0.0], "yaw": 1.5708}})


@pytest.mark.parametrize("text,needle", [
    ("[box]\nmass = -5.0\n", "box.mass"),
    ("[box]\nsize = [0.0, 0.0, 0.0]\n", "box.size[0]"),
    ("[box]\nmu_ground = 0.0\n", "box.mu_ground"),
    ("[box]\nfoo = 1\n", "box.foo"),
    ("[box]\nmass = \"ten\"\n", "box.mass"),
    ("[box\nmass=1", "valid TOML"),
])
def test_cli_exits_2_with_clear_message(tmp_path, capsys, text, needle):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    for argv in (["validate", str(f)], ["run", str(f), "--runner", "inprocess", "--out", str(tmp_path)]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert needle in err and "allowed" in err
    assert not (tmp_path / "bad").exists()  # nothing started, nothing written


def test_missing_file_exits_2(tmp_path, capsys):
    assert main(["run", str(tmp_path / "nope.toml")]) == 2
    assert "not found" in capsys.readouterr().err


def test_console_script_exit_code():
    r = subprocess.run([sys.executable, "-m", "kinopush.cli", "validate", "/nonexistent.toml"],
                       capture_output=True, text=True)
    assert r.returncode == 2
    assert "<file>" in r.stderr


def test_bad_fmu_paths_exit_2(tmp_path, capsys):
    notfmu = tmp_path / "not.fmu"
    notfmu.write_text("hello")
    for path, needle in ((tmp_path / "missing.fmu", "plant.fmu"), (notfmu, "plant.fmu")):
        f = tmp_path / "s.toml"
        f.write_text(f'[plant]\nfriction = "fmu"\nfmu = "{path}"\n')
        assert main(["validate", str(f)]) == 2
        assert needle in capsys.readouterr().err


def test_fmu_lacking_variables_exits_2(tmp_path, capsys):
    import zipfile

    from kinopush.fmu.build import ensure_fmu

    src = ensure_fmu()
    dst = tmp_path / "renamed.fmu"
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "modelDescription.xml":
                data = data.replace(b'name="fx"', b'name="force_x"')
            zout.writestr(item, data)
    f = tmp_path / "s.toml"
    f.write_text(f'[plant]\nfriction = "fmu"\nfmu = "{dst}"\n')
    assert main(["validate", str(f)]) == 2
    err = capsys.readouterr().err
    assert "plant.fmu" in err and "fx" in err


def test_bad_fmu_parameter_exits_2(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text('[plant]\nfriction = "fmu"\nc_viscous = -1.0\n')
    assert main(["validate", str(f)]) == 2
    assert "plant.c_viscous" in capsys.readouterr().err


def test_a_communication_step_is_a_whole_number_of_physics_steps_dividing_the_controller_period():
    """with_comm_step (kinopush bench run / report --comm-step): the plant tick grows, the physics
    step stays; a step that is not a whole multiple of it, does not divide the controller period
    (25 Hz: 40 ms) or leaves plant.dt's range raises ScenarioError naming plant.dt."""
    from kinopush.scenario import ScenarioError, with_comm_step

    base = load_scenario(ROOT / "scenarios" / "push_10kg.toml")
    sc = with_comm_step(base, 0.004)
    assert (sc.plant.dt, sc.plant.substeps) == (0.004, 4) and sc.decimation == 10
    assert sc.plant.dt / sc.plant.substeps == base.plant.dt / base.plant.substeps
    assert with_comm_step(base, 0.001) == base
    for step, allowed in ((0.003, "a divisor of the controller period (40 ms)"),
                          (0.0045, "a whole multiple of the physics step (1 ms)"),
                          (0.0, "a whole multiple of the physics step (1 ms)")):
        with pytest.raises(ScenarioError) as e:
            with_comm_step(base, step)
        assert e.value.field == "plant.dt" and e.value.allowed == allowed
    with pytest.raises(ScenarioError) as e:
        with_comm_step(base, 0.008)      # divides 40 ms, but over plant.dt's bound (5 ms)
    assert e.value.field == "plant.dt"
    # comm_steps lists exactly the steps with_comm_step takes (the verdict's hint picks from it)
    from kinopush.scenario import comm_steps

    for phys, rate in ((0.001, 25.0), (0.0005, 25.0), (0.001, 50.0), (0.001, 30.0)):
        b = base.with_overrides(plant={"dt": phys}, controller={"rate_hz": rate})
        ok = comm_steps(physics_step_s=phys, controller_rate_hz=rate)
        for n in range(1, 12):
            try:
                with_comm_step(b, n * phys)
                took = True
            except ScenarioError:
                took = False
            assert took == any(abs(s - n * phys) < 1e-12 for s in ok), (phys, rate, n)
    assert comm_steps(physics_step_s=0.001, controller_rate_hz=25.0) == [0.001, 0.002, 0.004, 0.005]


def test_a_bad_comm_step_option_exits_2_naming_it(capsys, tmp_path):
    """kinopush run / supervise / bench run / bench realtime / bench soak / report --comm-step:
    validated against the scenario before any run (no run directory is made)."""
    from kinopush.bench import main_bench_run, main_bench_soak
    from kinopush.controller.report import main_report
    from kinopush.rt_bench import main_bench_realtime

    push = str(ROOT / "scenarios" / "push_10kg.toml")
    out = tmp_path / "runs"
    for entry, prog, args in (
            (main_bench_run, "kinopush bench run", []), (main_report, "kinopush report", []),
            (main_bench_realtime, "kinopush bench realtime", []),
            (main_bench_soak, "kinopush bench soak", ["--scenario", push]),
            (lambda a: main(["run", push, "--out", str(out)] + a), "kinopush run", []),
            (lambda a: main(["supervise", push, "--out", str(out)] + a), "kinopush supervise", [])):
        with pytest.raises(SystemExit) as e:
            entry(args + ["--comm-step", "0.003"])
        assert e.value.code == 2
        assert (f"{prog}: --comm-step: scenario field 'plant.dt' = 0.003: allowed a divisor of the "
                "controller period (40 ms)") in capsys.readouterr().err
    assert not out.exists()


def test_run_takes_a_communication_step_and_the_motor_command(tmp_path):
    """kinopush run --comm-step 0.002 --mapper-command motor_pd: the plant ticks every 2 ms (two
    1 ms physics steps) and the summary says how the run was stepped."""
    out = tmp_path / "runs"
    assert main(["run", str(ROOT / "scenarios" / "stand.toml"), "--runner", "inprocess", "--duration",
                "0.2", "--comm-step", "0.002", "--mapper-command", "motor_pd", "--quiet",
                "--out", str(out)]) == 0
    s = json.loads(next(out.glob("stand-*/summary.json")).read_text())
    assert (s["ticks"], s["comm_step_s"], s["physics_step_s"], s["mapper_command"]) == (100, 0.002, 0.001, "motor_pd")
    assert s["sim_time_s"] == pytest.approx(0.2) and not s["fell"]


def test_the_wrench_latency_is_the_controller_latency_in_whole_ticks_rounded_up(capsys):
    """controller.latency (s) -> RunSpec.wrench_latency (ticks): the first tick at or after the
    wrench's state time + latency; an exact multiple of the tick is not rounded up."""
    from kinopush.bench import main_bench_run

    for dt, lat, want in ((0.001, 0.01, 10), (0.001, 0.0, 0), (0.004, 0.01, 3), (0.004, 0.012, 3),
                          (0.005, 0.2, 40), (0.001, 0.0105, 11)):
        assert from_dict({"plant": {"dt": dt}, "controller": {"latency": lat}}).wrench_latency == want
    with pytest.raises(SystemExit) as e:
        main_bench_run(["--controller-latency", "0.3"])
    assert e.value.code == 2
    assert "--controller-latency: scenario field 'controller.latency' = 0.3" in capsys.readouterr().err
    # another bad field is not blamed on the option
    assert main_bench_run(["--duration", "5000"]) == 2
    err = capsys.readouterr().err
    assert "scenario field 'run.duration' = 5000.0" in err and "--controller-latency" not in err


def test_the_grids_and_the_report_take_a_controller_latency_validated_before_any_run(capsys):
    """kinopush report / robustness / sweep --controller-latency S: every run's scenario gets it
    (the runner, the mapper and the controller all follow controller.latency); a bad value exits
    2 naming the field and its range before any run. The robustness grid's --set cannot set the
    controller's latency alone (the schedule would not follow it): it names the option to use."""
    from kinopush.controller.report import main_report
    from kinopush.controller.robustness import main_robustness
    from kinopush.scenario import latency_option
    from kinopush.sweep import main_sweep

    for main, argv, prog in ((main_report, [], "kinopush report"),
                             (main_robustness, ["walk"], "kinopush robustness"),
                             (main_sweep, ["--n", "2"], "kinopush sweep")):
        with pytest.raises(SystemExit) as e:
            main([*argv, "--controller-latency", "0.25"])
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert f"{prog}: --controller-latency: scenario field 'controller.latency' = 0.25" in err
        assert "allowed in [0.0, 0.2]" in err
    for bad in ("latency=0.01", "rate_hz=50", "plant_dt=0.002"):
        with pytest.raises(SystemExit) as e:
            main_robustness(["walk", "--set", bad])
        assert "comes from the scenario" in str(e.value.code)
    with pytest.raises(SystemExit) as e:
        main_robustness(["walk", "--set", "latency=0.01"])
    assert "use --controller-latency" in str(e.value.code)
    sc = from_dict({})
    assert latency_option(sc, None, prog="x") is sc
    assert latency_option(sc, 0.01, prog="x").wrench_latency == 10

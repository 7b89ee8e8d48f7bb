"""kinopush.ticktrace: the per-tick stamps of the plant and the mapper, and the tick's timeline.

Synthetic stamps with known hops here; the traced multi-process runs are in test_cosim.py.
"""
import numpy as np
import pytest

from kinopush import ticktrace
from kinopush.ticktrace import TickTrace, controller_timeline, timeline

US = 1e-6


#: the controller's hops of the synthetic Gauss-Seidel rows (us)
CTRL = {"state_to_controller": 700, "plan_wait": 3, "controller_compute": 4000, "wrench_put": 300,
        "wrench_to_mapper": 450}


def _gauss_seidel_rows(n, *, to_mapper=200, wrench=0, compute=150, to_plant=180, step=140, dec=None,
                       controller=None):
    """Plant and mapper rows of n ticks with fixed hops (us): each tick k the plant publishes
    state k at p_pub[k - 1], the mapper has it `to_mapper` later, ... With ``dec``, also the
    controller's rows (one per tick k % dec == 0, hops CTRL), which then list in ``controller``;
    the mapper's wrench comes CTRL["wrench_to_mapper"] after the controller published it."""
    plant, mapper = [], []
    t = 1000.0
    # tick 0: the plant waits for command 0 (state 0 came from the reset)
    t_pub_prev = t
    for k in range(n):
        t_state = t_pub_prev + to_mapper * US
        t_in = t_state + wrench * US
        if dec is not None and k % dec == 0:
            c_state = t_pub_prev + CTRL["state_to_controller"] * US
            c_start = c_state + CTRL["plan_wait"] * US
            c_comp = c_start + CTRL["controller_compute"] * US
            controller.append((k, t_pub_prev - 0.04, c_state, c_start, c_comp, c_comp + CTRL["wrench_put"] * US))
            t_in = c_comp + CTRL["wrench_to_mapper"] * US
        t_comp = t_in + compute * US
        t_cmd = t_comp + to_plant * US
        t_stepped = t_cmd + step * US
        mapper.append((k, t_pub_prev, t_state, t_in, t_comp, t_comp + 5 * US))
        plant.append((k, k, t_pub_prev, t_cmd, t_stepped, t_stepped, t_stepped + 7 * US))
        t_pub_prev = t_stepped
    return plant, mapper


def _save(tmp_path, plant, mapper, controller=None):
    for name, rows in (("plant", plant), ("mapper", mapper)) + ((("controller", controller),) if controller else ()):
        tr = TickTrace(name, tmp_path)
        for r in rows:
            tr.add(r)
        tr.save()


def test_the_environment_switches_tracing_on(tmp_path, monkeypatch):
    monkeypatch.delenv(ticktrace.ENV, raising=False)
    assert TickTrace.from_env("plant") is None
    monkeypatch.setenv(ticktrace.ENV, str(tmp_path / "t"))
    tr = TickTrace.from_env("mapper")
    assert tr is not None and tr.path == tmp_path / "t" / "mapper.npz"
    assert TickTrace.from_env("controller").path == tmp_path / "t" / "controller.npz"
    with pytest.raises(ValueError, match="allowed: \\['controller', 'mapper', 'plant'\\]"):
        TickTrace("planner", tmp_path)


def test_gauss_seidel_hops_are_the_stamps_differences_and_add_up_to_the_tick(tmp_path):
    plant, mapper = _gauss_seidel_rows(50)
    _save(tmp_path, plant, mapper)
    tl = timeline(tmp_path, coupling="gauss-seidel")
    assert tl["ticks"] == 49 and tl["violations"] == 0 and tl["held"] == 0
    want = {"state_to_mapper": 200, "wrench_wait": 0, "mapper_compute": 150, "command_to_plant": 180,
            "plant_step": 140, "plant_to_publish": 0}
    for h, v in want.items():
        assert tl["hops"][h]["median"] == pytest.approx(v, abs=1e-3), h
    assert tl["tick"]["median"] == pytest.approx(sum(want.values()), abs=1e-3)
    # a tick window
    assert timeline(tmp_path, coupling="gauss-seidel", ticks=(10, 19))["ticks"] == 10


def test_the_controllers_hops_are_its_stamps_differences_and_explain_the_mappers_wait(tmp_path):
    ctrl = []
    plant, mapper = _gauss_seidel_rows(41, dec=8, controller=ctrl)
    assert controller_timeline(tmp_path, coupling="gauss-seidel", latency=0) is None   # nothing saved yet
    _save(tmp_path, plant, mapper, ctrl)
    ct = controller_timeline(tmp_path, coupling="gauss-seidel", latency=0)
    # updates 8, 16, 24, 32, 40 (0 has no plant row before it)
    assert ct["updates"] == 5 and ct["waited"] == 5 and ct["violations"] == 0
    for h, v in CTRL.items():
        assert ct["hops"][h]["median"] == pytest.approx(v, abs=1e-3), h
    # the mapper had its state 200 us after the publication; the wrench came after the rest (the
    # put overlaps the wrench's hop)
    assert ct["hops"]["mapper_wrench_wait"]["median"] == pytest.approx(
        sum(CTRL.values()) - CTRL["wrench_put"] - 200, abs=1e-3)
    # and the tick timeline's mean wrench wait is that wait spread over the ticks it spans
    tl = timeline(tmp_path, coupling="gauss-seidel")
    assert tl["hops"]["wrench_wait"]["mean"] * tl["ticks"] == pytest.approx(
        ct["hops"]["mapper_wrench_wait"]["mean"] * 5, rel=1e-9)
    # Jacobi: the mapper takes wrench k in at tick k + 1 (here: the synthetic tick k + 1 row)
    ctj = controller_timeline(tmp_path, coupling="jacobi", latency=0)
    assert ctj["updates"] == 5 and ctj["hops"]["mapper_wrench_wait"]["median"] == pytest.approx(0, abs=1e-3)
    # real time: the mapper takes the newest wrench, no wait is matched to an update
    ctr = controller_timeline(tmp_path, coupling="jacobi", latency=0, timing="realtime")
    assert ctr["hops"]["wrench_to_mapper"] == {} and ctr["hops"]["controller_compute"]["median"] == \
        pytest.approx(CTRL["controller_compute"], abs=1e-3)
    # a wrench the mapper took in before it was computed
    k, *rest = mapper[16]
    mapper[16] = (k, rest[0], rest[1], ctrl[2][4] - 1e-3, rest[3], rest[4])
    _save(tmp_path, plant, mapper, ctrl)
    assert controller_timeline(tmp_path, coupling="gauss-seidel", latency=0)["violations"] == 1


def test_stamps_that_break_causality_are_counted(tmp_path):
    plant, mapper = _gauss_seidel_rows(20)
    k, t_wait, t_state, t_in, t_comp, t_done = mapper[7]
    # the mapper "had" state 7 before the plant's step 6 made it
    mapper[7] = (k, t_wait, plant[6][4] - 1e-3, t_in, t_comp, t_done)
    _save(tmp_path, plant, mapper)
    assert timeline(tmp_path, coupling="gauss-seidel")["violations"] == 1


def test_ticks_that_held_an_older_command_are_left_out(tmp_path):
    plant, mapper = _gauss_seidel_rows(20)
    plant[5] = (5, 4) + plant[5][2:]   # real time: command 5 came late, the plant held 4
    _save(tmp_path, plant, mapper)
    tl = timeline(tmp_path, coupling="gauss-seidel")
    assert tl["held"] == 1 and tl["ticks"] == 18 and tl["violations"] == 0


def test_a_trace_that_cannot_be_written_is_logged_by_a_service_not_raised(tmp_path, caplog):
    import logging

    (tmp_path / "file").write_text("x")
    tr = TickTrace("plant", tmp_path / "file" / "sub")   # a directory under a file
    tr.add((0, 0, 0.0, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(OSError):
        tr.save()
    with caplog.at_level(logging.WARNING):
        assert tr.save(logging.getLogger("kinopush.plant")) is None
    assert "tick trace not saved" in caplog.text


def test_a_trace_of_other_fields_is_refused(tmp_path):
    np.savez(tmp_path / "plant.npz", rows=np.zeros((3, 4)), fields=np.array(["a", "b", "c", "d"]))
    with pytest.raises(ValueError, match="plant trace: fields"):
        ticktrace.load(tmp_path, "plant")
    with pytest.raises(FileNotFoundError):
        ticktrace.load(tmp_path, "mapper")


def test_steps_after_a_block_replay_the_run_without_changing_it():
    """kinopush bench run's "steps after a block": the mapper and the plant replayed from a kept
    in-process run (stand, 0.2 s) into fresh cores; the replayed plant follows the run's
    trajectory to the bit (the replay times the same work), and the added time is the formula's."""
    from kinopush.bench import compute_after_block
    from kinopush.runner import make_cores, run_inprocess
    from kinopush.scenario import load_scenario
    from pathlib import Path

    sc = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "stand.toml").with_overrides(
        run={"duration": 0.2})
    r = run_inprocess(sc)
    b = compute_after_block(sc, r, gap_s=1e-4, ticks=120)
    assert b["ticks"] == 120 and b["gap_ms"] == pytest.approx(0.1)
    m, p = b["mapper"], b["plant"]
    assert min(m["warm_us"], m["after_block_us"], p["warm_us"], p["after_block_us"]) > 0
    assert b["added_us"]["gauss-seidel"] == pytest.approx(
        m["after_block_us"] + p["after_block_us"] - m["warm_us"] - p["warm_us"])
    assert b["added_us"]["jacobi"] == pytest.approx(
        max(m["after_block_us"], p["after_block_us"]) - max(m["warm_us"], p["warm_us"]))
    # the replay's plant is the run's plant: same commands, same states
    _, _, _, plant = make_cores(sc)
    plant.reset()
    for c in r.commands[:120]:
        out = plant.step_command(c)
    assert np.array_equal(np.asarray(out.state.q), np.asarray(r.states[120].q))
    with pytest.raises(ValueError, match="kept in-process run"):
        compute_after_block(sc, type(r)(scenario=sc, wall_s=0.0, sim_s=0.0, ticks=0, plan=None, run_dir=None))


@pytest.mark.slow
def test_bench_trace_reports_every_process_and_a_causal_timeline():
    """`kinopush bench trace --json` on a short standing run through the services: the five
    processes' figures per tick, and the Gauss-Seidel timeline from a third of the run on: every
    tick in it, causal, its hops adding up to the tick (no timing asserted)."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    stand = Path(__file__).resolve().parents[1] / "scenarios" / "stand.toml"
    r = subprocess.run([sys.executable, "-m", "kinopush.cli", "bench", "trace", "--scenario", str(stand),
                        "--duration", "1.5", "--window", "0.3", "--json"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout)
    assert out["ticks"] == 1500 and out["coupling"] == "gauss-seidel"
    assert set(out["processes"]) == {"plant", "mapper", "controller", "planner", "supervisor"}
    assert all(p["cpu_us"] > 0 and p["threads"] >= 1 for p in out["processes"].values())
    tl = out["timeline"]
    assert tl["ticks"] == 1498 - 500 + 1 and tl["violations"] == 0 and tl["held"] == 0
    assert sum(h["mean"] for h in tl["hops"].values()) == pytest.approx(tl["tick"]["mean"], rel=1e-9)
    # the controller's updates in the same span (every 40th tick), causal
    ct = out["controller_timeline"]
    assert ct["updates"] == len(range(520, 1498 + 1, 40)) and ct["violations"] == 0

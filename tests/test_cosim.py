"""The co-simulation: multi-process lockstep == in-process runner, failures, wiring, compose.

These start real OS processes talking Zenoh on loopback.
"""
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from kinopush.launcher import RunFailed, run_multiprocess
from kinopush.protocol import load_manifest, message_types
from kinopush.recording import read_recording
from kinopush.runner import run_inprocess
from kinopush.scenario import load_scenario
from kinopush.summary import trajectory_arrays

ROOT = Path(__file__).resolve().parents[1]
STAND = ROOT / "scenarios" / "stand.toml"


def _state_matrix(states):
    return np.array([np.concatenate([[s.tick, s.t], s.p_WB, s.quat_WB_wxyz, s.v_WB_W, s.omega_WB_B,
                                     s.q, s.qd, s.tau_applied, s.p_WO, s.quat_WO_wxyz]) for s in states])


@pytest.fixture(scope="module")
def stand_runs(tmp_path_factory):
    sc = load_scenario(STAND)
    out = tmp_path_factory.mktemp("cosim")
    summary = run_multiprocess(sc, run_dir=out / "mp")
    ip = run_inprocess(sc, run_dir=out / "ip")
    return sc, summary, out / "mp", ip


def test_standing_multiprocess_physics(stand_runs):
    sc, summary, mp_dir, _ = stand_runs
    rec = read_recording(mp_dir)
    states = rec[f"kinopush/{sc.run.name}/plant/state"]
    ticks = sorted({s.tick for s in states})
    assert ticks == list(range(sc.n_ticks + 1))  # every tick recorded, 10 s at 1 kHz
    a = trajectory_arrays(sorted({s.tick: s for s in states}.values(), key=lambda s: s.tick))
    z = a["p_WB"][:, 2]
    assert np.max(np.abs(z - z[0])) < 0.03
    assert np.degrees(np.max(np.abs(a["rpy_WB"][:, :2]))) < 3.0
    # the box is untouched: no horizontal motion; it only settles into the soft floor contact
    assert np.max(np.abs(a["p_WO"][:, :2] - a["p_WO"][0, :2])) < 1e-4
    assert np.max(np.abs(a["p_WO"][:, 2] - a["p_WO"][0, 2])) < 1e-3
    assert np.all(np.abs(a["tau"]) <= np.array([67.0 if i % 5 == 3 and i < 10 else 33.5 for i in range(16)]) + 1e-12)
    assert summary["error"] is None and summary["ticks"] == sc.n_ticks
    assert summary["real_time_factor"] > 0.3
    assert summary["dropped_messages"] == 0
    assert (mp_dir / "summary.json").exists() and (mp_dir / "scenario.toml").exists()


def test_inprocess_equals_multiprocess_to_the_bit(stand_runs):
    sc, _, mp_dir, ip = stand_runs
    rec = read_recording(mp_dir)
    mp_states = sorted({s.tick: s for s in rec[f"kinopush/{sc.run.name}/plant/state"]}.values(),
                       key=lambda s: s.tick)
    A, B = _state_matrix(mp_states), _state_matrix(ip.states)
    assert A.shape == B.shape
    assert np.array_equal(A, B)  # bit for bit, not approximately
    # and the in-process recording holds the same bytes for every state
    ip_rec = read_recording(ip.run_dir)
    C = _state_matrix(ip_rec[f"kinopush/{sc.run.name}/plant/state"])
    assert np.array_equal(B, C)


def test_pushing_through_the_cosimulation_equals_the_inprocess_run(tmp_path):
    """The 10 kg push (planner plan, hand contact, box friction) through the four processes:
    the box is pushed, and the trajectory equals the in-process runner's bit for bit. 6 s:
    approach, contact at ~2.8 s, ~3 s of pushing (the full 13 s run: kinopush run)."""
    sc = load_scenario(ROOT / "scenarios" / "push_10kg.toml").with_overrides(run={"duration": 6.0})
    summary = run_multiprocess(sc, run_dir=tmp_path / "mp")
    assert summary["error"] is None and summary["ticks"] == sc.n_ticks
    rec = read_recording(tmp_path / "mp")
    mp_states = sorted({s.tick: s for s in rec[f"kinopush/{sc.run.name}/plant/state"]}.values(),
                       key=lambda s: s.tick)
    a = trajectory_arrays(mp_states)
    assert a["p_WO"][-1, 0] - a["p_WO"][0, 0] > 0.3          # pushed (0.2 m/s, ~3 s)
    assert np.degrees(np.max(np.abs(a["rpy_WB"][:, :2]))) < 10.0
    assert rec[f"kinopush/{sc.run.name}/planner/plan"][0].ok == 1
    ip = run_inprocess(sc)
    assert np.array_equal(_state_matrix(mp_states), _state_matrix(ip.states))


@pytest.mark.slow
def test_jacobi_with_the_motor_command_through_the_cosimulation_equals_the_inprocess_run(tmp_path):
    """The other coupling and the motor-level command (JointCommand v2 with gains on the wire)
    over Zenoh: bit for bit the in-process runner's trajectory (4 s of the 10 kg push: the
    approach and the first contact), and the command is really motor-level on the wire."""
    sc = load_scenario(ROOT / "scenarios" / "push_10kg.toml").with_overrides(
        run={"duration": 4.0, "coupling": "jacobi"}, mapper={"command": "motor_pd"})
    summary = run_multiprocess(sc, run_dir=tmp_path / "mp")
    assert summary["error"] is None and summary["ticks"] == sc.n_ticks
    assert summary["coupling"] == "jacobi"
    rec = read_recording(tmp_path / "mp")
    mp_states = sorted({s.tick: s for s in rec[f"kinopush/{sc.run.name}/plant/state"]}.values(),
                       key=lambda s: s.tick)
    cmds = rec[f"kinopush/{sc.run.name}/mapper/joint_cmd"]
    assert sum(c.kp.any() for c in cmds) > 0.5 * len(cmds)
    ip = run_inprocess(sc)
    assert np.array_equal(_state_matrix(mp_states), _state_matrix(ip.states))
    assert trajectory_arrays(mp_states)["p_WO"][-1, 0] - mp_states[0].p_WO[0] > 0.05  # touched it


def test_killing_the_controller_ends_the_run_naming_it(tmp_path):
    sc = load_scenario(STAND).with_overrides(run={"duration": 30.0, "name": "killtest"})
    killed = {}

    def on_start(procs):
        def killer():
            # wait until the run is going (plant ticking), then kill -9 the controller
            from kinopush.transport import ZenohTransport  # noqa: F401  (only to be sure it imports)
            deadline = time.time() + 60
            while time.time() < deadline:
                log = (tmp_path / "plant.log")
                if log.exists() and (tmp_path / "run.mcap").stat().st_size > 2_000_000:
                    break
                time.sleep(0.05)
            killed["t"] = time.monotonic()
            os.kill(procs["controller"].pid, signal.SIGKILL)
        threading.Thread(target=killer, daemon=True).start()

    with pytest.raises(RunFailed) as ei:
        run_multiprocess(sc, run_dir=tmp_path, on_start=on_start)
    t_end = time.monotonic()
    assert "t" in killed
    assert ei.value.service == "controller"
    assert "controller" in str(ei.value)
    assert t_end - killed["t"] < 2.0
    rec = read_recording(tmp_path)  # readable up to the failure
    states = rec["kinopush/killtest/plant/state"]
    assert len(states) > 500
    assert (tmp_path / "summary.json").exists()


def test_nodes_over_the_fake_transport_match_the_runner():
    """The four node loops in threads on the in-memory bus: same trajectory as run_inprocess."""
    from kinopush.controller.node import run_controller
    from kinopush.mapper.node import run_mapper
    from kinopush.planner.node import run_planner
    from kinopush.plant.node import run_plant
    from kinopush.tasks import task_from_scenario
    from kinopush.transport import InMemoryBus, InMemoryTransport

    sc = load_scenario(STAND).with_overrides(run={"duration": 0.5, "name": "fake"})
    bus = InMemoryBus()
    states = []
    sup = InMemoryTransport(bus)
    man = load_manifest()
    T = message_types()
    sup.subscribe("kinopush/fake/plant/state", lambda k, p: states.append(T["PlantState"].decode(p)))
    task = task_from_scenario(sc).encode()
    sup.serve_latched("kinopush/fake/supervisor/task", lambda: task)
    errors = []

    def wrap(fn):
        def run():
            try:
                fn(scenario=sc, transport=InMemoryTransport(bus))
            except Exception as exc:  # surfaced below
                errors.append(exc)
        return threading.Thread(target=run, daemon=True)
    threads = [wrap(f) for f in (run_planner, run_controller, run_mapper)]
    for t in threads:
        t.start()
    sup.declare_alive(man.alive_expr("supervisor", run="fake"))
    run_plant(scenario=sc, transport=InMemoryTransport(bus))
    for t in threads:
        t.join(timeout=10)
    assert not errors
    ip = run_inprocess(sc)
    got = sorted({s.tick: s for s in states}.values(), key=lambda s: s.tick)
    assert np.array_equal(_state_matrix(got), _state_matrix(ip.states))


def test_compose_file_follows_the_manifest_and_its_commands_run(tmp_path):
    """No Docker engine here: parse docker-compose.yml, then run its service commands by hand
    against a router on loopback and check that they join and finish a short run."""
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    svcs = compose["services"]
    man = load_manifest()
    assert set(man.services) <= set(svcs)
    assert svcs["router"]["image"].startswith("eclipse/zenoh:")
    port = __import__("kinopush.launcher", fromlist=["free_port"]).free_port()
    ep = f"tcp/127.0.0.1:{port}"
    router = subprocess.Popen([sys.executable, "-m", "kinopush.cli", "router", "--listen", ep],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    procs = []
    try:
        time.sleep(1.0)
        for name in man.services:
            cmd = [c.replace("${KINOPUSH_SCENARIO:-scenarios/stand.toml}", str(STAND))
                   .replace("tcp/router:7447", ep) for c in svcs[name]["command"]]
            assert cmd[:2] == ["service", name]
            procs.append(subprocess.Popen([sys.executable, "-m", "kinopush.cli", *cmd,
                                           "--duration", "0.5", "--run", "compose"],
                                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT))
        sup_cmd = [c.replace("${KINOPUSH_SCENARIO:-scenarios/stand.toml}", str(STAND))
                   .replace("tcp/router:7447", ep) for c in svcs["supervisor"]["command"]]
        sup_cmd = [c if c != "runs" else str(tmp_path) for c in sup_cmd]
        r = subprocess.run([sys.executable, "-m", "kinopush.cli", *sup_cmd, "--duration", "0.5",
                            "--run", "compose"], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "real-time factor" in r.stdout
        for p in procs:
            assert p.wait(timeout=20) == 0
        rec = read_recording(tmp_path / "compose")
        assert len(rec["kinopush/compose/plant/state"]) >= 500
    finally:
        for p in procs + [router]:
            if p.poll() is None:
                p.kill()


def test_echo_and_malformed_messages_during_a_run(tmp_path):
    """`kinopush echo` decodes a live key; garbage on a key is dropped and counted, not fatal."""
    from kinopush.transport import ZenohTransport

    sc = load_scenario(STAND).with_overrides(run={"duration": 8.0, "name": "echo"})
    port = __import__("kinopush.launcher", fromlist=["free_port"]).free_port()
    ep = f"tcp/127.0.0.1:{port}"
    out = {}

    def on_start(procs):
        def started():  # the plant is ticking once the recording grows
            deadline = time.time() + 60
            while time.time() < deadline:
                f = tmp_path / "run.mcap"
                if f.exists() and f.stat().st_size > 200_000:
                    return
                time.sleep(0.05)

        def go():
            started()
            echo = subprocess.run([sys.executable, "-m", "kinopush.cli", "echo",
                                   "kinopush/echo/plant/state", "--connect", ep, "--count", "50",
                                   "--timeout", "20", "--json"], capture_output=True, text=True)
            out["echo"] = echo.stdout
        threading.Thread(target=go, daemon=True).start()

        def spam():
            started()
            t = ZenohTransport(connect=[ep])
            for _ in range(20):
                t.publish("kinopush/echo/mapper/joint_cmd", b"KPSH\x01garbage")
                t.publish("kinopush/echo/plant/state", b"\x00" * 8)
                time.sleep(0.01)
            t.close()
        threading.Thread(target=spam, daemon=True).start()
    summary = run_multiprocess(sc, run_dir=tmp_path, endpoint=ep, on_start=on_start)
    assert summary["error"] is None
    assert summary["dropped_messages"] >= 20  # the plant dropped (and counted) the garbage
    assert summary["ticks"] == sc.n_ticks
    # echo decodes the live key; the garbage spammed on the same key shows as "undecodable"
    lines = out.get("echo", "").splitlines()
    good = [l for l in lines if l.startswith("{")]
    assert len(good) >= 40 and all('"type": "PlantState"' in l for l in good)
    assert all(l.startswith("{") or "undecodable" in l for l in lines)


def test_realtime_mode_paces_to_the_wall_clock(tmp_path):
    sc = load_scenario(STAND).with_overrides(run={"duration": 2.0, "timing": "realtime", "name": "rt"})
    summary = run_multiprocess(sc, run_dir=tmp_path)
    assert summary["error"] is None
    assert 0.8 < summary["real_time_factor"] < 1.05
    assert isinstance(summary["deadline_misses"], int) and summary["deadline_misses"] >= 0
    a = trajectory_arrays(read_recording(tmp_path)["kinopush/rt/plant/state"])
    assert np.max(np.abs(a["p_WB"][:, 2] - a["p_WB"][0, 2])) < 0.03  # still standing


def test_late_controller_still_gets_the_plan(tmp_path):
    """The plan is latched: a process that joins after it was published fetches it."""
    from kinopush.protocol import decode
    from kinopush.tasks import task_from_scenario
    from kinopush.transport import ZenohTransport

    sc = load_scenario(STAND).with_overrides(run={"name": "late"})
    port = __import__("kinopush.launcher", fromlist=["free_port"]).free_port()
    ep = f"tcp/127.0.0.1:{port}"
    sup = ZenohTransport(mode="router", listen=[ep])
    task = task_from_scenario(sc).encode()
    sup.serve_latched("kinopush/late/supervisor/task", lambda: task)
    planner = subprocess.Popen([sys.executable, "-m", "kinopush.cli", "service", "planner", "--scenario",
                                str(STAND), "--connect", ep, "--run", "late"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        got = None
        deadline = time.time() + 60
        while got is None and time.time() < deadline:
            time.sleep(0.5)
            late = ZenohTransport(connect=[ep])
            got = late.fetch_latched("kinopush/late/planner/plan", timeout=1.0)
            late.close()
        assert got is not None
        plan = decode(got, expected="PosePlan")
        assert plan.ok == 1 and plan.F_hand_W[0] > 0
    finally:
        planner.kill()
        sup.close()


def test_ctrl_c_stops_every_service_and_keeps_the_recording(tmp_path):
    proc = subprocess.Popen([sys.executable, "-m", "kinopush.cli", "run", str(STAND), "--duration", "60",
                             "--run", "ctrlc", "--out", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    mcap = tmp_path / "ctrlc" / "run.mcap"
    deadline = time.time() + 60
    while time.time() < deadline and proc.poll() is None and not (mcap.exists() and mcap.stat().st_size > 1_000_000):
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 130, out + err
    assert "interrupted" in err
    states = read_recording(tmp_path / "ctrlc")["kinopush/ctrlc/plant/state"]
    assert len(states) > 300
    # no service is left running
    ps = subprocess.run(["pgrep", "-f", "kinopush.cli service .* --run ctrlc"], capture_output=True, text=True)
    assert ps.stdout.strip() == ""

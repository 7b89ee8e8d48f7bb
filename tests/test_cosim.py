"""The co-simulation: multi-process lockstep == in-process runner, failures, wiring, compose.

These start real OS processes talking Zenoh on loopback (marked slow). They wait on events
(a state tick, a token, a line), never on sleeps, and assert no timing.
"""
import os
import signal
import subprocess
import sys
import threading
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
from wirekit import Observer, state_matrix

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
STAND = ROOT / "scenarios" / "stand.toml"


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
    assert summary["error"] is None and summary["ticks"] == sc.n_ticks and summary["ok"] is True
    assert summary["dropped"] == {"controller": 0, "mapper": 0, "planner": 0, "plant": 0, "recorder": 0}
    assert (mp_dir / "summary.json").exists() and (mp_dir / "scenario.toml").exists()


def test_inprocess_equals_multiprocess_to_the_bit(stand_runs):
    sc, _, mp_dir, ip = stand_runs
    rec = read_recording(mp_dir)
    mp_states = sorted({s.tick: s for s in rec[f"kinopush/{sc.run.name}/plant/state"]}.values(),
                       key=lambda s: s.tick)
    A, B = state_matrix(mp_states), state_matrix(ip.states)
    assert A.shape == B.shape
    assert np.array_equal(A, B)  # bit for bit, not approximately
    # and the in-process recording holds the same bytes for every state
    ip_rec = read_recording(ip.run_dir)
    C = state_matrix(ip_rec[f"kinopush/{sc.run.name}/plant/state"])
    assert np.array_equal(B, C)


def test_pushing_through_the_cosimulation_equals_the_inprocess_run(tmp_path, monkeypatch):
    """The 10 kg push (planner plan, hand contact, box friction) through the four processes,
    each started without a scenario file (`kinopush service NAME --connect EP --run ID`: built
    from the run description on the wire): the box is pushed, and the trajectory equals the
    in-process runner's bit for bit. 6 s: approach, contact at ~2.8 s, ~3 s of pushing (the
    full 13 s run: kinopush run). The plant and the mapper trace their ticks meanwhile
    (KINOPUSH_TICK_TRACE), the controller its updates: tracing changes nothing, and the
    Gauss-Seidel timeline is causal and adds up to the tick."""
    from kinopush import ticktrace

    monkeypatch.setenv(ticktrace.ENV, str(tmp_path / "ticks"))
    sc = load_scenario(ROOT / "scenarios" / "push_10kg.toml").with_overrides(run={"duration": 6.0})
    cmds = []

    def on_start(procs):
        cmds.extend(p.args for p in procs.values())
    summary = run_multiprocess(sc, run_dir=tmp_path / "mp", on_start=on_start)
    assert len(cmds) == 4 and not any("--scenario" in c for c in cmds)
    assert summary["error"] is None and summary["ticks"] == sc.n_ticks
    rec = read_recording(tmp_path / "mp")
    mp_states = sorted({s.tick: s for s in rec[f"kinopush/{sc.run.name}/plant/state"]}.values(),
                       key=lambda s: s.tick)
    a = trajectory_arrays(mp_states)
    assert a["p_WO"][-1, 0] - a["p_WO"][0, 0] > 0.3          # pushed (0.2 m/s, ~3 s)
    assert np.degrees(np.max(np.abs(a["rpy_WB"][:, :2]))) < 10.0
    assert rec[f"kinopush/{sc.run.name}/planner/plan"][0].ok == 1
    ip = run_inprocess(sc)
    assert np.array_equal(state_matrix(mp_states), state_matrix(ip.states))
    tl = ticktrace.timeline(tmp_path / "ticks", coupling="gauss-seidel")
    assert tl["ticks"] == sc.n_ticks - 1 and tl["violations"] == 0 and tl["held"] == 0
    hops = sum(v["mean"] for v in tl["hops"].values())
    assert abs(hops - tl["tick"]["mean"]) < 1e-6 * tl["tick"]["mean"]
    assert tl["hops"]["plant_to_publish"]["p99"] == 0.0   # lockstep: no sleep before publishing
    # the controller traced its updates (every tick k % D == 0 after tick 0), causally
    ct = ticktrace.controller_timeline(tmp_path / "ticks", coupling="gauss-seidel",
                                      latency=sc.wrench_latency)
    # (state N, the last, too: the controller answers it though the mapper does not)
    assert ct["updates"] == len(range(sc.decimation, sc.n_ticks + 1, sc.decimation)) and ct["violations"] == 0


def test_jacobi_with_the_motor_command_through_the_cosimulation_equals_the_inprocess_run(tmp_path, monkeypatch):
    """The other coupling, the motor-level command (JointCommand v2 with gains on the wire) and a
    10 ms wrench latency over Zenoh: bit for bit the in-process runner's trajectory (4 s of the 10 kg push: the
    approach and the first contact), and the command is really motor-level on the wire. Traced
    too: every plant tick k steps with command k - 1, made before the plant took it."""
    from kinopush import ticktrace

    monkeypatch.setenv(ticktrace.ENV, str(tmp_path / "ticks"))
    sc = load_scenario(ROOT / "scenarios" / "push_10kg.toml").with_overrides(
        run={"duration": 4.0, "coupling": "jacobi"}, mapper={"command": "motor_pd"},
        controller={"latency": 0.01})
    summary = run_multiprocess(sc, run_dir=tmp_path / "mp")
    assert summary["error"] is None and summary["ticks"] == sc.n_ticks
    assert summary["coupling"] == "jacobi"
    rec = read_recording(tmp_path / "mp")
    mp_states = sorted({s.tick: s for s in rec[f"kinopush/{sc.run.name}/plant/state"]}.values(),
                       key=lambda s: s.tick)
    cmds = rec[f"kinopush/{sc.run.name}/mapper/joint_cmd"]
    assert sum(c.kp.any() for c in cmds) > 0.5 * len(cmds)
    ip = run_inprocess(sc)
    assert np.array_equal(state_matrix(mp_states), state_matrix(ip.states))
    assert trajectory_arrays(mp_states)["p_WO"][-1, 0] - mp_states[0].p_WO[0] > 0.05  # touched it
    plant = ticktrace.load(tmp_path / "ticks", "plant")
    assert np.array_equal(plant["cmd_tick"][1:], plant["tick"][1:] - 1)
    tl = ticktrace.timeline(tmp_path / "ticks", coupling="jacobi")
    assert tl["ticks"] == sc.n_ticks - 2 and tl["violations"] == 0 and tl["held"] == 0
    # with the wrench latency: each update matched to the mapper's tick k + L + 1, causally
    ct = ticktrace.controller_timeline(tmp_path / "ticks", coupling="jacobi", latency=sc.wrench_latency)
    assert sc.wrench_latency == 10 and ct["updates"] >= 90 and ct["violations"] == 0


def test_a_longer_communication_step_through_the_cosimulation_equals_the_inprocess_run(tmp_path):
    """A 4 ms communication step over the 1 ms physics step, motor command: over Zenoh the plant
    ticks (and the services exchange state and commands) every 4 ms, bit for bit the in-process
    trajectory (3 s of the 10 kg push)."""
    from kinopush.scenario import with_comm_step

    sc = with_comm_step(load_scenario(ROOT / "scenarios" / "push_10kg.toml").with_overrides(
        run={"duration": 3.0}, mapper={"command": "motor_pd"}), 0.004)
    summary = run_multiprocess(sc, run_dir=tmp_path / "mp")
    assert summary["error"] is None and summary["ticks"] == sc.n_ticks == 750
    rec = read_recording(tmp_path / "mp")
    mp_states = sorted({s.tick: s for s in rec[f"kinopush/{sc.run.name}/plant/state"]}.values(),
                       key=lambda s: s.tick)
    ip = run_inprocess(sc)
    assert np.array_equal(state_matrix(mp_states), state_matrix(ip.states))


def test_a_plant_whose_done_is_queued_behind_the_recorder_when_its_token_goes_ended_well(tmp_path, monkeypatch):
    """The plant publishes its final status (done), then leaves (its liveliness token goes, then
    the process exits). A recorder thread that has not taken the status in yet (behind a backlog:
    here it never drains during the run) must not make a finished run "left without 'done'": the
    supervisor takes in what came before it judges the token's loss."""
    from kinopush import launcher

    monkeypatch.setattr(launcher, "RECORD_PERIOD", 60.0)
    sc = load_scenario(STAND).with_overrides(run={"duration": 0.3})
    summary = run_multiprocess(sc, run_dir=tmp_path / "mp")
    assert summary["error"] is None and summary["ok"] is True and summary["ticks"] == sc.n_ticks
    states = read_recording(tmp_path / "mp")[f"kinopush/{sc.run.name}/plant/state"]
    assert sorted({s.tick for s in states}) == list(range(sc.n_ticks + 1))   # nothing lost


def test_killing_the_controller_ends_the_run_naming_it(tmp_path):
    sc = load_scenario(STAND).with_overrides(run={"duration": 30.0, "name": "killtest"})
    ep = f"tcp/127.0.0.1:{__import__('kinopush.launcher', fromlist=['free_port']).free_port()}"
    killed = {}

    def on_start(procs):
        def killer():  # once the plant ticks (tick 500 seen on the wire), kill -9 the controller
            obs = Observer(ep, "killtest")
            if obs.wait(lambda o: o.tick >= 500):
                killed["tick"] = obs.tick
                os.kill(procs["controller"].pid, signal.SIGKILL)
            obs.close()
        threading.Thread(target=killer, daemon=True).start()

    with pytest.raises(RunFailed) as ei:
        run_multiprocess(sc, run_dir=tmp_path, endpoint=ep, on_start=on_start)
    assert "tick" in killed
    assert ei.value.service == "controller"
    assert "controller" in str(ei.value)
    s = ei.value.summary
    assert s["ok"] is False and s["reasons"][0]["code"] == "service_failed" and s["reasons"][0]["exit_code"] == 1
    rec = read_recording(tmp_path)  # readable up to the failure
    states = rec["kinopush/killtest/plant/state"]
    assert 500 < len(states) < sc.n_ticks  # ended at the kill, not at the end of the 30 s
    assert rec.complete and (tmp_path / "summary.json").exists()


@pytest.mark.parametrize("coupling,latency", [("gauss-seidel", 0.0), ("jacobi", 0.01), ("gauss-seidel", 0.045)])
def test_nodes_over_the_fake_transport_match_the_runner(coupling, latency):
    """The four node loops in threads on the in-memory bus: same trajectory as run_inprocess, in
    both couplings, with a wrench latency too (45 ms: longer than the controller's period)."""
    from kinopush.controller.node import run_controller
    from kinopush.mapper.node import run_mapper
    from kinopush.planner.node import run_planner
    from kinopush.plant.node import run_plant
    from kinopush.runspec import wire_messages
    from kinopush.transport import InMemoryBus, InMemoryTransport

    sc = load_scenario(STAND).with_overrides(run={"duration": 0.5, "name": "fake", "coupling": coupling},
                                             controller={"latency": latency})
    bus = InMemoryBus()
    states = []
    sup = InMemoryTransport(bus)
    man = load_manifest()
    T = message_types()
    sup.subscribe("kinopush/fake/plant/state", lambda k, p: states.append(T["PlantState"].decode(p)))
    task, spec = (m.encode() for m in wire_messages(sc, session=1))
    sup.serve_latched("kinopush/fake/supervisor/task", lambda: task)
    sup.serve_latched("kinopush/fake/supervisor/run", lambda: spec)
    errors = []

    def wrap(fn):
        def run():
            try:
                fn(run="fake", transport=InMemoryTransport(bus))
            except Exception as exc:  # surfaced below
                errors.append(exc)
        return threading.Thread(target=run, daemon=True)
    threads = [wrap(f) for f in (run_planner, run_controller, run_mapper)]
    for t in threads:
        t.start()
    sup.declare_alive(man.alive_expr("supervisor", run="fake"))
    run_plant(run="fake", transport=InMemoryTransport(bus))
    for t in threads:
        t.join(timeout=10)
    assert not errors
    ip = run_inprocess(sc)
    got = sorted({s.tick: s for s in states}.values(), key=lambda s: s.tick)
    assert np.array_equal(state_matrix(got), state_matrix(ip.states))


def test_the_realtime_mapper_uses_a_wrench_from_its_state_plus_the_latency(monkeypatch):
    """Real time, L = 10 ticks: a wrench that comes early is held until tick j + L (the tick the
    controller planned it for), one that comes late is used at once. The mapper node on the
    in-memory bus is fed states one at a time (each answered before the next goes out); its
    commands equal a MapperCore stepped with the wrenches the rule names."""
    import kinopush.sched as sched
    from kinopush.mapper.core import MapperCore, MapperParams
    from kinopush.mapper.node import run_mapper
    from kinopush.node import RUNNING
    from kinopush.runspec import wire_messages
    from kinopush.transport import InMemoryBus, InMemoryTransport

    # the node's real-time scheduling would change this test process's threads
    monkeypatch.setattr(sched, "realtime_scheduling", lambda service, coupling: ("default", lambda: None))
    monkeypatch.setattr(sched, "rt_cpu_latency", lambda: (None, "test"))
    sc = load_scenario(ROOT / "scenarios" / "push_10kg.toml").with_overrides(
        run={"duration": 0.2, "name": "rtmap"}, controller={"latency": 0.01})
    assert sc.wrench_latency == 10 and sc.decimation == 40
    ip = run_inprocess(sc)
    rt = sc.with_overrides(run={"timing": "realtime"})
    w = {m.tick: m for m in ip.wrenches}
    # (wrenches published before this state, state tick, the wrench it must be answered with)
    feed = [((0,), 0, 0), ((), 5, 0), ((), 39, 0), ((40,), 40, 0), ((), 49, 0), ((), 50, 40),
            ((), 60, 40), ((), 95, 40), ((80,), 96, 80), ((), 120, 80)]
    bus = InMemoryBus()
    T = message_types()
    sup, plant = InMemoryTransport(bus), InMemoryTransport(bus)
    cmds, cv = {}, threading.Condition()

    def on_cmd(k, p):
        msg = T["JointCommand"].decode(p)
        with cv:
            cmds[msg.tick] = msg
            cv.notify_all()
    sup.subscribe("kinopush/rtmap/mapper/joint_cmd", on_cmd)
    running = []

    def on_status(k, p):  # the mapper has its inboxes and the plan: states reach it from now on
        if T["ServiceStatus"].decode(p).state == RUNNING:
            with cv:
                running.append(True)
                cv.notify_all()
    sup.subscribe("kinopush/rtmap/mapper/status", on_status)
    task, spec = (m.encode() for m in wire_messages(rt, session=1))
    plan = ip.plan.encode()
    sup.serve_latched("kinopush/rtmap/supervisor/task", lambda: task)
    sup.serve_latched("kinopush/rtmap/supervisor/run", lambda: spec)
    sup.serve_latched("kinopush/rtmap/planner/plan", lambda: plan)
    man = load_manifest()
    sup.declare_alive(man.alive_expr("supervisor", run="rtmap"))
    plant.declare_alive(man.alive_expr("plant", run="rtmap"))
    errors = []

    def serve():
        try:
            run_mapper(run="rtmap", transport=InMemoryTransport(bus))
        except Exception as exc:  # surfaced below
            errors.append(exc)
    th = threading.Thread(target=serve, daemon=True)
    th.start()
    with cv:
        assert cv.wait_for(lambda: running or errors, timeout=60.0) and not errors, errors
    ref = MapperCore(params=MapperParams.from_scenario(rt))
    newest = MapperCore(params=MapperParams.from_scenario(rt))  # the newest wrench that came
    differs, j_new = [], None
    try:
        for pubs, k, j in feed:
            for jj in pubs:
                j_new = jj
                plant.publish("kinopush/rtmap/controller/wrench", w[jj].encode())
            plant.publish("kinopush/rtmap/plant/state", ip.states[k].encode())
            with cv:
                assert cv.wait_for(lambda: k in cmds or errors, timeout=60.0), f"no answer to state {k}"
            assert not errors
            want = ref.step(state=ip.states[k], wrench=w[j], plan=ip.plan)
            assert np.array_equal(cmds[k].tau, want.tau), f"state {k}: not answered with wrench {j}"
            if not np.array_equal(newest.step(state=ip.states[k], wrench=w[j_new], plan=ip.plan).tau, want.tau):
                differs.append(k)
    finally:
        plant.close()  # the plant leaves: the mapper's run is over
        th.join(timeout=30)
    assert not errors and not th.is_alive()
    assert differs == [40, 49]  # the rule matters: the early wrench gives other torques


def test_compose_file_follows_the_manifest():
    """docker-compose.yml: one service per manifest service, each started as a user would (no
    scenario file, no run id: they serve any run, from the wire), a router healthcheck the
    services wait for, init, no host port by default. (Its commands run in test_services.py;
    the compose file itself runs in tests/compose/run.sh.)"""
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    svcs = compose["services"]
    man = load_manifest()
    assert set(man.services) <= set(svcs)
    router = svcs["router"]
    assert router["image"].startswith("eclipse/zenoh:") and "healthcheck" in router
    assert "ports" not in router  # opt-in only (commented)
    for name in (*man.services, "supervisor"):
        svc = svcs[name]
        assert svc["init"] is True
        assert svc["depends_on"]["router"]["condition"] == "service_healthy"
        assert "ports" not in svc
    for name in man.services:
        cmd = svcs[name]["command"]
        assert cmd[:2] == ["service", name] and "--scenario" not in cmd and "--run" not in cmd
        assert "volumes" not in svcs[name]  # nothing but the wire
    fallback = yaml.safe_load((ROOT / "docker-compose.router-kinopush.yml").read_text())
    assert fallback["services"]["router"]["image"] == svcs["plant"]["image"]
    assert "healthcheck" in fallback["services"]["router"]
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert ".git" in ignored and ".venv" in ignored and "runs" in ignored


def test_echo_and_malformed_messages_during_a_run(tmp_path):
    """`kinopush echo` decodes a live key; garbage on a key is dropped and counted, not fatal."""
    from kinopush.transport import ZenohTransport

    sc = load_scenario(STAND).with_overrides(run={"duration": 8.0, "name": "echo"})
    port = __import__("kinopush.launcher", fromlist=["free_port"]).free_port()
    ep = f"tcp/127.0.0.1:{port}"
    out = {}

    def on_start(procs):
        def go():
            obs = Observer(ep, "echo")
            if not obs.wait(lambda o: o.tick >= 200):  # the plant is ticking
                return
            obs.close()
            t = ZenohTransport(connect=[ep])
            for _ in range(20):
                t.publish("kinopush/echo/mapper/joint_cmd", b"KPSH\x01garbage")
                t.publish("kinopush/echo/plant/state", b"\x00" * 8)
            out["spammed"] = True
            echo = subprocess.run([sys.executable, "-m", "kinopush.cli", "echo",
                                   "kinopush/echo/plant/state", "--connect", ep, "--count", "50",
                                   "--timeout", "20", "--json"], capture_output=True, text=True)
            t.close()
            out["echo"] = echo.stdout
        threading.Thread(target=go, daemon=True).start()
    summary = run_multiprocess(sc, run_dir=tmp_path, endpoint=ep, on_start=on_start)
    assert summary["error"] is None and summary["ok"] is True
    assert out.get("spammed")
    # the subscribers dropped (and counted) every bad frame; the recorder wrote none of them (it
    # does not subscribe these 1 kHz keys: their frames come in FrameLogs; the controller
    # subscribes plant/state_ctrl)
    assert summary["dropped"] == {"controller": 0, "mapper": 20, "planner": 0, "plant": 20, "recorder": 0}
    assert summary["ticks"] == sc.n_ticks
    lines = out.get("echo", "").splitlines()
    good = [l for l in lines if l.startswith("{")]
    assert len(good) >= 40 and all('"type": "PlantState"' in l for l in good)
    assert all(l.startswith("{") or "undecodable" in l for l in lines)


def test_realtime_mode_runs_and_judges_its_deadline_misses(tmp_path):
    """Real time paces to the wall clock (its figures: kinopush bench run); here the outcome:
    it runs to the end, counts its misses, and the verdict follows them (> 1 % of ticks: not ok)."""
    from kinopush.verdict import REALTIME_MISS_LIMIT

    sc = load_scenario(STAND).with_overrides(run={"duration": 2.0, "timing": "realtime", "name": "rt"})
    summary = run_multiprocess(sc, run_dir=tmp_path)
    assert summary["error"] is None and summary["ticks"] == sc.n_ticks
    # each service says what it was given: SCHED_FIFO (or not) and the CPU wake-up latency
    # request (held, or the reason it could not be)
    for svc in ("plant", "mapper", "controller"):
        line = [l for l in (tmp_path / f"{svc}.log").read_text().splitlines() if "real-time scheduling:" in l]
        assert len(line) == 1 and "CPU wake-up latency" in line[0], svc
    misses = summary["deadline_misses"]
    assert isinstance(misses, int) and misses >= 0
    late = misses > REALTIME_MISS_LIMIT * sc.n_ticks
    codes = [r["code"] for r in summary["reasons"]]
    assert ("deadline_misses" in codes) == late
    if not late:  # kept real time: it stands (a loaded machine may starve it: then it says so)
        assert codes == []
        a = trajectory_arrays(read_recording(tmp_path)["kinopush/rt/plant/state"])
        assert np.max(np.abs(a["p_WB"][:, 2] - a["p_WB"][0, 2])) < 0.03


def test_late_controller_still_gets_the_plan(tmp_path):
    """The plan is latched: a process that joins after it was published fetches it."""
    from kinopush.protocol import decode
    from kinopush.runspec import wire_messages
    from kinopush.transport import ZenohTransport

    sc = load_scenario(STAND).with_overrides(run={"name": "late"})
    port = __import__("kinopush.launcher", fromlist=["free_port"]).free_port()
    ep = f"tcp/127.0.0.1:{port}"
    sup = ZenohTransport(mode="router", listen=[ep])
    task, spec = (m.encode() for m in wire_messages(sc, session=3))
    sup.serve_latched("kinopush/late/supervisor/task", lambda: task)
    sup.serve_latched("kinopush/late/supervisor/run", lambda: spec)
    sup.declare_alive("kinopush/late/alive/supervisor")
    published = threading.Event()
    sup.subscribe("kinopush/late/planner/plan", lambda k, p: published.set())
    planner = subprocess.Popen([sys.executable, "-m", "kinopush.cli", "service", "planner", "--scenario",
                                str(STAND), "--connect", ep, "--run", "late"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        assert published.wait(120)  # the plan went out; now a late joiner asks for it
        late = ZenohTransport(connect=[ep])
        got = late.fetch_latched("kinopush/late/planner/plan", timeout=10.0)
        late.close()
        assert got is not None
        plan = decode(got, expected="PosePlan")
        assert plan.ok == 1 and plan.F_hand_W[0] > 0
    finally:
        planner.kill()
        sup.close()

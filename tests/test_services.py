"""Services that need nothing but the wire: long-lived, run after run; liveness both ways;
the keys seen live (echo, keys). Real OS processes talking Zenoh on loopback.

No timing assertions: every wait is on an event (a line printed, a message received, a process
ending), with a timeout only so a broken build fails instead of hanging.
"""
import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest
import yaml

from kinopush.launcher import RunFailed, free_port, run_multiprocess
from kinopush.protocol import decode, load_manifest
from kinopush.recording import read_recording
from kinopush.scenario import load_scenario

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "kinopush.cli"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}


def _wait_line(proc, pattern: str, *, timeout: float = 120.0) -> re.Match:
    """The first line of ``proc``'s stdout matching ``pattern`` (a reader thread; timeout so a
    broken build fails instead of hanging)."""
    found, lines = {}, []
    ev = threading.Event()

    def read():
        for line in proc.stdout:
            lines.append(line)
            m = re.search(pattern, line)
            if m and not ev.is_set():
                found["m"] = m
                ev.set()
        ev.set()
    threading.Thread(target=read, daemon=True).start()
    assert ev.wait(timeout) and "m" in found, "".join(lines)
    return found["m"]


def _start(cmd, **kw):
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV, **kw)


def _stop(procs):
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            p.kill()


@pytest.fixture(scope="module")
def router():
    ep = f"tcp/127.0.0.1:{free_port()}"
    r = _start([*CLI, "router", "--listen", ep])
    _wait_line(r, "listening")
    yield ep
    _stop([r])


def _compose_command(name: str, ep: str) -> list[str]:
    """A service's command in docker-compose.yml, pointed at ``ep``."""
    svc = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"][name]
    return [c.replace("tcp/router:7447", ep) for c in svc["command"]]


@pytest.fixture(scope="module")
def long_lived(router):
    """planner, controller and mapper started once, exactly as docker-compose.yml starts them
    (no scenario file, no run id), serving every run of this module."""
    procs = {}
    for name in ("planner", "controller", "mapper"):
        cmd = _compose_command(name, router)
        assert cmd[:2] == ["service", name] and "--scenario" not in cmd and "--run" not in cmd
        procs[name] = _start([*CLI, *cmd])
    for name, p in procs.items():
        _wait_line(p, "waiting for a run")
    yield procs
    _stop(procs.values())
    for name, p in procs.items():
        assert p.returncode in (0, 143), name  # they were alive to the end (143: SIGTERM)


def _supervise(sc, router, tmp_path, **kw):
    """run_multiprocess in supervisor mode in a thread: (thread, result dict)."""
    res = {}

    def go():
        try:
            res["summary"] = run_multiprocess(sc, run_dir=tmp_path / sc.run.name, spawn=False,
                                              connect=router, **kw)
        except RunFailed as exc:
            res["error"] = exc
    th = threading.Thread(target=go, daemon=True)
    th.start()
    return th, res


def test_bench_run_goes_through_services_started_elsewhere(router, long_lived, tmp_path):
    """kinopush bench run --connect: both couplings' lockstep runs are served by the long-lived
    services (as in docker compose), the bare round trip is between two clients of that router,
    and the figures name it."""
    plant = _start([*CLI, *_compose_command("plant", router)])   # the supervisor waits for it
    try:
        r = subprocess.run([*CLI, "bench", "run", "--connect", router, "--scenario",
                            str(ROOT / "scenarios" / "stand.toml"), "--duration", "0.2", "--round-trips", "200",
                            "--json"], capture_output=True, text=True, timeout=300, env=ENV)
        assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
        out = json.loads(r.stdout[r.stdout.index("{"):])
        assert out["connect"] == router and set(out["multiprocess"]) == {"gauss-seidel", "jacobi"}
        # each run was served to its end by these processes: the plant logged both couplings' runs
        assert plant.poll() is None and all(p.poll() is None for p in long_lived.values())
    finally:
        _stop([plant])
    log = plant.stdout.read()
    assert len(re.findall(r"plant: run \S+ over", log)) == 2, log[-3000:]   # one per coupling


def test_long_lived_services_serve_run_after_run(router, long_lived, tmp_path):
    """docker compose up once (router + four services), then the supervisor many times: a
    standing run, a run of another scenario (no box: every service resets), the first again."""
    plant = _start([*CLI, *_compose_command("plant", router)])
    try:
        for name, duration in (("stand", 0.3), ("walk_in_place", 0.3), ("stand", 0.2)):
            sc = load_scenario(ROOT / "scenarios" / f"{name}.toml").with_overrides(run={"duration": duration})
            out = tmp_path / f"{name}-{duration}"
            r = subprocess.run([*CLI, "supervise", str(ROOT / "scenarios" / f"{name}.toml"), "--connect",
                                router, "--out", str(out), "--duration", str(duration)],
                               capture_output=True, text=True, timeout=180, env=ENV)
            assert r.returncode == 0, r.stdout + r.stderr
            (run_dir,) = out.iterdir()  # a unique run id: the services joined it from the wire
            run = run_dir.name
            assert run.startswith(f"{name}-") and f"run '{run}' via the Zenoh router at {router}" in r.stdout
            rec = read_recording(run_dir)
            states = rec[f"kinopush/{run}/plant/state"]
            assert sorted({s.tick for s in states}) == list(range(sc.n_ticks + 1))
            task = rec[f"kinopush/{run}/supervisor/task"][0]
            assert task.box_present == int(sc.box.enabled)
            # the plant built its scene from the wire: no box, no box state
            if not sc.box.enabled:
                assert all(s.p_WO.tolist() == [0.0, 0.0, 0.0] for s in states)
        for name, p in long_lived.items():
            assert p.poll() is None, name  # still serving
        assert plant.poll() is None
    finally:
        _stop([plant])


_FAKE_PLANT = textwrap.dedent("""
    # A plant that joins the run, answers 50 ticks, and leaves without "done" (it sends no
    # FrameLog: the recorder takes its states from plant/state).
    import sys
    from kinopush.node import NodeContext
    from kinopush.plant.core import PlantCore
    from kinopush.plant.node import REQUIRED
    from kinopush.runspec import initial_qpos_from_wire
    from kinopush.transport import ZenohTransport

    ep, run = sys.argv[1], sys.argv[2]
    t = ZenohTransport(connect=[ep])
    ctx = NodeContext(service="plant", run=run, transport=t)
    cmd_in = ctx.inbox("mapper", "joint_cmd")
    sc, spec, _task = ctx.join_run()
    core = PlantCore(scenario=sc, initial_qpos=initial_qpos_from_wire(spec))
    ctx.declare_alive()
    ctx.wait_alive(REQUIRED, timeout=120)
    def publish(state):  # plant/state, and plant/state_ctrl at the controller's ticks
        payload = ctx.publish("state", state)
        if state.tick % sc.decimation == 0:
            t.publish(ctx.key("plant", "state_ctrl"), payload)
    r = core.reset()
    publish(r.state)
    for k in range(50):
        cmd = cmd_in.wait_tick(k, 0.25)
        while cmd is None:
            publish(r.state)
            cmd = cmd_in.wait_tick(k, 0.25)
        r = core.step(tau=cmd.tau)
        publish(r.state)
    print("leaving without done", flush=True)
    t.close()
""")


@pytest.mark.parametrize("how", ["exit without done", "SIGKILL"])
def test_a_plant_that_leaves_ends_the_run_naming_it(router, long_lived, tmp_path, how):
    sc = load_scenario(ROOT / "scenarios" / "stand.toml").with_overrides(
        run={"duration": 60.0, "name": "leave" if how == "SIGKILL" else "quit"})
    if how == "SIGKILL":
        plant = _start([*CLI, "service", "plant", "--connect", router, "--run", sc.run.name, "--once"])
    else:
        script = tmp_path / "fake_plant.py"
        script.write_text(_FAKE_PLANT)
        plant = _start([sys.executable, str(script), router, sc.run.name])
    # the run is going once a state past tick 40 is out (our plant's recorded frames go in
    # bundles of 10: several of them are then out)
    from kinopush.transport import ZenohTransport
    ticking = threading.Event()
    watch = ZenohTransport(connect=[router])
    watch.subscribe(f"kinopush/{sc.run.name}/plant/state",
                    lambda k, p: decode(p).tick >= 40 and ticking.set())
    try:
        th, res = _supervise(sc, router, tmp_path)
        assert ticking.wait(120), "the run never started"
        if how == "SIGKILL":
            plant.send_signal(signal.SIGKILL)
        else:
            _wait_line(plant, "leaving without done")
        plant.wait(timeout=30)
        th.join(timeout=2.0)  # the run ends within 2 s of the plant leaving
        assert not th.is_alive(), "the supervisor did not end the run within 2 s"
    finally:
        watch.close()
        _stop([plant])
    exc = res.get("error")
    assert exc is not None, res
    assert exc.service == "plant"
    assert "plant left the run without 'done'" in str(exc)
    summary = read_recording(tmp_path / sc.run.name)  # readable up to the failure
    assert len(summary[f"kinopush/{sc.run.name}/plant/state"]) >= 20
    # every long-lived service left that run and is still up for the next one
    for name, p in long_lived.items():
        assert p.poll() is None, name


def _readme_block(title: str) -> list[str]:
    """The ``kinopush ...`` commands of the README's bash block under heading ``title``."""
    text = (ROOT / "README.md").read_text()
    section = text.split(f"### {title}", 1)[1]
    block = section.split("```bash", 1)[1].split("```", 1)[0]
    return [line.split("#", 1)[0].strip() for line in block.splitlines()
            if line.strip().startswith("kinopush ")]


def test_the_readme_echo_example_works_during_a_live_run(tmp_path):
    """README "Seeing the keys": `kinopush run` prints its endpoint; echo reaches the run, gets
    the latched task with enum names; keys lists the live keys with rates and the tokens."""
    cmds = _readme_block("Seeing the keys")
    run_cmd, rest = cmds[0], cmds[1:]
    assert run_cmd.startswith("kinopush run ") and any(c.startswith("kinopush echo") for c in rest)
    ep = f"tcp/127.0.0.1:{free_port()}"
    run = _start([*CLI, *run_cmd.split()[1:], "--listen", ep, "--out", str(tmp_path)], cwd=tmp_path)
    try:
        m = _wait_line(run, r"run '(\S+)' via the Zenoh router at (\S+)")
        run_id = m.group(1)
        assert m.group(2) == ep and run_id.startswith("stand-")
        outs = {}
        for cmd in rest:
            argv = [a.strip("'") for a in cmd.split()[1:]]
            r = subprocess.run([*CLI, *argv, "--connect", ep], capture_output=True, text=True,
                               timeout=180, env=ENV)
            assert r.returncode == 0, cmd + "\n" + r.stdout + r.stderr
            outs[cmd] = r.stdout
    finally:
        run.send_signal(signal.SIGINT)
        run.wait(timeout=60)
    state = next(o for c, o in outs.items() if "plant/state" in c)
    assert "(PlantState)" in state and re.search(r"^tick: \d+", state, re.M)
    task = next(o for c, o in outs.items() if "supervisor/task" in c)
    assert "(Task, latched)" in task and "mode: stand" in task and "approach: loco_manip+pose" in task
    keys = next(o for c, o in outs.items() if c.startswith("kinopush keys"))
    row = next(line for line in keys.splitlines() if line.startswith(f"kinopush/{run_id}/plant/state"))
    assert re.search(r"PlantState\s+[\d.]+ Hz\s+\d+\s+1000 Hz", row), keys
    assert re.search(rf"kinopush/{run_id}/supervisor/run\s+RunSpec\s+latched", keys), keys
    alive = next(line for line in keys.splitlines() if line.startswith("alive:"))
    for svc in load_manifest().services + ("supervisor",):
        assert f"kinopush/{run_id}/alive/{svc}" in alive

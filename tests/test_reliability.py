"""Nothing lost, no one in: the recorder, signals, the verdict, run ids, one-line failures and
Zenoh security. Every wait is on an event (a state tick, a frame count, a token, a process
exit); no test reads the wall clock."""
from __future__ import annotations

import ast
import json
import os
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from kinopush.protocol import load_manifest, message_types
from kinopush.recording import Recorder, read_recording, recover
from kinopush.scenario import load_scenario
from kinopush.summary import trajectory_arrays
from wirekit import Observer, bad_frames, manifest_keys, pids_of_run, state_matrix, wait_exited

ROOT = Path(__file__).resolve().parents[1]
STAND = ROOT / "scenarios" / "stand.toml"
PUSH = ROOT / "scenarios" / "push_10kg.toml"
PY = [sys.executable, "-m", "kinopush.cli"]
T = message_types()
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def _free_port() -> int:
    from kinopush.launcher import free_port
    return free_port()


def _states(rec, run):
    return sorted({s.tick: s for s in rec[f"kinopush/{run}/plant/state"]}.values(), key=lambda s: s.tick)


def _cli(*args, **kw):
    return subprocess.run([*PY, *map(str, args)], capture_output=True, text=True, env=ENV, timeout=300, **kw)


def _main(capsys, *args):
    """`kinopush ARGS` in this process (fast): (exit code, stdout, stderr)."""
    from kinopush.cli import main

    rc = main([str(a) for a in args])
    out = capsys.readouterr()
    return rc, out.out, out.err


def _one_line(err: str) -> str:
    lines = [l for l in err.splitlines() if l.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


# ------------------------------------------------------------------------- the recorder
def _stand_states(n=3):
    out = []
    for k in range(n):
        out.append(T["PlantState"].make(tick=k, t=k * 1e-3, quat_WB_wxyz=[1, 0, 0, 0],
                                        quat_WO_wxyz=[1, 0, 0, 0]))
    return out


def _recorder(tmp_path, **kw):
    sc = load_scenario(STAND).with_overrides(run={"name": "rec"})
    return sc, Recorder.create(tmp_path, scenario=sc, **kw)


def test_recorder_drops_counts_and_never_writes_bad_frames(tmp_path):
    sc, rec = _recorder(tmp_path, metadata={"runner": "test"})
    keys = manifest_keys("rec")
    good = _stand_states(3)
    for s in good:
        assert rec.write("kinopush/rec/plant/state", s.encode()) is not None
    for key, typ in keys.items():
        for fr in bad_frames(typ):
            assert rec.write(key, fr) is None
    assert rec.write("kinopush/rec/evil/key", good[0].encode()) is None  # not in the manifest
    rec.close(summary={"ok": True, "reasons": []})
    assert rec.dropped == {**{k: 6 for k in keys}, "kinopush/rec/evil/key": 1}
    r = read_recording(tmp_path)
    assert r.complete and r.unreadable == 0
    assert list(r) == ["kinopush/rec/plant/state"] and [s.tick for s in r["kinopush/rec/plant/state"]] == [0, 1, 2]
    # the scenario and the run's metadata are in the file, the summary at the end
    assert r.metadata["kinopush.run"]["run_id"] == "rec" and r.metadata["kinopush.run"]["runner"] == "test"
    assert r.attachments["scenario.toml"].decode() == (tmp_path / "scenario.toml").read_text()
    assert json.loads(r.attachments["summary.json"]) == {"ok": True, "reasons": []}
    assert r.metadata["kinopush.summary"]["ok"] == "true"


def _recording_of(tmp_path, n_states=400):
    """A finished recording of n_states states and the byte offsets of its structure."""
    sc, rec = _recorder(tmp_path)
    for k in range(n_states):
        rec.write_message("kinopush/rec/plant/state", T["PlantState"].make(
            tick=k, quat_WB_wxyz=[1, 0, 0, 0], quat_WO_wxyz=[1, 0, 0, 0]), sim_time_s=k * 1e-3)
    rec.close(summary={"ok": True, "reasons": []})
    return tmp_path / "run.mcap"


def test_a_recording_cut_anywhere_is_read_up_to_the_cut_and_recovered(tmp_path):
    full = _recording_of(tmp_path).read_bytes()
    n = 400
    for frac in (0.3, 0.55, 0.9, 0.999):
        cut = tmp_path / f"cut{frac}.mcap"
        cut.write_bytes(full[:int(len(full) * frac)])
        r = read_recording(cut)
        states = r.get("kinopush/rec/plant/state", [])
        assert not r.complete and r.unreadable <= 1
        # in order, nothing skipped before the cut; at most one chunk (16 KiB, 24 states) lost
        assert [s.tick for s in states] == list(range(len(states)))
        assert len(states) >= frac * n - 30
        res = recover(cut)
        assert res.messages == len(states) and res.damaged.exists()
        r2 = read_recording(cut)
        assert r2.complete and r2.unreadable == 0 and len(r2["kinopush/rec/plant/state"]) == len(states)
        assert recover(cut).was_complete  # nothing left to do


def test_a_corrupt_chunk_is_skipped_and_counted(tmp_path):
    from mcap.reader import make_reader

    p = _recording_of(tmp_path)
    data = bytearray(p.read_bytes())
    with open(p, "rb") as f:   # the middle chunk (zstd: chunks are a part of the file only)
        ci = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    c = ci[len(ci) // 2]
    mid = c.chunk_start_offset + c.chunk_length // 2
    data[mid:mid + 64] = b"\x00" * 64  # inside a chunk's messages: its CRC no longer matches
    p.write_bytes(bytes(data))
    r = read_recording(p)
    ticks = [s.tick for s in r["kinopush/rec/plant/state"]]
    assert r.unreadable == 1 and r.complete
    assert ticks == sorted(ticks) and 300 < len(ticks) < 400 and ticks[-1] == 399  # read past it


def test_kinopush_recover_is_one_line(tmp_path):
    p = _recording_of(tmp_path)
    p.write_bytes(p.read_bytes()[:-3000])
    r = _cli("recover", tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("recovered ") and "unreadable" in r.stdout
    assert read_recording(tmp_path).complete
    r = _cli("recover", tmp_path / "nothing")
    assert r.returncode == 2 and "no recording" in _one_line(r.stderr)


# ------------------------------------------------------------------------- the verdict
def test_verdict_reasons_and_their_exit_codes():
    from kinopush.verdict import EXIT_CODES, REALTIME_MISS_LIMIT, Reason, apply, exit_code, fell, judge

    p = np.zeros((3, 3))
    p[:, 2] = [0.55, 0.5, 0.31]
    assert not fell(p, np.zeros((3, 3)))
    p[2, 2] = 0.29
    assert fell(p, np.zeros((3, 3)))
    assert fell(np.full((2, 3), 0.55), np.array([[0, 0, 0], [0, np.radians(46), 0]]))
    ok = {"timing": "realtime", "ticks": 1000, "deadline_misses": int(REALTIME_MISS_LIMIT * 1000), "fell": False}
    assert judge(ok) == [] and exit_code(apply(dict(ok), [])) == 0
    late = dict(ok, deadline_misses=11)
    assert [r.code for r in judge(late)] == ["deadline_misses"]
    assert exit_code(apply(late, judge(late))) == EXIT_CODES["deadline_misses"] == 5
    assert judge(dict(late, timing="lockstep")) == []  # lockstep has no deadlines
    # Gauss-Seidel missing mostly through late commands: the message says what to try; not when
    # the plant overran, nor in Jacobi
    gs = dict(late, coupling="gauss-seidel", late_commands=9)
    assert "--coupling jacobi" in judge(gs)[0].message and "9 of them were late commands" in judge(gs)[0].message
    assert "--coupling" not in judge(dict(gs, late_commands=5))[0].message
    assert "--coupling" not in judge(dict(gs, coupling="jacobi"))[0].message
    assert "--coupling" not in judge(late)[0].message
    # a run that did not keep up: the message names the next communication step the scenario takes
    # (and the motor command, which holds the joints between commands); none past the longest
    stepped = dict(late, comm_step_s=0.001, physics_step_s=0.001, controller_rate_hz=25.0,
                   mapper_command="torque")
    assert "--comm-step 0.002 --mapper-command motor_pd" in judge(stepped)[0].message
    pd = judge(dict(stepped, comm_step_s=0.002, mapper_command="motor_pd"))[0].message
    assert "--comm-step 0.004)" in pd and "--mapper-command" not in pd
    assert "--comm-step" not in judge(dict(stepped, comm_step_s=0.005))[0].message
    assert "--comm-step" not in judge(late)[0].message and judge(dict(stepped, timing="lockstep")) == []
    plan = T["PosePlan"].make(ok=0, message="infeasible: too heavy")
    both = dict(late, fell=True)
    rs = judge(both, plan=plan, plan_needed=True, extra=[Reason.of("service_failed", "x")])
    assert [r.code for r in rs] == ["service_failed", "infeasible_plan", "deadline_misses", "fell"]
    assert exit_code(apply(both, rs)) == 1 and both["ok"] is False
    assert judge({"fell": False}, plan=plan, plan_needed=False) == []  # a stand ignores the plan


def _scenario_file(tmp_path, src, name, **sections):
    from kinopush.scenario import to_toml
    sections["run"] = {"name": name, **sections.get("run", {})}
    sc = load_scenario(src).with_overrides(**sections)
    p = tmp_path / f"{name}.toml"
    p.write_text(to_toml(sc))
    return p


def test_bad_outcomes_exit_with_their_code(tmp_path, capsys):
    """In process (fast): an infeasible plan exits 3, a fall 4; the summary says why."""
    heavy = _scenario_file(tmp_path, PUSH, "heavy", box={"mass": 150.0, "mu_ground": 1.0})
    rc, _, err = _main(capsys, "run", heavy, "--runner", "inprocess", "--duration", "0.05", "--out", tmp_path / "runs")
    assert rc == 3, err
    assert err.strip().splitlines()[-1].startswith("kinopush run: no feasible pushing pose")
    s = json.loads(next((tmp_path / "runs").glob("heavy-*/summary.json")).read_text())
    assert s["ok"] is False and [x["code"] for x in s["reasons"]] == ["infeasible_plan"]
    # a 20 kg box thrown at the standing robot (a force on the box; contact does the rest)
    fall = _scenario_file(tmp_path, STAND, "fall", box={"mass": 20.0, "position": [0.8, 0.0]},
                          disturbance=[{"force": [-2000.0, 0.0, 0.0], "start": 0.05, "duration": 0.3}])
    rc, _, err = _main(capsys, "run", fall, "--runner", "inprocess", "--duration", "1.5", "--out", tmp_path / "runs")
    assert rc == 4, err
    assert "the robot fell" in err.strip().splitlines()[-1]


# ------------------------------------------------------------------------- run ids and dirs
@pytest.mark.parametrize("name", ["../escape/x", "a*b", "a$b", "a/b", "..", "a b", ""])
def test_bad_run_names_exit_2(tmp_path, capsys, name):
    with pytest.raises(SystemExit) as ei:
        _main(capsys, "run", STAND, "--runner", "inprocess", "--run", name, "--out", tmp_path)
    err = capsys.readouterr().err
    assert ei.value.code == 2
    assert "argument --run" in _one_line(err) and "letters, digits" in err
    assert list(tmp_path.iterdir()) == []


def test_a_bad_run_name_in_the_scenario_exits_2(tmp_path, capsys):
    p = tmp_path / "s.toml"
    p.write_text(STAND.read_text().replace('name = "stand"', 'name = "../escape"'))
    rc, _, err = _main(capsys, "validate", p)
    assert rc == 2 and "run.name" in _one_line(err)


def test_runs_never_collide(tmp_path, capsys):
    from kinopush.recording import RunDirError, claim_run_dir

    a = claim_run_dir(tmp_path, name="stand")
    b = claim_run_dir(tmp_path, name="stand")  # the same second: another directory
    assert a.run_id != b.run_id and a.run_id.startswith("stand-") and b.path.is_dir()
    with pytest.raises(RunDirError) as ei:
        claim_run_dir(tmp_path, name="x", run_id=a.run_id, force=True)  # a live run holds it
    assert ei.value.kind == "busy"
    a.release()
    b.release()
    out = tmp_path / "runs"
    run = ("run", STAND, "--runner", "inprocess", "--out", out)
    assert _main(capsys, *run, "--duration", "0.01", "--run", "same")[0] == 0
    rc, _, err = _main(capsys, *run, "--duration", "0.01", "--run", "same")
    assert rc == 2 and "exists" in _one_line(err) and "--force" in err
    assert _main(capsys, *run, "--duration", "0.02", "--run", "same", "--force")[0] == 0
    assert json.loads((out / "same" / "summary.json").read_text())["ticks"] == 20
    assert _main(capsys, *run, "--duration", "0.01")[0] == 0
    ids = sorted(p.name for p in out.iterdir())
    assert len(ids) == 2 and ids[1] == "stand-" + ids[1].split("-", 1)[1]


# ------------------------------------------------------------------------- one-line failures
def test_read_only_output_exits_8(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    cmd = " ".join([*PY, "run", str(STAND), "--runner", "inprocess", "--duration", "0.01", "--out", str(ro / "runs")])
    # a read-only file system (root ignores file modes): a user+mount namespace, if allowed
    r = subprocess.run(["unshare", "-rm", "sh", "-c", f"mount -t tmpfs -o ro none {ro} && {cmd}"],
                       capture_output=True, text=True, env=ENV, timeout=300)
    if r.returncode != 8 and "mount" in r.stderr and os.geteuid() != 0:
        os.chmod(ro, 0o500)
        r = _cli("run", STAND, "--runner", "inprocess", "--duration", "0.01", "--out", ro / "runs")
    assert r.returncode == 8, r.stderr
    assert "cannot write the run directory" in _one_line(r.stderr)


def test_port_in_use_exits_7(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        r = _cli("router", "--listen", ep)
        assert r.returncode == 7 and f"cannot listen on {ep}: address already in use" in _one_line(r.stderr)
        r = _cli("run", STAND, "--duration", "0.1", "--listen", ep, "--out", tmp_path)
        assert r.returncode == 7 and "address already in use" in _one_line(r.stderr)
        assert list(tmp_path.iterdir()) == []  # nothing left behind


def test_router_unreachable_exits_7_naming_the_endpoint():
    from kinopush.transport import CONNECT_TIMEOUT_MS

    ep = f"tcp/127.0.0.1:{_free_port()}"
    r = _cli("service", "plant", "--scenario", STAND, "--connect", ep)
    assert r.returncode == 7
    assert f"cannot reach the Zenoh router at {ep} within {CONNECT_TIMEOUT_MS / 1000:g} s" in _one_line(r.stderr)
    assert CONNECT_TIMEOUT_MS <= 4000  # the one line comes within 5 s of the start
    r = _cli("echo", "kinopush/**", "--connect", ep)
    assert r.returncode == 7 and ep in _one_line(r.stderr)


def test_a_bad_zenoh_runtime_variable_exits_2_quoting_it(tmp_path, monkeypatch):
    """ZENOH_RUNTIME (Zenoh's thread pools, RON) that Zenoh cannot parse: Zenoh panics on it
    (its own message and backtrace on stderr first), kinopush's last line quotes the value and
    the parse error, exit 2, no run directory left; an empty one counts as unset."""
    from kinopush import transport

    r = subprocess.run([*PY, "run", STAND, "--duration", "0.1", "--out", tmp_path], capture_output=True,
                       text=True, timeout=300, env={**ENV, "ZENOH_RUNTIME": "(rx: (worker_threadz: 1))"})
    last = r.stderr.strip().splitlines()[-1]
    assert r.returncode == 2, r.stderr
    assert last.startswith("kinopush run: ZENOH_RUNTIME='(rx: (worker_threadz: 1))' is not a Zenoh runtime "
                           "configuration") and "worker_threadz" in last.split("):", 1)[1]
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setenv("ZENOH_RUNTIME", "")
    transport.configure_runtime()
    assert os.environ["ZENOH_RUNTIME"] == transport.ZENOH_RUNTIME


def test_broken_pipe_exits_141_in_one_line():
    p = subprocess.Popen([*PY, "plan", "--mass", "10", "--size", "0.5", "0.5", "0.5", "--mu-ground", "0.5",
                          "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV)
    p.stdout.close()  # the reader is gone before the command writes anything
    err = p.stderr.read().decode()
    assert p.wait(timeout=300) == 141
    assert "broken pipe" in _one_line(err)


def test_listeners_bind_to_loopback_by_default_and_others_warn(capsys):
    from kinopush.cli import DEFAULT_ENDPOINT, _warn_exposed, build_parser
    from kinopush.transport import is_loopback

    p = build_parser()
    assert p.parse_args(["router"]).listen == DEFAULT_ENDPOINT and is_loopback(DEFAULT_ENDPOINT)
    assert is_loopback(p.parse_args(["service", "plant", "--scenario", "x"]).listen)
    assert p.parse_args(["run", "x"]).listen is None  # a free loopback port
    for ep in ("tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tcp/localhost:1"):
        _warn_exposed(ep, "x")
        assert capsys.readouterr().err == ""
    _warn_exposed("tcp/0.0.0.0:7447", "the router")
    assert "warning: the router listens on tcp/0.0.0.0:7447" in capsys.readouterr().err
    compose = (ROOT / "docker-compose.yml").read_text()
    assert '"7447:7447"' not in compose or "127.0.0.1:7447:7447" in compose


@pytest.mark.slow
def test_did_not_join_names_the_run_id_of_each_side(tmp_path):
    """A service started for run 'aaa' (`--run aaa`), a supervisor on 'bbb': the supervisor's
    one line names both run ids and the service; the service names both in its log (it stays
    up: it serves run 'aaa' whenever that comes)."""
    quick = _scenario_file(tmp_path, STAND, "quick", run={"startup_timeout": 2.0})
    ep = f"tcp/127.0.0.1:{_free_port()}"
    router = subprocess.Popen([*PY, "router", "--listen", ep], stdout=subprocess.PIPE, env=ENV)
    procs = [router]
    try:
        assert router.stdout.readline().startswith(b"zenoh router listening")
        obs = Observer(ep, "*")
        plant = subprocess.Popen([*PY, "service", "plant", "--connect", ep, "--run", "aaa"],
                                 stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=ENV)
        procs.append(plant)
        assert obs.wait(lambda o: o.alive.get("kinopush/aaa/waiting/plant"))
        r = _cli("supervise", quick, "--connect", ep, "--run", "bbb", "--out", tmp_path / "runs")
        assert r.returncode == 6
        line = _one_line(r.stderr)
        assert "did not join run 'bbb'" in line and "'aaa' (plant)" in line
        assert plant.poll() is None  # still waiting for its own run
        plant.terminate()
        _, err = plant.communicate(timeout=60)
        assert plant.returncode == 143
        assert "a supervisor is up on run 'bbb', but this service serves only run 'aaa'" in err
        obs.close()
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()


# ------------------------------------------------------------------------- signals
def test_sigterm_ends_an_inprocess_run_with_a_finished_recording(tmp_path):
    """The plant core sends SIGTERM to this process at tick 100 (an event, not a timer)."""
    from kinopush.runner import make_cores, run_inprocess

    sc = load_scenario(STAND).with_overrides(run={"duration": 1.0, "name": "term"})
    planner, controller, mapper, plant = make_cores(sc)
    step = plant.step

    def step_and_signal(*, tau):
        r = step(tau=tau)
        if r.state.tick == 100:
            os.kill(os.getpid(), signal.SIGTERM)
        return r
    plant.step = step_and_signal
    res = run_inprocess(sc, run_dir=tmp_path, cores=(planner, controller, mapper, plant))
    assert res.error == "interrupted (SIGTERM)" and res.ticks == 100
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["ok"] is False and s["reasons"][0]["code"] == "interrupted" and s["reasons"][0]["exit_code"] == 143
    r = read_recording(tmp_path)
    assert r.complete and r.unreadable == 0 and len(r["kinopush/term/plant/state"]) == 101
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # the handler is gone again


def _start_run(tmp_path, run, *extra, scenario=STAND, duration="30"):
    ep = f"tcp/127.0.0.1:{_free_port()}"
    proc = subprocess.Popen([*PY, "run", str(scenario), "--duration", duration, "--run", run, "--listen", ep,
                             "--out", str(tmp_path), *extra], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=ENV)
    return proc, ep


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_or_ctrl_c_of_the_supervisor_keeps_a_valid_recording(tmp_path, sig):
    run = f"sig{sig.value}"
    proc, ep = _start_run(tmp_path, run)
    obs = Observer(ep, run)
    assert obs.wait(lambda o: o.tick >= 1000)  # 1 s of the run recorded
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=120)
    obs.close()
    assert proc.returncode == 128 + sig.value, out + err
    name = "Ctrl-C" if sig == signal.SIGINT else "SIGTERM"
    assert err.strip().splitlines()[-1] == f"kinopush run: interrupted ({name})"
    s = json.loads((tmp_path / run / "summary.json").read_text())
    assert s["ok"] is False and s["reasons"][0]["code"] == "interrupted"
    r = read_recording(tmp_path / run)
    assert r.complete and r.unreadable == 0 and len(r[f"kinopush/{run}/plant/state"]) > 1000
    assert r.metadata["kinopush.summary"]["ok"] == "false"
    assert wait_exited(pids_of_run(run)) == []  # every service stopped


@pytest.mark.slow
def test_sigkill_of_the_supervisor_loses_under_1_percent(tmp_path):
    run = "sigkill"
    proc, ep = _start_run(tmp_path, run, duration="60")  # killed about a third of the way in
    obs = Observer(ep, run)
    try:
        # What a SIGKILL loses is what the recorder had not written yet: a lag of its drain
        # period and its open chunk, ~130 messages on a slow 2-core VM under host steal. 1 % of
        # 20000: about the size of the 13 s push's recording (21479 in one real-time run).
        assert obs.wait(lambda o: o.count >= 20000)
        seen = obs.count
        proc.kill()
        proc.wait(timeout=60)
        obs.close()
        r = read_recording(tmp_path / run)
        assert not r.complete and r.unreadable <= 1
        assert r.message_count >= 0.99 * seen, (r.message_count, seen)
        assert not (tmp_path / run / "summary.json").exists()
        res = recover(tmp_path / run)
        assert res.messages == r.message_count and read_recording(tmp_path / run).complete
        # the services notice the supervisor is gone and leave
        assert wait_exited(pids_of_run(run)) == []
    finally:
        for pid in pids_of_run(run):
            os.kill(pid, signal.SIGKILL)


# ------------------------------------------------------------------------- fault injection
# who subscribes to what (services/*/node.py; every service joins through supervisor/run and
# supervisor/task, kinopush.node.NodeContext.join_run): every subscriber must count every bad frame
_JOIN = ("supervisor/run", "supervisor/task", "plant/status")
SUBSCRIBED = {"plant": ("mapper/joint_cmd", *_JOIN),
              "planner": ("controller/plan_request", *_JOIN),   # re-plan requests
              "controller": ("plant/state_ctrl", "planner/plan", *_JOIN),
              "mapper": ("plant/state", "controller/wrench", "planner/plan", *_JOIN)}


@pytest.mark.slow
def test_fault_injection_on_every_key_during_a_push(tmp_path):
    from kinopush.launcher import run_multiprocess
    from kinopush.runner import run_inprocess
    from kinopush.transport import ZenohTransport

    run = "faults"
    sc = load_scenario(PUSH).with_overrides(run={"duration": 3.0, "name": run})
    ep = f"tcp/127.0.0.1:{_free_port()}"
    keys = manifest_keys(run)
    sent = {}

    def inject(procs):
        def go():
            obs = Observer(ep, run)
            if obs.wait(lambda o: o.tick >= 500):  # walking toward the box
                t = ZenohTransport(connect=[ep])
                for key, typ in keys.items():
                    for i, fr in enumerate(bad_frames(typ, seed=len(sent))):
                        t.publish(key, fr)
                        sent[key] = sent.get(key, 0) + 1
                t.close()
            obs.close()
        threading.Thread(target=go, daemon=True).start()

    summary = run_multiprocess(sc, run_dir=tmp_path, endpoint=ep, on_start=inject)
    assert summary["ok"] is True and summary["error"] is None, summary["reasons"]
    n = {k.split("/", 2)[2]: v for k, v in sent.items()}
    assert set(n.values()) == {6} and len(n) == len(load_manifest().keys)
    # every dropped frame counted, per service, and by the recorder per key
    # (the recorder subscribes the recorded keys: the 1 kHz ones come in FrameLogs)
    recorded = {k.key.replace("*", "plant").format(run=run) for k in load_manifest().recorded_keys()}
    assert summary["dropped"] == {**{svc: sum(n[k] for k in ks) for svc, ks in SUBSCRIBED.items()},
                                  "recorder": sum(v for k, v in sent.items() if k in recorded)}
    assert summary["recorder_dropped_by_key"] == {k: v for k, v in sent.items() if k in recorded}
    rec = read_recording(tmp_path)
    assert rec.complete and rec.unreadable == 0  # only valid frames were written
    got = _states(rec, run)
    ip = run_inprocess(sc)
    assert np.array_equal(state_matrix(got), state_matrix(ip.states))  # the trajectory of a clean run
    assert trajectory_arrays(got)["p_WB"][-1, 0] > 0.1  # it walked toward the box


# ------------------------------------------------------------------------- no one in
def test_the_acl_follows_the_manifest():
    from kinopush.security import acl, identities

    man = load_manifest()
    a = acl(man)
    assert a["enabled"] and a["default_permission"] == "deny"
    rules = {r["id"]: r for r in a["rules"]}
    policies = {p["subjects"][0]: p["rules"] for p in a["policies"] if len(p["subjects"]) == 1}
    for k in man.keys:
        putters = [who for who in identities(man) if who in policies and any(
            k.key.format(run="*").replace("/*/status", f"/{who}/status") in rules[r]["key_exprs"]
            for r in policies[who] if r.endswith("-put"))]
        if k.publisher == "any":
            assert set(putters) == set(identities(man)) - {"observer"}
        else:
            assert putters == [k.publisher], (k.key, putters)
    assert rules["mapper-put"]["key_exprs"] == ["kinopush/*/mapper/joint_cmd", "kinopush/*/mapper/log",
                                                "kinopush/*/mapper/status"]
    assert "observer" not in policies  # read only


@pytest.mark.slow
def test_only_the_runs_own_services_can_command_the_robot(tmp_path):
    """Secure run: a session without credentials, with a wrong password or with another
    service's identity cannot get a joint_cmd frame to the plant; the trajectory is a clean
    run's."""
    from kinopush.launcher import run_multiprocess
    from kinopush.runner import run_inprocess
    from kinopush.security import client_config, init
    from kinopush.transport import TransportError, ZenohTransport

    run = "secure"
    creds = init(tmp_path / "creds")
    sc = load_scenario(STAND).with_overrides(run={"duration": 2.0, "name": run})
    ep = f"tcp/127.0.0.1:{_free_port()}"
    out = {}

    def attack(procs):
        def go():
            try:
                obs = Observer(ep, run, extra=client_config(creds, "controller"))
                if obs.wait(lambda o: o.tick >= 200):
                    # no credentials / a wrong password: refused (one attempt each, the router is up)
                    for extra in ({}, {"transport/auth/usrpwd/user": "mapper",
                                       "transport/auth/usrpwd/password": "guess"}):
                        try:
                            ZenohTransport(connect=[ep], extra={**extra, "connect/timeout_ms": 0}).close()
                            out.setdefault("opened", []).append(extra)
                        except TransportError:
                            out.setdefault("refused", []).append(extra)
                    t = obs.t  # logged in as the controller
                    for k in range(obs.tick, obs.tick + 1000):
                        t.publish(f"kinopush/{run}/mapper/joint_cmd",
                                  T["JointCommand"].make(tick=k, tau=np.full(16, 1e4)).encode())
                    # the controller may publish its own status: the session is live
                    t.publish(f"kinopush/{run}/controller/status", T["ServiceStatus"].make(
                        service="controller", state=2, message="probe").encode())
                    last = obs.tick
                    out["attacked"] = obs.wait(lambda o: o.tick > last)  # the run went on
                obs.close()
            except Exception as exc:  # surfaced below
                out["error"] = repr(exc)
        threading.Thread(target=go, daemon=True).start()

    summary = run_multiprocess(sc, run_dir=tmp_path / "run", endpoint=ep, on_start=attack, secure=creds)
    assert "error" not in out and out.get("attacked") and len(out["refused"]) == 2 and "opened" not in out
    assert summary["ok"] is True and summary["secure"] is True
    rec = read_recording(tmp_path / "run")
    cmds = rec[f"kinopush/{run}/mapper/joint_cmd"]
    assert cmds and max(float(np.max(np.abs(c.tau))) for c in cmds) < 100  # none of the attacker's
    assert any(s.message == "probe" for s in rec[f"kinopush/{run}/controller/status"])  # it was connected
    assert np.array_equal(state_matrix(_states(rec, run)), state_matrix(run_inprocess(sc).states))


# ------------------------------------------------------------------------- no wall clock
_CLOCKS = {"time", "perf_counter", "monotonic", "sleep", "process_time", "now", "utcnow"}
_TIMING_WORDS = ("real_time_factor", "wall_time", "solve_time", "compute_ms", "wait_ms", "overhead_ms", "rtf")


def test_no_test_reads_the_wall_clock():
    """Tests synchronize on events and assert outcomes: no clock reads, no sleeps, no timing
    figures in assertions (those are benchmarks: kinopush bench ...)."""
    bad = []
    for f in sorted((ROOT / "tests").glob("*.py")):
        tree = ast.parse(f.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and \
                    isinstance(node.func.value, ast.Name) and node.func.value.id in ("time", "datetime") \
                    and node.func.attr in _CLOCKS:
                bad.append(f"{f.name}:{node.lineno}: {node.func.value.id}.{node.func.attr}()")
            if isinstance(node, ast.Assert):
                text = ast.unparse(node.test)
                bad += [f"{f.name}:{node.lineno}: asserts {w}" for w in _TIMING_WORDS if w in text]
    assert bad == []


def test_compose_security_overlay_follows_the_credentials(tmp_path):
    """docker-compose.secure.yml: each container mounts only its own key; the router gets the
    passwords and the zenohd settings `kinopush secure init` writes (the manifest's ACL)."""
    import yaml

    from kinopush.security import ZENOHD_CONFIG, acl, identities, init

    d = init(tmp_path / "secure")
    assert {p.name for p in d.iterdir()} == {f"{w}.key" for w in identities()} | {"passwords.txt", ZENOHD_CONFIG}
    assert all((p.stat().st_mode & 0o077) == 0 for p in d.glob("*.key"))
    conf = json.loads("\n".join(l for l in (d / ZENOHD_CONFIG).read_text().splitlines()
                                if not l.startswith("//")))
    assert conf["access_control"] == acl() and conf["transport"]["auth"]["usrpwd"]["dictionary_file"] == "/secure/passwords.txt"
    overlay = yaml.safe_load((ROOT / "docker-compose.secure.yml").read_text())["services"]
    for name in (*load_manifest().services, "supervisor"):
        svc = overlay[name]
        assert svc["environment"] == {"KINOPUSH_SECURE": "/secure"}
        assert svc["volumes"] == [f"./secure/{name}.key:/secure/{name}.key:ro"]
    assert overlay["router"]["command"][:2] == ["-c", f"/secure/{ZENOHD_CONFIG}"]
    # the healthcheck's REST plugin stays on the router container's loopback
    assert overlay["router"]["command"][2:] == ["--rest-http-port", "127.0.0.1:8000"]
    assert overlay["router"]["environment"] == {"KINOPUSH_SECURE": "/secure"}  # the fallback router
    assert sorted(overlay["router"]["volumes"]) == [f"./secure/passwords.txt:/secure/passwords.txt:ro",
                                                    f"./secure/{ZENOHD_CONFIG}:/secure/{ZENOHD_CONFIG}:ro"]

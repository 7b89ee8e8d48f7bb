"""`kinopush run`: the multi-process co-simulation on loopback.

Starts one Zenoh router (a Python session in router mode: no zenohd needed) and the four
services as separate OS processes, each a Zenoh client of it, started with the same command a
user would type (``kinopush service NAME --scenario ... --connect ...``). This process is the
*supervisor*: it publishes the task (latched), records every key to MCAP, and ends the run when
the plant reports done, or at once when a child dies (naming it) or on Ctrl-C.
"""
from __future__ import annotations

import json
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from kinopush.node import DONE, ERROR, STATE_NAMES
from kinopush.protocol import DecodeError, decode, load_manifest, peek_schema, peek_tick, unpack_frames
from kinopush.recording import Recorder
from kinopush.scenario import Scenario
from kinopush.tasks import task_from_scenario

log = logging.getLogger("kinopush.launcher")
SERVICES = ("planner", "controller", "mapper", "plant")
#: s between the recorder's batches; messages it can hold (a lockstep plant waits when full)
RECORD_PERIOD = 0.02
RECORD_QUEUE = 1 << 16
#: nice increment of the recorder thread (Linux: per thread)
RECORDER_NICE = 5


def _lower_priority(inc: int) -> None:
    """Raise this thread's nice value by ``inc`` (Linux applies it per thread; elsewhere no-op)."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), os.getpriority(
            os.PRIO_PROCESS, threading.get_native_id()) + inc)
    except (OSError, AttributeError):
        pass


class RunFailed(RuntimeError):
    def __init__(self, message: str, *, service: str | None):
        super().__init__(message)
        self.service = service


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def service_command(name: str, *, scenario_path: Path, endpoint: str, run: str) -> list[str]:
    return [sys.executable, "-m", "kinopush.cli", "service", name, "--scenario", str(scenario_path),
            "--connect", endpoint, "--run", run]


def run_multiprocess(sc: Scenario, *, run_dir: Path, endpoint: str | None = None,
                     on_start=None, spawn: bool = True, connect: str | None = None) -> dict:
    """Run ``sc`` through four processes; returns the summary dict (raises RunFailed).

    ``spawn=False, connect=EP``: supervise services started elsewhere (other terminals,
    containers) through the router at ``EP``: publish the task, record, wait for the end.
    """
    from kinopush.summary import realtime_reasons, summarize_states
    from kinopush.transport import ZenohTransport

    man = load_manifest()
    run = sc.run.name
    run_dir = Path(run_dir)
    rec = Recorder.create(run_dir, scenario=sc)
    scenario_path = run_dir / "scenario.toml"
    if connect:
        endpoint = connect
        sup = ZenohTransport(connect=[connect])
    else:
        endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
        sup = ZenohTransport(mode="router", listen=[endpoint])
    dt = sc.plant.dt
    states, diags = [], []
    plant_status: dict = {}
    statuses: dict[str, object] = {}
    done = threading.Event()

    state_key = man.expr("plant", "state", run=run)
    diag_key = man.expr("plant", "diag", run=run)
    status_pat = man.expr("plant", "status", run=run).rsplit("/", 2)[0]

    def on_msg(key: str, payload: bytes):
        # 2 kHz: no full decode except for status messages.
        tick = peek_tick(payload)
        if tick is None:
            try:
                msg = decode(payload)
            except DecodeError as exc:
                log.warning("recorder: undecodable message on %s: %s", key, exc)
                return
            if msg.TYPE.name == "ServiceStatus" and key.startswith(status_pat):
                prev = statuses.get(msg.service)
                if prev is None or prev.state not in (DONE, ERROR):  # the first final status wins
                    statuses[msg.service] = msg
                if msg.service == "plant":
                    if "last" not in plant_status or plant_status["last"].state not in (DONE, ERROR):
                        plant_status["last"] = msg
                    if msg.state in (DONE, ERROR):
                        done.set()
            rec.write(key, payload, sim_time_s=plant_status.get("t", 0.0))
            return
        rec.write(key, payload, sim_time_s=tick * dt)
        if key == state_key:
            states.append(payload)
            plant_status["t"] = tick * dt
        elif key == diag_key:
            diags.append(payload)

    # The recorder is off the critical path: it subscribes every recorded key but the 1 kHz ones,
    # whose frames come in FrameLogs (bundles, 50 Hz; see the manifest's recorded_in); Zenoh
    # queues the samples (Rust channels: no Python runs per message on the network thread) and
    # this thread takes them in batches RECORD_PERIOD s apart, at a lower CPU priority.
    channels = [sup.channel(k.expr(run), capacity=RECORD_QUEUE) for k in man.recorded_keys()]
    frame_logs = {k.expr(run): k.key for k in man.recorded_keys() if k.type == "FrameLog"}
    log_keys: dict[tuple[str, str], str] = {}

    def on_log(key: str, payload: bytes):
        try:
            frames = unpack_frames(decode(payload, expected="FrameLog").frames)
        except DecodeError as exc:
            log.warning("recorder: undecodable frame log on %s: %s", key, exc)
            return
        for f in frames:
            try:
                t = peek_schema(f)[0].removeprefix("kinopush.")
            except DecodeError as exc:
                log.warning("recorder: undecodable frame in %s: %s", key, exc)
                continue
            k = log_keys.get((key, t))
            if k is None:
                try:
                    k = log_keys[(key, t)] = man.logged_key(frame_logs[key], t).expr(run)
                except KeyError:
                    log.warning("recorder: frame of type %s in %s belongs to no key", t, key)
                    continue
            on_msg(k, f)

    def record_drain():
        for ch in channels:
            while (item := ch.try_recv_keyed()) is not None:
                (on_log if item[0] in frame_logs else on_msg)(*item)

    def record_loop():
        _lower_priority(RECORDER_NICE)
        while not rec_stop.is_set():
            record_drain()
            rec_stop.wait(RECORD_PERIOD)

    rec_stop = threading.Event()
    recorder = threading.Thread(target=record_loop, name="recorder", daemon=True)
    recorder.start()
    alive: dict[str, bool] = {}
    sup.watch_alive(man.liveliness.format(run=run, service="*"),
                    lambda k, up: alive.__setitem__(k.rsplit("/", 1)[-1], up))
    task = task_from_scenario(sc)
    task_payload = task.encode()
    sup.serve_latched(man.expr("supervisor", "task", run=run), lambda: task_payload)
    sup.declare_alive(man.alive_expr("supervisor", run=run))

    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    # Five processes share the cores: BLAS worker threads would only spin against each other
    # (the MPC's small dense products went from 0.4 ms to 14 ms with OpenBLAS threads on).
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    procs: dict[str, subprocess.Popen] = {}
    logs = {}
    error: RunFailed | None = None
    t_wall0 = time.perf_counter()
    t_start = None
    try:
        for name in SERVICES if spawn else ():
            logs[name] = open(run_dir / f"{name}.log", "wb")
            procs[name] = subprocess.Popen(
                service_command(name, scenario_path=scenario_path, endpoint=endpoint, run=run),
                stdout=logs[name], stderr=subprocess.STDOUT, env=env, start_new_session=True)
        if on_start is not None:
            on_start(procs)
        deadline = time.monotonic() + sc.run.startup_timeout
        task_sent = False
        while not done.is_set():
            for name, p in procs.items():
                rc = p.poll()
                if rc is not None:
                    raise RunFailed(f"service '{name}' exited with code {rc} before the run ended "
                                    f"(log: {run_dir / (name + '.log')})", service=name)
            if not task_sent and all(alive.get(s) for s in SERVICES):
                sup.publish(man.expr("supervisor", "task", run=run), task_payload)
                rec.write(man.expr("supervisor", "task", run=run), task_payload, sim_time_s=0.0)
                task_sent = True
                t_start = time.perf_counter()
            if not task_sent and time.monotonic() > deadline:
                missing = [s for s in SERVICES if not alive.get(s)]
                raise RunFailed(f"services did not join within {sc.run.startup_timeout} s: "
                                f"{', '.join(missing)}", service=missing[0] if missing else None)
            done.wait(0.02)
        st = plant_status.get("last")
        if st is not None and st.state == ERROR:
            culprit = st.message.split(":", 1)[0].strip() or "plant"
            raise RunFailed(f"plant stopped the run: {st.message}", service=culprit)
        # normal end: services leave on the plant's DONE status
        t_end = time.monotonic() + 5.0
        for name, p in procs.items():
            try:
                p.wait(timeout=max(0.1, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.terminate()
    except KeyboardInterrupt:
        error = RunFailed("interrupted (Ctrl-C)", service=None)
    except RunFailed as exc:
        error = exc
    finally:
        for p in procs.values():
            if p.poll() is None:
                try:
                    os.killpg(p.pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        grace = time.monotonic() + (0.5 if error is not None else 3.0)
        for p in procs.values():
            try:
                p.wait(timeout=max(0.05, grace - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        for f in logs.values():
            f.close()
        wall = time.perf_counter() - (t_start or t_wall0)
        rec_stop.set()
        recorder.join()
        record_drain()  # what is left, at the supervisor's own priority: nothing is left behind
        sup.close()
        # a state re-sent at start-up (subscription race) is recorded twice: keep one per tick
        states[:] = sorted({s.tick: s for s in map(decode, states)}.values(), key=lambda s: s.tick)
        diags[:] = sorted({d.tick: d for d in map(decode, diags)}.values(), key=lambda d: d.tick)
        extra = {"runner": "multiprocess", "endpoint": endpoint,
                 "services": {n: {"exit_code": p.returncode} for n, p in procs.items()},
                 "error": str(error) if error else None,
                 "failed_service": error.service if error else None}
        st = plant_status.get("last")
        if st is not None and st.state == DONE:
            try:
                pstats = json.loads(st.message)
                extra["deadline_misses"] = pstats.get("deadline_misses")
                extra["plant_cmd_wait_ms"] = pstats.get("cmd_wait_ms")
                extra["dropped_messages"] = pstats.get("dropped")
                for k in ("late_commands", "overruns", "state_lateness_ms", "loop_s"):
                    if k in pstats:
                        extra[k if k != "loop_s" else "plant_loop_s"] = pstats[k]
            except ValueError:
                pass
        for name in ("mapper", "controller"):
            s = statuses.get(name)
            if s is not None and s.state == DONE:
                try:
                    extra[f"{name}_compute_ms"] = json.loads(s.message)
                except ValueError:
                    pass
        if extra.get("plant_cmd_wait_ms") and extra.get("mapper_compute_ms"):
            w, c = extra["plant_cmd_wait_ms"], extra["mapper_compute_ms"]
            extra["transport_overhead_ms"] = {"median": w["median"] - c.get("median_ms", 0.0),
                                              "p99": w["p99"] - c.get("median_ms", 0.0)}
        summary = summarize_states(states, diags, scenario=sc, wall_s=wall, extra=extra)
        summary["coupling"] = sc.run.coupling
        summary["realtime_reasons"] = realtime_reasons(summary)
        summary["service_states"] = {n: STATE_NAMES[s.state] for n, s in statuses.items()}
        rec.close(summary=summary)
    if error is not None:
        raise error
    return summary

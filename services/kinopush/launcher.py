"""`kinopush run`: the multi-process co-simulation on loopback.

Starts one Zenoh router (a Python session in router mode: no zenohd needed) and the four
services as separate OS processes, each a Zenoh client of it, started with the same command a
user would type (``kinopush service NAME --scenario ... --connect ...``). This process is the
*supervisor*: it publishes the task (latched), records every valid frame to MCAP, and ends the
run when the plant reports done, or at once when a child dies (naming it) or on SIGINT/SIGTERM;
the summary it writes carries the verdict (kinopush.verdict).
"""
from __future__ import annotations

import json
import logging
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

from kinopush.node import DONE, ERROR, STATE_NAMES, other_runs_text
from kinopush.protocol import load_manifest
from kinopush.recording import Recorder, StopSignals
from kinopush.security import SECURE_ENV
from kinopush.scenario import Scenario
from kinopush.tasks import task_from_scenario

log = logging.getLogger("kinopush.launcher")
#: the plant's running status in real time carries its deadline misses so far (progress line)
_MISSES = re.compile(r"deadline misses (\d+)")
SERVICES = ("planner", "controller", "mapper", "plant")


class RunFailed(RuntimeError):
    """A run that could not finish. ``code``: a key of kinopush.verdict.EXIT_CODES
    ("service_failed", "did_not_join", "interrupted"); ``service``: the culprit, if any;
    ``signum``: the signal that interrupted it; ``summary``: the summary written."""

    def __init__(self, message: str, *, service: str | None, code: str = "service_failed",
                 signum: int | None = None):
        super().__init__(message)
        self.service = service
        self.code = code
        self.signum = signum
        self.summary: dict | None = None


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def service_command(name: str, *, scenario_path: Path, endpoint: str, run: str,
                    secure: bool = False) -> list[str]:
    cmd = [sys.executable, "-m", "kinopush.cli", "service", name, "--scenario", str(scenario_path),
           "--connect", endpoint, "--run", run]
    # secure: through the router only (peer-to-peer links would bypass its access control)
    return cmd + ["--zenoh-mode", "client"] if secure else cmd


def run_multiprocess(sc: Scenario, *, run_dir: Path, endpoint: str | None = None,
                     on_start=None, spawn: bool = True, connect: str | None = None,
                     secure: Path | None = None, progress=None) -> dict:
    """Run ``sc`` through four processes; returns the judged summary dict (``ok``, ``reasons``;
    raises RunFailed, with the summary written, when the run could not finish).

    ``spawn=False, connect=EP``: supervise services started elsewhere (other terminals,
    containers) through the router at ``EP``: publish the task, record, wait for the end.
    ``secure``: a credentials directory (kinopush.security): the router authenticates every
    session and enforces the manifest's publishers; the services log in with their own keys.
    ``progress``: a :class:`kinopush.progress.RunProgress` shown while the run goes.
    SIGINT and SIGTERM end the run cleanly (services stopped, recording finished, summary
    marked not ok) when this runs in the main thread.
    """
    from kinopush.security import client_config, router_config
    from kinopush.summary import summarize_states
    from kinopush.tasks import uses_pose_plan
    from kinopush.transport import ZenohTransport
    from kinopush.verdict import Reason, apply, judge

    man = load_manifest()
    run = sc.run.name
    run_dir = Path(run_dir)
    if connect:
        endpoint = connect
        sup = ZenohTransport(connect=[connect],
                             extra=client_config(secure, "supervisor") if secure else None)
    else:
        endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
        sup = ZenohTransport(mode="router", listen=[endpoint],
                             extra=router_config(secure) if secure else None)
    rec = Recorder.create(run_dir, scenario=sc, metadata={
        "runner": "multiprocess", "endpoint": endpoint, "secure": bool(secure)})
    scenario_path = run_dir / "scenario.toml"
    states, diags = [], []
    plant_status: dict = {}
    statuses: dict[str, object] = {}
    got_plan: dict = {}
    done = threading.Event()
    task = task_from_scenario(sc)
    task_payload = task.encode()
    plan_needed = uses_pose_plan(task)
    task_key = man.expr("supervisor", "task", run=run)
    state_key = man.expr("plant", "state", run=run)
    diag_key = man.expr("plant", "diag", run=run)
    plan_key = man.expr("planner", "plan", run=run)

    def on_msg(key: str, payload: bytes):
        msg = rec.write(key, payload)  # checked: None = a bad frame (dropped, counted, logged)
        if msg is None:
            return
        if key == state_key:
            states.append(msg)
        elif key == diag_key:
            diags.append(msg)
        elif key == plan_key:
            if "plan" not in got_plan and plan_needed and not msg.ok:
                log.warning("planner: %s (the run goes on without the pushing pose; verdict: "
                            "infeasible plan)", msg.message)
            got_plan.setdefault("plan", msg)
        elif msg.TYPE.name == "ServiceStatus":
            prev = statuses.get(msg.service)
            if prev is None or prev.state not in (DONE, ERROR):  # the first final status wins
                statuses[msg.service] = msg
            if msg.service == "plant":
                m = _MISSES.search(msg.message)
                if m:
                    plant_status["misses"] = int(m.group(1))
                if "last" not in plant_status or plant_status["last"].state not in (DONE, ERROR):
                    plant_status["last"] = msg
                if msg.state in (DONE, ERROR):
                    done.set()

    sup.subscribe(f"kinopush/{run}/**", on_msg)
    alive: dict[str, bool] = {}
    sup.watch_alive(man.liveliness.format(run=run, service="*"),
                    lambda k, up: alive.__setitem__(k.rsplit("/", 1)[-1], up))
    seen_runs: dict[str, set] = {}

    def on_any_alive(k: str, up: bool):  # every run id seen: names a run-id mismatch
        if up:
            seen_runs.setdefault(k.split("/")[1], set()).add(k.rsplit("/", 1)[-1])
    sup.watch_alive(man.liveliness.format(run="*", service="*"), on_any_alive)
    sup.serve_latched(task_key, lambda: task_payload)
    sup.declare_alive(man.alive_expr("supervisor", run=run))

    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    # Five processes share the cores: BLAS worker threads would only spin against each other
    # (the MPC's small dense products went from 0.4 ms to 14 ms with OpenBLAS threads on).
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    if secure:
        env[SECURE_ENV] = str(Path(secure).resolve())
    procs: dict[str, subprocess.Popen] = {}
    logs = {}
    error: RunFailed | None = None
    t_wall0 = time.perf_counter()
    t_start = None
    stop = StopSignals(on_signal=done.set)
    with stop:
        try:
            for name in SERVICES if spawn else ():
                logs[name] = open(run_dir / f"{name}.log", "wb")
                procs[name] = subprocess.Popen(
                    service_command(name, scenario_path=scenario_path, endpoint=endpoint, run=run,
                                    secure=bool(secure)),
                    stdout=logs[name], stderr=subprocess.STDOUT, env=env, start_new_session=True)
            if on_start is not None:
                on_start(procs)
            deadline = time.monotonic() + sc.run.startup_timeout
            task_sent = False
            t_shown = 0.0
            log.info("router at %s; waiting for %s", endpoint, ", ".join(SERVICES))
            while not done.is_set():
                for name, p in procs.items():
                    rc = p.poll()
                    if rc is not None:
                        raise RunFailed(f"service '{name}' exited with code {rc} before the run ended "
                                        f"(log: {run_dir / (name + '.log')})", service=name)
                if not task_sent and all(alive.get(s) for s in SERVICES):
                    sup.publish(task_key, task_payload)
                    task_sent = True
                    t_start = time.perf_counter()
                    log.info("all services alive: task published")
                    if progress is not None:
                        progress.start()
                if not task_sent and time.monotonic() > deadline:
                    missing = [s for s in SERVICES if not alive.get(s)]
                    raise RunFailed(f"services did not join run '{run}' within {sc.run.startup_timeout} s: "
                                    f"{', '.join(missing)}" + other_runs_text(seen_runs, run, SERVICES),
                                    service=missing[0] if missing else None, code="did_not_join")
                done.wait(0.02)
                if progress is not None and states and time.monotonic() - t_shown > 0.25:
                    t_shown = time.monotonic()
                    progress.update(states[-1], misses=plant_status.get("misses"))
            if stop.signum is not None:
                raise RunFailed(stop.describe(), service=None, code="interrupted", signum=stop.signum)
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
        except KeyboardInterrupt:  # not in the main thread: no handler of ours
            error = RunFailed("interrupted (Ctrl-C)", service=None, code="interrupted",
                              signum=signal.SIGINT)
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
            if progress is not None:
                if states:
                    progress.update(states[-1], misses=plant_status.get("misses"))
                progress.close()
            wall = time.perf_counter() - (t_start or t_wall0)
            sup.close()
            # a state re-sent at start-up (subscription race) is recorded twice: keep one per tick
            states[:] = sorted({s.tick: s for s in states}.values(), key=lambda s: s.tick)
            diags[:] = sorted({d.tick: d for d in diags}.values(), key=lambda d: d.tick)
            extra = {"runner": "multiprocess", "endpoint": endpoint, "secure": bool(secure),
                     "services": {n: {"exit_code": p.returncode} for n, p in procs.items()},
                     "error": str(error) if error else None,
                     "failed_service": error.service if error else None,
                     # bad frames dropped by each service (its last status) and the recorder
                     "dropped": {**{n: int(s.dropped) for n, s in sorted(statuses.items())},
                                 "recorder": sum(rec.dropped.values())},
                     "recorder_dropped_by_key": dict(rec.dropped)}
            st = plant_status.get("last")
            if st is not None and st.state == DONE:
                try:
                    pstats = json.loads(st.message)
                    extra["deadline_misses"] = pstats.get("deadline_misses")
                    extra["plant_cmd_wait_ms"] = pstats.get("cmd_wait_ms")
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
            summary["service_states"] = {n: STATE_NAMES[s.state] for n, s in statuses.items()}
            failure = []
            if error is not None:
                failure = [Reason.of(error.code, str(error), exit_code=128 + error.signum
                                     if error.signum else None)]
            apply(summary, judge(summary, plan=got_plan.get("plan"), plan_needed=plan_needed,
                                 extra=failure))
            rec.close(summary=summary)
    if error is not None:
        error.summary = summary
        raise error
    return summary

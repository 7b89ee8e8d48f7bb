"""`kinopush run`: the multi-process co-simulation on loopback.

Starts one Zenoh router (a Python session in router mode: no zenohd needed) and the four
services as separate OS processes, each a Zenoh client of it, started with the same command a
user would type (``kinopush service NAME --connect ... --run ID``: no scenario file, the
services build themselves from the run description on the wire). This process is the
*supervisor*: it publishes the run description (Task + RunSpec, latched), records every key to
MCAP, and ends the run when the plant reports done, or at once when a service fails or leaves
(naming it) or on Ctrl-C.
"""
from __future__ import annotations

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
from kinopush.protocol import DecodeError, decode, load_manifest, message_types, peek_tick
from kinopush.recording import Recorder
from kinopush.scenario import Scenario

log = logging.getLogger("kinopush.launcher")
SERVICES = ("planner", "controller", "mapper", "plant")


class RunFailed(RuntimeError):
    def __init__(self, message: str, *, service: str | None):
        super().__init__(message)
        self.service = service


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def service_command(name: str, *, endpoint: str, run: str) -> list[str]:
    """The command that starts one service for one run: no scenario file, the wire has it all."""
    return [sys.executable, "-m", "kinopush.cli", "service", name, "--connect", endpoint, "--run", run,
            "--once"]


def open_router(endpoint: str | None, *, fallback: bool):
    """(router transport, endpoint): a router session listening on ``endpoint`` (a free
    loopback port if None). ``fallback``: if ``endpoint`` is taken, use a free port instead."""
    from kinopush.transport import ZenohTransport

    if endpoint is not None:
        try:
            return ZenohTransport(mode="router", listen=[endpoint]), endpoint
        except Exception as exc:  # zenoh.ZError: the port is taken
            if not fallback:
                raise RunFailed(f"cannot listen on {endpoint}: {exc}", service=None) from None
            log.warning("%s is taken (%s): using a free port", endpoint, str(exc).split(" at ")[0])
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    return ZenohTransport(mode="router", listen=[endpoint]), endpoint


def run_multiprocess(sc: Scenario, *, run_dir: Path, endpoint: str | None = None,
                     on_start=None, spawn: bool = True, connect: str | None = None,
                     on_router=None, endpoint_fallback: bool = False) -> dict:
    """Run ``sc`` through four processes; returns the summary dict (raises RunFailed).

    The router listens on ``endpoint`` (default: a free loopback port; ``endpoint_fallback``: a
    free port if ``endpoint`` is taken); ``on_router(endpoint)`` is called once it listens.
    ``spawn=False, connect=EP``: supervise services started elsewhere (other terminals,
    containers, long-lived ``kinopush service`` processes) through the router at ``EP``.

    The run ends when the plant reports done; it fails, naming the service, when a service
    reports an error, when a participant's liveliness token disappears before the plant's
    "done", when a spawned process exits early, or on Ctrl-C. Either way the supervisor then
    publishes its own final status, on which every service leaves the run.
    """
    from kinopush.runspec import new_session, wire_messages
    from kinopush.summary import summarize_states
    from kinopush.transport import ZenohTransport

    man = load_manifest()
    T = message_types()
    run = sc.run.name
    run_dir = Path(run_dir)
    rec = Recorder.create(run_dir, scenario=sc)
    if connect:
        endpoint = connect
        sup = ZenohTransport(connect=[connect])
    else:
        try:
            sup, endpoint = open_router(endpoint, fallback=endpoint_fallback)
        except RunFailed:
            rec.close()
            raise
    if on_router is not None:
        on_router(endpoint)
    dt = sc.plant.dt
    states, diags = [], []
    plant_status: dict = {}
    statuses: dict[str, object] = {}
    done = threading.Event()  # the plant's final status came
    wake = threading.Event()  # something the main loop must look at

    state_key = man.expr("plant", "state", run=run)
    diag_key = man.expr("plant", "diag", run=run)
    status_pat = man.expr("plant", "status", run=run).rsplit("/", 2)[0]

    def on_msg(key: str, payload: bytes):
        # Hot path (2 kHz): no full decode except for status messages.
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
                if msg.state == ERROR:
                    wake.set()
                if msg.service == "plant":
                    if "last" not in plant_status or plant_status["last"].state not in (DONE, ERROR):
                        plant_status["last"] = msg
                    if msg.state in (DONE, ERROR):
                        done.set()
                        wake.set()
            rec.write(key, payload, sim_time_s=plant_status.get("t", 0.0))
            return
        rec.write(key, payload, sim_time_s=tick * dt)
        if key == state_key:
            states.append(payload)
            plant_status["t"] = tick * dt
        elif key == diag_key:
            diags.append(payload)

    sup.subscribe(f"kinopush/{run}/**", on_msg)
    alive: dict[str, bool] = {}
    lost: list[str] = []

    def on_alive(k: str, up: bool):
        svc = k.rsplit("/", 1)[-1]
        if alive.get(svc) and not up:
            lost.append(svc)
            wake.set()
        alive[svc] = up
    sup.watch_alive(man.liveliness.format(run=run, service="*"), on_alive)
    task, spec = wire_messages(sc, session=new_session())
    task_payload, spec_payload = task.encode(), spec.encode()
    task_key, spec_key = man.expr("supervisor", "task", run=run), man.expr("supervisor", "run", run=run)
    sup.serve_latched(spec_key, lambda: spec_payload)
    sup.serve_latched(task_key, lambda: task_payload)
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
    t_start = t_done = None

    def final_status(state: int, message: str) -> None:
        msg = T["ServiceStatus"].make(service="supervisor", state=state, message=message,
                                      tick=int(round(plant_status.get("t", 0.0) / dt)))
        try:
            sup.publish(man.expr("supervisor", "status", run=run), msg.encode())
        except Exception:  # best effort: the services also leave when our token goes
            log.exception("supervisor status publish failed")

    try:
        for name in SERVICES if spawn else ():
            logs[name] = open(run_dir / f"{name}.log", "wb")
            procs[name] = subprocess.Popen(
                service_command(name, endpoint=endpoint, run=run),
                stdout=logs[name], stderr=subprocess.STDOUT, env=env, start_new_session=True)
        if on_start is not None:
            on_start(procs)
        deadline = time.monotonic() + sc.run.startup_timeout
        task_sent = False
        while not done.is_set():
            wake.clear()
            for name, p in procs.items():
                rc = p.poll()
                if rc is not None:
                    raise RunFailed(f"service '{name}' exited with code {rc} before the run ended "
                                    f"(log: {run_dir / (name + '.log')})", service=name)
            for name, st in list(statuses.items()):
                if st.state == ERROR and name != "plant":
                    culprit = _culprit(st.message, default=name)
                    raise RunFailed(f"{name} failed: {st.message}", service=culprit)
            if task_sent and lost and not done.wait(0.2):  # (its "done" may be on the way)
                svc = lost[0]
                raise RunFailed(f"{svc} left the run without 'done' (its liveliness token "
                                f"disappeared: the process died or disconnected)", service=svc)
            if not task_sent and all(alive.get(s) for s in SERVICES):
                lost.clear()  # a token lost before every service joined was a stale one
                for key, payload in ((spec_key, spec_payload), (task_key, task_payload)):
                    sup.publish(key, payload)
                    rec.write(key, payload, sim_time_s=0.0)
                task_sent = True
                t_start = time.perf_counter()
            if not task_sent and time.monotonic() > deadline:
                missing = [s for s in SERVICES if not alive.get(s)]
                raise RunFailed(f"services did not join run '{run}' within {sc.run.startup_timeout} s: "
                                f"{', '.join(missing)}", service=missing[0] if missing else None)
            wake.wait(0.02)
        t_done = time.perf_counter()
        st = plant_status.get("last")
        if st is not None and st.state == ERROR:
            raise RunFailed(f"plant stopped the run: {st.message}", service=_culprit(st.message, default="plant"))
        # normal end: the services leave on the plant's "done" (processes exit, tokens go)
        t_end = time.monotonic() + 5.0
        for name, p in procs.items():
            try:
                p.wait(timeout=max(0.1, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.terminate()
        while any(alive.get(s) for s in SERVICES) and time.monotonic() < t_end:
            wake.wait(0.02)
            wake.clear()
        final_status(DONE, "done")
    except KeyboardInterrupt:
        error = RunFailed("interrupted (Ctrl-C)", service=None)
    except RunFailed as exc:
        error = exc
    finally:
        if error is not None:
            final_status(ERROR, f"{error.service or 'supervisor'}: {error}")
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
        wall = (t_done or time.perf_counter()) - (t_start or t_wall0)
        sup.close()
        # a state re-sent at start-up (subscription race) is recorded twice: keep one per tick
        states[:] = sorted({s.tick: s for s in map(decode, states)}.values(), key=lambda s: s.tick)
        diags[:] = sorted({d.tick: d for d in map(decode, diags)}.values(), key=lambda d: d.tick)
        extra = {"runner": "multiprocess", "endpoint": endpoint,
                 "services": {n: {"exit_code": p.returncode} for n, p in procs.items()},
                 "error": str(error) if error else None,
                 "failed_service": error.service if error else None}
        extra.update(_status_figures(statuses))
        summary = summarize_states(states, diags, scenario=sc, wall_s=wall, extra=extra)
        summary["service_states"] = {n: STATE_NAMES[s.state] for n, s in statuses.items()}
        rec.close(summary=summary)
    if error is not None:
        raise error
    return summary


def _culprit(message: str, *, default: str) -> str:
    """The service an error status blames: its message starts with ``NAME:``."""
    head = message.split(":", 1)[0].strip()
    return head if head in (*SERVICES, "supervisor") else default


def _status_figures(statuses: dict) -> dict:
    """Summary figures from the services' final ServiceStatus (typed fields)."""
    out: dict = {}
    dropped = {n: int(s.dropped) for n, s in statuses.items() if n in SERVICES}
    out["dropped_by_service"] = dropped
    out["dropped_messages"] = sum(dropped.values())
    st = statuses.get("plant")
    if st is not None and st.state == DONE:
        out["deadline_misses"] = int(st.deadline_misses)
        if st.steps:
            out["plant_cmd_wait_ms"] = {"median": st.wait_median_s * 1e3, "p99": st.wait_p99_s * 1e3}
    for name in ("mapper", "controller", "planner"):
        s = statuses.get(name)
        if s is not None and s.state == DONE and s.steps:
            out[f"{name}_compute_ms"] = {"median_ms": s.compute_median_s * 1e3,
                                         "p99_ms": s.compute_p99_s * 1e3, "n": int(s.steps)}
    w, c = out.get("plant_cmd_wait_ms"), out.get("mapper_compute_ms")
    if w and c:
        out["transport_overhead_ms"] = {"median": w["median"] - c["median_ms"],
                                        "p99": w["p99"] - c["median_ms"]}
    return out

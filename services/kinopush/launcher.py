"""`kinopush run`: the multi-process co-simulation on loopback.

Starts one Zenoh router (a Python session in router mode: no zenohd needed) and the four
services as separate OS processes, each a Zenoh client of it, started with the same command a
user would type (``kinopush service NAME --connect ... --run ID``: no scenario file, the
services build themselves from the run description on the wire). This process is the
*supervisor*: it publishes the run description (Task + RunSpec, latched), records every valid
frame to MCAP, and ends the run when the plant reports done, or at once when a service fails or
leaves (naming it) or on SIGINT/SIGTERM; the summary it writes carries the verdict
(kinopush.verdict).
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

from kinopush.node import DONE, ERROR, STATE_NAMES, FrameLog, other_runs_text
from kinopush.protocol import DecodeError, decode, load_manifest, message_types, peek_schema, unpack_frames
from kinopush.recording import Recorder, StopSignals
from kinopush.scenario import Scenario
from kinopush.sched import supervisor_lockstep_scheduling
from kinopush.security import SECURE_ENV

log = logging.getLogger("kinopush.launcher")
SERVICES = ("planner", "controller", "mapper", "plant")
#: s between the recorder's batches; messages it can hold (a lockstep plant waits when full)
RECORD_PERIOD = 0.01
RECORD_QUEUE = 1 << 16
#: nice increment of the recorder thread (Linux: per thread)
RECORDER_NICE = 5
#: s, how long a service that exited with code 0 may precede the plant's final status
EXIT_GRACE = 2.0
#: s, the same for a service whose liveliness token went: the plant publishes its final status
#: before it drops its token, so what is left to wait for is a frame in flight
LOST_GRACE = 0.5
FRAME_LOG_EVERY = FrameLog.EVERY


def _lower_priority(inc: int) -> None:
    """Raise this thread's nice value by ``inc`` (Linux applies it per thread; elsewhere no-op)."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), os.getpriority(
            os.PRIO_PROCESS, threading.get_native_id()) + inc)
    except (OSError, AttributeError):
        pass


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


def service_command(name: str, *, endpoint: str, run: str, secure: bool = False) -> list[str]:
    """The command that starts one service for one run: no scenario file, the wire has it all."""
    cmd = [sys.executable, "-m", "kinopush.cli", "service", name, "--connect", endpoint, "--run", run,
           "--once"]
    # secure: through the router only (peer-to-peer links would bypass its access control)
    return cmd + ["--zenoh-mode", "client"] if secure else cmd


def open_router(endpoint: str | None, *, fallback: bool, extra: dict | None = None):
    """(router transport, endpoint): a router session listening on ``endpoint`` (a free
    loopback port if None). ``fallback``: if ``endpoint`` is taken, use a free port instead
    (else the TransportError "cannot listen on ..." goes up: exit 7)."""
    from kinopush.transport import TransportError, ZenohTransport

    if endpoint is not None:
        try:
            return ZenohTransport(mode="router", listen=[endpoint], extra=extra), endpoint
        except TransportError as exc:
            if not fallback or exc.kind != "listen":
                raise
            log.warning("%s: using a free port", exc)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    return ZenohTransport(mode="router", listen=[endpoint], extra=extra), endpoint


def run_multiprocess(sc: Scenario, *, run_dir: Path, endpoint: str | None = None,
                     on_start=None, spawn: bool = True, connect: str | None = None,
                     on_router=None, endpoint_fallback: bool = False,
                     secure: Path | None = None, progress=None) -> dict:
    """Run ``sc`` through four processes; returns the judged summary dict (``ok``, ``reasons``;
    raises RunFailed, with the summary written, when the run could not finish).

    The router listens on ``endpoint`` (default: a free loopback port; ``endpoint_fallback``: a
    free port if ``endpoint`` is taken); ``on_router(endpoint)`` is called once it listens.
    ``spawn=False, connect=EP``: supervise services started elsewhere (other terminals,
    containers, long-lived ``kinopush service`` processes) through the router at ``EP``.
    ``secure``: a credentials directory (kinopush.security): the router authenticates every
    session and enforces the manifest's publishers; the services log in with their own keys.

    The run ends when the plant reports done; it fails, naming the service, when a service
    reports an error, when a participant's liveliness token disappears before the plant's
    "done", when a spawned process exits early, or on SIGINT/SIGTERM (when this runs in the
    main thread: services stopped, recording finished, summary marked not ok). Either way the
    supervisor then publishes its own final status, on which every service leaves the run.
    ``progress``: a :class:`kinopush.progress.RunProgress` shown while the run goes.
    """
    from kinopush.runspec import new_session, wire_messages
    from kinopush.security import client_config, router_config
    from kinopush.summary import summarize_states
    from kinopush.tasks import uses_pose_plan
    from kinopush.transport import ZenohTransport
    from kinopush.verdict import Reason, apply, judge

    man = load_manifest()
    T = message_types()
    run = sc.run.name
    run_dir = Path(run_dir)
    if connect:
        endpoint = connect
        sup = ZenohTransport(connect=[connect],
                             extra=client_config(secure, "supervisor") if secure else None)
    else:
        sup, endpoint = open_router(endpoint, fallback=endpoint_fallback,
                                    extra=router_config(secure) if secure else None)
    if on_router is not None:
        on_router(endpoint)
    rec = Recorder.create(run_dir, scenario=sc, metadata={
        "runner": "multiprocess", "endpoint": endpoint, "secure": bool(secure)})
    states, diags = [], []
    plant_status: dict = {}
    statuses: dict[str, object] = {}
    got_plan: dict = {}
    done = threading.Event()  # the plant's final status came (or a signal)
    wake = threading.Event()  # something the main loop must look at
    task, spec = wire_messages(sc, session=new_session())
    task_payload, spec_payload = task.encode(), spec.encode()
    plan_needed = uses_pose_plan(task)
    realtime = sc.run.timing != "lockstep"
    task_key, spec_key = man.expr("supervisor", "task", run=run), man.expr("supervisor", "run", run=run)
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
            if msg.state == ERROR:
                wake.set()
            if msg.service == "plant":
                if realtime:   # the plant's typed count so far (progress line); none in lockstep
                    plant_status["misses"] = int(msg.deadline_misses)
                if "last" not in plant_status or plant_status["last"].state not in (DONE, ERROR):
                    plant_status["last"] = msg
                if msg.state in (DONE, ERROR):
                    done.set()
                    wake.set()

    # The recorder is off the critical path: the frames of the 1 kHz keys come in FrameLogs
    # (bundles, 100 Hz; see the manifest's recorded_in), Zenoh queues the samples (Rust channels:
    # no Python runs per message on the network thread) and a thread takes them in batches
    # RECORD_PERIOD s apart, at a lower CPU priority. A 1 kHz key is also subscribed until its
    # publisher's first FrameLog comes (then its frames there are dropped: the FrameLog has them
    # all); a publisher that sends none (a third-party plant) is recorded from the key itself.
    channels = {k.expr(run): sup.channel(k.expr(run), capacity=RECORD_QUEUE) for k in man.recorded_keys()}
    frame_logs = {k.expr(run): k.key for k in man.recorded_keys() if k.type == "FrameLog"}
    log_keys: dict[tuple[str, str], str] = {}
    #: log key -> its keys' direct channels and the frames they brought while undecided;
    #: None once the FrameLog came (bundled), "direct" once decided without one
    direct: dict[str, object] = {}
    for lk, tmpl in frame_logs.items():
        keys = [k.expr(run) for k in man.keys if k.recorded_in == tmpl and k.recorded]
        direct[lk] = {"chs": {k: sup.channel(k, capacity=RECORD_QUEUE) for k in keys}, "held": []}

    def on_log(key: str, payload: bytes):
        try:
            frames = unpack_frames(decode(payload, expected="FrameLog").frames)
        except DecodeError as exc:
            rec.drop(key, str(exc))
            return
        d = direct.get(key)
        if isinstance(d, dict):  # the first FrameLog: its keys are recorded from it alone
            for ch in d["chs"].values():
                ch.close()
            direct[key] = None
        for f in frames:
            try:
                t = peek_schema(f)[0].removeprefix("kinopush.")
                k = log_keys.get((key, t))
                if k is None:
                    k = log_keys[(key, t)] = man.logged_key(frame_logs[key], t).expr(run)
            except (DecodeError, KeyError) as exc:
                rec.drop(key, f"a frame that belongs to no key: {exc}")
                continue
            on_msg(k, f)

    def drain_direct(final: bool):
        for lk, d in direct.items():
            if d is None:
                continue
            chs = d["chs"] if isinstance(d, dict) else direct_chs[lk]
            for ch in chs.values():
                while (item := ch.try_recv_keyed()) is not None:
                    (d["held"].append(item) if isinstance(d, dict) else on_msg(*item))
            # no FrameLog after this many frames (ours sends one every 10), or at the end:
            # this publisher sends none, record its keys themselves
            if isinstance(d, dict) and (len(d["held"]) > 10 * FRAME_LOG_EVERY or final):
                if not final or d["held"]:
                    log.info("recorder: no FrameLog on %s: recording its keys directly", lk)
                direct_chs[lk] = d["chs"]
                direct[lk] = "direct"
                for item in d["held"]:
                    on_msg(*item)

    direct_chs: dict[str, dict] = {}

    drain_lock = threading.Lock()  # the recorder thread, or the main loop when a process exited

    def record_drain(final: bool = False):
        with drain_lock:
            for key, ch in channels.items():
                while (item := ch.try_recv_keyed()) is not None:
                    (on_log if key in frame_logs else on_msg)(*item)
            drain_direct(final)

    def final_status_came(grace: float = EXIT_GRACE) -> bool:
        """A service process exited with code 0, or a service's liveliness token went: the
        plant's final status may still be queued for the (niced, periodic) recorder thread, or
        in flight. Take in what came, here, until it is there or ``grace`` s passed."""
        t_end = time.monotonic() + grace
        while True:
            record_drain()
            if done.is_set() or time.monotonic() > t_end:
                return done.is_set()
            done.wait(max(0.0, min(RECORD_PERIOD, t_end - time.monotonic())))

    rec_stop = threading.Event()

    def record_loop():
        _lower_priority(RECORDER_NICE)
        while not rec_stop.is_set():
            record_drain()
            rec_stop.wait(RECORD_PERIOD)

    recorder = threading.Thread(target=record_loop, name="recorder", daemon=True)
    recorder.start()
    alive: dict[str, bool] = {}
    lost: list[str] = []

    def on_alive(k: str, up: bool):
        svc = k.rsplit("/", 1)[-1]
        if alive.get(svc) and not up:
            lost.append(svc)
            wake.set()
        alive[svc] = up
    sup.watch_alive(man.liveliness.format(run=run, service="*"), on_alive)
    seen_runs: dict[str, set] = {}

    def on_any_alive(k: str, up: bool):  # every run id seen: names a run-id mismatch
        if up:
            seen_runs.setdefault(k.split("/")[1], set()).add(k.rsplit("/", 1)[-1])
    sup.watch_alive(man.liveliness.format(run="*", service="*"), on_any_alive)
    sup.watch_alive(man.waiting_expr("*", run="*"), on_any_alive)  # services pinned to a run id
    sup.serve_latched(spec_key, lambda: spec_payload)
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
    t_start = t_done = None

    def final_status(state: int, message: str) -> None:
        tick = states[-1].tick if states else 0
        msg = T["ServiceStatus"].make(service="supervisor", state=state, message=message, tick=tick)
        try:
            sup.publish(man.expr("supervisor", "status", run=run), msg.encode())
        except Exception:  # best effort: the services also leave when our token goes
            log.exception("supervisor status publish failed")

    stop = StopSignals(on_signal=lambda: (done.set(), wake.set()))
    restore_sched = lambda: None  # noqa: E731
    with stop:
        try:
            if sc.run.timing == "lockstep":  # below the services, above the rest (kinopush.sched)
                what, restore_sched = supervisor_lockstep_scheduling()
                log.info("supervisor scheduling: %s", what)
            for name in SERVICES if spawn else ():
                logs[name] = open(run_dir / f"{name}.log", "wb")
                procs[name] = subprocess.Popen(
                    service_command(name, endpoint=endpoint, run=run, secure=bool(secure)),
                    stdout=logs[name], stderr=subprocess.STDOUT, env=env, start_new_session=True)
            if on_start is not None:
                on_start(procs)
            deadline = time.monotonic() + sc.run.startup_timeout
            task_sent = False
            t_shown = 0.0
            log.info("router at %s; waiting for %s", endpoint, ", ".join(SERVICES))
            while not done.is_set():
                wake.clear()
                for name, p in procs.items():
                    rc = p.poll()
                    if rc is not None and not (rc == 0 and final_status_came()):
                        raise RunFailed(f"service '{name}' exited with code {rc} before the run ended "
                                        f"(log: {run_dir / (name + '.log')})", service=name)
                for name, st in list(statuses.items()):
                    if st.state == ERROR and name != "plant":
                        culprit = _culprit(st.message, default=name)
                        raise RunFailed(f"{name} failed: {st.message}", service=culprit)
                # (its "done" may be queued behind the recorder's backlog, or on the way)
                if task_sent and lost and not final_status_came(LOST_GRACE):
                    svc = lost[0]
                    raise RunFailed(f"{svc} left the run without 'done' (its liveliness token "
                                    f"disappeared: the process died or disconnected)", service=svc)
                if not task_sent and all(alive.get(s) for s in SERVICES):
                    lost.clear()  # a token lost before every service joined was a stale one
                    # (recorded through our own subscription, like every key of the run)
                    sup.publish(spec_key, spec_payload)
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
                wake.wait(0.02)
                if progress is not None and states and time.monotonic() - t_shown > 0.25:
                    t_shown = time.monotonic()
                    progress.update(states[-1], misses=plant_status.get("misses"))
            t_done = time.perf_counter()
            if stop.signum is not None:
                raise RunFailed(stop.describe(), service=None, code="interrupted", signum=stop.signum)
            st = plant_status.get("last")
            if st is not None and st.state == ERROR:
                raise RunFailed(f"plant stopped the run: {st.message}",
                                service=_culprit(st.message, default="plant"))
            # normal end: the services leave on the plant's "done" (processes exit, tokens go)
            t_end = time.monotonic() + 5.0
            for name, p in procs.items():
                try:
                    p.wait(timeout=max(0.1, t_end - time.monotonic()))
                except subprocess.TimeoutExpired:
                    p.terminate()
            while any(alive.get(s) for s in SERVICES) and time.monotonic() < t_end \
                    and stop.signum is None:
                wake.wait(0.02)
                wake.clear()
            final_status(DONE, "done")
        except KeyboardInterrupt:  # not in the main thread: no handler of ours
            error = RunFailed("interrupted (Ctrl-C)", service=None, code="interrupted",
                              signum=signal.SIGINT)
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
            if progress is not None:
                if states:
                    progress.update(states[-1], misses=plant_status.get("misses"))
                progress.close()
            wall = (t_done or time.perf_counter()) - (t_start or t_wall0)
            rec_stop.set()
            recorder.join()
            record_drain(final=True)  # what is left, at the supervisor's priority: nothing left behind
            sup.close()
            restore_sched()
            # a state re-sent at start-up (subscription race) is recorded twice: keep one per tick
            states[:] = sorted({s.tick: s for s in states}.values(), key=lambda s: s.tick)
            diags[:] = sorted({d.tick: d for d in diags}.values(), key=lambda d: d.tick)
            extra = {"runner": "multiprocess", "endpoint": endpoint, "secure": bool(secure),
                     "services": {n: {"exit_code": p.returncode} for n, p in procs.items()},
                     "error": str(error) if error else None,
                     "failed_service": error.service if error else None,
                     # bad frames dropped by each service (its last status) and the recorder
                     "dropped": {**{n: int(s.dropped) for n, s in sorted(statuses.items())
                                    if n in SERVICES},
                                 "recorder": sum(rec.dropped.values())},
                     "recorder_dropped_by_key": dict(rec.dropped)}
            extra.update(_status_figures(statuses, lockstep=sc.run.timing == "lockstep"))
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


def _culprit(message: str, *, default: str) -> str:
    """The service an error status blames: its message starts with ``NAME:``."""
    head = message.split(":", 1)[0].strip()
    return head if head in (*SERVICES, "supervisor") else default


def _status_figures(statuses: dict, *, lockstep: bool) -> dict:
    """Summary figures from the services' final ServiceStatus (typed fields; the dropped
    counts are in ``dropped``). The transport overhead only in lockstep (in real time the
    plant does not wait for the command: it latches it at a fixed time)."""
    out: dict = {}
    st = statuses.get("plant")
    if st is not None and st.state == DONE:
        out["deadline_misses"] = int(st.deadline_misses)
        out["late_commands"], out["overruns"] = int(st.late_commands), int(st.overruns)
        if st.loop_s:
            out["plant_loop_s"] = float(st.loop_s)
        if st.steps:
            out["plant_cmd_wait_ms"] = {"median": st.wait_median_s * 1e3, "p99": st.wait_p99_s * 1e3}
    for name in ("mapper", "controller", "planner"):
        s = statuses.get(name)
        if s is not None and s.state == DONE and s.steps:
            out[f"{name}_compute_ms"] = {"median_ms": s.compute_median_s * 1e3,
                                         "p99_ms": s.compute_p99_s * 1e3, "n": int(s.steps)}
    w, c = out.get("plant_cmd_wait_ms"), out.get("mapper_compute_ms")
    if w and c and lockstep:
        out["transport_overhead_ms"] = {"median": w["median"] - c["median_ms"],
                                        "p99": w["p99"] - c["median_ms"]}
    return out

"""Plant service wiring: PlantCore <-> Zenoh keys (plant/state, plant/diag <- mapper/joint_cmd).

The plant is built from the run description on the wire (supervisor/run + supervisor/task).
Lockstep (default): publish state k, wait for the command the coupling prescribes (Gauss-Seidel:
the one computed from state k; Jacobi: from state k-1), step. Reproducible to the bit.
Real time: tick k starts at wall time t0 + k dt; the plant applies the command the coupling
prescribes if it has arrived by the latch time, 0.8 dt after state k went out (Gauss-Seidel: the
mapper's answer to state k; Jacobi: to state k-1, so the mapper had 1.8 dt), else holds the
newest earlier one and counts the tick as missed. It sleeps between ticks (no busy wait).
"""
from __future__ import annotations

import ctypes
import time

import numpy as np

from kinopush.coupling import command_tick, first_wrench_tick
from kinopush.node import (DONE, ERROR, READY, RUNNING, FrameLog, NodeContext, ServiceError,
                           no_gc_pauses, timing_stats)
from kinopush.plant.core import PlantCore, validate_command
from kinopush.plant.friction import friction_model_for
from kinopush.runspec import initial_qpos_from_wire
from kinopush.scenario import Scenario, ScenarioError
from kinopush.ticktrace import TickTrace, clock

#: The plant starts ticking when these are alive (the supervisor publishes the task and records).
REQUIRED = ("mapper", "controller", "planner", "supervisor")
#: Real time: the latch time, as a fraction of the tick after its state went out (the rest is the
#: plant's step and publish).
RT_LATCH = 0.8


class _Outputs:
    """The plant's publications: state (and, at the controller's ticks, state_ctrl), diag, and
    the FrameLog that carries both to recorders."""

    def __init__(self, ctx: NodeContext, sc: Scenario):
        self.ctx = ctx
        self.dec = sc.decimation
        self.log = FrameLog(ctx)
        self._state_key = ctx.key("plant", "state")

    def state(self, msg, *, again: bool = False) -> None:
        if msg.tick % self.dec == 0:
            # the controller's ticks: the same frame on state_ctrl first. The mapper, waiting
            # for state k on this CPU, would run before the plant's second publication and delay
            # the controller's (the update is the longer path: the mapper waits for its wrench
            # when it takes longer than the wrench latency)
            payload = self.ctx.publish("state_ctrl", msg)
            self.ctx.t.publish(self._state_key, payload)
        else:
            payload = self.ctx.publish("state", msg)
        if not again:
            self.log.add(payload)

    def diag(self, msg) -> None:
        self.log.add(self.ctx.publish("diag", msg))


def run_plant(*, transport, run: str, expect: Scenario | None = None,
              core: PlantCore | None = None) -> dict:
    """Serve run ``run`` to its last tick. Returns the plant's statistics ({} if the run ended
    before it began); raises ServiceError. ``expect``: a scenario file to check the wire against."""
    ctx = NodeContext(service="plant", run=run, transport=transport)
    stats = {"deadline_misses": 0, "wait_s": [], "step_s": []}
    out = None
    try:
        joined = ctx.join_run(expect=expect)
        if joined is None:
            ctx.close()
            return {}
        sc, spec, _task = joined
        rt = sc.run.timing == "realtime"
        # lockstep needs every command in order; in real time the newest wins
        cmd_in = ctx.inbox("mapper", "joint_cmd", capacity=64 if rt else 1024, drop_oldest=rt,
                           validate=validate_command)
        if core is None:
            try:
                core = PlantCore(scenario=sc, friction_model=friction_model_for(sc),
                                 initial_qpos=initial_qpos_from_wire(spec))
            except (ScenarioError, ValueError) as exc:
                raise ServiceError(f"cannot build the plant for this run: {exc}", service="plant") from None
        out = _Outputs(ctx, sc)
        ctx.declare_alive()
        ctx.status(READY, "waiting for services")
        ctx.wait_alive(REQUIRED, timeout=sc.run.startup_timeout)
        r = core.reset()
        out.state(r.state)
        out.diag(r.diag)
        ctx.status(RUNNING, "running", tick=0)
        ctx.start_heartbeat()
        trace = TickTrace.from_env("plant")
        with no_gc_pauses():
            if rt:
                _realtime(ctx, out, core, sc, r, cmd_in, stats, trace)
            else:
                _lockstep(ctx, out, core, sc, r, cmd_in, stats, trace)
        if trace is not None:
            trace.save(ctx.log)
    except ServiceError as exc:
        if out is not None:
            out.log.flush()
        ctx.status(ERROR, f"{exc.service}: {exc}")
        ctx.stop.set()
        ctx.close()
        raise
    except BaseException as exc:
        if out is not None:
            out.log.flush()
        ctx.status(ERROR, f"plant: {type(exc).__name__}: {exc}")
        ctx.stop.set()
        ctx.close()
        raise
    ctx.stats.update(deadline_misses=stats["deadline_misses"], steps=len(stats["step_s"]),
                     late_commands=stats.get("late_commands", 0), overruns=stats.get("overruns", 0),
                     loop_s=stats.get("loop_s", 0.0),
                     **timing_stats(stats.pop("wait_s"), "wait"),
                     **timing_stats(stats.pop("step_s"), "compute"))
    stats["dropped"] = ctx.dropped
    out.log.flush()
    ctx.status(DONE, "done", tick=core.tick)
    ctx.stop.set()
    ctx.close()
    return stats


def _check_lost(ctx: NodeContext) -> None:
    if ctx.lost:
        svc = ctx.lost[0]
        raise ServiceError(f"{svc} lost liveliness (process died or disconnected)", service=svc)
    st = ctx.supervisor_status
    if st is not None:  # the supervisor ended the run (another service failed)
        raise ServiceError(f"the supervisor ended the run: {st.message}", service="supervisor")


def _wait_command(ctx, out, sc, r, cmd_in, k: int, need: int, *, first: int = 0):
    """The JointCommand of tick ``need`` (lockstep), re-publishing state 0 while tick 0 waits.
    Tick 0 and the first command that uses the controller's first wrench (``first``:
    ``coupling.first_wrench_tick``) may take the start-up time (the services joining; the MPC's
    set-up and first plan)."""
    limit = sc.run.startup_timeout if k == 0 or need == first else sc.run.timeout
    deadline = time.monotonic() + limit
    while True:
        cmd = cmd_in.wait_tick(need, min(0.25, limit), stop=ctx.interrupt)
        _check_lost(ctx)
        if cmd is not None:
            return cmd
        if time.monotonic() > deadline:
            missing = [s for s in REQUIRED if not ctx.alive.get(s)]
            who = missing[0] if missing else "mapper"
            raise ServiceError(f"no mapper/joint_cmd for tick {need} within {limit:.2f} s"
                               + (f"; not alive: {', '.join(missing)}" if missing else ""),
                               service=who)
        if k == 0:  # the first state may have raced a subscription: publish it again (idempotent)
            out.state(r.state, again=True)


def _lockstep(ctx, out, core, sc, r, cmd_in, stats, trace=None) -> None:
    coupling = sc.run.coupling
    first = first_wrench_tick(coupling, latency=sc.wrench_latency)
    waits, steps = stats["wait_s"], stats["step_s"]
    t_loop = None
    for k in range(sc.n_ticks):
        t_wait = clock()
        if k == 1:
            t_loop = t_wait
        need = command_tick(k, coupling)
        cmd = _wait_command(ctx, out, sc, r, cmd_in, k, need, first=first)
        t_step = clock()
        waits.append(t_step - t_wait)
        cmd_in.discard_upto(need)
        r = core.step_command(cmd)
        t_stepped = clock()
        steps.append(t_stepped - t_step)
        out.state(r.state)
        if r.diag is not None:
            out.diag(r.diag)
        if trace is not None:
            trace.add((k, cmd.tick, t_wait, t_step, t_stepped, t_stepped, clock()))
        if k % 1000 == 0:
            ctx.set_tick(k)
    if t_loop is not None:  # ticks 1..N-1: the steady state (tick 0 waits for the plan)
        stats["loop_s"] = time.perf_counter() - t_loop


def _timer_slack(ns: int) -> None:
    """Linux: this thread's timer slack (default 50 us: sleeps end up to that late)."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(29, ns, 0, 0, 0)  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        pass


def _sleep_until(t: float) -> None:
    left = t - time.perf_counter()
    if left > 0:
        time.sleep(left)


def _realtime(ctx, out, core, sc, r, cmd_in, stats, trace=None) -> None:
    dt = sc.plant.dt
    coupling = sc.run.coupling
    latch = RT_LATCH * dt
    _timer_slack(1000)
    # start-up: the first command (controller and mapper warm, the plan fetched) starts the clock
    cmd = _wait_command(ctx, out, sc, r, cmd_in, 0, 0)
    late = overrun = missed = 0
    lateness = []  # s, how late each state went out
    steps = stats["step_s"]
    t0 = time.perf_counter()
    for k in range(sc.n_ticks):
        t_wait = clock()
        miss = False
        if k:
            need = command_tick(k, coupling)
            got = cmd_in.wait_tick(need, 0.0)  # (Jacobi: usually here already, step at once)
            if got is None:
                _sleep_until(t0 + k * dt + latch)
                got = cmd_in.wait_tick(need, 0.0)
            if got is not None:
                cmd = got
            else:  # not in time: hold the newest command that did come (a motor driver holds too)
                late += 1
                miss = True
                newest = cmd_in.latest
                if newest is not None and newest.tick > cmd.tick:
                    cmd = newest
            cmd_in.discard_upto(need)
        t_step = clock()
        r = core.step_command(cmd)
        t_stepped = clock()
        steps.append(t_stepped - t_step)
        target = t0 + (k + 1) * dt
        if t_stepped > target + 0.5 * dt:
            overrun += 1  # the plant itself fell behind the wall clock
            miss = True
        else:
            _sleep_until(target)
        t_pub = clock()
        out.state(r.state)
        lateness.append(max(0.0, clock() - target))
        if r.diag is not None:
            out.diag(r.diag)
        if trace is not None:
            trace.add((k, cmd.tick, t_wait, t_step, t_stepped, t_pub, clock()))
        missed += miss
        _check_lost(ctx)
        if k % 1000 == 0:
            ctx.set_tick(k)
            # the misses so far on every status (heartbeat included): the supervisor's progress line
            ctx.stats["deadline_misses"] = missed
    stats["loop_s"] = time.perf_counter() - t0
    stats["late_commands"] = late
    stats["overruns"] = overrun
    stats["deadline_misses"] = missed
    a = np.asarray(lateness) * 1e3
    stats["state_lateness_ms"] = {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
                                  "max": float(a.max())}

"""Mapper service wiring: plant/state + controller/wrench (+ planner/plan) -> mapper/joint_cmd.

Built from the run description on the wire. Lockstep: for state k, wait for the wrench the
coupling and the wrench latency L prescribe (``coupling.wrench_tick``: the newest computed from a
state j with j + L <= k, Gauss-Seidel, or j + L < k, Jacobi; none before the first), answer
with joint_cmd k. A repeated state k is answered again with the same command (idempotent).
Real time: answer the newest state k with the newest wrench that has come and is due
(j + L <= k: each wrench from the later of tick j + L and its arrival); before the first one
is due, the first that came.
"""
from __future__ import annotations

from kinopush.coupling import first_wrench_tick, wrench_tick
from kinopush.mapper.core import MapperCore, MapperParams
from kinopush.node import DONE, RUNNING, FrameLog, NodeContext, ServiceError, pause_free_gc, timing_stats
from kinopush.scenario import Scenario
from kinopush.ticktrace import TickTrace, clock


def run_mapper(*, transport, run: str, expect: Scenario | None = None,
               core: MapperCore | None = None) -> None:
    ctx = NodeContext(service="mapper", run=run, transport=transport)
    try:
        _serve(ctx, expect=expect, core=core)
    finally:
        ctx.close()


def _serve(ctx: NodeContext, *, expect, core) -> None:
    plan_in = ctx.inbox("planner", "plan")
    joined = ctx.join_run(expect=expect)
    if joined is None:
        return
    sc = joined[0]
    lockstep = sc.run.timing == "lockstep"
    # real time: only the newest state matters (older ones are dropped, never answered late)
    state_in = ctx.inbox("plant", "state", capacity=1024 if lockstep else 4, drop_oldest=not lockstep)
    wrench_in = ctx.inbox("controller", "wrench", capacity=1024 if lockstep else 16, drop_oldest=not lockstep)
    core = core or MapperCore(params=MapperParams.from_scenario(sc))
    ctx.announce_ready()
    dec = sc.decimation
    coupling, latency = sc.run.coupling, sc.wrench_latency
    first = first_wrench_tick(coupling, latency=latency)
    last_tick, last_payload = -1, None
    held = None  # real time: the wrench in use
    compute = []
    log = FrameLog(ctx)
    trace = TickTrace.from_env("mapper")
    try:
        plan = ctx.fetch_latched("planner", "plan", plan_in, timeout=sc.run.startup_timeout)
        ctx.status(RUNNING)
        restore_gc = pause_free_gc()
        try:
            while not ctx.stop.is_set():
                t_wait = clock() if trace is not None else 0.0
                if lockstep:
                    state = state_in.wait_newer(last_tick - 1, 0.25, stop=ctx.stop)
                else:
                    state = state_in.wait_newer(last_tick, 0.25, stop=ctx.stop, newest=True)
                if state is None:
                    continue
                k = state.tick
                t_state = clock() if trace is not None else 0.0
                if k == last_tick:  # repeated state: answer again
                    if last_payload is not None:
                        ctx.t.publish(ctx.key("mapper", "joint_cmd"), last_payload)
                    state_in.discard_upto(k + 1)
                    continue
                if lockstep:
                    kw = wrench_tick(k, dec, coupling, latency=latency)
                    wrench = None
                    if kw is not None:
                        limit = sc.run.startup_timeout if k <= first else sc.run.timeout
                        wrench = wrench_in.wait_tick(kw, limit, stop=ctx.stop)
                        if wrench is None:
                            if ctx.stop.is_set():
                                break
                            raise ServiceError(f"no controller/wrench for tick {kw} within {limit:.2f} s",
                                               service="controller")
                        wrench_in.discard_upto(kw)
                else:
                    # the newest wrench that is due (j + L <= k: a fast update is held until the
                    # tick it was planned for, a late one is used when it comes); at start-up,
                    # the first to come
                    due = wrench_in.newest_upto(k - latency)
                    if due is None and held is None:
                        due = wrench_in.wait_any(sc.run.startup_timeout, stop=ctx.stop)
                        if due is None:
                            break
                    if due is not None and due is not held:  # (older ones are no longer needed)
                        held = due
                        wrench_in.discard_upto(held.tick)
                    wrench = held
                a = clock()
                cmd = core.step(state=state, wrench=wrench, plan=plan)
                b = clock()
                compute.append(b - a)
                last_payload = ctx.publish("joint_cmd", cmd)
                log.add(last_payload)
                if trace is not None:
                    trace.add((k, t_wait, t_state, a, b, clock()))
                last_tick = k
                state_in.discard_upto(k + 1)
                if k % 1000 == 0:
                    ctx.set_tick(k)
        finally:
            restore_gc()
            if trace is not None:
                trace.save(ctx.log)
        ctx.stats.update(steps=len(compute), **timing_stats(compute, "compute"))
        log.flush()
        ctx.status(DONE, "done")
    finally:
        log.flush()

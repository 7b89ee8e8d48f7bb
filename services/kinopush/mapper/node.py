"""Mapper service wiring: plant/state + controller/wrench (+ planner/plan) -> mapper/joint_cmd.

Built from the run description on the wire. Lockstep: for state k, wait for the wrench computed
at tick k - k % decimation, answer with joint_cmd k. A repeated state k is answered again with
the same command (idempotent).
"""
from __future__ import annotations

import time

from kinopush.mapper.core import MapperCore
from kinopush.node import DONE, RUNNING, NodeContext, ServiceError, timing_stats
from kinopush.scenario import Scenario


def run_mapper(*, transport, run: str, expect: Scenario | None = None,
               core: MapperCore | None = None) -> None:
    ctx = NodeContext(service="mapper", run=run, transport=transport)
    state_in = ctx.inbox("plant", "state")
    wrench_in = ctx.inbox("controller", "wrench")
    plan_in = ctx.inbox("planner", "plan")
    joined = ctx.join_run(expect=expect)
    if joined is None:
        return
    sc = joined[0]
    core = core or MapperCore(scenario=sc)
    ctx.announce_ready()
    lockstep = sc.run.timing == "lockstep"
    dec = sc.decimation
    last_tick, last_payload = -1, None
    compute = []
    plan = ctx.fetch_latched("planner", "plan", plan_in, timeout=sc.run.startup_timeout)
    ctx.status(RUNNING)
    while not ctx.stop.is_set():
        if lockstep:
            state = state_in.wait_newer(last_tick - 1, 0.25, stop=ctx.stop)
        else:  # real time: the newest state wins
            state = state_in.wait_newer(last_tick, 0.25, stop=ctx.stop)
            if state is not None and state_in.latest.tick > state.tick:
                state = state_in.latest
        if state is None:
            continue
        k = state.tick
        if k == last_tick:  # repeated state: answer again
            if last_payload is not None:
                ctx.t.publish(ctx.key("mapper", "joint_cmd"), last_payload)
            state_in.discard_upto(k + 1)
            continue
        if lockstep:
            kw = k - k % dec
            limit = sc.run.startup_timeout if k == 0 else sc.run.timeout
            wrench = wrench_in.wait_tick(kw, limit, stop=ctx.stop)
            if wrench is None:
                if ctx.stop.is_set():
                    break
                raise ServiceError(f"no controller/wrench for tick {kw} within {limit:.2f} s",
                                   service="controller")
            wrench_in.discard_upto(kw)
        else:
            wrench = wrench_in.latest or wrench_in.wait_any(sc.run.startup_timeout, stop=ctx.stop)
            if wrench is None:
                break
        a = time.perf_counter()
        cmd = core.step(state=state, wrench=wrench, plan=plan)
        compute.append(time.perf_counter() - a)
        last_payload = ctx.publish("joint_cmd", cmd)
        last_tick = k
        state_in.discard_upto(k + 1)
        if k % 1000 == 0:
            ctx.set_tick(k)
    ctx.stats.update(steps=len(compute), **timing_stats(compute, "compute"))
    ctx.status(DONE, "done")

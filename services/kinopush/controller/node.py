"""Controller service wiring: plant/state (+ planner/plan, supervisor/task) -> controller/wrench.

Computes a wrench for every state whose tick is a multiple of the decimation (25 Hz at 1 kHz).
"""
from __future__ import annotations

import time

from kinopush.controller.core import ControllerCore
from kinopush.node import DONE, RUNNING, NodeContext, pause_free_gc, stats_json
from kinopush.scenario import Scenario


def run_controller(*, scenario: Scenario, transport, core: ControllerCore | None = None) -> None:
    sc = scenario
    ctx = NodeContext(service="controller", run=sc.run.name, transport=transport)
    dec = sc.decimation
    lockstep = sc.run.timing == "lockstep"
    # only every dec-th state is used: plant/state_ctrl carries just those (real time: the newest
    # wins, older ones are dropped)
    state_in = ctx.inbox("plant", "state_ctrl", tick_filter=lambda t: t % dec == 0, drop_oldest=not lockstep)
    plan_in = ctx.inbox("planner", "plan")
    task_in = ctx.inbox("supervisor", "task")
    core = core or ControllerCore(scenario=sc)
    ctx.announce_ready()
    task = ctx.fetch_latched("supervisor", "task", task_in, timeout=sc.run.startup_timeout)
    plan = ctx.fetch_latched("planner", "plan", plan_in, timeout=sc.run.startup_timeout)
    ctx.status(RUNNING)
    pause_free_gc()  # no collector pauses in the loop (the process ends with it)
    last_tick, last_payload, compute = -1, None, []
    while not ctx.stop.is_set():
        state = state_in.wait_newer(last_tick - 1 if lockstep else last_tick, 0.25, stop=ctx.stop)
        if state is None:
            continue
        k = state.tick
        state_in.discard_upto(k + 1)
        if k == last_tick:
            if last_payload is not None and k % dec == 0:
                ctx.t.publish(ctx.key("controller", "wrench"), last_payload)
            continue
        last_tick = k
        if lockstep and k % dec != 0:
            continue
        if not lockstep and last_payload is not None and k % dec != 0:
            continue
        a = time.perf_counter()
        w = core.step(state=state, plan=plan, task=task)
        compute.append(time.perf_counter() - a)
        while core.task_problems:
            ctx.log.warning("%s", core.task_problems.pop(0))
        last_payload = ctx.publish("wrench", w)
        ctx.set_tick(k)
    ctx.status(DONE, stats_json(compute))
    ctx.close()

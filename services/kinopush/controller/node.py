"""Controller service wiring: plant/state (+ planner/plan, supervisor/task) -> controller/wrench
(+ controller/preview, what the MPC planned: for viewers).

Built from the run description on the wire. Computes a wrench for every state whose tick is a
multiple of the decimation (25 Hz at 1 kHz). When the core wants a new plan
(``ControllerCore.plan_request``: the box got away) the node publishes a PlanRequest on
controller/plan_request; in lockstep it waits for the planner's answer (planner/plan with that
request_seq) before its next update, so the run stays deterministic (the in-process runner does
the same); in real time the answer is used when it arrives.
"""
from __future__ import annotations

from kinopush.controller.core import ControllerCore
from kinopush.controller.params import ControllerParams
from kinopush.controller.preview import preview_message
from kinopush.node import DONE, RUNNING, NodeContext, ServiceError, pause_free_gc, timing_stats
from kinopush.runner import plan_request_message
from kinopush.scenario import Scenario
from kinopush.ticktrace import TickTrace, clock


def run_controller(*, transport, run: str, expect: Scenario | None = None,
                   core: ControllerCore | None = None) -> None:
    ctx = NodeContext(service="controller", run=run, transport=transport)
    joined = ctx.join_run(expect=expect)
    if joined is None:
        ctx.close()
        return
    sc, _spec, task = joined
    dec = sc.decimation
    lockstep = sc.run.timing == "lockstep"
    # only every dec-th state is used: plant/state_ctrl carries just those (real time: the newest
    # wins, older ones are dropped)
    state_in = ctx.inbox("plant", "state_ctrl", tick_filter=lambda t: t % dec == 0, drop_oldest=not lockstep,
                         capacity=1024 if lockstep else 16)
    plan_in = ctx.inbox("planner", "plan")
    core = core or ControllerCore(params=ControllerParams.from_scenario(sc))
    ctx.announce_ready()
    plan = ctx.fetch_latched("planner", "plan", plan_in, timeout=sc.run.startup_timeout)
    ctx.status(RUNNING)
    restore_gc = pause_free_gc()  # no collector pauses in the loop
    compute: list[float] = []
    trace = TickTrace.from_env("controller")
    try:
        _loop(ctx, sc, core, state_in, plan_in, plan, task, compute, trace)
    finally:
        restore_gc()
        if trace is not None:
            trace.save(ctx.log)
    ctx.stats.update(steps=len(compute), **timing_stats(compute, "compute"))
    ctx.status(DONE, "done")
    ctx.close()


def _loop(ctx, sc, core, state_in, plan_in, plan, task, compute, trace) -> None:
    dec = sc.decimation
    lockstep = sc.run.timing == "lockstep"
    last_tick, last_payload = -1, None
    asked, n_req = None, 0
    while not ctx.stop.is_set():
        t_wait = clock() if trace is not None else 0.0
        state = state_in.wait_newer(last_tick - 1 if lockstep else last_tick, 0.25, stop=ctx.stop)
        if state is None:
            continue
        k = state.tick
        t_state = clock() if trace is not None else 0.0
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
        if n_req and int(plan.request_seq) != n_req:
            answered = lambda m: int(m.request_seq) == n_req   # noqa: E731
            newer = plan_in.wait_for(answered, sc.run.startup_timeout if lockstep else 0.0, stop=ctx.stop)
            if newer is not None:
                plan = newer
            elif lockstep:
                raise ServiceError(f"no answer to plan request {n_req}", service="planner")
        a = clock()
        w = core.step(state=state, plan=plan, task=task)
        b = clock()
        compute.append(b - a)
        last_payload = ctx.publish("wrench", w)
        if trace is not None:
            trace.add((k, t_wait, t_state, a, b, clock()))
        while core.task_problems:
            ctx.log.warning("%s", core.task_problems.pop(0))
        if core.plan_request is not None and core.plan_request is not asked:
            asked = core.plan_request
            n_req += 1
            ctx.publish("plan_request", plan_request_message(seq=n_req, tick=k, request=asked))
        pv = preview_message(core, w)
        if pv is not None:
            ctx.publish("preview", pv)
        ctx.set_tick(k)

"""Planner service wiring: supervisor/task (+ controller/plan_request) -> planner/plan (latched:
served to late joiners). Each PlanRequest (the controller's re-plan) is answered with a new plan
whose request_seq is its seq.

An infeasible task is not a service error: the plan says so (ok = 0, message) and the planner
stays in the run.
"""
from __future__ import annotations

import time

from kinopush.node import DONE, RUNNING, NodeContext
from kinopush.scenario import Scenario


def run_planner(*, transport, run: str, expect: Scenario | None = None, core=None) -> None:
    """Serve run ``run``. ``core``: a PlannerCore to reuse (its NLP is built once per process)."""
    from kinopush.planner.core import PlannerCore

    ctx = NodeContext(service="planner", run=run, transport=transport)
    latest = {"payload": None}
    req_in = ctx.inbox("controller", "plan_request")
    ctx.t.serve_latched(ctx.key("planner", "plan"), lambda: latest["payload"])
    joined = ctx.join_run(expect=expect)
    if joined is None:
        ctx.close()
        return
    task = joined[2]
    core = core or PlannerCore()
    ctx.announce_ready()
    t0 = time.perf_counter()
    plan = core.solve(task=task)
    solve_s = time.perf_counter() - t0
    ctx.stats.update(steps=1, compute_median_s=solve_s, compute_p99_s=solve_s)
    latest["payload"] = ctx.publish("plan", plan)
    ctx.status(RUNNING, "plan ok" if plan.ok else f"plan not ok: {plan.message}")
    last_seq = 0
    while not ctx.stop.is_set():
        req = req_in.wait_for(lambda m: int(m.seq) > last_seq, 0.25, stop=ctx.stop)
        if req is None:
            continue
        last_seq = int(req.seq)
        latest["payload"] = ctx.publish("plan", core.solve(task=task, request=req))
    ctx.status(DONE, "done")
    ctx.close()

"""Planner service wiring: supervisor/task (+ controller/plan_request) -> planner/plan (latched:
served to late joiners). Each PlanRequest is answered with a new plan (request_seq = its seq)."""
from __future__ import annotations

from kinopush.node import DONE, ERROR, RUNNING, NodeContext
from kinopush.scenario import Scenario


def run_planner(*, scenario: Scenario, transport, core=None) -> None:
    from kinopush.planner.core import PlannerCore

    ctx = NodeContext(service="planner", run=scenario.run.name, transport=transport)
    task_in = ctx.inbox("supervisor", "task")
    req_in = ctx.inbox("controller", "plan_request")
    core = core or PlannerCore()
    latest = {"payload": None}
    ctx.t.serve_latched(ctx.key("planner", "plan"), lambda: latest["payload"])
    ctx.announce_ready()
    task = ctx.fetch_latched("supervisor", "task", task_in, timeout=scenario.run.startup_timeout)
    if task is None:
        return
    plan = core.solve(task=task)
    latest["payload"] = ctx.publish("plan", plan)
    ctx.status(RUNNING if plan.ok else ERROR, plan.message)
    last_seq = 0
    while not ctx.stop.is_set():
        req = req_in.wait_for(lambda m: int(m.seq) > last_seq, 0.25, stop=ctx.stop)
        if req is None:
            continue
        last_seq = int(req.seq)
        plan = core.solve(task=task, request=req)
        latest["payload"] = ctx.publish("plan", plan)
    ctx.status(DONE)

"""Planner service wiring: supervisor/task -> planner/plan (latched: served to late joiners)."""
from __future__ import annotations

from kinopush.node import DONE, ERROR, RUNNING, NodeContext
from kinopush.scenario import Scenario


def run_planner(*, scenario: Scenario, transport, core=None) -> None:
    from kinopush.planner.core import PlannerCore

    ctx = NodeContext(service="planner", run=scenario.run.name, transport=transport)
    task_in = ctx.inbox("supervisor", "task")
    core = core or PlannerCore()
    latest = {"payload": None}
    ctx.t.serve_latched(ctx.key("planner", "plan"), lambda: latest["payload"])
    ctx.announce_ready()
    task = ctx.fetch_latched("supervisor", "task", task_in, timeout=scenario.run.startup_timeout)
    if task is None:
        ctx.close()
        return
    plan = core.solve(task=task)
    latest["payload"] = ctx.publish("plan", plan)
    ctx.status(RUNNING if plan.ok else ERROR, plan.message)
    ctx.stop.wait()
    ctx.status(DONE)
    ctx.close()

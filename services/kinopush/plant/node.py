"""Plant service wiring: PlantCore <-> Zenoh keys (plant/state, plant/diag <- mapper/joint_cmd).

The plant is built from the run description on the wire (supervisor/run + supervisor/task).
Lockstep (default): publish state k, wait for joint_cmd k, step. Reproducible to the bit.
Real-time: step on the wall clock with the latest command; count deadline misses.
"""
from __future__ import annotations

import time

import numpy as np

from kinopush.node import DONE, ERROR, READY, RUNNING, NodeContext, ServiceError, timing_stats
from kinopush.plant.core import PlantCore
from kinopush.plant.friction import friction_model_for
from kinopush.runspec import initial_qpos_from_wire
from kinopush.scenario import Scenario, ScenarioError

#: The plant starts ticking when these are alive (the supervisor publishes the task and records).
REQUIRED = ("mapper", "controller", "planner", "supervisor")


def run_plant(*, transport, run: str, expect: Scenario | None = None,
              core: PlantCore | None = None) -> dict:
    """Serve run ``run`` to its last tick. Returns the plant's statistics ({} if the run ended
    before it began); raises ServiceError. ``expect``: a scenario file to check the wire against."""
    ctx = NodeContext(service="plant", run=run, transport=transport)
    cmd_in = ctx.inbox("mapper", "joint_cmd")
    stats = {"deadline_misses": 0, "wait_s": [], "step_s": []}
    try:
        joined = ctx.join_run(expect=expect)
        if joined is None:
            return {}
        sc, spec, _task = joined
        if core is None:
            try:
                core = PlantCore(scenario=sc, friction_model=friction_model_for(sc),
                                 initial_qpos=initial_qpos_from_wire(spec))
            except (ScenarioError, ValueError) as exc:
                raise ServiceError(f"cannot build the plant for this run: {exc}", service="plant") from None
        ctx.declare_alive()
        ctx.status(READY, "waiting for services")
        ctx.wait_alive(REQUIRED, timeout=sc.run.startup_timeout)
        r = core.reset()
        ctx.publish("state", r.state)
        ctx.publish("diag", r.diag)
        ctx.status(RUNNING, "running", tick=0)
        ctx.start_heartbeat()
        if sc.run.timing == "lockstep":
            _lockstep(ctx, core, sc, r, cmd_in, stats)
        else:
            _realtime(ctx, core, sc, cmd_in, stats)
    except ServiceError as exc:
        ctx.status(ERROR, f"{exc.service}: {exc}")
        ctx.stop.set()
        raise
    except BaseException as exc:
        ctx.status(ERROR, f"plant: {type(exc).__name__}: {exc}")
        ctx.stop.set()
        raise
    ctx.stats.update(deadline_misses=stats["deadline_misses"], steps=len(stats["step_s"]),
                     **timing_stats(stats.pop("wait_s"), "wait"),
                     **timing_stats(stats.pop("step_s"), "compute"))
    stats["dropped"] = ctx.dropped
    ctx.status(DONE, "done", tick=core.tick)
    ctx.stop.set()
    return stats


def _check_lost(ctx: NodeContext) -> None:
    if ctx.lost:
        svc = ctx.lost[0]
        raise ServiceError(f"{svc} lost liveliness (process died or disconnected)", service=svc)
    st = ctx.supervisor_status
    if st is not None:  # the supervisor ended the run (another service failed)
        raise ServiceError(f"the supervisor ended the run: {st.message}", service="supervisor")


def _lockstep(ctx, core, sc, r, cmd_in, stats) -> None:
    timeout = sc.run.timeout
    for k in range(sc.n_ticks):
        t_pub = time.perf_counter()
        limit = sc.run.startup_timeout if k == 0 else timeout
        deadline = time.monotonic() + limit
        cmd = None
        while cmd is None:
            cmd = cmd_in.wait_tick(k, min(0.25, limit))
            _check_lost(ctx)
            if cmd is None:
                if time.monotonic() > deadline:
                    missing = [s for s in REQUIRED if not ctx.alive.get(s)]
                    who = missing[0] if missing else "mapper"
                    raise ServiceError(f"no mapper/joint_cmd for tick {k} within {limit:.2f} s"
                                       + (f"; not alive: {', '.join(missing)}" if missing else ""),
                                       service=who)
                # the first state may have raced a subscription: publish it again (idempotent)
                ctx.publish("state", r.state)
        stats["wait_s"].append(time.perf_counter() - t_pub)
        cmd_in.discard_upto(k)
        t_step = time.perf_counter()
        r = core.step(tau=cmd.tau)
        stats["step_s"].append(time.perf_counter() - t_step)
        ctx.publish("state", r.state)
        if r.diag is not None:
            ctx.publish("diag", r.diag)
        if k % 1000 == 0:
            ctx.set_tick(k)


def _realtime(ctx, core, sc, cmd_in, stats) -> None:
    dt = sc.plant.dt
    t0 = time.perf_counter()
    for k in range(sc.n_ticks):
        target = t0 + (k + 1) * dt
        cmd = cmd_in.latest
        tau = cmd.tau if cmd is not None else np.zeros(16)
        t_step = time.perf_counter()
        r = core.step(tau=tau)
        stats["step_s"].append(time.perf_counter() - t_step)
        ctx.publish("state", r.state)
        if r.diag is not None:
            ctx.publish("diag", r.diag)
        _check_lost(ctx)
        now = time.perf_counter()
        if now > target:
            stats["deadline_misses"] += 1
        else:
            time.sleep(max(0.0, target - now - 5e-5))
            while time.perf_counter() < target:
                pass
        if k % 1000 == 0:
            ctx.set_tick(k)
            # the misses so far on every status (heartbeat included): the supervisor's progress line
            ctx.stats["deadline_misses"] = stats["deadline_misses"]
    stats["wall_s"] = time.perf_counter() - t0

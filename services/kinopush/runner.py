"""In-process runner: the same service cores as the Zenoh run, wired in one process.

Data flow per plant tick k (identical to the lockstep protocol, see protocol/README.md and
:mod:`kinopush.coupling`): state_k -> [controller, if k % decimation == 0] -> wrench_k; the
mapper answers state_k with the wrench the coupling and the wrench latency prescribe
(``coupling.wrench_tick``) -> joint_cmd_k; the plant steps k with joint_cmd_k (Gauss-Seidel) or
joint_cmd_(k-1) (Jacobi: the mapper's answer to state k waits for step k+1). Messages are not
re-decoded in process (the codec is exact, so a decoded copy equals the original); the
trajectory equals the multi-process lockstep run to the bit, in both couplings (tested).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from kinopush.coupling import JACOBI, wrench_tick
from kinopush.node import pause_free_gc
from kinopush.protocol import decode, load_manifest, message_types
from kinopush.scenario import Scenario
from kinopush.runspec import new_session, wire_messages

log = logging.getLogger("kinopush.runner")
_T = message_types()


@dataclass
class RunResult:
    scenario: Scenario
    wall_s: float
    sim_s: float
    ticks: int
    plan: object
    states: list = field(default_factory=list)      # decoded PlantState per tick (0..N)
    diags: list = field(default_factory=list)
    wrenches: list = field(default_factory=list)
    commands: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    #: s, wall time of ticks 1..N-1 (the steady state: without the plan and the first MPC setup)
    loop_s: float = 0.0
    run_dir: Path | None = None
    error: str | None = None

    @property
    def rtf(self) -> float:
        return self.sim_s / self.wall_s if self.wall_s > 0 else float("inf")


def make_cores(sc: Scenario):
    """Construct the four service cores for a scenario (planner, controller, mapper, plant)."""
    from kinopush.controller.core import ControllerCore
    from kinopush.controller.params import ControllerParams
    from kinopush.mapper.core import MapperCore, MapperParams
    from kinopush.plant.core import PlantCore
    from kinopush.plant.friction import friction_model_for
    from kinopush.planner.core import PlannerCore

    return (PlannerCore(), ControllerCore(params=ControllerParams.from_scenario(sc)),
            MapperCore(params=MapperParams.from_scenario(sc)),
            PlantCore(scenario=sc, friction_model=friction_model_for(sc)))


def _rt(msg):
    """Wire round trip: what a receiver gets."""
    return decode(msg.encode(), expected=msg.TYPE.name)


#: where run_inprocess records: a child process (off the tick loop), or inline in the loop
RECORD_IN = ("process", "inline")


def run_inprocess(sc: Scenario, *, run_dir: Path | None = None, keep: bool = True,
                  cores=None, progress=None, record_in: str = "process") -> RunResult:
    """Run ``sc`` to its duration in this process; optionally record to ``run_dir`` (with the
    judged summary). SIGINT/SIGTERM (main thread) end the run after the current tick, with the
    recording finished and ``error`` = 'interrupted (...)'. ``progress``: a
    :class:`kinopush.progress.RunProgress`, updated every 100 ticks.

    ``record_in``: "process" (default) records in a child process
    (:class:`kinopush.recorder_process.RecorderProcess`: the loop only hands over the wire
    frames); "inline" encodes and writes in the loop (a :class:`kinopush.recording.Recorder`:
    where no child process can be started). Both write the same file. A recorder process that
    fails raises :class:`kinopush.recorder_process.RecorderProcessError` (a RuntimeError)."""
    if record_in not in RECORD_IN:
        raise ValueError(f"record_in: {record_in!r} is not one of {list(RECORD_IN)}")
    from kinopush.controller.preview import preview_message
    from kinopush.recording import Recorder, StopSignals
    from kinopush.tasks import uses_pose_plan
    from kinopush.verdict import Reason, apply, judge

    man = load_manifest()
    run = sc.run.name
    keys = {n: man.expr(*n.split("/"), run=run) for n in (
        "supervisor/task", "supervisor/run", "planner/plan", "plant/state", "plant/diag",
        "controller/wrench", "controller/plan_request", "controller/preview", "mapper/joint_cmd")}
    rec = None
    if run_dir is not None:
        if record_in == "process":
            from kinopush.recorder_process import RecorderProcess

            rec = RecorderProcess.create(run_dir, scenario=sc, metadata={"runner": "inprocess"})
        else:
            rec = Recorder.create(run_dir, scenario=sc, metadata={"runner": "inprocess"})
    res = RunResult(scenario=sc, wall_s=0.0, sim_s=0.0, ticks=0, plan=None, run_dir=run_dir)
    t_ctrl, t_map, t_plant = [], [], []

    def emit(name, msg, tick):
        # The wire codec is exact for every field (f64 bit patterns, integers, UTF-8), so the
        # receiver's decoded copy equals ``msg``; encode only to record. (A test checks that
        # this runner's trajectory equals the Zenoh run's to the bit.)
        if rec is not None:
            rec.write_message(keys[name], msg, sim_time_s=tick * sc.plant.dt)
        return msg

    t0 = time.perf_counter()
    task = None
    stop = StopSignals()
    restore_gc = None
    if progress is not None:
        progress.start()
    try:
        with stop:
            planner, controller, mapper, plant = cores or make_cores(sc)
            task, spec = wire_messages(sc, session=new_session())
            emit("supervisor/run", spec, 0)
            task = emit("supervisor/task", task, 0)
            plan = emit("planner/plan", planner.solve(task=task), 0)
            res.plan = plan
            r = plant.reset()
            state, diag = emit("plant/state", r.state, 0), emit("plant/diag", r.diag, 0)
            dec = sc.decimation
            coupling, latency = sc.run.coupling, sc.wrench_latency
            jacobi = coupling == JACOBI
            wrench = None
            #: controller tick -> its wrench, until no later state is answered with it
            wrench_at: dict = {}
            asked, n_req = None, 0
            pending = None  # Jacobi: the mapper's answer to the previous state
            t_loop = None
            restore_gc = pause_free_gc()
            for k in range(sc.n_ticks):
                if stop.signum is not None:
                    res.error = stop.describe()
                    break
                if k == 1:
                    t_loop = time.perf_counter()
                if keep:
                    res.states.append(state)
                    if diag is not None:
                        res.diags.append(diag)
                if k % dec == 0:
                    a = time.perf_counter()
                    wrench = emit("controller/wrench", controller.step(state=state, plan=plan, task=task), k)
                    t_ctrl.append(time.perf_counter() - a)
                    wrench_at[k] = wrench
                    if rec is not None:
                        pv = preview_message(controller, wrench)
                        if pv is not None:
                            emit("controller/preview", pv, k)
                    if controller.plan_request is not None and controller.plan_request is not asked:
                        # a re-plan: the planner answers before the controller's next update (the
                        # multi-process run does the same: the controller waits for the answer)
                        asked = controller.plan_request
                        n_req += 1
                        req = emit("controller/plan_request", plan_request_message(
                            seq=n_req, tick=k, request=asked), k)
                        plan = emit("planner/plan", planner.solve(task=task, request=req), k)
                    while controller.task_problems:
                        log.warning("%s", controller.task_problems.pop(0))
                    if keep:
                        res.wrenches.append(wrench)
                kw = wrench_tick(k, dec, coupling, latency=latency)
                if kw is not None and len(wrench_at) > 1:
                    for j in [j for j in wrench_at if j < kw]:
                        del wrench_at[j]
                a = time.perf_counter()
                cmd = emit("mapper/joint_cmd", mapper.step(
                    state=state, wrench=None if kw is None else wrench_at[kw], plan=plan), k)
                b = time.perf_counter()
                if jacobi:
                    cmd, pending = (cmd if pending is None else pending), cmd
                r = plant.step_command(cmd)
                t_plant.append(time.perf_counter() - b)
                t_map.append(b - a)
                if keep:
                    res.commands.append(cmd)
                state = emit("plant/state", r.state, k + 1)
                diag = emit("plant/diag", r.diag, k + 1) if r.diag is not None else None
                res.ticks = k + 1
                if progress is not None and res.ticks % 100 == 0:
                    progress.update(state)
            if t_loop is not None:
                res.loop_s = time.perf_counter() - t_loop
            if keep:
                res.states.append(state)
                if diag is not None:
                    res.diags.append(diag)
    except Exception as exc:
        res.error = f"{type(exc).__name__}: {exc}"
        raise
    finally:
        if restore_gc is not None:
            restore_gc()
        if progress is not None:
            progress.close()
        res.wall_s = time.perf_counter() - t0
        res.sim_s = res.ticks * sc.plant.dt
        res.timings = {n: _stats(v) for n, v in (("controller", t_ctrl), ("mapper", t_map),
                                                  ("plant", t_plant))}
        if rec is not None:
            from kinopush.summary import summarize_states

            summary = None
            if keep:
                summary = summarize_states(res.states, res.diags, scenario=sc, wall_s=res.wall_s,
                                           extra={"runner": "inprocess", "error": res.error,
                                                  "timings": res.timings})
                failure = []
                if stop.signum is not None:
                    failure = [Reason.of("interrupted", res.error, exit_code=128 + stop.signum)]
                elif res.error is not None:
                    failure = [Reason.of("service_failed", res.error)]
                apply(summary, judge(summary, plan=res.plan,
                                     plan_needed=task is not None and uses_pose_plan(task),
                                     extra=failure))
            rec.close(summary=summary)
    return res


def plan_request_message(*, seq: int, tick: int, request):
    """ControllerCore.plan_request ((p_box_W, yaw)) as a PlanRequest message."""
    p_box, yaw = request
    return _T["PlanRequest"].make(seq=seq, tick=tick, p_box_W=np.asarray(p_box, float), yaw_box=float(yaw))


def _stats(v) -> dict:
    if not v:
        return {}
    a = np.asarray(v) * 1e3
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "n": len(a)}

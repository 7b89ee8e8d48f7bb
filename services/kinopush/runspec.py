"""The run on the wire: a Scenario as the latched Task + RunSpec pair, and back.

The supervisor publishes both (``supervisor/task``, ``supervisor/run``). A service builds all it
needs from them with :func:`scenario_from_wire` - no scenario file - and, when it was given a
file as well, :func:`scenario_mismatch` names every field where the file and the wire differ.
Everything round-trips exactly (f64 bit patterns, JSON floats by ``repr``), so a service built
from the wire behaves bit for bit like one built from the file (tested).
"""
from __future__ import annotations

import dataclasses
import json
import math
import random
from pathlib import Path

import numpy as np

from kinopush.protocol import message_types
from kinopush.scenario import RunConfig, Scenario, ScenarioError, from_dict, to_dict
from kinopush.tasks import task_from_scenario

__all__ = ["run_spec_from_scenario", "scenario_from_wire", "scenario_mismatch", "task_from_scenario",
           "wire_messages", "new_session"]

#: coupling of a scenario whose RunConfig has no ``coupling`` field
DEFAULT_COUPLING = "gauss-seidel"
_HAS_COUPLING = any(f.name == "coupling" for f in dataclasses.fields(RunConfig))


def new_session() -> int:
    """A random non-zero 64-bit id for one run instance (RunSpec.session)."""
    return random.SystemRandom().randrange(1, 2**64)


def _fmu_path(sc: Scenario) -> str:
    """plant.fmu as the plant must open it: a relative path is relative to the scenario file."""
    p = sc.plant.fmu
    if p and not Path(p).is_absolute() and sc.source:
        return str((Path(sc.source).parent / p).resolve())
    return p


def run_spec_from_scenario(sc: Scenario, *, session: int):
    """The RunSpec message of ``sc`` (the initial state: :func:`kinopush.models.initial_qpos`)."""
    from kinopush.models import initial_qpos

    R = message_types()["RunSpec"]
    q0 = initial_qpos()
    return R.make(
        session=session, duration=sc.run.duration, n_ticks=sc.n_ticks, dt=sc.plant.dt,
        substeps=sc.plant.substeps, timing=R.enum_value("timing", sc.run.timing),
        coupling=getattr(sc.run, "coupling", DEFAULT_COUPLING), mapper_command=sc.mapper.command,
        controller_rate_hz=sc.controller.rate_hz, decimation=sc.decimation,
        controller_latency=sc.controller.latency, wrench_latency=sc.wrench_latency,
        horizon=sc.controller.horizon, timeout=sc.run.timeout,
        startup_timeout=sc.run.startup_timeout, seed=sc.run.seed,
        friction=R.enum_value("friction", sc.plant.friction), fmu_path=_fmu_path(sc),
        mu_static=sc.plant.mu_static, v_stribeck=sc.plant.v_stribeck, c_viscous=sc.plant.c_viscous,
        disturbances=json.dumps([[*d.force, d.start, d.duration] for d in sc.disturbance]),
        p_WB0=q0[0:3], quat_WB0_wxyz=q0[3:7], q0=q0[7:])


def wire_messages(sc: Scenario, *, session: int):
    """(Task, RunSpec) of a scenario: what the supervisor serves."""
    return task_from_scenario(sc), run_spec_from_scenario(sc, session=session)


def _json_list(text: str, field: str, n: int) -> list:
    try:
        v = json.loads(text or "[]")
    except ValueError:
        v = None
    if not isinstance(v, list) or not all(
            isinstance(w, list) and len(w) == n and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in w)
            for w in v):
        raise ScenarioError(field, text, f"a JSON list of {n}-number lists")
    return v


def _enum(mt, field: str, value: int, where: str) -> str:
    names = mt.enums[field]
    if not 0 <= int(value) < len(names):
        raise ScenarioError(where, int(value), f"0..{len(names) - 1} ({', '.join(names)})")
    return names[int(value)]


def scenario_from_wire(*, run: str, spec, task) -> Scenario:
    """The Scenario described by a RunSpec and a Task (run id ``run``), validated like a file.

    Raises ScenarioError naming the message field (``RunSpec.x`` / ``Task.x``) or the scenario
    field it maps to, with the allowed range."""
    T, R = message_types()["Task"], message_types()["RunSpec"]
    run_sec = {"name": run, "duration": float(spec.duration),
               "timing": _enum(R, "timing", spec.timing, "RunSpec.timing"), "seed": int(spec.seed),
               "timeout": float(spec.timeout), "startup_timeout": float(spec.startup_timeout)}
    if _HAS_COUPLING:
        run_sec["coupling"] = spec.coupling
    elif spec.coupling not in ("", DEFAULT_COUPLING):
        raise ScenarioError("RunSpec.coupling", spec.coupling, f"'{DEFAULT_COUPLING}'")
    data = {
        "run": run_sec,
        "box": {"size": [float(x) for x in task.box_size_m], "mass": float(task.box_mass_kg),
                "mu_ground": float(task.mu_ground), "mu_hand": float(task.mu_hand),
                "position": [float(task.p_box0_W[0]), float(task.p_box0_W[1])],
                "yaw": float(task.yaw_box0), "enabled": bool(task.box_present)},
        "robot": {"mu_foot": float(task.mu_foot)},
        "command": {"mode": _enum(T, "mode", task.mode, "Task.mode"),
                    "approach": _enum(T, "approach", task.approach, "Task.approach"),
                    "velocity": [float(x) for x in task.v_cmd_B], "start_time": float(task.t_start),
                    "yaw_waypoints": _json_list(task.waypoints, "Task.waypoints", 2),
                    "path_waypoints": _json_list(task.path_waypoints, "Task.path_waypoints", 3)},
        "disturbance": [{"force": d[0:3], "start": d[3], "duration": d[4]}
                        for d in _json_list(spec.disturbances, "RunSpec.disturbances", 5)],
        "plant": {"dt": float(spec.dt), "substeps": int(spec.substeps),
                  "friction": _enum(R, "friction", spec.friction, "RunSpec.friction"),
                  "fmu": spec.fmu_path, "mu_static": float(spec.mu_static),
                  "v_stribeck": float(spec.v_stribeck), "c_viscous": float(spec.c_viscous)},
        "controller": {"rate_hz": float(spec.controller_rate_hz), "horizon": int(spec.horizon),
                       "latency": float(spec.controller_latency)},
        "mapper": {"command": spec.mapper_command},
    }
    sc = from_dict(data)
    # the derived numbers a third-party service reads must agree with the ones we derive
    for name, want, src in (("n_ticks", sc.n_ticks, "duration and dt"),
                            ("decimation", sc.decimation, "dt and controller_rate_hz"),
                            ("wrench_latency", sc.wrench_latency, "dt and controller_latency")):
        if int(getattr(spec, name)) != want:
            raise ScenarioError(f"RunSpec.{name}", int(getattr(spec, name)), f"{want} (derived from {src})")
    if abs(float(task.p_box0_W[2]) - sc.box.size[2] / 2) > 1e-12:
        raise ScenarioError("Task.p_box0_W[2]", float(task.p_box0_W[2]),
                            f"the box half height {sc.box.size[2] / 2} (the box rests on the floor)")
    return sc


def initial_qpos_from_wire(spec) -> np.ndarray:
    """Robot qpos at tick 0 from a RunSpec: p_WB0, quat_WB0_wxyz, q0 (23 values)."""
    return np.concatenate((spec.p_WB0, spec.quat_WB0_wxyz, spec.q0))


def scenario_mismatch(expected: Scenario, got: Scenario) -> list[str]:
    """Where ``expected`` (a scenario file) and ``got`` (the wire) differ: one
    ``"section.field: file X, wire Y"`` per field. The run id (run.name) is not compared."""
    a, b = to_dict(expected), to_dict(got)
    a["plant"]["fmu"], b["plant"]["fmu"] = _fmu_path(expected), _fmu_path(got)
    out = []
    for sec in a:
        if sec == "disturbance":
            if a[sec] != b[sec]:
                out.append(f"disturbance: file {a[sec]}, wire {b[sec]}")
            continue
        for k, v in a[sec].items():
            if (sec, k) != ("run", "name") and b[sec].get(k) != v:
                out.append(f"{sec}.{k}: file {v!r}, wire {b[sec].get(k)!r}")
    return out
